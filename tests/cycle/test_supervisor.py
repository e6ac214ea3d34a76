"""The supervisor without a bus: evidence in, state out.

Arming (the on-time streak, what may wait and what trips before arming, the start-up timeout),
trips, STOPPED's behaviour (STOP every cycle, crossings and new faults still recorded), the
latch and its persistence, re-arm, and the shutdown sequence.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import pytest

from drivers import StopReason
from rtdaemon.cycle.faults import FaultCode, Verdict
from rtdaemon.cycle.supervisor import (
    QUIET_CYCLES_BEFORE_NEW_EVENT,
    SHUTDOWN_STOP_MAX_S,
    SHUTDOWN_STOP_MIN_CYCLES,
    State,
    Supervisor,
)

T = 0.001


class Facts:
    """Records what would be persisted; can be made to fail."""

    def __init__(self, fail: bool = False) -> None:
        self.latched: dict[str, Any] | None = None
        self.fail = fail
        self.cleared = 0

    def set_latched(self, **trip: Any) -> tuple[bool, str]:
        if self.fail:
            return False, "read-only (test)"
        self.latched = trip
        return True, "ok"

    def clear_latched(self) -> tuple[bool, str]:
        if self.fail:
            return False, "read-only (test)"
        self.latched = None
        self.cleared += 1
        return True, "ok"


class Run:
    def __init__(self, arm_after: int = 3, timeout_s: float = 0.05, **kw: Any) -> None:
        self.events: list[tuple[str, int | None, dict]] = []
        self.sup = Supervisor(
            period_s=T,
            arm_after_on_time=arm_after,
            startup_timeout_s=timeout_s,
            emit=lambda kind, cycle=None, **f: self.events.append((kind, cycle, f)),
            **kw,
        )
        self.cycle = -1
        self.sup.begin(0, 0.0)

    def step(
        self,
        code: FaultCode = FaultCode.NONE,
        *,
        crossed: bool = False,
        late: bool = False,
        may_wait: bool = False,
        seen: bool = True,
        quick_stopped: bool = False,
        expected_when_stopped: bool = False,
    ) -> State:
        self.cycle += 1
        v = Verdict(
            code=code,
            detail={"x": 1} if code is not FaultCode.NONE else {},
            late=late,
            may_wait=may_wait,
            expected_when_stopped=expected_when_stopped,
        )
        self.sup.decide(
            self.cycle,
            self.cycle * T,
            v,
            crossed,
            lambda: {"joints": [4], "link": 4},
            lambda: 0b1000,
            seen,
            quick_stopped,
        )
        self.sup.after_write(self.cycle)
        return self.sup.state

    def kinds(self) -> list[str]:
        return [k for k, _, _ in self.events]


def test_arms_after_the_on_time_streak_and_every_source_seen():
    r = Run(arm_after=3)
    assert r.step(seen=False) is State.STARTING
    assert r.step() is State.STARTING  # on time 2
    assert r.step() is State.ARMED  # on time 3, every source seen
    assert r.kinds() == ["arm"]


def test_late_cycles_before_arming_reset_the_streak_instead_of_tripping():
    r = Run(arm_after=3)
    r.step()
    r.step()
    assert r.step(FaultCode.DEADLINE_MISS, late=True, may_wait=True) is State.STARTING
    r.step()
    r.step()
    assert r.sup.state is State.STARTING
    assert r.step() is State.ARMED
    assert r.sup.trips == []


def test_a_fault_that_cannot_wait_trips_before_arming():
    r = Run()
    assert r.step(FaultCode.BAD_FRAMES) is State.STOPPED
    assert r.sup.trip.fault is FaultCode.BAD_FRAMES
    assert r.sup.stop_args == (int(StopReason.E2E_FAULT), 0, 0)


@pytest.mark.parametrize("seen", [False, True])
def test_not_armed_by_the_start_up_timeout_is_a_trip(seen):
    r = Run(arm_after=3, timeout_s=0.01)
    for _ in range(11):
        r.step(FaultCode.DEADLINE_MISS, late=True, may_wait=True, seen=seen)
    assert r.sup.state is State.STARTING
    r.step(FaultCode.DEADLINE_MISS, late=True, may_wait=True, seen=seen)
    assert r.sup.trip.fault is FaultCode.STARTUP_TIMEOUT
    fault = [f for k, _, f in r.events if k == "fault"][0]
    assert fault["code"] == "STARTUP_TIMEOUT" and "timeout_s" in fault


def test_armed_trips_on_a_crossing_and_stays_stopped_sending_stop():
    r = Run(arm_after=1)
    r.step()
    assert r.step(crossed=True) is State.STOPPED
    trip = r.sup.trip
    assert trip.reason is StopReason.COLLISION and trip.joint_mask == 0b1000
    for _ in range(20):  # nothing re-arms by itself; STOP every cycle
        r.step()
        assert r.sup.state is State.STOPPED and r.sup.stop_args == (1, 0b1000, 1)


def test_stopped_still_records_crossings_and_new_faults_at_their_onset():
    r = Run(arm_after=1)
    r.step()
    r.step(FaultCode.FRAME_MISSING)  # the trip, cycle 1
    n = len(r.events)
    r.step(FaultCode.FRAME_MISSING)  # the trip's cause going on: not news
    r.step(crossed=True)  # cycle 3: a crossing while latched
    r.step(crossed=True)  # still over: no second event
    r.step()
    r.step(crossed=True)  # back within 20 cycles: the same contact hovering, not news
    for _ in range(QUIET_CYCLES_BEFORE_NEW_EVENT):
        r.step()
    r.step(crossed=True)  # cycle 27: a new crossing after a quiet spell
    r.step(FaultCode.DRIVE_FAULT)  # cycle 28: a new fault
    r.step(FaultCode.DRIVE_FAULT)
    r.step(FaultCode.DRIVE_FAULT, expected_when_stopped=True)  # quick stop: our own doing
    later = [(k, c, f.get("while_stopped")) for k, c, f in r.events[n:]]
    assert later == [("collision", 3, True), ("collision", 27, True), ("fault", 28, True)]
    assert len(r.sup.trips) == 1  # recorded, not a new trip
    assert r.sup.fault_onsets == {"FRAME_MISSING": 1, "DRIVE_FAULT": 28}


def test_a_trip_persists_the_latch_and_only_a_granted_rearm_clears_it():
    facts = Facts()
    r = Run(arm_after=1, facts=facts)
    r.step()
    r.sup.decide(1, T, Verdict(code=FaultCode.IMPLAUSIBLE), False, dict, int, True, False)
    assert r.sup.state is State.STOPPED and r.sup.stop_args is not None
    assert facts.latched is None  # not before the cycle's STOP is on the bus ...
    r.sup.after_write(1)
    assert facts.latched == {"reason": "E2E_FAULT", "fault": "IMPLAUSIBLE", "cycle": 1}
    ok, why = r.sup.rearm(2, "test", "IMPLAUSIBLE: an implausible value 0 cycles ago")
    assert not ok and "implausible" in why and facts.latched is not None
    assert r.sup.state is State.STOPPED
    ok, why = r.sup.rearm(3, "test", None)
    assert ok and facts.latched is None and r.sup.state is State.ARMED
    assert r.sup.stop_args is None
    assert r.kinds()[-2:] == ["rearm_refused", "rearm"]


def test_rearm_is_refused_when_the_cleared_latch_cannot_be_persisted():
    facts = Facts()
    r = Run(arm_after=1, facts=facts)
    r.step()
    r.step(crossed=True)
    facts.fail = True
    ok, why = r.sup.rearm(3, "test", None)
    assert not ok and "cannot be persisted" in why and r.sup.state is State.STOPPED


def test_a_failed_latch_write_is_said_and_stays_stopped():
    r = Run(arm_after=1, facts=Facts(fail=True))
    r.step()
    r.step(crossed=True)
    assert r.sup.state is State.STOPPED and "latch_persist_failed" in r.kinds()


def test_rearm_when_not_stopped_is_refused():
    r = Run(arm_after=1)
    r.step()
    ok, why = r.sup.rearm(1, "test", None)
    assert not ok and "not stopped" in why


def test_a_latched_start_is_stopped_from_the_first_cycle_and_never_arms_by_itself():
    facts = Facts()
    r = Run(
        arm_after=1,
        facts=facts,
        latched_why="the previous run did not end cleanly",
        latched_reason=StopReason.FRAME_TIMEOUT,
    )
    assert r.sup.state is State.STOPPED and r.sup.start_latched
    assert r.sup.stop_args == (int(StopReason.FRAME_TIMEOUT), 0, 0)
    assert r.kinds() == ["latched_at_start"]
    r.sup.after_write(0)
    assert facts.latched is not None  # a clean exit from here keeps it latched
    for _ in range(50):
        assert r.step() is State.STOPPED
    assert r.sup.trip.fault is FaultCode.LATCHED_AT_START
    ok, _ = r.sup.rearm(51, "test", None)
    assert ok and r.sup.state is State.ARMED and facts.latched is None


def test_shutdown_from_armed_sends_stop_shutdown_for_a_bounded_few_cycles_and_latches_nothing():
    facts = Facts()
    r = Run(arm_after=1, facts=facts)
    r.step()
    r.sup.request_shutdown("signal SIGTERM")
    r.step()
    assert r.sup.state is State.STOPPED
    assert r.sup.stop_args[0] == int(StopReason.SHUTDOWN)
    assert facts.latched is None and r.sup.trips == []
    n = 1
    while not r.sup.done:
        r.step()
        n += 1
        assert n < 1000
    assert n == int(round(SHUTDOWN_STOP_MAX_S / T)) + 1
    assert r.kinds()[-2:] == ["shutdown_stop", "shutdown_stop_done"]


def test_shutdown_ends_early_once_every_drive_reports_quick_stop():
    r = Run(arm_after=1)
    r.step()
    r.sup.request_shutdown("signal SIGINT")
    r.step()
    n = 1
    while not r.sup.done:
        r.step(quick_stopped=True)
        n += 1
    assert n == SHUTDOWN_STOP_MIN_CYCLES


def test_shutdown_while_latched_keeps_the_trips_stop_and_the_latch():
    facts = Facts()
    r = Run(arm_after=1, facts=facts)
    r.step()
    r.step(crossed=True)
    r.sup.request_shutdown("signal SIGTERM")
    while not r.sup.done:
        r.step()
    assert r.sup.stop_args[0] == int(StopReason.COLLISION) and facts.latched is not None
    ok, why = r.sup.rearm(99, "test", None)
    assert not ok and why == "shutting down"


# ---------------------------------------------------------------- the latch on its own thread


class SlowFacts(Facts):
    """A state directory whose writes block until released (a disk busy for tens of ms)."""

    def __init__(self, fail: bool = False) -> None:
        super().__init__(fail)
        self.release = threading.Event()
        self.writing = threading.Event()
        self.writer_thread: str | None = None

    def set_latched(self, **trip: Any) -> tuple[bool, str]:
        self.writer_thread = threading.current_thread().name
        self.writing.set()
        assert self.release.wait(10.0)
        return super().set_latched(**trip)


def test_with_persist_async_the_latch_write_never_holds_the_cycle():
    facts = SlowFacts()
    r = Run(arm_after=1, facts=facts, persist_async=True)
    r.sup.start()
    r.step()
    r.step(crossed=True)  # the trip: its after_write hands the write over and returns
    assert r.sup.state is State.STOPPED and facts.writing.wait(5.0)
    for _ in range(20):  # the loop goes on sending STOP while the disk is busy
        r.step()
        assert r.sup.stop_args is not None
    assert facts.latched is None and facts.writer_thread == "rtdaemon-latch"
    facts.release.set()
    assert r.sup.close(r.cycle)  # the end waits for it: the latch is on disk
    assert facts.latched == {"reason": "COLLISION", "fault": "NONE", "cycle": 1}
    assert "latch_persist_failed" not in r.kinds()


def test_a_rearm_during_the_latch_write_is_refused_so_the_clear_never_overtakes_it():
    facts = SlowFacts()
    r = Run(arm_after=1, facts=facts, persist_async=True)
    r.step()
    r.step(crossed=True)
    assert facts.writing.wait(5.0)
    ok, why = r.sup.rearm(r.cycle, "test", None)  # refused at once, not waited for
    assert not ok and "still being written" in why and r.sup.state is State.STOPPED
    assert facts.cleared == 0
    facts.release.set()
    for _ in range(200):
        ok, why = r.sup.rearm(r.cycle, "test", None)
        if ok:
            break
        time.sleep(0.005)
        r.step()
    assert ok, why
    assert facts.latched is None and facts.cleared == 1  # set, then cleared: in that order
    assert r.sup.close(r.cycle)


def test_a_latch_write_that_hangs_leaves_the_end_unsettled():
    facts = SlowFacts()
    r = Run(arm_after=1, facts=facts, persist_async=True)
    r.step()
    r.step(crossed=True)
    assert facts.writing.wait(5.0)
    assert r.sup.settle_persist(r.cycle, timeout_s=0.05) is False
    assert r.sup.close(r.cycle, timeout_s=0.05) is False  # the running fact must stay
    facts.release.set()


def test_a_failed_asynchronous_latch_write_is_said_in_a_later_cycle():
    facts = Facts(fail=True)
    r = Run(arm_after=1, facts=facts, persist_async=True)
    r.step()
    r.step(crossed=True)
    for _ in range(200):
        if "latch_persist_failed" in r.kinds():
            break
        time.sleep(0.005)
        r.step()
    (failed,) = [e for e in r.events if e[0] == "latch_persist_failed"]
    assert failed[2]["error"] == "read-only (test)" and failed[1] > 1
    assert r.sup.state is State.STOPPED
    assert r.sup.close(r.cycle)
