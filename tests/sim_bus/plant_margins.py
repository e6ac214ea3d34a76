"""The daemon's max |residual| / threshold per joint on a scenario, exact arm vs a true robot.

Run: ``.venv/bin/python tests/sim_bus/plant_margins.py [--scenario free_motion]
[--plant '{payload: {mass_kg: 1.0}}' ...] [--out DIR]``: one run per ``--plant`` (YAML
mapping; ``exact`` is the scenario without a plant section), each through
``rtdaemon.tools.simulate`` (lockstep, full audit), read back from the run's ``trace.bin``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rtdaemon.audit import read_trace
from rtdaemon.config import load_config
from rtdaemon.tools.simulate import scenario_path, simulate
from sim_bus.plant_spec import build_plant_spec
from sim_bus.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]


def margins(run_dir: Path) -> dict[str, Any]:
    """Per joint max |residual| / threshold over the run (1.0 = at the threshold)."""
    tr, _ = read_trace(run_dir)
    ratio = np.abs(tr["residual_nm"]) / tr["collision_threshold_nm"]
    worst = ratio.max(axis=0)
    at = tr["cycle"][ratio.argmax(axis=0)]
    return {"max_ratio": [round(float(v), 3) for v in worst], "at_cycle": [int(c) for c in at]}


def run(scenario: str, plant: str, out: Path, config: Path) -> dict[str, Any]:
    cfg = load_config(config)
    sc = load_scenario(scenario_path(scenario), cfg)
    if plant == "exact":
        sc = dataclasses.replace(sc, plant=None)
    else:
        spec = build_plant_spec(
            yaml.safe_load(plant),
            n_joints=cfg.n_joints,
            robot_name=cfg.robot.name,
            source_path=str(sc.source_path),
        )
        sc = dataclasses.replace(sc, plant=spec)
    entry = simulate(cfg, sc, audit_parent=out, report=False)
    m = margins(Path(entry["run_dir"]))
    return {
        "scenario": scenario,
        "plant": plant,
        "detected_s": entry["detected_s"],
        "expect_ok": entry["expect"]["ok"],
        "frames_lost": entry["_truth"]["frames_lost"],
        **m,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="free_motion")
    ap.add_argument("--plant", action="append", default=None)
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "dcra7.yaml")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    plants = a.plant or ["exact", "{payload: {mass_kg: 1.0}}", "{base: as_built}"]
    out = a.out or Path(tempfile.mkdtemp(prefix="plant_margins_"))
    for p in plants:
        print(json.dumps(run(a.scenario, p, out, a.config)), flush=True)


if __name__ == "__main__":
    main()
