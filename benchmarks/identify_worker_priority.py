"""How late a SCHED_FIFO loop wakes while the identify decision runs on a thread beside it.

``python benchmarks/identify_worker_priority.py [--repeats 2] [--decisions 5]``

The loop and the decision worker share the interpreter lock (rtdaemon/cycle/offload.py). A
stand-in for the loop (a thread at SCHED_FIFO 80, the shipped ``cycle.rt_priority``: it sleeps
to each 1 ms period and holds the lock for 0.2 ms of work, the switch interval at the realtime
clock's 100 µs) records its wake-up lateness while a worker thread runs
``ContactIdentifier.identify`` on a trip (twice the collision level on J2 and J4, the shipped
config) ``--decisions`` times at SCHED_OTHER nice 0 (``other``), at SCHED_OTHER nice
``WORKER_NICE`` (``other-nice``: the daemon's worker where the loop has no SCHED_FIFO,
``rtdaemon.cycle.offload.normal_priority``) and at SCHED_FIFO 10 (``fifo``: below the loop),
``--repeats`` times in turn. Printed per run: the host's load, the decision's median wall
time, the stand-in's lateness while idle (max) and while the worker decides (p50, p99, max,
periods late by more than one period). Needs root (SCHED_FIFO). Not a test: a figure, and it
depends on what else the host runs (the worker at SCHED_OTHER is preempted by other work
while it holds the lock).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time

import numpy as np

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.core.pipeline import ResidualPipeline
from rtdaemon.cycle.clock import SWITCH_INTERVAL_S
from rtdaemon.cycle.identify import TripFollowUp
from rtdaemon.cycle.offload import WORKER_NICE, normal_priority

LOOP_PRIORITY = 80
WORKER_FIFO_PRIORITY = 10
PERIOD_S = 1e-3
WORK_S = 2e-4
Q = np.array([0.0, 0.5, 0.0, 1.2, 0.0, 0.7, 0.0])


def _prepared(cfg, pipe) -> TripFollowUp:
    """A follow-up whose decider holds a trip's history, due for identify."""
    fu = TripFollowUp.from_config(cfg, pipe, lambda *a, **k: None, None)
    ident = fu.identifier
    thr = pipe.detector.thresholds_nm
    trip = 150
    for c in range(trip + ident.window_cycles + 1):
        r = np.zeros(cfg.n_joints)
        if c >= trip:
            r[1], r[3] = 2.0 * thr[1], 2.0 * thr[3]
        ident.record(c * cfg.cycle.period_s, Q, np.zeros(cfg.n_joints), r)
        if c == trip:
            ident.trip()
    ident.copy_to(fu.decider)
    return fu


def one_run(cfg, pipe, policy: str, decisions: int) -> dict:
    fu = _prepared(cfg, pipe)
    fu.decider.identify()  # warm: the first call builds what later ones reuse
    lateness: list[float] = []
    stop = threading.Event()

    def loop_stand_in() -> None:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(LOOP_PRIORITY))
        nxt = time.monotonic() + PERIOD_S
        while not stop.is_set():
            time.sleep(max(0.0, nxt - time.monotonic()))
            lateness.append(time.monotonic() - nxt)
            nxt += PERIOD_S
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < WORK_S:
                pass

    durations: list[float] = []

    def worker() -> None:
        if policy == "fifo":
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(WORKER_FIFO_PRIORITY))
        else:  # what the daemon's worker does (nice WORKER_NICE), or at nice 0
            normal_priority(WORKER_NICE if policy == "other-nice" else 0)
        for _ in range(decisions):
            fu.identifier.copy_to(fu.decider)
            t0 = time.perf_counter()
            fu.decider.identify()
            durations.append(time.perf_counter() - t0)

    ticker = threading.Thread(target=loop_stand_in)
    ticker.start()
    time.sleep(0.2)
    n0 = len(lateness)
    w = threading.Thread(target=worker)
    w.start()
    w.join()
    n1 = len(lateness)
    stop.set()
    ticker.join()
    idle = np.array(lateness[:n0]) * 1e3
    busy = np.array(lateness[n0:n1]) * 1e3
    return {
        "policy": policy,
        "load": round(os.getloadavg()[0], 2),
        "identify_ms": round(float(np.median(durations)) * 1e3, 2),
        "idle_late_max_ms": round(float(idle.max()), 3),
        "late_p50_ms": round(float(np.median(busy)), 3),
        "late_p99_ms": round(float(np.percentile(busy, 99)), 3),
        "late_max_ms": round(float(busy.max()), 3),
        "late_over_period": int((busy > PERIOD_S * 1e3).sum()),
        "ticks": len(busy),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--decisions", type=int, default=5)
    args = p.parse_args(argv)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        print("identify_worker_priority: needs SCHED_FIFO (root)", file=sys.stderr)
        return 2
    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
    pipe = ResidualPipeline.from_config(cfg)
    before = sys.getswitchinterval()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    try:
        print("worker      load  identify ms  idle max ms  late p50  p99 ms  max ms  late>1 period")
        for _ in range(args.repeats):
            for policy in ("other", "other-nice", "fifo"):
                r = one_run(cfg, pipe, policy, args.decisions)
                print(
                    f"{r['policy']:10s} {r['load']:5.1f} {r['identify_ms']:12.1f} "
                    f"{r['idle_late_max_ms']:12.2f} {r['late_p50_ms']:9.2f} "
                    f"{r['late_p99_ms']:7.2f} {r['late_max_ms']:7.2f} "
                    f"{r['late_over_period']:6d}/{r['ticks']}",
                    flush=True,
                )
    finally:
        sys.setswitchinterval(before)
    return 0


if __name__ == "__main__":
    sys.exit(main())
