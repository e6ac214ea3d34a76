"""Benchmarks of the per-cycle work, reported as medians and percentiles.

Timed here, never in tests: the machines are shared and noisy, so a figure means something only
with its percentiles, its command and the machine it ran on (``machine_info``).
"""

from __future__ import annotations

import gc
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rtdaemon.audit.trail import resolve_writer
from rtdaemon.config import Config, load_config
from rtdaemon.core.dynamics import RigidBodyModel
from rtdaemon.core.observers import OBSERVER_KINDS, make_observer

__all__ = [
    "machine_info",
    "time_calls",
    "percentiles_us",
    "observer_step_us",
    "held_drives",
    "Percentiles",
]

Percentiles = dict[str, float]


def machine_info() -> dict[str, str | int | list[float]]:
    """What the figures were measured on, and how loaded it was when asked (the load average
    over 1, 5 and 15 minutes: on a shared machine the figures mean little without it)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import pinocchio

    return {
        "cpu": cpu,
        "cores": os.cpu_count() or 0,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "pinocchio": pinocchio.__version__,
        "system": f"{platform.system()} {platform.release()}",
        "load_avg_1_5_15": [round(v, 2) for v in os.getloadavg()],
    }


def time_calls(fn: Callable[[int], object], n_calls: int, warmup: int = 500) -> Percentiles:
    """Wall time of ``fn(i)`` per call, in µs: median, p90, p99, p99.9, max.

    Each call is timed on its own with ``perf_counter_ns`` (the timer's own cost, ~0.1 µs, is
    included and stated in the README); the garbage collector is off during the run, as it is
    in the daemon's realtime loop.
    """
    for i in range(warmup):
        fn(i % n_calls)
    samples = np.empty(n_calls)
    clock = time.perf_counter_ns
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        for i in range(n_calls):
            t0 = clock()
            fn(i)
            samples[i] = clock() - t0
    finally:
        if was_enabled:
            gc.enable()
    return percentiles_us(samples)


def percentiles_us(samples_ns: np.ndarray) -> Percentiles:
    """Median, p90, p99, p99.9 and max of ``samples_ns`` in µs, and their count ``n``."""
    us = samples_ns / 1e3
    return {
        "median": float(np.median(us)),
        "p90": float(np.percentile(us, 90)),
        "p99": float(np.percentile(us, 99)),
        "p99.9": float(np.percentile(us, 99.9)),
        "max": float(us.max()),
        "n": int(us.size),
    }


def observer_step_us(
    cfg: Config, kind: str, n_calls: int = 20_000, seed: int = 0, inverse: str = "aba"
) -> Percentiles:
    """One observer update including the rigid-body terms it needs, on ``cfg``'s robot.

    Each call computes the dynamics terms for a fresh (q, qd, tau) — drawn once in advance
    within the joint limits — and the observer update: what the daemon does per cycle for one
    observer.
    """
    if kind not in OBSERVER_KINDS:
        raise ValueError(f"unknown observer {kind!r}")
    n = cfg.n_joints
    ob = make_observer(
        kind,
        n,
        cfg.cycle.period_s,
        omega_o_rad_s=cfg.observer.omega_o_rad_s,
        gm_gain_1_s=cfg.observer.gm_gain_1_s,
        discretization=cfg.observer.discretization,
    )
    dyn = RigidBodyModel.from_config(cfg, ob.needs, inverse=inverse)
    rng = np.random.default_rng(seed)
    lo, hi = cfg.joint_array("position_min_rad"), cfg.joint_array("position_max_rad")
    qs = rng.uniform(lo, hi, (n_calls, n))
    qds = rng.uniform(-1.0, 1.0, (n_calls, n))
    taus = rng.uniform(-20.0, 20.0, (n_calls, n))

    def one(i: int) -> None:
        q, qd = qs[i], qds[i]
        dyn.step(q, qd, taus[i])
        ob.step(dyn, q, qd)

    return time_calls(one, n_calls)


def observer_table(config_paths: dict[str, Path], n_calls: int = 20_000) -> dict:
    """µs per observer update for each robot config: ``{kind: {robot: percentiles}}``."""
    cfgs = {name: load_config(path) for name, path in config_paths.items()}
    table = {
        kind: {name: observer_step_us(cfg, kind, n_calls) for name, cfg in cfgs.items()}
        for kind in OBSERVER_KINDS
    }
    # RESO as the paper costs it: a generic O(n^3) inverse instead of Pinocchio's O(n^2) ABA
    table["RESO-lapack"] = {
        name: observer_step_us(cfg, "RESO", n_calls, inverse="lapack") for name, cfg in cfgs.items()
    }
    return table


def held_drives(cfg: Config) -> dict:
    """The :class:`~rtdaemon.tools.rig.Rig` arguments of drives holding the arm still on
    ``cfg``'s profile: native, a ``HoldingArm`` (the rig's default, no plant); cia402 and
    ethercat, the profile's simulated drives (``Cia402SimNode``, which has no plant-less mode;
    the EtherCAT line in its child process) on the shipped free-motion scenario without
    trajectory or contacts, at the holding pose: the plant integrates, the controller holds the
    arm. Not the line's own hold mode: it samples the arm once, before the controller's first
    step, so its drives report zero motor torque (0x6077) against the gauges' gravity load
    and the daemon trips COLLISION once it arms.
    The drives' work is the other end of the bus; the benchmarks take it out."""
    if cfg.bus.profile == "native":
        return {}
    import dataclasses

    from rtdaemon.config import SHIPPED_CONFIG_DIR
    from rtdaemon.tools.rig import holding_pose
    from sim_bus.scenario import load_scenario

    base = load_scenario(SHIPPED_CONFIG_DIR / "scenarios" / "free_motion.yaml", cfg)
    q = np.degrees(holding_pose(cfg))
    held = dataclasses.replace(
        base, initial_q_deg=tuple(float(v) for v in q), trajectory=(), contacts=()
    )
    return {"scenario": held}


def cycle_us(
    cfg: Config,
    n_cycles: int = 20_000,
    audit_dir: str | Path | None = None,
    shadow: bool = True,
    raw_bus_log: bool = True,
    audit: bool = True,
    transport: str = "inprocess",
    audit_writer: Literal["thread", "process"] | None = None,
    pause_s: float = 0.0,
) -> dict:
    """One full daemon cycle in lockstep against drives holding the arm still, on ``transport``:
    ``inprocess`` (:mod:`drivers.inprocess`, the default: what is measured is the daemon) or
    python-can's ``virtual`` (which deep-copies every frame for every receiver).

    Per cycle: SYNC out, all frames in and decoded with their counters and CRCs, θ→q, dynamics,
    the primary and (``shadow``) the shadow observer, decision, trace record and raw frame log.
    Two clocks per cycle, both excluding the drives' own work (answering the SYNC inside
    ``settle``: the other end of the bus, not the daemon):

    * ``cpu``: CPU time of the loop thread (``CLOCK_THREAD_CPUTIME_ID``) — the daemon's work;
    * ``wall``: wall time, which here also holds the audit writer thread's turns at the GIL,
      because lockstep runs cycles back to back. At a real 1 kHz rate the writer runs in the
      idle part of each period; its cost per cycle is ``wall - cpu``.

    ``audit_writer``: ``thread`` or ``process`` (:mod:`rtdaemon.audit.proctrail`, the writer
    off the loop's GIL); None: the config's ``audit.writer``.

    ``pause_s``: a sleep between cycles, outside the timing (0: back to back). A daemon on the
    realtime clock sleeps most of each period, and its next cycle starts with caches others
    have used meanwhile: back to back, every cycle finds the last one's code and data still
    there, which no real rate gives. The pause shows what that costs, in lockstep.

    The drives are :func:`held_drives` for ``cfg``'s profile. Also per cycle: ``wait``, the
    wall time the cycle waited for its frames (the profile's ``last_wait_s``: on ethercat the
    one process-data exchange, out through the kernel and the veth pair to the simulated line
    and back; it is in ``wall``, not in ``cpu``); and on ethercat ``exchange_cpu``, the loop
    thread's CPU inside that exchange (SOEM's send and receive, the kernel's part of it too:
    ``CLOCK_THREAD_CPUTIME_ID`` counts system time), which is in ``cpu``; and
    ``mailbox_wall`` / ``mailbox_cpu``, the profile's mailbox poll in the same cycle (one
    subdevice's mailbox status read, a second frame to the line and back: in ``wall`` and
    ``cpu``, not in ``wait``).
    """
    import dataclasses
    import tempfile

    from rtdaemon.config import replace
    from rtdaemon.cycle.clock import LockstepClock
    from rtdaemon.tools.rig import Rig

    if not shadow:
        cfg = replace(cfg, observer=dataclasses.replace(cfg.observer, shadow=None))
    if not raw_bus_log:
        cfg = replace(cfg, audit=dataclasses.replace(cfg.audit, raw_bus_log=False))
    if audit_writer is not None:
        cfg = replace(cfg, audit=dataclasses.replace(cfg.audit, writer=audit_writer))
    thread_ns = time.thread_time_ns
    settle_cpu = [0]

    def clock(period_s: float, peers: list[Callable[[], bool]]) -> LockstepClock:
        (arm_service,) = peers

        def drives() -> bool:
            t0 = thread_ns()
            did = arm_service()
            settle_cpu[0] += thread_ns() - t0
            return did

        return LockstepClock(period_s, [drives])

    wall = np.empty(n_cycles)
    cpu = np.empty(n_cycles)
    wait = np.empty(n_cycles)
    exchange_cpu = np.zeros(n_cycles)
    mailbox_cpu = np.zeros(n_cycles)
    mailbox_wall = np.zeros(n_cycles)
    exchange_ns = [0, 0, 0]  # this cycle's exchange CPU, mailbox CPU, mailbox wall
    with (
        tempfile.TemporaryDirectory() as tmp,
        Rig(
            cfg,
            clock=clock,
            audit=audit,
            audit_parent=audit_dir or tmp,
            run_name="bench",
            lossless=False,
            transport=transport,  # type: ignore[arg-type]  # the CLI's choices
            **held_drives(cfg),
        ) as rig,
    ):
        loop = rig.loop
        timed_exchange = cfg.bus.profile == "ethercat"
        if timed_exchange:
            # the profile's exchange and mailbox poll, timed on the loop thread (instance
            # attributes shadow the methods for this rig only)
            fb: Any = loop.fieldbus
            exchange, poll = fb._exchange, fb._poll_mailbox

            def timed() -> int:
                c0 = thread_ns()
                try:
                    return exchange()
                finally:
                    exchange_ns[0] += thread_ns() - c0

            def timed_poll(*args: Any) -> None:
                c0, t0 = thread_ns(), time.perf_counter_ns()
                try:
                    poll(*args)
                finally:
                    exchange_ns[1] += thread_ns() - c0
                    exchange_ns[2] += time.perf_counter_ns() - t0

            fb._exchange, fb._poll_mailbox = timed, timed_poll
        rig.start()
        for _ in range(500):
            loop.run_cycle()
        clk = time.perf_counter_ns
        was = gc.isenabled()
        gc.collect()
        gc.disable()
        try:
            for i in range(n_cycles):
                if pause_s:
                    time.sleep(pause_s)
                settle_cpu[0] = 0
                exchange_ns[0] = exchange_ns[1] = exchange_ns[2] = 0
                t0, c0 = clk(), thread_ns()
                loop.run_cycle()
                c1, t1 = thread_ns(), clk()
                cpu[i] = c1 - c0 - settle_cpu[0]
                wall[i] = t1 - t0 - loop.last_settle_s * 1e9
                wait[i] = loop.last_wait_s * 1e9
                exchange_cpu[i], mailbox_cpu[i], mailbox_wall[i] = exchange_ns
        finally:
            if was:
                gc.enable()
        state = loop.state.name
        trips = [{"cycle": t.cycle, "reason": t.reason.name} for t in loop.trips]
        kernels = loop.kernel_paths()

    return {
        "cpu": percentiles_us(cpu),
        "wall": percentiles_us(wall),
        "wait": percentiles_us(wait),
        "exchange_cpu": percentiles_us(exchange_cpu) if timed_exchange else None,
        "mailbox_cpu": percentiles_us(mailbox_cpu) if timed_exchange else None,
        "mailbox_wall": percentiles_us(mailbox_wall) if timed_exchange else None,
        "profile": cfg.bus.profile,
        "state_at_end": state,
        "trips": trips,
        "shadow": shadow,
        "raw_bus_log": raw_bus_log and audit,
        "audit": audit,
        "fd": cfg.bus.fd,
        "n_joints": cfg.n_joints,
        "transport": transport,
        "audit_writer": resolve_writer(cfg),
        "kernels": kernels,
        "pause_s": pause_s,
    }


def realtime_run(
    cfg: Config,
    period_s: float,
    duration_s: float,
    audit_dir: str | Path | None = None,
    raw_bus_log: bool = True,
    progress: Callable[[int, int], None] | None = None,
    audit_writer: Literal["thread", "process"] | None = None,
) -> dict:
    """The daemon on the realtime clock at ``period_s`` for ``duration_s``, on ``virtual``.

    The drives are :func:`held_drives` for the profile (native: a
    :class:`~sim_bus.responder.HoldingArm`) answering inside the cycle (an in-process peer of
    the clock; ethercat: the simulated line in a child process), so what is measured is the
    daemon's timing: wake-up lateness, cycles whose work overran the period, cycles skipped
    after a pause, and the CPU work per cycle, all from the trace. SCHED_FIFO, mlockall and
    the frozen collector are asked for as in production; the report says what was granted.

    ``cycles_run``, ``cycles_skipped``, ``deadline_misses`` and ``overruns`` are the run's own
    counters, read from its ``shutdown`` event (the same numbers ``rtdaemon status`` shows): a
    deadline miss is a cycle that woke later than ``faults.lateness_max_s`` or whose work ended
    after the next cycle's start (an overrun), and each period the clock skipped; DEADLINE_MISS
    trips on ``faults.deadline_misses_max`` consecutive ones. ``trace_rows`` are the rows the
    trace kept (fewer than the cycles when its ring overwrote rows the writer had not saved);
    ``decided_after_next_start`` the rows whose decision came after the next cycle's start.
    ``progress(cycle, cycles)`` is called every 512 cycles (a terminal's progress line).
    ``audit_writer``: ``thread`` or ``process``; None: the config's ``audit.writer``.
    """
    import dataclasses
    import tempfile

    from rtdaemon.audit import read_events, read_trace
    from rtdaemon.config import replace
    from rtdaemon.tools.rig import Rig

    cfg = replace(
        cfg,
        cycle=dataclasses.replace(cfg.cycle, period_s=period_s, clock="realtime"),
        audit=dataclasses.replace(
            cfg.audit,
            raw_bus_log=raw_bus_log,
            writer=audit_writer if audit_writer is not None else cfg.audit.writer,
        ),
    )
    keep = audit_dir is not None
    tmp = None if keep else tempfile.TemporaryDirectory()
    parent = audit_dir if tmp is None else tmp.name
    with Rig(
        cfg, audit_parent=parent, run_name="bench-rt", lossless=False, **held_drives(cfg)
    ) as rig:
        loop, clock, trail = rig.loop, rig.clock, rig.trail
        assert trail is not None  # the rig keeps an audit trail unless told audit=False
        rig.start()
        n = int(round(duration_s / period_s))
        t0 = time.monotonic()
        ran = 0
        while clock.cycle + 1 < n:
            loop.run_cycle()
            # between cycles, one test per cycle; the callback every 512 cycles run (0.5 s at
            # 1 kHz; counted here, as the clock's cycle jumps over the periods it skipped)
            ran += 1
            if progress is not None and ran & 511 == 0:
                progress(clock.cycle, n)
        wall = time.monotonic() - t0
    trace, _ = read_trace(trail.run_dir)
    events, _ = read_events(trail.run_dir)
    start = next((e for e in events if e["event"] == "start"), {})
    granted: object = start.get("granted_rt", {})
    # the counters are the run's own (its shutdown event, what `rtdaemon status` and the
    # report show): one definition of each, never recomputed here
    shutdown = next(e for e in events if e["event"] == "shutdown")
    audit_counts = shutdown.get("audit") or {}
    trace_counts = (audit_counts.get("streams") or {}).get("trace") or {}
    late = trace["lateness_s"] * 1e6
    work = (trace["t_compute_done_s"] - trace["t_sync_s"]) * 1e6
    cpu = trace["cpu_us"].astype(float)
    work_us = trace["work_us"].astype(float)
    period_us = period_s * 1e6
    # not a deadline miss (that is the daemon's count, above): the cycles whose decision came
    # after the next cycle should have begun, from the trace's times
    decided_late = late + np.nan_to_num(work, nan=0.0)
    out = {
        "period_s": period_s,
        "duration_s": duration_s,
        "wall_s": wall,
        "cycles_run": int(shutdown["cycles"]),
        "trace_rows": int(len(trace)),
        "cycles_skipped": int(shutdown["skipped_cycles"]),
        "deadline_misses": int(shutdown["deadline_misses"]),
        "overruns": int(shutdown["overruns"]),
        "decided_after_next_start": int(np.count_nonzero(decided_late > period_us)),
        "lateness_us": {
            k: float(np.percentile(late, q)) for k, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9))
        }
        | {"max": float(late.max())},
        "cpu_us": {
            k: float(np.percentile(cpu, q)) for k, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9))
        }
        | {"max": float(cpu.max())},
        "work_us": {
            k: float(np.percentile(work_us, q))
            for k, q in (("p50", 50), ("p99", 99), ("p99.9", 99.9))
        }
        | {"max": float(work_us.max())},
        "raw_bus_log": raw_bus_log,
        "kernels": start.get("kernels"),
        "audit_writer": resolve_writer(cfg),
        "profile": cfg.bus.profile,
        # the writer's own exact counts (shutdown event): committed but not on disk
        "trace_rows_lost": int(trace_counts.get("lost_rows", 0) or 0),
        "frames_lost": int(audit_counts.get("frames_lost", 0) or 0),
        "state_at_end": loop.state.name,
        "trips": [
            {"cycle": t.cycle, "reason": t.reason.name, "fault": t.fault.name} for t in loop.trips
        ],
        "granted_rt": granted,
        "run_dir": str(trail.run_dir) if keep else None,
    }
    if tmp is not None:
        tmp.cleanup()
    return out
