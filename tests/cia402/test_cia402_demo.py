"""`rtdaemon demo --config config/dcra7-cia402.yaml`: the paper's scenarios on CANopen drives
with the native demo's expectations (tests/test_demo.py), and replay and report on its logs."""

from __future__ import annotations

import json

import pytest
from cia402rig import CONFIG

from rtdaemon.config import load_config
from rtdaemon.tools.cli import main
from rtdaemon.tools.replay import replay_log


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo_cia402")
    path = out / "demo.json"
    rc = main(["demo", "--config", str(CONFIG), "--out", str(out / "runs"), "--json", str(path)])
    data = json.loads(path.read_text())
    return rc, {e["name"]: e for e in data["scenarios"]}


def test_demo_passes_the_native_demos_expectations(demo):
    rc, entries = demo
    assert rc == 0, {n: e["expect"] for n, e in entries.items()}
    assert set(entries) == {"free_motion", "impact_fast", "impact_outstretched", "clamp"}
    free = entries["free_motion"]
    assert free["detected_cycle"] is None and free["stop_sent_s"] is None and free["faults"] == []


@pytest.mark.parametrize(
    "name,link", [("impact_fast", 1), ("impact_outstretched", 4), ("clamp", 4)]
)
def test_every_contact_detected_stop_in_the_crossing_cycle(demo, name, link):
    e = demo[1][name]
    assert e["detected_cycle"] is not None and e["stop_cycle_lag"] == 0
    assert e["link"] == link == e["truth_link"]
    assert e["faults"] == []


def test_the_run_is_recorded_reported_and_replays_to_the_same_stop(demo):
    e = demo[1]["impact_fast"]
    from pathlib import Path

    run = Path(e["run_dir"])
    assert (run / "report.md").is_file() and (run / "frames.blf").stat().st_size > 0
    result = replay_log(run, load_config(CONFIG))
    a = result["agreement"]
    assert a["same"], a["differences"]
    assert a["replay_first_stop"]["trip_cycle"] == e["detected_cycle"]
    assert a["original_first_stop_frame"]["data"] == "0200"  # the quick-stop controlword
    assert result["frames_rejected"] == {}
    assert result["trips"][0]["link"] == 1
