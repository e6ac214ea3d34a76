"""What STOPPED does on the bus, a clean shutdown, and bounds on the cycle's own path, in
lockstep through the real bus objects (each fails on a loop where STOPPED is only a flag), and
how a backlog of frames is caught up."""

from __future__ import annotations

from pathlib import Path

import can
import numpy as np

from drivers import FrameKind, StopReason, default_codec, make_message
from rtdaemon.audit import read_events, read_trace
from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.loop import CycleLoop, State, frame_budget_per_cycle
from rtdaemon.tools.rig import Rig
from sim_bus.responder import torque_offset

CODEC = default_codec()
CONFIG = Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml"
Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])


def _stops(frames: list[can.Message]) -> list[tuple[int, int]]:
    out = []
    for m in frames:
        d = CODEC.decode(m.arbitration_id, m.data)
        if d.kind is FrameKind.STOP:
            out.append((int(d.values[0]), int(d.values[2])))
    return out


def _sniff(rig):
    sniffer = can.Bus(interface="virtual", channel=rig.channel)
    return sniffer, lambda: list(iter(lambda: sniffer.recv(timeout=0), None))


def test_a_latched_start_sends_stop_every_cycle_and_records_a_crossing(rig):
    # a contact while latched: j4 reads 20 Nm more from cycle 50 (threshold 8 Nm)
    r = rig(start_latched=True, tamper=torque_offset(3, 50, -20.0))
    sniffer, drain = _sniff(r)
    try:
        r.run(120)
        stops = _stops(drain())
    finally:
        sniffer.shutdown()
    assert r.loop.state is State.STOPPED
    assert len(stops) == 120  # every cycle, from the first
    assert {reason for reason, _ in stops} == {int(StopReason.INTERNAL_ERROR)}
    assert r.loop.trips[0].cycle == 0
    r.close()
    events, _ = read_events(r.trail.run_dir)
    kinds = [e["event"] for e in events]
    assert kinds[:3] == ["start", "latched_at_start", "stop_sent"]
    hit = [e for e in events if e["event"] == "collision"]
    assert len(hit) == 1 and hit[0]["while_stopped"] is True and 4 in hit[0]["joints"]
    assert 50 <= hit[0]["cycle"] <= 60
    trace, _ = read_trace(r.trail.run_dir)
    assert (trace["state"] == int(State.STOPPED)).all()
    assert np.isfinite(trace["t_stop_sent_s"]).all()


def test_request_stop_from_armed_sends_stop_shutdown_then_returns(rig):
    r = rig()
    sniffer, drain = _sniff(r)
    try:
        r.run(50)
        assert r.loop.state is State.ARMED
        r.loop.request_stop("test")
        r.run(10_000)  # returns by itself once the shutdown's STOPs went out
        stops = _stops(drain())
    finally:
        sniffer.shutdown()
    assert r.loop.done and r.loop.cycles_run < 50 + 100
    assert stops and {reason for reason, _ in stops} == {int(StopReason.SHUTDOWN)}
    assert r.loop.trips == []  # a clean stop is not a trip
    r.close()
    kinds = [e["event"] for e in read_events(r.trail.run_dir)[0]]
    assert "shutdown_stop" in kinds and "fault" not in kinds
    shutdown = [e for e in read_events(r.trail.run_dir)[0] if e["event"] == "shutdown"][0]
    assert shutdown["latched"] is False


def test_the_cycle_number_past_the_trace_fields_width_does_not_overflow(tmp_path):
    """At 4 kHz a uint32 cycle number wraps after 12 days: the trace wraps it, the loop and
    the STOP frame's 16-bit cycle field never raise."""

    class LateStart(LockstepClock):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.cycle = 2**32 - 3

    with Rig(load_config(CONFIG), hold_q=Q_HOLD, clock=LateStart, audit_parent=tmp_path) as r:
        r.run(10)
        assert r.loop.cycles_run == 10 and r.loop.state is State.ARMED
        r.loop.request_stop("test")
        r.run(100)
        assert r.loop.done
    trace, _ = read_trace(r.trail.run_dir)
    assert list(trace["cycle"][:5]) == [2**32 - 2, 2**32 - 1, 0, 1, 2]


class FloodBus(can.BusABC):
    """A receive queue that never empties: every recv returns another frame."""

    def __init__(self):
        super().__init__("flood")
        self.sent = []
        self.read = 0

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        self.read += 1
        return make_message(0x5A5, bytes(8), fd=True), False


class TickingClock(LockstepClock):
    """Each reading of the clock is 50 µs after the last: time passes while frames come."""

    def now(self):
        self._t += 50e-6
        return self._t

    def wait_next_cycle(self):
        self.cycle += 1
        self._t = self.cycle * self.period_s
        return 0.0


def test_a_flood_costs_at_most_a_period_of_reading_and_trips(tmp_path):
    import dataclasses

    cfg = load_config(CONFIG)
    cfg = dataclasses.replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="realtime"))
    bus = FloodBus()
    clock = TickingClock(cfg.cycle.period_s)
    loop = CycleLoop(cfg, bus, clock)
    loop.start()
    for _ in range(5):
        before = bus.read
        loop.run_cycle()
        # a period of reading (1 ms) at 50 µs per frame: ~20 frames, below the budget of 64
        assert bus.read - before <= int(1e-3 / 50e-6) + 2
    assert bus.read < frame_budget_per_cycle(loop.collector.n_sources) * 5
    assert loop.state is State.STOPPED  # unknown ids every cycle: BAD_FRAMES
    assert loop.cycles_run == 5


def test_the_bus_log_is_one_monotonic_time_line_on_one_channel(tmp_path):
    """The daemon's own frames (SYNC, STOP, heartbeat) carry the time they were handed to the
    bus and the channel received frames carry: the log's time line never steps back, and the
    STOP's time is when it went out."""
    from rtdaemon.audit import read_frames
    from rtdaemon.audit.framelog import RX

    with Rig(
        load_config(CONFIG),
        hold_q=Q_HOLD,
        audit_parent=tmp_path,
        tamper=torque_offset(3, 100, -20.0),
    ) as r:
        r.run(300)
        assert r.loop.state is State.STOPPED
    frames = read_frames(r.trail.run_dir)
    own = (frames["flags"] & RX) == 0
    assert own.any() and (~own).any()
    assert (frames["t_s"] > 1e9).all()  # wall-clock stamps, none left at 0.0
    assert (np.diff(frames["t_s"]) >= 0).all()
    assert len(set(frames["channel"].tolist())) == 1
    stops = frames[frames["arbitration_id"] == CODEC.stop_id]
    assert len(stops) == 300 - r.loop.trips[0].cycle


def test_a_backlog_is_caught_up_in_one_cycle_not_carried_for_good(tmp_path):
    """After a hiccup leaves the previous cycle's frames queued, the next cycle reads them and
    its own: each source's newer frame (alive counter +1) supersedes the older, nothing is
    rejected, and the queue is empty again (the loop of old stayed a cycle behind for good)."""
    with Rig(load_config(CONFIG), hold_q=Q_HOLD, audit_parent=tmp_path) as r:
        r.run(20)
        assert r.loop.state is State.ARMED
        # the drives answer a SYNC the daemon never collected: one set of frames left queued
        r.node.answer(r.node.cycle + 1)
        assert r.bus_daemon.queue.qsize() >= 8
        r.run(1)
        assert r.bus_daemon.queue.qsize() == 0
        assert r.loop.collector.superseded == 8
        assert r.loop.collector.rejected_this_cycle == 0
        r.run(50)
        assert r.loop.state is State.ARMED and r.loop.trips == []


def test_the_latch_is_persisted_after_the_trips_stop_is_on_the_bus(rig):
    """An fsync never delays the stop: the trip cycle's STOP is on the bus before the latch is
    written (in that same cycle)."""
    r = rig(tamper=torque_offset(3, 40, -20.0))
    sniffer, drain = _sniff(r)
    seen: list[tuple[int, int]] = []

    class Facts:
        def set_latched(self, **trip):
            seen.append((trip["cycle"], len(_stops(drain()))))
            return True, "ok"

        def clear_latched(self):
            return True, "ok"

    r.loop.supervisor.facts = Facts()
    try:
        r.run(80)
    finally:
        sniffer.shutdown()
    trip = r.loop.trips[0]
    assert seen == [(trip.cycle, 1)]  # written once, with the first STOP already out


def test_a_boot_up_is_not_hidden_by_a_later_heartbeat_in_the_same_collection(rig):
    """A backlog can hold a drive's BOOT_UP and, after it, an OPERATIONAL heartbeat of the
    same node (someone restarted it, or forged it): the cycle still judges the BOOT_UP."""
    r = rig()
    r.run(20)
    assert r.loop.state is State.ARMED
    hb = CODEC.heartbeat_ids[3]
    r.bus_sim.send(make_message(hb, CODEC.encode_heartbeat(3, 0, 0), fd=True))  # BOOT_UP
    r.bus_sim.send(make_message(hb, CODEC.encode_heartbeat(3, 5, 1), fd=True))  # OPERATIONAL
    r.run(1)
    assert r.loop.state is State.STOPPED
    assert r.loop.trip.fault.name == "DRIVE_FAULT"
    assert r.loop.trip.fields["nmt_state"] == "BOOT_UP" and r.loop.trip.fields["node"] == 3


def test_the_heartbeat_survives_skipped_periods_that_jump_over_its_cycle(tmp_path):
    """The realtime clock's cycle index jumps over the periods a host pause skipped. A jump
    over every heartbeat multiple (``cycle % every == 0``) once silenced the heartbeat, and the
    stop SRDO refreshed with it, until the drives' SCT expired and braked the arm (two-process
    cia402 run under load): the heartbeat is due by count, at most ``every`` indices apart."""

    class JumpOverHeartbeat(LockstepClock):
        every = 0  # set from the loop below

        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.skipped_cycles = 0

        def wait_next_cycle(self):
            lateness = super().wait_next_cycle()
            if self.every and self.cycle % self.every == 0:
                self.cycle += 1  # a host pause: the heartbeat's period skipped
                self.skipped_cycles += 1
                self._t = self.cycle * self.period_s
            return lateness

    cfg = load_config(CONFIG)
    with Rig(cfg, hold_q=Q_HOLD, clock=JumpOverHeartbeat, audit_parent=tmp_path) as r:
        every = r.loop._hb_every
        assert every > 1
        sent: list[int] = []
        fb = r.loop.fieldbus
        orig = fb.write_heartbeat

        def record(state: int) -> bool:
            sent.append(r.loop.clock.cycle)
            return orig(state)

        fb.write_heartbeat = record
        r.loop.clock.every = every
        r.run(20 * every)
        assert len(sent) >= 10, sent
        gaps = np.diff(sent)
        assert gaps.max() <= every + 1, sent  # +1: the skipped period itself


def test_rejections_older_than_the_window_do_not_count_after_skipped_periods(tmp_path):
    """The rejection rate is a ring of one slot per period. 10 rejected frames (the most the
    window allows) at cycles 100..190; the clock then skips periods 1096..1199, whose slots
    still held them: they were counted for one window more, and one rejection at 1250 made 11
    (BAD_FRAMES). The skipped periods saw no frames: their slots are 0."""
    from rtdaemon.config import FaultSection, replace

    codec = default_codec()
    bad_cycles = set(range(100, 200, 10)) | {1250}

    def corrupt(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        if can_id == codec.encoder_ids[2] and cycle in bad_cycles:
            return [(can_id, bytes([data[0] ^ 0xFF]) + data[1:])]  # CRC no longer matches
        return [(can_id, data)]

    class SkipOnce(LockstepClock):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            self.skipped_cycles = 0

        def wait_next_cycle(self):
            lateness = super().wait_next_cycle()
            if self.cycle == 1096:
                self.cycle, self.skipped_cycles = 1200, 104
                self._t = self.cycle * self.period_s
            return lateness

    cfg = load_config(CONFIG)
    # the noisy_host profile rides through a 104-period skip (the standard one trips on it)
    cfg = replace(cfg, faults=FaultSection.from_profile("noisy_host"))
    with Rig(cfg, hold_q=Q_HOLD, tamper=corrupt, clock=SkipOnce, audit_parent=tmp_path) as r:
        r.run(1300 - 104)
        assert r.loop.faults.skipped_cycles == 104
        # every corrupted frame was rejected (the fault bookkeeping saw all 11)...
        assert sum(r.loop.collector.rejected.values()) == 11, r.loop.collector.rejected
        # ...and only the one at 1250 is inside the window: no BAD_FRAMES
        assert r.loop.state is State.ARMED, r.loop.supervisor.trips


def test_a_blocking_wait_is_not_subtracted_from_the_cycles_cpu(tmp_path):
    """The trace's cpu_us is the loop thread's CPU less the wait for inputs when that wait
    spins (the CAN drains poll). EtherCAT's exchange blocks in the kernel and burns no CPU:
    subtracting it made cpu_us negative (median -825 us in `bench --profiles`). A fieldbus
    that waits 5 ms blocking says wait_spins False, and cpu_us stays positive."""
    import time

    with Rig(load_config(CONFIG), hold_q=Q_HOLD, audit_parent=tmp_path) as r:
        fb = r.loop.fieldbus
        read = fb.read

        def blocking_read(ev, window):
            read(ev, window)
            t0 = time.perf_counter()
            time.sleep(0.005)  # a blocking exchange: wall time, no CPU
            # the wait as measured, as a real exchange reports it (a loaded host oversleeps)
            fb.last_wait_s = time.perf_counter() - t0

        fb.read = blocking_read
        fb.wait_spins = False
        r.loop._wait_spins = False  # read at construction, as the profile sets it
        r.run(30)
        r.loop.request_stop("test")
        r.run(5)
    trace, _ = read_trace(r.trail.run_dir)
    assert (trace["cpu_us"][5:30] > 0).all(), trace["cpu_us"][5:30]
    assert (trace["work_us"][5:30] < 5000).all()  # the wait is not work either
