"""Fuzz the whole cycle: a lockstep daemon against drives whose frames are, from a random cycle
on, replaced at random by random bytes or random ids.

Properties: no exception leaves ``CycleLoop.run``; every cycle is in the trace; the daemon ends
STOPPED by a fault (BAD_FRAMES, or FRAME_MISSING when one source was hit three cycles running),
never a collision made of garbage and never ARMED while garbage flows: it trips no later than
the fault bounds allow, counted from what the tamper itself garbled.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import numpy as np
from fuzz_report import FUZZ_CYCLES, write_report
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers import default_codec
from rtdaemon.audit import read_trace
from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.faults import FaultCode
from rtdaemon.cycle.loop import State
from rtdaemon.tools.rig import Rig

CFG = load_config(Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml")
CODEC = default_codec()
Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])
CYCLES_PER_RUN = 1_500
_ids = sorted(m.frame_id for m in CODEC.frame_set.messages)
ID_RANGE = (max(0, _ids[0] - 16), min(0x7FF, _ids[-1] + 16))


class Garbler:
    """Tamper: from ``start`` on, each frame is replaced with probability ``rate``."""

    def __init__(self, seed: int, start: int, rate: float) -> None:
        self.rng = np.random.default_rng(seed)
        self.start = start
        self.rate = rate
        self.per_cycle: Counter[int] = Counter()
        self.frames_seen = 0
        self.kinds: Counter[str] = Counter()

    def __call__(self, cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        self.frames_seen += 1
        rng = self.rng
        if cycle < self.start or rng.random() >= self.rate:
            return [(can_id, data)]
        self.per_cycle[cycle] += 1
        junk = rng.integers(0, 256, int(rng.integers(0, 65)), dtype=np.uint8).tobytes()
        if rng.random() < 0.5:
            self.kinds["random_bytes"] += 1
            return [(can_id, junk)]
        self.kinds["random_id"] += 1
        return [(int(rng.integers(ID_RANGE[0], ID_RANGE[1] + 1)), junk)]

    def latest_trip(self, n_cycles: int) -> int | None:
        """The last cycle by which the fault bounds must have tripped: the third consecutive
        cycle with a garbled frame, or the first with more than the window allows."""
        lim = CFG.faults
        window: list[int] = []
        consecutive = 0
        for k in range(self.start, n_cycles):
            bad = self.per_cycle.get(k, 0)
            consecutive = consecutive + 1 if bad else 0
            window.append(bad)
            if len(window) > lim.bad_frame_window_cycles:
                window.pop(0)
            if (
                consecutive >= lim.bad_frame_consecutive
                or sum(window) > lim.bad_frame_max_in_window
            ):
                return k
        return None


def run_fuzzed(tmp: Path, seed: int, start: int, rate: float, n_cycles: int) -> dict:
    garbler = Garbler(seed, start, rate)
    with Rig(
        CFG,
        hold_q=Q_HOLD,
        tamper=garbler,
        clock=LockstepClock,
        audit_parent=tmp,
        run_name=f"fuzz-{seed}",
    ) as rig:
        rig.run(n_cycles)  # an exception here fails the test: none may escape
    loop, trail = rig.loop, rig.trail
    trace, _ = read_trace(trail.run_dir)
    assert len(trace) == n_cycles
    np.testing.assert_array_equal(trace["cycle"], np.arange(n_cycles))
    assert loop.state is State.STOPPED
    first = loop.trips[0]
    assert first.fault in (FaultCode.BAD_FRAMES, FaultCode.FRAME_MISSING), first
    latest = garbler.latest_trip(n_cycles)
    assert latest is not None  # every example garbles enough to trip
    assert start <= first.cycle <= latest, (start, first.cycle, latest)
    # latched: STOPPED and a STOP on the wire in every cycle from the trip on
    after = trace[first.cycle :]
    assert np.all(after["state"] == State.STOPPED)
    assert np.all(np.isfinite(after["t_stop_sent_s"]))
    assert not np.any(trace["state"][first.cycle :] == State.ARMED)
    return {
        "frames_seen": garbler.frames_seen,
        "garbled": sum(garbler.per_cycle.values()),
        "kinds": garbler.kinds,
        "fault": first.fault.name,
        "trip_after_cycles": first.cycle - start,
        "trip_cycle": first.cycle,
        "latest_trip": latest,
        "ever_armed": bool(np.any(trace["state"] == State.ARMED)),
        "rejected": loop.collector.rejected,
    }


def test_garbage_frames_trip_a_fault_and_never_leave_the_arm_armed(tmp_path):
    n_runs = max(1, -(-FUZZ_CYCLES // CYCLES_PER_RUN))
    totals = {"runs": 0, "cycles": 0, "frames_seen": 0, "garbled": 0}
    kinds: Counter[str] = Counter()
    faults: Counter[str] = Counter()
    rejected: Counter[str] = Counter()
    worst_trip_after = 0
    t0 = time.perf_counter()

    def one(seed, start, rate):
        nonlocal worst_trip_after
        out = run_fuzzed(tmp_path / f"run{totals['runs']}", seed, start, rate, CYCLES_PER_RUN)
        totals["runs"] += 1
        totals["cycles"] += CYCLES_PER_RUN
        totals["frames_seen"] += out["frames_seen"]
        totals["garbled"] += out["garbled"]
        kinds.update(out["kinds"])
        faults[out["fault"]] += 1
        rejected.update(out["rejected"])
        worst_trip_after = max(worst_trip_after, out["trip_after_cycles"])

    # garbage from the first cycle (the daemon must never arm on it) and after arming
    @settings(
        max_examples=n_runs,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow],
    )
    @given(
        seed=st.integers(0, 2**63 - 1),
        start=st.one_of(st.just(0), st.integers(1, 600)),
        rate=st.floats(0.02, 0.6),
    )
    def fuzz(seed, start, rate):
        one(seed, start, rate)

    fuzz()
    k = 0
    while totals["cycles"] < FUZZ_CYCLES:
        one(k, 100, 0.1)
        k += 1
    elapsed = time.perf_counter() - t0
    write_report(
        "loop",
        {
            **totals,
            "exceptions_escaped": 0,
            "seconds": round(elapsed, 2),
            "garbage_kinds": dict(kinds),
            "first_trip_fault": dict(faults),
            "worst_cycles_from_garbage_to_trip": worst_trip_after,
            "collector_rejected": dict(rejected),
        },
    )


def test_garbage_from_cycle_zero_never_arms(tmp_path):
    # every frame of the first cycles is junk: the daemon trips in STARTING and never arms
    out = run_fuzzed(tmp_path, seed=3, start=0, rate=1.0, n_cycles=300)
    # 8 junk frames a cycle: the window bound (10) trips in cycle 1, before the consecutive one
    assert out["trip_cycle"] == out["latest_trip"] == 1
    assert not out["ever_armed"]
