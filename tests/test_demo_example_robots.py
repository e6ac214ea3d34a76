"""The UR5 and the Panda of example-robot-data, from their URDFs to `rtdaemon demo`.

Each config is written by `rtdaemon config from-urdf` (the Panda's two finger joints locked),
with its frame set; `rtdaemon demo --config C` then runs the scenarios generated for the arm
(sim_bus/generated.py) on the bus: no false alarm in the free motion, every link's contact
detected after its onset, STOP in the same cycle, and the link eq. 31 allows named.
"""

from __future__ import annotations

import importlib.metadata
import json
from pathlib import Path

import pytest

from rtdaemon.tools.cli import main
from rtdaemon.tools.output import EXIT_OK

#: URDF (path inside the example-robot-data distribution), joints locked, joint count
ROBOTS = {
    "ur5": ("robots/ur_description/urdf/ur5_robot.urdf", (), 6),
    "panda": (
        "robots/panda_description/urdf/panda.urdf",
        ("panda_finger_joint1", "panda_finger_joint2"),
        7,
    ),
}


def _urdf(tail: str) -> Path:
    # the wheel ships the URDFs as data, not as an importable module: find them through it
    files = importlib.metadata.files("example-robot-data") or []
    found = [f for f in files if str(f).endswith(tail)]
    assert found, f"example-robot-data has no {tail}"
    return Path(str(found[0].locate()))


@pytest.fixture(scope="module", params=sorted(ROBOTS))
def demo(request, tmp_path_factory):
    name = request.param
    tail, locked, n = ROBOTS[name]
    out = tmp_path_factory.mktemp(f"demo_{name}")
    cfg = out / f"{name}.yaml"
    argv = ["config", "from-urdf", str(_urdf(tail)), "--out", str(cfg)]
    for j in locked:
        argv += ["--lock", j]
    assert main(argv) == EXIT_OK
    path = out / "demo.json"
    rc = main(["demo", "--config", str(cfg), "--out", str(out / "runs"), "--json", str(path)])
    entries = {e["name"]: e for e in json.loads(path.read_text())["scenarios"]}
    return name, n, rc, entries


def test_the_generated_set_runs_and_passes(demo):
    name, n, rc, entries = demo
    assert set(entries) == {"free_motion_all"} | {f"contact_link{k}" for k in range(1, n + 1)}
    assert rc == EXIT_OK, {s: e["expect"] for s, e in entries.items() if not e["expect"]["ok"]}


def test_no_false_alarm_in_free_motion(demo):
    e = demo[3]["free_motion_all"]
    assert e["detected_cycle"] is None and e["stop_sent_s"] is None and e["faults"] == []
    assert e["contact_onset_s"] is None


def test_every_contact_detected_and_its_link_named(demo):
    name, n, _, entries = demo
    for k in range(1, n + 1):
        e = entries[f"contact_link{k}"]
        assert e["contact_onset_s"] is not None, (name, k)
        assert e["detected_cycle"] is not None and e["stop_cycle_lag"] == 0, (name, k)
        assert e["detection_delay_ms"] > 0, (name, k, e["detection_delay_ms"])
        # each generated contact is placed so that joint k crosses first: eq. 31 names link k,
        # and the plant's truth (highest joint over half its threshold) agrees
        assert e["link"] == k == e["truth_link"], (name, k, e["joints"])
        assert e["faults"] == []
