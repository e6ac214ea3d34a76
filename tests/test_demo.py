"""`rtdaemon demo` end to end: every contact detected, STOP in the crossing cycle, the right
link named, no alarm in free motion; the report and its plots written per scenario."""

import json
from pathlib import Path

import pytest

from rtdaemon.tools.cli import main


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    path = out / "demo.json"
    rc = main(["demo", "--out", str(out / "runs"), "--json", str(path)])
    data = json.loads(path.read_text())
    return rc, {e["name"]: e for e in data["scenarios"]}


def test_demo_passes_its_expectations(demo):
    rc, entries = demo
    assert rc == 0, {n: e["expect"] for n, e in entries.items()}
    assert set(entries) == {"free_motion", "impact_fast", "impact_outstretched", "clamp"}


def test_free_motion_raises_no_alarm(demo):
    e = demo[1]["free_motion"]
    assert e["detected_cycle"] is None and e["stop_sent_s"] is None and e["faults"] == []
    assert e["contact_onset_s"] is None


@pytest.mark.parametrize(
    "name,link", [("impact_fast", 1), ("impact_outstretched", 4), ("clamp", 4)]
)
def test_contacts_detected_with_stop_in_the_same_cycle(demo, name, link):
    e = demo[1][name]
    assert e["detected_cycle"] is not None
    assert e["stop_cycle_lag"] == 0
    assert e["link"] == link == e["truth_link"]
    assert 0 < e["detection_delay_ms"] < (250 if name == "clamp" else 60)
    # the JSON shape of the issue
    for key in (
        "contact_onset_s",
        "detected_s",
        "detection_delay_ms",
        "detected_cycle",
        "joints",
        "link",
        "stop_sent_s",
        "stop_cycle_lag",
        "peak_force_n",
        "force_duration_ms",
    ):
        assert key in e


def test_impacts_stay_under_the_papers_force_bounds(demo):
    # paper Sec. 6.1: force peaks under 120 N, lasting under 100 ms, with the emergency stop
    for name in ("impact_fast", "impact_outstretched"):
        e = demo[1][name]
        assert e["peak_force_n"] < 120 and e["force_duration_ms"] < 100


def test_each_run_has_a_report(demo):
    for e in demo[1].values():
        run = Path(e["run_dir"])
        assert (run / "report.md").is_file() and (run / "residuals.png").is_file()
        assert (run / "frames.blf").stat().st_size > 0
