"""The issue's clamp, end to end in lockstep on the as-built arm (not the daemon's model): a
forearm presses a hand onto a table at 0.2 m/s (config/scenarios/clamp_hand.yaml). The daemon
stops in the crossing cycle, identifies link 4 and a clamp, and its STOP asks the drives for a
release; the simulated drives back off (or float) and the clamp force falls below the hand's
quasi-static limit (ISO/TS 15066: 140 N) within ``reaction.release_limit_s`` of the stop.
Without a release the drives hold the clamp and the force stays above the limit."""

import dataclasses

import pytest

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config, replace
from rtdaemon.tools.simulate import simulate

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
HAND_LIMIT_N = 140.0


def _run(tmp_path, release: str) -> dict:
    cfg = replace(
        CFG,
        reaction=dataclasses.replace(
            CFG.reaction, release=dataclasses.replace(CFG.reaction.release, clamp=release)
        ),
    )
    return simulate(cfg, "clamp_hand", audit_parent=tmp_path, report=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clamp_hand")
    return {mode: _run(tmp / mode, mode) for mode in ("back_off", "float", "none")}


@pytest.mark.parametrize("mode", ["back_off", "float"])
def test_the_release_brings_the_clamp_force_under_the_hands_limit_in_time(runs, mode):
    e = runs[mode]
    assert e["expect"]["ok"], e["expect"]
    ident, truth, reaction = e["identification"], e["truth"], e["reaction"]
    assert ident["link"] == truth["link"] == 4
    assert ident["kind"] == truth["kind"] == "clamp"
    assert ident["body_region"]["region"] == "hand_finger"
    assert ident["body_region"]["quasi_static_limit_n"] == HAND_LIMIT_N
    assert ident["body_region"]["exceeded"]  # the stop alone did not keep it under
    # the drives did what the STOP's reaction byte asked
    assert reaction["release"] == mode
    assert reaction["stop_category"] == 1
    below = reaction["below_limit_after_stop_s"]
    assert below is not None and below <= CFG.reaction.release_limit_s, reaction
    assert reaction["force_at_end_n"] < HAND_LIMIT_N


def test_without_a_release_the_clamp_is_held_above_the_limit(runs):
    e = runs["none"]
    reaction = e["reaction"]
    assert reaction["release"] is None  # the STOP asked none: the drives hold
    assert reaction["force_at_end_n"] > HAND_LIMIT_N
    assert reaction["below_limit_after_stop_s"] is None
    # held, the clamp force goes on rising after the stop (the drives press into the hold
    # position they braked to); a release ends that, so its peak is no higher
    for mode in ("back_off", "float"):
        assert runs[mode]["reaction"]["peak_force_n"] <= reaction["peak_force_n"]


def test_the_estimate_at_the_window(runs):
    e = runs["back_off"]
    ident, truth = e["identification"], e["truth"]
    assert ident["at_s"] == pytest.approx(truth["at_s"], abs=1e-9)
    # only J2 and J4 (parallel axes) see a vertical force on the forearm: a family of points
    # along it and forces explain their two torques, and the estimate picks the one whose force
    # is normal to the forearm's tube (config/dcra7.urdf), 13 degrees from the table's normal
    # at this posture: the force's size is what the joints cannot narrow, said by the range
    # (the truth inside it); its direction within 20 degrees, the point on the forearm within
    # 15 cm (said: ambiguity)
    import numpy as np

    f, ft = np.array(ident["force_n"]), np.array(truth["force_n"])
    lo, hi = ident["force_magnitude_range_n"]
    assert lo <= np.linalg.norm(ft) <= hi
    assert hi - lo < 3.0 * np.linalg.norm(ft)
    cos = f @ ft / (np.linalg.norm(f) * np.linalg.norm(ft))
    assert np.degrees(np.arccos(min(cos, 1.0))) < 20.0
    assert np.linalg.norm(np.array(ident["point_m"]) - np.array(truth["point_m"])) < 0.15


def test_the_report_shows_the_estimate_and_marks_the_exceedance(runs):
    from pathlib import Path

    from rtdaemon.tools.report import write_report

    run_dir = Path(runs["back_off"]["run_dir"])
    text = write_report(run_dir)
    section = text.split("## Identification", 1)[1].split("## Latency", 1)[0]
    assert "**EXCEEDED**" in section and "hand_finger" in section
    assert "release back_off" in section
    svgs = list(run_dir.glob("identified_*.svg"))
    assert len(svgs) == 1 and svgs[0].name in section
    import xml.etree.ElementTree as ET

    root = ET.parse(svgs[0]).getroot()
    assert root.tag.endswith("svg") and "N</" in svgs[0].read_text()
