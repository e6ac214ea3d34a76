"""The issue's clamp (config/scenarios/clamp_hand.yaml) on the cia402 profile, in lockstep, as
tests/identification/test_clamp_release.py runs it on the native one: the STOP carries the
reaction in CiA 402 terms (the controlword's quick stop, the release in the manufacturer object
0x2101 on the drives' RPDO2), the simulated CANopen drives perform it, and the clamp force
falls below the hand's quasi-static limit (ISO/TS 15066: 140 N) within
``reaction.release_limit_s`` of the stop. Before the profile carried the release, the drives
held the clamp at 332 N to the end of the run."""

import dataclasses

import pytest

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config, replace
from rtdaemon.tools.simulate import simulate

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7-cia402.yaml")
HAND_LIMIT_N = 140.0


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clamp_hand_cia402")
    out = {}
    for mode in ("back_off", "float"):
        cfg = replace(
            CFG,
            reaction=dataclasses.replace(
                CFG.reaction, release=dataclasses.replace(CFG.reaction.release, clamp=mode)
            ),
        )
        out[mode] = simulate(cfg, "clamp_hand", audit_parent=tmp / mode, report=False)
    return out


@pytest.mark.parametrize("mode", ["back_off", "float"])
def test_the_release_brings_the_clamp_force_under_the_hands_limit_in_time(runs, mode):
    e = runs[mode]
    assert e["expect"]["ok"], e["expect"]
    assert e["faults"] == []  # the category asked is confirmed: no "quick stop not confirmed"
    ident, reaction = e["identification"], e["reaction"]
    assert ident["kind"] == "clamp" and ident["link"] == 4
    assert ident["body_region"]["region"] == "hand_finger"
    assert ident["body_region"]["quasi_static_limit_n"] == HAND_LIMIT_N
    # the simulated CiA 402 drives did what the STOP's controlword and 0x2101 asked
    assert reaction["stop_category"] == 1
    assert reaction["release"] == mode
    below = reaction["below_limit_after_stop_s"]
    assert below is not None and below <= CFG.reaction.release_limit_s, reaction
    assert reaction["force_at_end_n"] < HAND_LIMIT_N
