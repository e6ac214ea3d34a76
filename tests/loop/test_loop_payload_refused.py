"""A payload the robot controller announces and the model refuses is a doubt: STOP.

The PAYLOAD frame says what the arm carries. When the daemon cannot take it (above the rated
payload, CoM out of reach, not a physical body), its model is knowingly wrong from then on:
the judge trips IMPLAUSIBLE (reason in the fault's detail), and keeps doing so every cycle the
refused announcement stands, so a re-arm waits for a payload the model can take. An operator's
refused request (``rtdaemon payload``) only answers no: the arm's load did not change.
"""

from __future__ import annotations

import json
from pathlib import Path

from rtdaemon.config import load_config
from rtdaemon.tools.simulate import simulate

DCRA7 = load_config("config/dcra7.yaml")

SCENARIO = """
name: payload_{name}
description: The robot controller announces a {mass} kg payload in its PAYLOAD frame.
duration_s: 0.6
initial_q_deg: [0.0, 20.0, 0.0, 90.0, 0.0, 40.0, 0.0]
trajectory: []
contacts: []
plant:
  payload: {{mass_kg: {mass}, com_m: [0.0, 0.0, 0.05], announce: true}}
obey_stop: true
expect: {{detect: false, link: null}}
"""


def _run(tmp_path: Path, name: str, mass: float) -> tuple[dict, list[dict]]:
    path = tmp_path / f"{name}.yaml"
    path.write_text(SCENARIO.format(name=name, mass=mass))
    entry = simulate(DCRA7, path, audit_parent=tmp_path, report=False)
    events = [
        json.loads(line)
        for line in (Path(entry["run_dir"]) / "events.jsonl").read_text().splitlines()
    ]
    return entry, events


def test_a_payload_over_rated_announced_on_the_bus_stops(tmp_path):
    rated = DCRA7.robot.rated_payload_kg
    _, events = _run(tmp_path, "over_rated", rated + 2.0)
    refused = [e for e in events if e["event"] == "payload_refused"]
    assert refused and refused[0]["who"] == "bus", refused
    assert len(refused) == 1  # the 10 Hz repetitions are not an event each
    faults = [e for e in events if e["event"] == "fault" and e.get("code") == "IMPLAUSIBLE"]
    assert faults, [e["event"] for e in events]
    assert faults[0]["what"] == "payload announced by the robot controller"
    assert f"{rated + 2.0:g} kg" in faults[0]["why"]
    stops = [e for e in events if e["event"] == "stop_sent"]
    assert stops and stops[0]["cycle"] <= faults[0]["cycle"] + 1, stops
    assert not [e for e in events if e["event"] == "payload_changed"]


def test_a_payload_within_rated_announced_on_the_bus_is_taken(tmp_path):
    _, events = _run(tmp_path, "within_rated", DCRA7.robot.rated_payload_kg - 0.5)
    assert [e for e in events if e["event"] == "payload_changed" and e["who"] == "bus"]
    assert not [e for e in events if e["event"] in ("payload_refused", "stop_sent")]
