"""The audit writer as a thread vs as a process: 4 kHz realtime runs and the cycle benchmark.

``python benchmarks/audit_writer.py [--runs 5] [--period-s 0.00025] [--duration-s 10]
[--calls 20000] [--only loop_side|realtime|cycle] [--json FILE]``

Alternates the two writers run by run (``thread``, ``process``, ``thread``, ...), so a change
of the machine's load hits both alike, and reports per writer the median over the runs, with
each run's figures and the machine's load average before each run:

* ``rtdaemon bench realtime`` (:func:`rtdaemon.tools.bench.realtime_run`) with the raw frame
  log on: deadline misses, skipped periods, trace rows kept against cycles run (every row
  kept is the goal), wake-up lateness;
* the loop's audit calls alone (a trace row and 8 CAN FD frames per cycle, paced at the
  period): what the loop pays per cycle for the audit, and whether the writer kept up;
* ``rtdaemon bench cycle`` (:func:`rtdaemon.tools.bench.cycle_us`, full audit): the loop
  thread's CPU and the wall time per cycle, whose difference holds the writer thread's turns
  at the GIL when the writer is a thread.

Not a test: figures, to be read with the load they were measured under.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

from rtdaemon.config import load_config
from rtdaemon.tools.bench import cycle_us, machine_info, realtime_run

ROOT = Path(__file__).resolve().parents[1]
WRITERS = ("thread", "process")


def _realtime(cfg: Any, writer: str, args: argparse.Namespace) -> dict[str, Any]:
    r = realtime_run(cfg, args.period_s, args.duration_s, audit_writer=writer)  # type: ignore[arg-type]
    return {
        "cycles_run": r["cycles_run"],
        "trace_rows": r["trace_rows"],
        "rows_kept": r["trace_rows"] / max(1, r["cycles_run"]),
        "trace_rows_lost": r["trace_rows_lost"],
        "frames_lost": r["frames_lost"],
        "deadline_misses": r["deadline_misses"],
        "miss_ratio": r["deadline_misses"] / max(1, r["cycles_run"]),
        "cycles_skipped": r["cycles_skipped"],
        "overruns": r["overruns"],
        "lateness_p99_us": r["lateness_us"]["p99"],
        "cpu_p50_us": r["cpu_us"]["p50"],
        "cpu_p99_us": r["cpu_us"]["p99"],
        "state_at_end": r["state_at_end"],
        "granted_rt": r["granted_rt"],
    }


def _cycle(cfg: Any, writer: str, args: argparse.Namespace) -> dict[str, Any]:
    r = cycle_us(cfg, args.calls, audit_writer=writer)  # type: ignore[arg-type]
    return {
        "cpu_p50_us": r["cpu"]["median"],
        "cpu_p99_us": r["cpu"]["p99"],
        "wall_p50_us": r["wall"]["median"],
        "wall_p99_us": r["wall"]["p99"],
    }


def _loop_side(cfg: Any, writer: str, args: argparse.Namespace) -> dict[str, Any]:
    """The loop's audit calls alone, one cycle's worth timed per cycle, paced at
    ``--period-s`` so the writer runs beside them as in the daemon: the calls the loop makes
    (the trace row through its :class:`~rtdaemon.audit.rowpack.RowPacker`, the drain's batch
    of 8 frames in one ``frames`` call, the SYNC's own frame by ``frame``)."""
    import tempfile

    import can
    import numpy as np

    from rtdaemon.audit import AuditTrail, ProcessAuditTrail
    from rtdaemon.audit.rowpack import RowPacker
    from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, TRACE_ROW_SCALARS
    from rtdaemon.tools.bench import percentiles_us

    make = ProcessAuditTrail.create if writer == "process" else AuditTrail.create
    n = args.calls
    msgs = [
        can.Message(timestamp=1.7e9, arbitration_id=0x100 + i, data=bytes(64), is_fd=True)
        for i in range(8)
    ]
    sync = can.Message(timestamp=1.7e9, arbitration_id=0x080, data=bytes(4), is_rx=False)
    arrays = [
        (name, np.arange(7.0))
        for name in ("residual_nm", "collision_threshold_nm", "torque_nm", "q_rad", "qd_rad_s")
    ]
    values = (0, 0.1, 0.1, 0.1, 0.1, float("nan"), 0.0, 8, 0, 1, 0, 50.0, 50.0, 0)
    dt = np.empty(n)
    with tempfile.TemporaryDirectory() as tmp:
        trail = make(tmp, "loopside", frame_data_bytes=64)
        tr = trail.open_trace(
            [f"j{i}" for i in range(7)], [1.0] * 7, args.period_s, extra_fields=TRACE_EXTRA_FIELDS
        )
        pack = RowPacker(tr, TRACE_ROW_SCALARS, arrays).pack
        frame, frames = trail.frame, trail.frames
        clk = time.perf_counter_ns
        t_next = time.monotonic()
        for k in range(n):
            t0 = clk()
            frame(sync)
            frames(msgs)
            pack(k, *values[1:])
            tr.commit()
            dt[k] = clk() - t0
            t_next += args.period_s
            while time.monotonic() < t_next:
                pass
        trail.close()
        st = trail.stats()
    p = percentiles_us(dt)
    return {
        "call_p50_us": p["median"],
        "call_p99_us": p["p99"],
        "call_p99.9_us": p["p99.9"],
        "rows_lost": st["streams"]["trace"]["lost_rows"],
        "frames_lost": st["frames_lost"],
    }


def _medians(runs: list[dict[str, Any]]) -> dict[str, float]:
    keys = [k for k, v in runs[0].items() if isinstance(v, (int, float)) and k != "granted_rt"]
    return {k: statistics.median(r[k] for r in runs) for k in keys}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--runs", type=int, default=5, help="runs per writer and benchmark")
    ap.add_argument("--period-s", type=float, default=0.00025)
    ap.add_argument("--duration-s", type=float, default=10.0)
    ap.add_argument("--calls", type=int, default=20_000, help="cycle benchmark: cycles timed")
    ap.add_argument(
        "--only", choices=("loop_side", "realtime", "cycle"), default=None, help="one of them"
    )
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    cfg = load_config(args.config)
    out: dict[str, Any] = {"machine": machine_info(), "args": vars(args)}
    benches = (("loop_side", _loop_side), ("realtime", _realtime), ("cycle", _cycle))
    for bench, fn in benches:
        if args.only not in (None, bench):
            continue
        runs: dict[str, list[dict[str, Any]]] = {w: [] for w in WRITERS}
        for i in range(args.runs):
            for w in WRITERS if i % 2 == 0 else WRITERS[::-1]:
                load = os.getloadavg()[0]
                r = fn(cfg, w, args)
                r["load_1min"] = load
                runs[w].append(r)
                print(f"{bench} {w} run {i + 1}: {json.dumps(r)}", flush=True)
        med = {w: _medians(runs[w]) for w in WRITERS}
        out[bench] = {"runs": runs, "median": med}
        print(f"{bench}: medians over {args.runs} runs")
        keys = list(med["thread"])
        print(f"  {'':18} {'thread':>12} {'process':>12} {'process/thread':>15}")
        for k in keys:
            a, b = med["thread"][k], med["process"][k]
            ratio = f"{b / a:15.3f}" if a else f"{'-':>15}"
            print(f"  {k:18} {a:12.4g} {b:12.4g} {ratio}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1, default=str) + "\n")


if __name__ == "__main__":
    main()
