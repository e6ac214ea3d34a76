"""The daemon against the true robot, end to end (lockstep, rtdaemon.tools.simulate): an
unannounced payload picked up mid-motion is a false alarm, the same payload announced by the
robot controller (PAYLOAD frame) is not; the residual margins come from the run's trace."""

from __future__ import annotations

import dataclasses

import pytest
from plant_margins import margins

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.tools.simulate import simulate
from sim_bus.plant_spec import build_plant_spec
from sim_bus.scenario import load_scenario

CFG = load_config("config/dcra7.yaml")
FREE = SHIPPED_CONFIG_DIR / "scenarios" / "free_motion.yaml"


def _run(tmp_path, plant, duration_s=1.3):
    sc = load_scenario(FREE, CFG)
    spec = build_plant_spec(plant, n_joints=7, robot_name="dcra7", source_path=str(FREE))
    sc = dataclasses.replace(sc, plant=spec, duration_s=duration_s)
    entry = simulate(CFG, sc, audit_parent=tmp_path, report=False)
    return entry, margins(entry["run_dir"])


@pytest.mark.parametrize("announce", [False, True])
def test_a_payload_picked_up_mid_motion(tmp_path, announce):
    # 3 kg at 1.0 s, J2 and J4 stretching the arm (free_motion's first move), against the
    # shipped levels (calibrated with up to 0.7 kg unannounced): 1.5 kg, enough against the
    # paper's 15 / 15 / 8 Nm, stays below them (at most 0.70 of J2's in all of free_motion);
    # 3 kg reaches 1.8 of J2's and trips 39 ms after the pick-up
    # (tests/sim_bus/plant_margins.py --plant '{payload: {mass_kg: 0.0, changes: [...]}}')
    change = {"at_s": 1.0, "mass_kg": 3.0, "com_m": [0.0, 0.0, 0.05], "announce": announce}
    entry, m = _run(tmp_path, {"payload": {"mass_kg": 0.0, "changes": [change]}})
    if announce:
        assert entry["detected_s"] is None, entry
        assert max(m["max_ratio"]) < 0.2, m  # the daemon's model carries it from the frame on
        assert entry["_truth"]["payload_frames_sent"] >= 3
    else:
        assert entry["detected_s"] is not None and 1.0 < entry["detected_s"] < 1.1, entry
        assert max(m["max_ratio"]) > 1.0, m
