"""What the decisions after a collision trip cost the realtime loop's timing.

``python benchmarks/trip_followup_timing.py --runs 5 [--scenario NAME] [--pythonpath DIR]
[--json F]``

Each run is the two-process pair (tests/two_process/pair.sh inside ``unshare -n``, as
``benchmarks/two_process_impact.py``; impact_fast unless ``--scenario``): the simulator, then
``rtdaemon run`` on the realtime clock at 1 ms. From the daemon's trace
(``rtdaemon.audit.read_trace``) and events, per run: the periods the realtime clock skipped and
the worst wake-up lateness over the :data:`WINDOW_S` from the first cycle after the collision
trip's, and over the follow-up's whole span (to :data:`SETTLE_CYCLES` after the last decision's
event); per decision (``identified``, ``contact_kind``) its ``compute_ms``, the loop's work in
the cycle it fell due, the cycles from due to delivered (``due_cycle``; 0 for a revision that
decides inline, whose events have none) and the skipped periods and worst lateness from due to
:data:`SETTLE_CYCLES` after delivered; the crossing cycle's own work and the periods it overran
(the STOP, eq. 31's isolation, the flight dump: not the follow-up's) apart; the same figures
over the :data:`WINDOW_S` before the trip (the host's own noise). Then the medians. Needs
root (``unshare -n``). Not a test: a figure.

``--pythonpath DIR`` runs another revision (``git archive REV rtdaemon drivers sim_bus config``
unpacked into DIR): the before/after comparison.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "two_process"))

import numpy as np  # noqa: E402
from twoproc import netns_reason, pair_run  # noqa: E402

from rtdaemon.audit import read_events, read_trace  # noqa: E402

DURATION_S = 2.5  # as tests/two_process
TIMEOUT_S = 60.0
#: the span after (and before) the trip that is judged, s
WINDOW_S = 0.1
#: cycles after a decision's event still counted as its span (a late wake-up it caused)
SETTLE_CYCLES = 10


def _span(trace: np.ndarray, first: int, last: int) -> dict:
    """Skipped periods and the worst lateness over cycles first..last of the trace."""
    cyc = trace["cycle"].astype(np.int64)
    sel = (cyc >= first) & (cyc <= last)
    if not sel.any():
        return {"skipped": None, "late_max_ms": None, "rows": 0}
    c = cyc[sel]
    gaps = np.diff(c) - 1
    return {
        "skipped": int(gaps[gaps > 0].sum()),
        "late_max_ms": round(float(np.nanmax(trace["lateness_s"][sel])) * 1e3, 3),
        "rows": int(sel.sum()),
    }


def one_run(tmp: Path, scenario: Path | None) -> dict:
    load1 = os.getloadavg()[0]
    extra = {} if scenario is None else {"scenario": scenario}
    r = pair_run(tmp, duration_s=DURATION_S, timeout_s=TIMEOUT_S, **extra)
    row: dict = {"load": round(load1, 2), "ok": False}
    if not r["run_dirs"]:
        return row
    run_dir = r["run_dirs"][-1]
    events, _ = read_events(run_dir)
    trace, meta = read_trace(run_dir)
    period = float(meta.get("period_s", 0.001))
    trips = [e for e in events if e["event"] == "stop_sent" and e.get("reason") == "COLLISION"]
    cyc = trace["cycle"].astype(np.int64)
    trip = int(trips[0]["trip_cycle"]) if trips else -1
    at = np.flatnonzero(cyc == trip)
    if not at.size or at[0] + 1 >= len(trace):
        return row
    span = int(round(WINDOW_S / period))
    nxt = int(cyc[at[0] + 1])  # the first cycle the loop ran after the crossing one
    row.update(ok=True, trip_cycle=trip, run_dir=str(run_dir))
    row["trip_cycle_work_ms"] = round(float(trace["work_us"][at[0]]) * 1e-3, 3)
    row["trip_cycle_skipped"] = nxt - trip - 1
    row["before"] = _span(trace, trip - span, trip - 1)
    row["after"] = _span(trace, nxt, nxt + span)
    last = nxt
    for kind in ("identified", "contact_kind"):
        ev = next((e for e in events if e["event"] == kind), None)
        if ev is None:
            row[kind] = None
            continue
        cycle = int(ev["cycle"])
        due = int(ev.get("due_cycle", cycle))
        i = np.flatnonzero(cyc == due)
        last = max(last, cycle + SETTLE_CYCLES)
        row[kind] = {
            "cycle": cycle,
            "compute_ms": ev.get("compute_ms"),
            "delivered_after_cycles": cycle - due,
            "due_cycle_work_ms": round(float(trace["work_us"][i[0]]) * 1e-3, 3) if i.size else None,
            **_span(trace, due, cycle + SETTLE_CYCLES),
        }
    row["follow_up_span"] = _span(trace, nxt, last)
    row["identification_failed"] = sum(1 for e in events if e["event"] == "identification_failed")
    return row


def _median(rows: list[dict], *path: str) -> float | None:
    vals = []
    for r in rows:
        v: object = r
        for p in path:
            v = v.get(p) if isinstance(v, dict) else None
        if isinstance(v, (int, float)):
            vals.append(float(v))
    return statistics.median(vals) if vals else None


#: the printed columns: (heading, path into a row)
COLUMNS = (
    ("trip ms", ("trip_cycle_work_ms",)),
    ("skip", ("trip_cycle_skipped",)),
    ("100ms skip", ("after", "skipped")),
    ("late ms", ("after", "late_max_ms")),
    ("span skip", ("follow_up_span", "skipped")),
    ("late ms", ("follow_up_span", "late_max_ms")),
    ("id comp ms", ("identified", "compute_ms")),
    ("due work", ("identified", "due_cycle_work_ms")),
    ("after", ("identified", "delivered_after_cycles")),
    ("skip", ("identified", "skipped")),
    ("kind comp", ("contact_kind", "compute_ms")),
    ("due work", ("contact_kind", "due_cycle_work_ms")),
    ("after", ("contact_kind", "delivered_after_cycles")),
    ("skip", ("contact_kind", "skipped")),
    ("pre skip", ("before", "skipped")),
    ("late ms", ("before", "late_max_ms")),
)


def _get(row: dict, path: tuple[str, ...]) -> object:
    v: object = row
    for p in path:
        v = v.get(p) if isinstance(v, dict) else None
    return v


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=5)
    p.add_argument("--pythonpath", default=None)
    p.add_argument("--json", default=None, help="write the rows and medians here")
    p.add_argument(
        "--scenario", default=None, help="a name under config/scenarios (default: the pair's)"
    )
    args = p.parse_args(argv)
    why = netns_reason()
    if why:
        print(f"trip_followup_timing: cannot run here: {why}", file=sys.stderr)
        return 2
    if args.pythonpath:
        os.environ["PYTHONPATH"] = os.pathsep.join(
            [str(Path(args.pythonpath).resolve())]
            + [x for x in [os.environ.get("PYTHONPATH")] if x]
        )
    scenario = (
        None if args.scenario is None else ROOT / "config/scenarios" / f"{args.scenario}.yaml"
    )
    base = Path(tempfile.mkdtemp(prefix="trip_followup_timing_"))
    print(f"runs in {base}")
    print("run load " + " ".join(f"{h:>10}" for h, _ in COLUMNS))
    rows = []
    for i in range(args.runs):
        row = one_run(base / f"run{i:02d}", scenario)
        rows.append(row)
        if not row["ok"]:
            print(f"{i + 1:3d} {row['load']:4.1f} run failed or no collision trip")
            continue
        print(
            f"{i + 1:3d} {row['load']:4.1f} "
            + " ".join(f"{_get(row, path)!s:>10}" for _, path in COLUMNS),
            flush=True,
        )
    ok = [r for r in rows if r["ok"]]
    med = {"/".join(path): _median(ok, *path) for _, path in COLUMNS}
    print(f"\nmedians over {len(ok)}/{args.runs} runs:")
    print("         " + " ".join(f"{m!s:>10}" for m in med.values()))
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "medians": med}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
