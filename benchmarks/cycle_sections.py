"""Where one daemon cycle's time goes: the median of each section of ``CycleLoop.run_cycle``.

``python benchmarks/cycle_sections.py [--profile native] [--calls 3000] [--rounds 1]
[--json FILE]``

The rig of ``rtdaemon bench cycle`` (:func:`rtdaemon.tools.bench.cycle_us`: lockstep, drives
holding the arm still, the full audit: trace and raw frame log, the in-process bus) on the
profile's shipped config; the named steps of the cycle (the loop's methods, the fieldbus's
read, the pipeline's parts, the audit's calls) are wrapped, on this rig's objects only, in a
timer that adds their ``perf_counter_ns`` time into the cycle's sample. Per-frame steps (recv,
the frame log, accept, decode) are summed over the cycle. Each section's median over the cycles
is printed, indented under the section that calls it; a parent's median includes its children
and the timers inside it (~0.1 µs each, the ``timer`` line says how much: the median of two
back-to-back timer calls). ``cycle cpu`` is the loop thread's CPU for the whole cycle without
the drives' answer (``settle``), as ``bench cycle`` reports it, measured with the timers in.

Medians of wall time per section, not a profiler's per-call accounting: a cycle preempted by
another process lands in the tail, not in the median. The load average is printed with the
figures: read them with it. Not a test: no pass/fail.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from rtdaemon.config import load_config, replace
from rtdaemon.tools.bench import held_drives, machine_info
from rtdaemon.tools.bench_profiles import PROFILE_CONFIGS
from rtdaemon.tools.rig import Rig, default_clock

_pc = time.perf_counter_ns


class Sections:
    """Per-cycle accumulators of named sections, and their samples over the cycles."""

    def __init__(self, n_cycles: int) -> None:
        self.names: list[str] = []
        self.depth: dict[str, int] = {}
        self.acc: dict[str, list[int]] = {}
        self.samples: dict[str, np.ndarray] = {}
        self.n_cycles = n_cycles

    def wrap(self, obj: Any, attr: str, name: str, depth: int) -> None:
        """Time ``obj.attr`` (a method or a module function) under ``name``."""
        orig: Callable[..., Any] = getattr(obj, attr)
        acc = [0]
        self.names.append(name)
        self.depth[name] = depth
        self.acc[name] = acc
        self.samples[name] = np.zeros(self.n_cycles)

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = _pc()
            try:
                return orig(*args, **kwargs)
            finally:
                acc[0] += _pc() - t0

        setattr(obj, attr, timed)

    def take(self, i: int) -> None:
        """The cycle ``i`` ended: its sums into the samples, the accumulators to zero."""
        for name, acc in self.acc.items():
            self.samples[name][i] = acc[0]
            acc[0] = 0

    def reset(self) -> None:
        for acc in self.acc.values():
            acc[0] = 0


def instrument(rig: Rig, s: Sections) -> None:
    """The named steps of ``rig``'s cycle, wrapped (the native and CAN profiles' names)."""
    import rtdaemon.fieldbus.native as native

    loop = rig.loop
    fb: Any = loop.fieldbus
    pipe = loop.pipeline
    s.wrap(loop, "_begin", "_begin (settle excluded below)", 0)
    s.wrap(loop.clock, "wait_next_cycle", "clock wait (excluded)", 0)
    s.wrap(loop.clock, "settle", "settle (the drives: excluded)", 1)
    s.wrap(fb, "begin_cycle", "fieldbus.begin_cycle (SYNC)", 1)
    s.wrap(loop, "_collect", "_collect", 0)
    s.wrap(fb, "read", "fieldbus.read", 1)
    if hasattr(native, "drain") and getattr(fb, "profile", "") == "native":
        s.wrap(native, "drain", "drain", 2)
    for attr, name in (
        ("_recv", "recv (sum)"),
        ("_recv_many", "recv_many (sum)"),
        ("_log_frame", "frame log (sum)"),
        ("_log_frames", "frame log of a batch (sum)"),
    ):
        if getattr(fb, attr, None) is not None:
            s.wrap(fb, attr, name, 3)
    if hasattr(fb, "_accept"):
        s.wrap(fb, "_accept", "fieldbus._accept (sum)", 3)
    book = fb.book
    if hasattr(book, "gather") and getattr(fb, "_flush", None) is not None:
        # the batch: the drain gathers each frame, flushes at an empty queue (the timed ones
        # replace what the fieldbus hands the drain, so the batching is what it is unwrapped)
        s.wrap(book, "gather", "collector.gather (sum)", 4)
        fb._accept_data = book.gather
        s.wrap(fb, "_flush", "collector.flush (sum)", 4)
    elif hasattr(book, "accept"):
        s.wrap(book, "accept", "collector.accept (sum)", 4)
        if getattr(fb, "_accept_data", None) is not None:
            # the drain calls the collector's accept directly for ordinary frames: the timed one
            fb._accept_data = book.accept
    if hasattr(book, "_decode"):
        s.wrap(book, "_decode", "codec.decode (sum)", 5)
    s.wrap(book, "end_cycle", "collector.end_cycle", 2)
    s.wrap(loop, "_compute", "_compute", 0)
    s.wrap(loop.estimator, "update", "estimator.update (θ→q)", 1)
    s.wrap(pipe, "step", "pipeline.step", 1)
    if getattr(pipe, "_kernel", None) is not None:
        # the compiled pipeline: Pinocchio's three calls, then one kernel call (a C method
        # cannot be wrapped in place: a stand-in object carries the timed one)
        s.wrap(pipe.dynamics, "compute_momentum_terms", "Pinocchio (M, C, g)", 2)
        s.wrap(pipe.thresholds, "begin_update", "thresholds.begin_update", 2)

        class _Kernel:
            step = pipe._kernel.step

        stand_in = _Kernel()
        s.wrap(stand_in, "step", "the kernel's step (p, tau_p ... level)", 2)
        pipe._kernel = stand_in
    else:
        s.wrap(pipe.dynamics, "step", "dynamics.step", 2)
        s.wrap(pipe.friction, "torque", "friction.torque", 2)
        for k, ob in enumerate(pipe.observers):
            s.wrap(ob, "step", f"observer {ob.name} step" + (" (shadow)" if k else ""), 2)
        s.wrap(pipe.thresholds, "update", "thresholds.update", 2)
        s.wrap(pipe.detector, "level", "detector.level", 2)
    s.wrap(loop, "_decide", "_decide", 0)
    s.wrap(loop.faults, "check", "faults.check (the judge)", 1)
    s.wrap(loop.supervisor, "decide", "supervisor.decide", 1)
    s.wrap(loop.follow_up, "after_decide", "follow_up.after_decide", 1)
    s.wrap(loop, "_write", "_write", 0)
    s.wrap(fb, "write_heartbeat", "fieldbus.write_heartbeat", 1)
    s.wrap(loop.supervisor, "after_write", "supervisor.after_write", 0)
    s.wrap(loop, "_record_cycle", "_record_cycle", 0)
    s.wrap(loop, "_record", "_record (trace row)", 1)


def run(
    profile: str,
    n_cycles: int,
    audit_writer: str | None = None,
    realtime_period_s: float | None = None,
    kernels: str | None = None,
) -> dict:
    cfg = load_config(PROFILE_CONFIGS[profile])
    if audit_writer is not None:
        cfg = replace(cfg, audit=dataclasses.replace(cfg.audit, writer=audit_writer))
    if kernels is not None:
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, kernels=kernels))
    if realtime_period_s is not None:
        cfg = replace(
            cfg,
            cycle=dataclasses.replace(cfg.cycle, period_s=realtime_period_s, clock="realtime"),
        )
    s = Sections(n_cycles)
    thread_ns = time.thread_time_ns
    cpu = np.zeros(n_cycles)
    with (
        tempfile.TemporaryDirectory() as tmp,
        Rig(
            cfg,
            clock=default_clock(cfg),
            audit=True,
            audit_parent=tmp,
            run_name="sections",
            lossless=False,
            transport="inprocess",
            **held_drives(cfg),
        ) as rig,
    ):
        loop = rig.loop
        instrument(rig, s)
        settle = s.acc["settle (the drives: excluded)"]
        waited = s.acc["clock wait (excluded)"]
        rig.start()
        for _ in range(500):
            loop.run_cycle()
        s.reset()
        timer = np.empty(n_cycles)
        was = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            for i in range(n_cycles):
                c0 = thread_ns()
                loop.run_cycle()
                c1 = thread_ns()
                # settle's wall time stands in for its CPU (the drives do not wait); the
                # realtime clock's wait for the period (its sleep and spin) is not the cycle's
                cpu[i] = c1 - c0 - settle[0] - waited[0]
                s.take(i)
                t0 = _pc()
                timer[i] = _pc() - t0
        finally:
            if was:
                gc.enable()
        state = loop.state.name
    rows = [
        {"section": n, "depth": s.depth[n], "p50_us": float(np.median(s.samples[n])) / 1e3}
        for n in s.names
    ]
    return {
        "profile": profile,
        "cycles": n_cycles,
        "state_at_end": state,
        "cycle_cpu_p50_us": float(np.median(cpu)) / 1e3,
        "cycle_cpu_p99_us": float(np.percentile(cpu, 99)) / 1e3,
        "timer_p50_us": float(np.median(timer)) / 1e3,
        "sections": rows,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", default="native", choices=("native", "cia402"))
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=1, help="runs; the medians of their medians")
    ap.add_argument("--json", default=None, help="also write the figures here")
    ap.add_argument(
        "--realtime-period-s",
        type=float,
        default=None,
        help="on the realtime clock at this period (default: lockstep, cycles back to back)",
    )
    ap.add_argument("--kernels", default=None, choices=("auto", "compiled", "python"))
    ap.add_argument(
        "--audit-writer",
        default=None,
        choices=("thread", "process"),
        help="the audit writer (default: the config's, a thread in lockstep)",
    )
    args = ap.parse_args()
    info = machine_info()
    results = [
        run(args.profile, args.calls, args.audit_writer, args.realtime_period_s, args.kernels)
        for _ in range(args.rounds)
    ]
    first = results[0]
    print(f"machine: {info['cpu']}, load before {info['load_avg_1_5_15']}")
    print(
        f"{args.profile}: {args.calls} lockstep cycles x {args.rounds}, trace + frame log, "
        f"section medians (µs; medians of the rounds' medians); state at end "
        f"{' '.join(r['state_at_end'] for r in results)}"
    )

    def med(pick: Callable[[dict], float]) -> float:
        return float(np.median([pick(r) for r in results]))

    for k, row in enumerate(first["sections"]):
        value = med(lambda r, k=k: r["sections"][k]["p50_us"])
        print(f"{'  ' * row['depth']}{row['section']:<{44 - 2 * row['depth']}} {value:8.1f}")
    p50, p99 = med(lambda r: r["cycle_cpu_p50_us"]), med(lambda r: r["cycle_cpu_p99_us"])
    print(f"{'cycle cpu (settle excluded, timers in)':<44} {p50:8.1f}  p99 {p99:.1f}")
    print(f"{'timer (two perf_counter_ns calls)':<44} {med(lambda r: r['timer_p50_us']):8.2f}")
    print(f"load after {machine_info()['load_avg_1_5_15']}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "rounds": results}, f, indent=1)


if __name__ == "__main__":
    main()
