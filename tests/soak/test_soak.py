"""Soak: the daemon on the realtime clock at 1 kHz on ``virtual`` against a HoldingArm.

The same set-up as :func:`rtdaemon.tools.bench.realtime_run` (SCHED_FIFO, mlockall and the frozen,
disabled collector asked for as in production; the drives answer inside the cycle as a peer of
the clock), with the process's memory sampled once a second from the loop thread, in the idle
part of a period, after the cycle's record:

* ``VmRSS`` from ``/proc/self/status`` (with mlockall granted every mapped page is resident,
  so RSS is the whole footprint);
* ``sys.getallocatedblocks()`` (Python objects alive) and ``gc.get_count()[0]`` (containers
  allocated minus freed since the last collection: with the collector disabled, any cycle of
  garbage the loop made per cycle would pile up here);
* tracemalloc's traced size only with ``RTDAEMON_SOAK_TRACEMALLOC=1``: it hooks every
  allocation (python-can allocates a Message per frame, 10 a cycle), which would show in the
  timing figures this run also reports.

What is bounded, and why memory must stay flat: the trace ring and the flight recorder ring
are allocated at open; the event and frame queues are deques the writer thread drains every
tick (``min(trace_flush_s / 2, 50 ms)``); the virtual bus queues are drained every cycle.
What may legitimately move between two samples is what is in flight: up to one writer tick of
frames (~50 cycles x 11 frames, a few hundred kB; more after a host pause) and allocator
arenas kept after such a burst. Hence the bounds below, far under what a leak would add: one
leaked 64-byte object per cycle is +3.7 MiB of RSS and +60,000 blocks in 60 s.

Timing figures (lateness, misses, skipped cycles) are printed and written, never asserted:
this VM pauses for tens of ms at times. Select the 10-minute run with ``pytest -m soak``.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import os
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from rtdaemon.audit import read_events, read_trace
from rtdaemon.config import load_config, replace
from rtdaemon.tools.rig import Rig

CONFIG = Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml"
PERIOD_S = 0.001
#: frames the flight recorder keeps per cycle of ``flight_recorder_cycles`` (AuditTrail's
#: default ``frames_per_cycle``), and the frames a cycle logs here: SYNC, 7 encoders, the FD
#: torque frame, a tenth of a heartbeat
FLIGHT_FRAMES_PER_CYCLE = 16
LOGGED_FRAMES_PER_CYCLE = 9.1
#: after warm-up, memory is taken as "start": by then the flight recorder's frame ring (a
#: deque of the Messages themselves, 2000 x 16 = 32,000 of them: 3.5 s to fill at 9.1 a cycle)
#: is full, and every other ring was allocated at open. Measured: +18,000 blocks and +1 MiB of
#: RSS between 3 s and 6 s, then flat.
WARMUP_SLACK_S = 2.0
SAMPLE_EVERY_S = 1.0
#: RSS growth allowed from start to end: in-flight frames and arena slack (module docstring)
RSS_GROWTH_MAX_KIB = 2048
#: live Python blocks allowed to differ start to end: a writer tick's frames in flight (~450
#: Messages of ~3 blocks), more after a host pause; a leak of one object per 6 cycles is more
BLOCKS_GROWTH_MAX = 10_000
#: GC-tracked objects alive beyond the last collection (the in-flight Messages are tracked):
#: with the collector off, the loop making cyclic garbage would grow this without bound
GC_GEN0_GROWTH_MAX = 3_000


def _rss_kib() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError("no VmRSS in /proc/self/status")


SAMPLE_FIELDS = ("t_s", "rss_kib", "blocks", "gc_gen0", "tracemalloc_kib")


def _sample(row: np.ndarray, t0: float, trace_tm: bool) -> None:
    # Into a preallocated row: a dict per sample would itself be the slow leak this looks for.
    row[0] = time.monotonic() - t0
    row[1] = _rss_kib()
    row[2] = sys.getallocatedblocks()
    row[3] = gc.get_count()[0]
    row[4] = tracemalloc.get_traced_memory()[0] / 1024 if trace_tm else np.nan


def _as_dict(row: np.ndarray) -> dict[str, float]:
    d = dict(zip(SAMPLE_FIELDS, row.tolist(), strict=True))
    for k in ("rss_kib", "blocks", "gc_gen0"):
        d[k] = int(d[k])
    if d["tracemalloc_kib"] != d["tracemalloc_kib"]:  # NaN: not traced; JSON has no NaN
        d["tracemalloc_kib"] = None
    return d


def _pct(x: np.ndarray) -> dict[str, float]:
    return {
        k: float(np.percentile(x, q)) for k, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9))
    } | {"max": float(x.max())}


def soak(duration_s: float, audit_parent: Path) -> dict[str, Any]:
    """``duration_s`` of realtime cycles; the figures (see the module docstring)."""
    cfg = load_config(CONFIG)
    cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, period_s=PERIOD_S, clock="realtime"))
    trace_tm = os.environ.get("RTDAEMON_SOAK_TRACEMALLOC") == "1"
    rig = Rig(cfg, audit_parent=audit_parent, run_name="soak", lossless=False)
    loop, clock, trail, arm = rig.loop, rig.clock, rig.trail, rig.node
    if trace_tm:
        tracemalloc.start(1)
    n = int(round(duration_s / PERIOD_S))
    every = int(round(SAMPLE_EVERY_S / PERIOD_S))
    fill_s = (
        cfg.audit.flight_recorder_cycles
        * FLIGHT_FRAMES_PER_CYCLE
        / LOGGED_FRAMES_PER_CYCLE
        * PERIOD_S
    )
    warm = int(round((fill_s + WARMUP_SLACK_S) / PERIOD_S))
    rows = np.full((n // every + 2, len(SAMPLE_FIELDS)), np.nan)
    k = 0
    try:
        rig.start()
        t0 = time.monotonic()
        next_sample = warm
        dumped = False
        while clock.cycle + 1 < n:
            loop.run_cycle()
            if not dumped and clock.cycle >= warm // 2:
                # One flight-recorder dump inside the warm-up: its first use allocates the
                # writer's npz buffers (~7 MiB of RSS that malloc keeps), which a trip later in
                # the run (a host pause on this VM -> DEADLINE_MISS, the daemon's correct
                # reaction) would otherwise put inside the measured window. A leak still shows.
                trail.dump("soak_warmup", clock.cycle)
                dumped = True
            if clock.cycle >= next_sample and k < len(rows) - 1:
                _sample(rows[k], t0, trace_tm)  # after the record: the idle part of the period
                k += 1
                next_sample = clock.cycle + every
        _sample(rows[k], t0, trace_tm)
        k += 1
        wall = time.monotonic() - t0
    finally:
        rig.close()
        if trace_tm:
            tracemalloc.stop()
    assert k >= 2, "the run ended before the warm-up: nothing to compare"
    samples = [_as_dict(r) for r in rows[:k]]
    start, end = samples[0], samples[-1]
    trace, _ = read_trace(trail.run_dir)
    events, bad_lines = read_events(trail.run_dir)
    shutdown = next(e for e in events if e["event"] == "shutdown")
    granted = next(e for e in events if e["event"] == "start").get("granted_rt", {})
    closed = next((e for e in events if e["event"] == "audit_closed"), {})
    late = trace["lateness_s"] * 1e6
    work = np.nan_to_num((trace["t_compute_done_s"] - trace["t_sync_s"]) * 1e6, nan=0.0)
    # as realtime_run names it: the decision came after the next cycle should have begun (not
    # a deadline miss: that is the daemon's own counter, in the shutdown event)
    decided_late = int(np.count_nonzero(late + work > PERIOD_S * 1e6))
    rss = rows[:k, 1]
    return {
        "period_s": PERIOD_S,
        "duration_s": duration_s,
        "wall_s": wall,
        "cycles_target": n,
        "cycles_run": loop.cycles_run,
        "cycles_skipped": clock.skipped_cycles,
        "last_cycle": clock.cycle,
        "trace_rows": int(len(trace)),
        "trace_last_cycle": int(trace["cycle"][-1]),
        "trace_dropped_rows": sum(s["dropped_rows"] for s in closed.get("streams", {}).values()),
        "frames_dropped": closed.get("frames_dropped"),
        "event_lines_bad": bad_lines,
        "deadline_misses": shutdown.get("deadline_misses"),
        "decided_after_next_start": decided_late,
        "lateness_us": _pct(late),
        "cpu_us": _pct(trace["cpu_us"].astype(float)),
        "work_us": _pct(trace["work_us"].astype(float)),
        "state_at_end": loop.state.name,
        "trips": [
            {"cycle": t.cycle, "reason": t.reason.name, "fault": t.fault.name} for t in loop.trips
        ],
        "arm_syncs_seen": arm.syncs_seen,
        "granted_rt": granted,
        "memory": {
            "warmup_s": warm * PERIOD_S,
            "start": start,
            "end": end,
            "rss_max_kib": int(rss.max()),
            "rss_growth_kib": end["rss_kib"] - start["rss_kib"],
            "blocks_growth": end["blocks"] - start["blocks"],
            "gc_gen0_growth": end["gc_gen0"] - start["gc_gen0"],
            "samples": samples,
        },
    }


def readme_line(r: dict[str, Any]) -> str:
    m, lat = r["memory"], r["lateness_us"]
    g = r["granted_rt"]
    fifo = f"SCHED_FIFO {g.get('sched_fifo')}" if g.get("sched_fifo") else "no SCHED_FIFO"
    return (
        f"soak {r['duration_s']:g} s at {1 / r['period_s']:g} Hz on virtual (daemon + "
        f"HoldingArm, {fifo}, mlockall {g.get('mlockall')}): {r['cycles_run']} cycles, "
        f"{r['cycles_skipped']} skipped, {r['deadline_misses']} deadline misses; "
        f"wake-up lateness p50 {lat['p50']:.0f} / p99 {lat['p99']:.0f} / p99.9 "
        f"{lat['p99.9']:.0f} / max {lat['max']:.0f} µs; RSS {m['start']['rss_kib'] / 1024:.1f}"
        f" -> {m['end']['rss_kib'] / 1024:.1f} MiB ({m['rss_growth_kib']:+d} KiB), Python "
        f"blocks {m['blocks_growth']:+d}; state {r['state_at_end']}, {len(r['trips'])} "
        f"trip(s)"
    )


def _write_report(label: str, r: dict[str, Any]) -> None:
    path = os.environ.get("RTDAEMON_SOAK_REPORT")
    if not path:
        return
    p = Path(path)
    data = json.loads(p.read_text()) if p.exists() and p.stat().st_size else {}
    data[label] = r | {"readme_line": readme_line(r)}
    p.write_text(json.dumps(data, indent=2, default=str) + "\n")


def check(r: dict[str, Any]) -> None:
    # No crash is the run returning; the rest: every cycle accounted for, memory flat.
    assert r["cycles_run"] + r["cycles_skipped"] == r["last_cycle"] + 1
    # the run ends on the first cycle at or past the target; a skip may overshoot it
    assert r["cycles_target"] <= r["last_cycle"] + 1 <= r["cycles_target"] + r["cycles_skipped"]
    assert r["arm_syncs_seen"] == r["cycles_run"]  # one SYNC per cycle run, all answered
    # what the trace holds: every cycle run, or the writer says how many rows it dropped
    assert r["trace_rows"] + r["trace_dropped_rows"] == r["cycles_run"]
    assert r["trace_last_cycle"] == r["last_cycle"]
    assert r["event_lines_bad"] == 0
    m = r["memory"]
    assert m["rss_growth_kib"] <= RSS_GROWTH_MAX_KIB, m
    assert m["blocks_growth"] <= BLOCKS_GROWTH_MAX, {k: m[k] for k in m if k != "samples"}
    assert m["gc_gen0_growth"] <= GC_GEN0_GROWTH_MAX, {k: m[k] for k in m if k != "samples"}


def _run(label: str, duration_s: float) -> None:
    with tempfile.TemporaryDirectory(prefix="rtdaemon-soak-") as tmp:
        r = soak(duration_s, Path(tmp))
    print(f"\n[{label}] {readme_line(r)}")
    _write_report(label, r)
    check(r)


def test_soak_60s():
    _run("soak_60s", 60.0)


@pytest.mark.soak
def test_soak_10min():
    _run("soak_10min", 600.0)
