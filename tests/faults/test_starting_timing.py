"""Timing while starting: late cycles delay arming (a streak of on-time cycles is needed on a
realtime clock), they do not latch a DEADLINE_MISS that would keep the daemon from ever
arming; a start whose timing never settles is a STARTUP_TIMEOUT trip."""

import dataclasses
import json

from faultrig import CONFIG_DIR, FaultRig

from rtdaemon.config import load_config, replace
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.faults import FaultCode
from rtdaemon.cycle.loop import ARM_ON_TIME_CYCLES, State

LATE_UNTIL = 40


class LateAtStartClock(LockstepClock):
    """Simulated time, but the first LATE_UNTIL cycles wake 3 ms late."""

    def wait_next_cycle(self) -> float:
        super().wait_next_cycle()
        return 0.003 if self.cycle < LATE_UNTIL else 0.0


class AlwaysLateClock(LockstepClock):
    def wait_next_cycle(self) -> float:
        super().wait_next_cycle()
        return 0.003


def _realtime_cfg():
    # a realtime config (the arming streak applies), driven by a simulated clock
    cfg = load_config(CONFIG_DIR / "dcra7.yaml")
    return replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="realtime"))


def _rig(tmp_path, clock):
    rig = FaultRig(tmp_path, cfg=_realtime_cfg(), clock=clock)
    # the rig's loop collects like a lockstep one only if told so: frames are queued by settle
    rig.loop._lockstep = True
    return rig


def test_late_start_delays_arming_without_a_trip(tmp_path):
    rig = _rig(tmp_path, LateAtStartClock)
    try:
        rig.run(200)
        assert rig.loop.trips == []
        assert rig.loop.state is State.ARMED
        need = ARM_ON_TIME_CYCLES
        events = rig.trail.run_dir / "events.jsonl"
        rig.trail.close()
        arm = [json.loads(line) for line in events.read_text().splitlines() if '"arm"' in line]
        assert arm and arm[0]["cycle"] == LATE_UNTIL + need - 1
    finally:
        rig.close()


def test_timing_that_never_settles_is_a_startup_timeout(tmp_path):
    rig = _rig(tmp_path, AlwaysLateClock)
    try:
        rig.run(700)
        trip = rig.loop.trips[0]
        assert trip.fault is FaultCode.STARTUP_TIMEOUT
        assert "timing never settled" in trip.fields["reason"]
        assert rig.loop.state is State.STOPPED
    finally:
        rig.close()
