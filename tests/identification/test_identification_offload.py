"""The decisions after a collision trip run off the loop's cycle thread (rtdaemon.cycle.identify,
rtdaemon.cycle.offload): the same events in the same cycles in lockstep as deciding inline; on
the realtime clock a slow decision holds no cycle; a failing one is an event and the stop
holds; a re-arm discards a decision in flight; the worker does not run at SCHED_FIFO."""

import json
import os
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from drivers.tables import encode_reaction
from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.core.isolation import STAGE_CLASSIFY, STAGE_IDENTIFY, ContactIdentifier
from rtdaemon.core.pipeline import ResidualPipeline
from rtdaemon.cycle.identify import TripFollowUp
from rtdaemon.cycle.offload import WORKER_NICE, worker_fifo_priority
from rtdaemon.tools.simulate import simulate

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
PERIOD_S = CFG.cycle.period_s
Q = np.array([0.0, 0.5, 0.0, 1.2, 0.0, 0.7, 0.0])
TRIP = 150
#: the identify decision falls due this many recorded samples after the trip
WINDOW = int(round(CFG.identification.window_s / PERIOD_S))
#: how long a gated decision may wait for the test to open its gate, s (a failure, never hit)
GATE_S = 20.0
#: fields the follow-up adds to a decision's own (not the decision's result)
ADDED = {"trip_cycle", "due_cycle", "compute_ms", "sample_cycle", "body_region", "regions_may_meet"}


@pytest.fixture(scope="module")
def pipe():
    return ResidualPipeline.from_config(CFG)


def _follow_up(pipe, wait):
    events = []
    reactions = []
    fu = TripFollowUp.from_config(
        CFG,
        pipe,
        lambda kind, cycle, **f: events.append((kind, cycle, f)),
        reactions.append,
        wait_for_result=wait,
    )
    return fu, events, reactions


class _Supervisor:
    """What the follow-up reads of the supervisor: its trips and its state."""

    def __init__(self):
        self.trips = []
        self.state = SimpleNamespace(name="ARMED")

    def trip(self, cycle):
        self.trips.append(SimpleNamespace(cycle=cycle, reason=1))  # StopReason.COLLISION
        self.state = SimpleNamespace(name="STOPPED")

    def rearm(self):
        self.state = SimpleNamespace(name="ARMED")


def _residual(pipe, cycle, trip, joints=(1, 3)):
    """Zero before the trip; from it, twice the collision level on ``joints`` (0-based)."""
    r = np.zeros(CFG.n_joints)
    if trip is not None and cycle >= trip:
        for j in joints:
            r[j] = 2.0 * pipe.detector.thresholds_nm[j] * (1.0 + 0.01 * (cycle - trip))
    return r


def _cycle(fu, sup, pipe, cycle, trip, joints=(1, 3)):
    fu.after_decide(
        cycle,
        cycle * PERIOD_S,
        True,
        sup,
        Q,
        np.zeros(CFG.n_joints),
        _residual(pipe, cycle, trip, joints),
    )


def _gate(fu, stage_name="identify"):
    """Hold the worker's decision until the test opens the gate (the decision's true work
    after that); ``started`` is set once the worker is in it."""
    gate, started = threading.Event(), threading.Event()
    orig = getattr(fu.decider, stage_name)

    def gated():
        started.set()
        if not gate.wait(GATE_S):
            raise TimeoutError("the test never opened the gate")
        return orig()

    setattr(fu.decider, stage_name, gated)
    return gate, started


def _json(fields):
    return json.loads(json.dumps(fields))


# ---------------------------------------------------------------- lockstep: as inline


def test_a_lockstep_run_gives_the_inline_decisions_in_the_same_cycles(tmp_path, monkeypatch):
    # what the loop recorded (float64 copies), to decide inline on afterwards
    log, trips = [], []
    record, trip = ContactIdentifier.record, ContactIdentifier.trip

    def logged_record(self, t_s, q, qd, residual):
        log.append((t_s, q.copy(), qd.copy(), residual.copy(), self.thresholds_nm.copy()))
        record(self, t_s, q, qd, residual)

    def logged_trip(self):
        trips.append(len(log) - 1)
        trip(self)

    monkeypatch.setattr(ContactIdentifier, "record", logged_record)
    monkeypatch.setattr(ContactIdentifier, "trip", logged_trip)
    e = simulate(CFG, "clamp_hand", audit_parent=tmp_path, report=False)
    monkeypatch.undo()
    events = [json.loads(line) for line in (tmp_path / e["run_dir"] / "events.jsonl").open()]
    ident = next(x for x in events if x["event"] == "identified")
    kind = next(x for x in events if x["event"] == "contact_kind")
    assert not [x for x in events if x["event"] == "identification_failed"]
    # the cycles the inline decisions had (recorded from the code that decided inline), each
    # delivered in the cycle it fell due
    assert (ident["trip_cycle"], ident["cycle"], ident["due_cycle"]) == (662, 672, 672)
    assert (kind["cycle"], kind["due_cycle"]) == (726, 726)
    assert ident["sample_cycle"] == 672 and ident["at_s"] == pytest.approx(0.672)
    assert ident["link_eq31"] == 4 and ident["joints_active"] == [2, 4]
    assert ident["peak_residual_nm"] == [0.5176, 74.7625, 0.2479, 38.5664, 0.0761, 0.0943, 0.0647]
    assert kind["contact_kind"] == "clamp"
    assert kind["reaction"]["reaction_byte"] == 18  # category 1, release back_off
    # and every field as the same decisions made inline on what the loop recorded
    ref = TripFollowUp.from_config(
        CFG, ResidualPipeline.from_config(CFG), lambda *a, **k: None, None
    )
    ri = ref.identifier
    ri.thresholds_nm = np.zeros(CFG.n_joints)
    decided = {}
    for k, (t_s, q, qd, r, thr) in enumerate(log):
        ri.thresholds_nm[:] = thr
        ri.record(t_s, q, qd, r)
        if k == trips[0]:
            ri.trip()
        if not ri.tripped:
            continue
        stage = ri.step()
        cycle = int(round(t_s / PERIOD_S))
        if stage == STAGE_IDENTIFY:
            decided["identified"] = (cycle, ri.identify())
        elif stage == STAGE_CLASSIFY:
            decided["contact_kind"] = (cycle, ri.classify())
            break
    cycle, fields = decided["identified"]
    assert cycle == ident["cycle"]
    assert ident["sample_cycle"] == cycle - fields.pop("samples_ago")
    assert {k: v for k, v in ident.items() if k in fields} == _json(fields)
    cycle, fields = decided["contact_kind"]
    assert cycle == kind["cycle"]
    assert {k: v for k, v in kind.items() if k in fields} == _json(fields)


# ---------------------------------------------------------------- realtime: never waits


def test_a_slow_decision_holds_no_cycle_and_decides_on_the_due_cycles_copy(pipe):
    fu, events, _ = _follow_up(pipe, wait=False)
    ref, _, _ = _follow_up(pipe, wait=False)  # the same history, decided inline at the due cycle
    gate, started = _gate(fu)
    sup, ref_sup = _Supervisor(), _Supervisor()
    due = TRIP + WINDOW
    inline = None
    try:
        for c in range(due + 1):
            if c == TRIP:
                sup.trip(c)
                ref_sup.trip(c)
            _cycle(fu, sup, pipe, c, TRIP)
            ref.identifier.record(c * PERIOD_S, Q, np.zeros(CFG.n_joints), _residual(pipe, c, TRIP))
            if c == TRIP:
                ref.identifier.trip()
        inline = ref.identifier.identify()
        assert started.wait(GATE_S)  # the decision is running on the worker...
        # ...and the loop goes on: more cycles than the ring holds, all while the decision
        # cannot end (its gate is shut); a waiting after_decide would hang here until the gate
        # timed out, and the decision would then fail instead of being identified
        held = fu.identifier.capacity + 10
        for c in range(due + 1, due + 1 + held):
            _cycle(fu, sup, pipe, c, TRIP)
        assert fu.worker.busy and not [e for e in events if e[0] == "identified"]
    finally:
        gate.set()
    assert fu.worker.wait(GATE_S)
    delivered = due + 1 + held
    _cycle(fu, sup, pipe, delivered, TRIP)
    fu.close()
    ((kind, cycle, fields),) = [e for e in events if e[0] == "identified"]
    assert cycle == delivered and fields["due_cycle"] == due and fields["trip_cycle"] == TRIP
    assert fields["sample_cycle"] == due - inline.pop("samples_ago")
    # decided on the ring as it was at the due cycle, not as the loop overwrote it since
    assert {k: v for k, v in fields.items() if k not in ADDED} == inline
    assert fields["compute_ms"] > 0


# ---------------------------------------------------------------- failures


@pytest.mark.parametrize("stage", ["identify", "classify"])
def test_a_failing_decision_is_an_event_and_the_stop_holds(pipe, stage):
    fu, events, reactions = _follow_up(pipe, wait=True)
    later = []

    def boom():
        raise ValueError("no estimate here")

    setattr(fu.decider, stage, boom)
    if stage == "identify":
        fu.decider.classify = lambda: later.append("classify")
    sup = _Supervisor()
    category = encode_reaction(CFG.reaction.category)
    kind_max = int(round(CFG.identification.kind_window_max_s / PERIOD_S))
    for c in range(TRIP + kind_max + 50):
        if c == TRIP:
            sup.trip(c)
        _cycle(fu, sup, pipe, c, TRIP)  # never raises
    fu.close()
    failed = [e for e in events if e[0] == "identification_failed"]
    assert len(failed) == 1, events
    _, cycle, fields = failed[0]
    assert fields["stage"] == stage and fields["error_type"] == "ValueError"
    assert fields["error"] == "no estimate here" and fields["due_cycle"] == cycle
    assert fields["trip_cycle"] == TRIP and fields["reaction_byte"] == category
    assert not [e for e in events if e[0] == "contact_kind"]
    assert [e[0] for e in events].count("identified") == (stage == "classify")
    # the trip's category, no release: the stop holds
    assert fu.reaction == category and reactions[-1] == category
    assert later == []  # nothing decided after a failed identify


def test_a_rearm_while_a_decision_is_in_flight_discards_it(pipe):
    fu, events, reactions = _follow_up(pipe, wait=False)
    gate, started = _gate(fu)
    sup = _Supervisor()
    due = TRIP + WINDOW
    try:
        for c in range(due + 1):
            if c == TRIP:
                sup.trip(c)
            _cycle(fu, sup, pipe, c, TRIP)
        assert started.wait(GATE_S)
        sup.rearm()  # granted while the decision runs
        for c in range(due + 1, due + 20):
            _cycle(fu, sup, pipe, c, None)
        assert fu.reaction == 0
    finally:
        gate.set()
    assert fu.worker.wait(GATE_S)
    second = due + 40
    for c in range(due + 20, second):
        _cycle(fu, sup, pipe, c, None)
    # the forgotten trip's result was discarded, not applied
    assert not [e for e in events if e[0] != "identification_failed"] and not events
    assert fu.identified is None and fu.identifier.identification is None
    assert fu.reaction == 0 and reactions[-1] == 0
    # the next trip is decided on its own history (another joint), delivered as its own
    fu.wait_for_result = True
    for c in range(second, second + WINDOW + 1):
        if c == second:
            sup.trip(c)
        _cycle(fu, sup, pipe, c, second, joints=(0,))
    fu.close()
    ((_, cycle, fields),) = events
    assert fields["trip_cycle"] == second and fields["due_cycle"] == cycle == second + WINDOW
    assert fields["joints_active"] == [1] and fields["at_s"] >= second * PERIOD_S


# ---------------------------------------------------------------- the thread


@pytest.mark.parametrize(
    ("creator", "expected"),
    [
        # the loop at the shipped rt_priority: one below it, so nothing but the loop preempts
        # it while it holds the GIL (not the audit writer's boost, 70, nor other realtime work)
        ((os.SCHED_FIFO, 80), (os.SCHED_FIFO, 79, None)),
        ((os.SCHED_FIFO, 5), (os.SCHED_FIFO, 4, None)),
        # a loop at 1 leaves nothing below it: an ordinary thread at nice -20
        ((os.SCHED_FIFO, 1), (os.SCHED_OTHER, 0, WORKER_NICE)),
        # made by an ordinary thread (lockstep, a daemon refused SCHED_FIFO)
        ((os.SCHED_OTHER, 0), (os.SCHED_OTHER, 0, WORKER_NICE)),
    ],
)
def test_the_worker_sets_its_priority_below_the_loop_that_made_it(pipe, creator, expected):
    before = os.sched_getscheduler(0), os.sched_getparam(0).sched_priority
    try:
        os.sched_setscheduler(0, creator[0], os.sched_param(creator[1]))
    except PermissionError:
        pytest.skip("this host grants no SCHED_FIFO (not root): nothing is inherited")
    seen = []
    try:
        fu, events, _ = _follow_up(pipe, wait=True)

        def probe():
            seen.append(os.sched_getscheduler(0))
            seen.append(os.sched_getparam(0).sched_priority)
            tid = threading.get_native_id()
            seen.append(None if seen[0] == os.SCHED_FIFO else os.getpriority(os.PRIO_PROCESS, tid))
            raise RuntimeError("probed")

        fu.decider.identify = probe
        fu.start()  # as the loop's start does, from its (here: this) thread
        sup = _Supervisor()
        for c in range(TRIP + WINDOW + 1):
            if c == TRIP:
                sup.trip(c)
            _cycle(fu, sup, pipe, c, TRIP)
    finally:
        os.sched_setscheduler(0, before[0], os.sched_param(before[1]))
    assert fu.close()
    assert tuple(seen) == expected
    assert (fu.worker.policy, fu.worker.priority, fu.worker.nice) == expected
    assert [e[0] for e in events] == ["identification_failed"]


def test_the_worker_fifo_priority_is_one_below_the_loop():
    assert [worker_fifo_priority(p) for p in (99, 80, 2, 1, 0)] == [98, 79, 1, None, None]


def test_close_waits_a_bounded_time_and_the_loop_closes_the_worker(pipe, tmp_path):
    fu, _, _ = _follow_up(pipe, wait=False)
    gate, started = _gate(fu)
    sup = _Supervisor()
    try:
        for c in range(TRIP + WINDOW + 1):
            if c == TRIP:
                sup.trip(c)
            _cycle(fu, sup, pipe, c, TRIP)
        assert started.wait(GATE_S)
        assert fu.close(timeout_s=0.05) is False  # still deciding: not waited for past the bound
        assert fu.worker._thread is not None and fu.worker._thread.daemon
    finally:
        gate.set()
    assert fu.close() is True and fu.worker._thread is None
    # the loop starts its worker with itself and stops it in its close
    from rtdaemon.tools.rig import Rig

    with Rig(CFG, hold_q=Q, audit=False) as rig:
        rig.run(3)
        thread = rig.loop.follow_up.worker._thread
        assert thread is not None and thread.is_alive()
    assert not thread.is_alive()
