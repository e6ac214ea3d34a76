"""How often the two-process impact_fast run stops the contact as a COLLISION on this host.

``python benchmarks/two_process_impact.py --runs 10 [--profile noisy_host]``

Each run is tests/two_process/pair.sh inside ``unshare -n`` (lo only, udp_multicast on lo):
``python -m sim_bus`` with the impact_fast scenario, then ``rtdaemon run`` on the realtime clock,
with the config's ``faults.profile`` (timing bounds) and the shipped integrity bounds. Per run
it prints what stopped the arm first (COLLISION, or the fault code that tripped before it), the
detection delay in plant time (STOP at the drives minus the contact onset, minus one period: the
same figure tests/two_process asserts), the faults the daemon logged, its deadline misses and
cycles skipped, the host's worst timing in the run (from the daemon's trace), the 1-minute load
average before the run (other work on the VM slows the simulator: it must answer every SYNC
within the 1 ms cycle in Python), and then the tally. Needs root (unshare -n). Not a test: no
pass/fail, a figure.

``--pythonpath DIR`` puts DIR first on the processes' PYTHONPATH (a snapshot of another
revision of rtdaemon/ drivers/ sim_bus/ config/, e.g. ``git archive HEAD``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "two_process"))

import numpy as np  # noqa: E402
from twoproc import EXIT_LATCHED, RIG_PERIOD_S, logs_text, netns_reason, pair_run  # noqa: E402

from rtdaemon.audit import read_events, read_trace  # noqa: E402

DURATION_S = 2.5  # as tests/two_process: longer than the scenario's 1.5 s of plant time
TIMEOUT_S = 60.0


def host_figures(run_dir: Path) -> dict:
    """What the host did to the timing, from the daemon's trace, to set noisy_host by: the
    worst wake-up lateness, the longest wall gap between two traced cycles (a pause), the
    longest streak of late-or-skipped cycles (what deadline_misses_max counts), the longest
    streak of cycles missing some expected frame (missing_frame_cycles)."""
    try:
        trace, meta = read_trace(run_dir)
    except (OSError, ValueError, KeyError):
        return {}
    if len(trace) < 2:
        return {}
    period = float(meta.get("period_s", 0.001))
    late = trace["lateness_s"]
    cyc = trace["cycle"].astype(np.int64)
    t = trace["t_sync_s"]
    gaps = np.diff(t[np.isfinite(t)])
    skipped = np.diff(cyc) - 1
    # a cycle counts as missed when late past the standard bound, or skipped by the clock
    missed = np.nan_to_num(late) > 0.002
    streak = best = 0
    for k in range(len(cyc)):
        if k and skipped[k - 1] > 0:
            streak += int(skipped[k - 1])
        streak = streak + 1 if missed[k] else (streak if k and skipped[k - 1] > 0 else 0)
        best = max(best, streak)
    # before the first STOP only: after it the simulator brakes and ends its scenario, and
    # the daemon's remaining cycles have no frames by design
    stop_at = np.flatnonzero(np.isfinite(trace["t_stop_sent_s"]))
    end = int(stop_at[0]) if stop_at.size else len(trace)
    ok = trace["frames_ok"][:end].astype(np.int64)
    expected = int(np.median(ok)) if ok.size else 0
    short = ok < expected
    run = worst_short = 0
    for v in short:
        run = run + 1 if v else 0
        worst_short = max(worst_short, run)
    return {
        "late_max_ms": float(np.nanmax(late)) * 1e3,
        "pause_max_ms": float(gaps.max()) * 1e3 if gaps.size else 0.0,
        "miss_streak": best,
        "short_streak": worst_short,
        "skipped": int(skipped[skipped > 0].sum()),
        "period_s": period,
    }


def one_run(tmp: Path, profile: str) -> dict:
    load1 = os.getloadavg()[0]
    r = pair_run(tmp, duration_s=DURATION_S, timeout_s=TIMEOUT_S, profile=profile)
    row: dict = {
        "load": load1,
        "outcome": "RUN_FAILED",
        "delay_ms": None,
        "faults": [],
        "misses": None,
        "skipped": None,
        "rc": (r["rc"], r["sim_rc"], r["daemon_rc"]),
        "brake": None,
    }
    if not r["run_dirs"]:
        row["detail"] = logs_text(r["logs"], 800)
        return row
    events, _ = read_events(r["run_dirs"][-1])
    faults = [e for e in events if e["event"] == "fault"]
    stops = [e for e in events if e["event"] == "stop_sent"]
    shutdown = next((e for e in events if e["event"] == "shutdown"), {})
    # trips only: faults logged while already STOPPED (FRAME_MISSING once the simulator's
    # scenario has ended, ...) are counted apart
    row["faults"] = [e.get("code") for e in faults if not e.get("while_stopped")]
    row["after_stop"] = sum(1 for e in faults if e.get("while_stopped"))
    row["host"] = host_figures(r["run_dirs"][-1])
    row["misses"] = shutdown.get("deadline_misses")
    if stops:
        first = stops[0]
        row["outcome"] = (
            "COLLISION"
            if first.get("reason") == "COLLISION"
            else f"{first.get('reason')}({faults[0].get('code') if faults else '?'})"
        )
    else:
        row["outcome"] = "NO_STOP"
    summ_path = r["sim_out"] / "sim_summary.json"
    if summ_path.exists():
        s = json.loads(summ_path.read_text())
        row["brake"] = s.get("brake_reason")
        onset, stop = s.get("contact_onset_s"), s.get("stop_received_s")
        if onset is not None and stop is not None:
            # minus one period: the STOP is judged at the SYNC after the crossing cycle
            row["delay_ms"] = (stop - onset) * 1e3 - RIG_PERIOD_S * 1e3
        if row["outcome"] == "COLLISION" and (onset is None or stop is None or stop <= onset):
            # a COLLISION STOP before the contact (the arm braked short of it): a false trip
            row["outcome"] = "COLLISION_BEFORE_CONTACT"
            row["delay_ms"] = None
    # the daemon exits EXIT_LATCHED after a trip (it ends STOPPED), 0 after a clean stop
    if r["rc"] != 0 or r["daemon_rc"] not in (0, EXIT_LATCHED) or r["sim_rc"] != 0:
        row["outcome"] += " [rc]"
        row["detail"] = logs_text(r["logs"], 800)
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--profile", default="noisy_host", choices=["standard", "noisy_host"])
    p.add_argument("--pythonpath", default=None)
    p.add_argument("--keep", action="store_true", help="keep the run directories")
    args = p.parse_args(argv)
    why = netns_reason()
    if why:
        print(f"two_process_impact: cannot run here: {why}", file=sys.stderr)
        return 2
    if args.pythonpath:
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [str(Path(args.pythonpath).resolve())]
            + [x for x in [os.environ.get("PYTHONPATH")] if x]
        )
    tally: Counter[str] = Counter()
    delays = []
    base = Path(tempfile.mkdtemp(prefix="two_process_impact_"))
    print(f"profile {args.profile}; runs in {base}")
    print(
        f"{'run':>3} {'load':>4}  {'outcome':28} {'delay ms':>8}  {'brake':6} {'misses':>6}  "
        f"{'late ms':>7} {'pause ms':>8} {'streak':>6} {'short':>5}  fault trips"
    )
    worst: dict[str, float] = {}
    for i in range(args.runs):
        row = one_run(base / f"run{i:02d}", args.profile)
        tally[row["outcome"]] += 1
        d = row["delay_ms"]
        if row["outcome"] == "COLLISION" and d is not None:
            delays.append(d)
        faults = (",".join(map(str, row["faults"])) or "—") + (
            f" (+{row['after_stop']} while stopped)" if row.get("after_stop") else ""
        )
        h = row.get("host") or {}
        for k in ("late_max_ms", "pause_max_ms", "miss_streak", "short_streak"):
            if k in h:
                worst[k] = max(worst.get(k, 0.0), h[k])
        delay = "—" if d is None else f"{d:8.0f}"
        print(
            f"{i + 1:3d} {row['load']:4.1f}  {row['outcome']:28} {delay:>8}  "
            f"{str(row['brake']):6} {str(row['misses']):>6}  "
            f"{h.get('late_max_ms', np.nan):7.1f} {h.get('pause_max_ms', np.nan):8.1f} "
            f"{h.get('miss_streak', '—'):>6} {h.get('short_streak', '—'):>5}  {faults}",
            flush=True,
        )
        if "detail" in row:
            print("     " + row["detail"].replace("\n", "\n     ")[:1600])
    n_coll = tally["COLLISION"]
    print(
        f"\nCOLLISION {n_coll}/{args.runs}; "
        + ", ".join(f"{k} {v}" for k, v in tally.items() if k != "COLLISION")
    )
    if worst:
        print(
            f"host, worst over the runs: wake-up lateness {worst.get('late_max_ms', 0):.1f} ms, "
            f"pause between cycles {worst.get('pause_max_ms', 0):.1f} ms, late-or-skipped "
            f"streak {worst.get('miss_streak', 0):.0f} cycles, cycles short of a frame in a "
            f"row {worst.get('short_streak', 0):.0f}"
        )
    if delays:
        delays.sort()
        print(
            f"detection delay (plant time) over the COLLISION runs: min {delays[0]:.0f} ms, "
            f"median {delays[len(delays) // 2]:.0f} ms, max {delays[-1]:.0f} ms"
        )
    if not args.keep:
        import shutil

        shutil.rmtree(base, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
