"""Scenario files: strict loading, the reference, and the shipped experiments' geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from rtdaemon.config import ConfigError, load_config
from sim_bus.node import SimNode
from sim_bus.scenario import ScenarioReference, load_scenario, scenario_from_mapping
from sim_bus.trajectory import TrapezoidProfile, deg

CFG = load_config("config/dcra7.yaml")
SCENARIOS = sorted(Path("config/scenarios").glob("*.yaml"))
#: The paper's TCP speeds at impact (Sec. 6.1).
PAPER_TCP_SPEED_M_S = {"impact_fast": 0.9, "impact_outstretched": 0.5}


def _minimal(**over):
    d = {
        "name": "t",
        "description": "d",
        "duration_s": 1.0,
        "initial_q_deg": 0.0,
        "obey_stop": True,
        "expect": {"detect": False},
    }
    d.update(over)
    return d


def _obstacle(**over):
    d = {
        "kind": "obstacle",
        "link": "flange",
        "point_m": [0, 0, 0],
        "shape": "plane",
        "position_m": [0, 0, 0],
        "normal": [0, 0, 1],
        "stiffness_n_m": 1000.0,
    }
    d.update(over)
    return d


def test_all_shipped_scenarios_load():
    names = {load_scenario(p, CFG).name for p in SCENARIOS}
    assert {"cushion", "impact_fast", "impact_outstretched", "clamp", "free_motion"} <= names
    for p in SCENARIOS:
        sc = load_scenario(p, CFG)
        assert sc.name == p.stem
        assert 1.0 <= sc.duration_s <= 4.0, "keep the demo short"


@pytest.mark.parametrize(
    "data, key, words",
    [
        (_minimal(speed=3), "speed", "unknown key"),
        (_minimal(duration_s=-1), "duration_s", "must be > 0"),
        (_minimal(initial_q_deg=[0, 0, 0]), "initial_q_deg", "one value per joint"),
        (_minimal(initial_q_deg=[0, 0, 0, 170, 0, 0, 0]), "initial_q_deg[3]", "limits"),
        (_minimal(obey_stop="yes"), "obey_stop", "true or false"),
        ({k: v for k, v in _minimal().items() if k != "expect"}, "expect", "missing"),
        (_minimal(expect={"detect": False, "link": 2}), "expect.link", "null"),
        (_minimal(expect={"detect": True, "link": 9}), "expect.link", "1..7"),
        (
            _minimal(
                trajectory=[
                    {"joint": 8, "to_deg": 1, "velocity_deg_s": 1, "acceleration_deg_s2": 1}
                ]
            ),
            "trajectory[0].joint",
            "1..7",
        ),
        (
            _minimal(
                trajectory=[
                    {"joint": 1, "to_deg": 1, "velocity_deg_s": 500, "acceleration_deg_s2": 1}
                ]
            ),
            "trajectory[0].velocity_deg_s",
            "limit",
        ),
        (
            _minimal(
                trajectory=[
                    {"joint": 1, "to_deg": 1, "velocity_deg_s": 1, "acceleration_deg_s2": 1}
                ]
                * 2
            ),
            "trajectory[1].joint",
            "already",
        ),
        (
            _minimal(
                trajectory=[
                    {
                        "joint": 1,
                        "to_deg": 1,
                        "velocity_deg_s": 1,
                        "acceleration_deg_s2": 1,
                        "dwell_s": 1,
                    }
                ]
            ),
            "trajectory[0].dwell_s",
            "back_and_forth",
        ),
        (_minimal(contacts=[{"kind": "spring"}]), "contacts[0].kind", "must be one of"),
        (
            _minimal(
                contacts=[
                    {"kind": "square", "joint": 1, "start_s": 0, "end_s": 1, "amplitude_nm": 1}
                ]
            ),
            "contacts[0].period_s",
            "required",
        ),
        (
            _minimal(
                contacts=[{"kind": "step", "joint": 1, "start_s": 2, "end_s": 1, "amplitude_nm": 1}]
            ),
            "contacts[0].end_s",
            "after start_s",
        ),
        (_minimal(contacts=[_obstacle(link="hand")]), "contacts[0].link", "'hand'"),
        (_minimal(contacts=[_obstacle(normal=None)]), "contacts[0].normal", "required"),
        (_minimal(contacts=[_obstacle(normal=[0, 0, 0])]), "contacts[0].normal", "not all zero"),
        (_minimal(contacts=[_obstacle(point_m=[0, 0])]), "contacts[0].point_m", "3 values"),
        (_minimal(contacts=[_obstacle(shape="sphere")]), "contacts[0].radius_m", "required"),
        (
            _minimal(contacts=[_obstacle(mount_stiffness_n_m=5.0)]),
            "contacts[0].mount_stiffness_n_m",
            "mounted body",
        ),
        (
            _minimal(contacts=[_obstacle(stiffness_n_m=float("nan"))]),
            "contacts[0].stiffness_n_m",
            "finite",
        ),
    ],
)
def test_bad_scenarios_name_the_key(data, key, words):
    with pytest.raises(ConfigError) as err:
        scenario_from_mapping(data, CFG, source_path="bad.yaml")
    assert err.value.file == "bad.yaml"
    assert err.value.key == key, str(err.value)
    assert words in err.value.message


def test_file_errors_name_the_file(tmp_path):
    p = tmp_path / "s.yaml"
    p.write_text("name: [unclosed\n")
    with pytest.raises(ConfigError, match=r"s\.yaml: not valid YAML at line"):
        load_scenario(p, CFG)
    with pytest.raises(ConfigError, match="cannot read"):
        load_scenario(tmp_path / "missing.yaml", CFG)
    p.write_text(yaml.safe_dump(_minimal(contacts=[_obstacle(link="hand")])))
    with pytest.raises(ConfigError) as err:
        load_scenario(p, CFG)
    assert err.value.file == str(p) and err.value.key == "contacts[0].link"


def test_reference_equals_the_trapezoid_profile():
    moves = [
        {
            "joint": 1,
            "to_deg": 30,
            "velocity_deg_s": 60,
            "acceleration_deg_s2": 280,
            "start_s": 0.3,
            "back_and_forth": True,
            "dwell_s": 0.1,
        },
        {"joint": 4, "to_deg": 2, "velocity_deg_s": 80, "acceleration_deg_s2": 280, "start_s": 0.1},
    ]  # J4's move is triangular
    q0 = [-30, 10, 0, 0, 0, 0, 0]
    sc = scenario_from_mapping(_minimal(initial_q_deg=q0, trajectory=moves), CFG)
    ref = ScenarioReference(sc)
    j1 = TrapezoidProfile(
        deg([-30]), deg([30]), deg(60), deg(280), t_start_s=0.3, back_and_forth=True, dwell_s=0.1
    )
    j4 = TrapezoidProfile(deg([0]), deg([2]), deg(80), deg(280), t_start_s=0.1)
    for t in np.linspace(0.0, 6.0, 601):
        q, qd = ref.sample(t)
        for j, prof in ((0, j1), (3, j4)):
            pq, pqd = prof.sample(t)
            assert q[j] == pytest.approx(pq[0], abs=1e-12)
            assert qd[j] == pytest.approx(pqd[0], abs=1e-12)
        assert q[1] == pytest.approx(np.radians(10)) and qd[1] == 0.0


@pytest.fixture(scope="module")
def first_contacts():
    """Every shipped scenario run on the plant alone to 80 ms past its first contact."""
    out = {}
    for p in SCENARIOS:
        sc = load_scenario(p, CFG)
        node = SimNode(CFG, sc, None)
        limit = int(round(sc.duration_s / CFG.cycle.period_s))
        onset = None
        while node.cycle < limit:
            node.run_cycles(1)
            if onset is None and node.contacts.active.any():
                onset = node.cycle
            if onset is not None and node.cycle >= onset + 80:
                break
        out[sc.name] = (sc, node)
    return out


def test_tcp_speed_at_impact_matches_the_paper(first_contacts):
    for name, (_sc, node) in sorted(first_contacts.items()):
        s = node.truth_summary()
        print(
            f"{name}: onset {s['contact_onset_s']} s, TCP speed at impact "
            f"{s['tcp_speed_at_onset_m_s']} m/s, peak force {s['peak_force_n']:.0f} N, "
            f"truth link {s['truth_link']}"
        )
        if name in PAPER_TCP_SPEED_M_S:
            want = PAPER_TCP_SPEED_M_S[name]
            assert s["tcp_speed_at_onset_m_s"] == pytest.approx(want, rel=0.10)


def test_true_link_is_what_each_scenario_expects(first_contacts):
    for name, (sc, node) in first_contacts.items():
        s = node.truth_summary()
        if sc.expect.detect:
            assert s["contact_onset_s"] is not None, name
            assert s["truth_link"] == sc.expect.link, (name, s["episodes"][0])
        else:
            assert s["contact_onset_s"] is None, name


def test_impacts_peak_and_decay_like_the_paper(first_contacts):
    # Sec. 6.1: force peaks below 120 N lasting less than 100 ms (first contact episode).
    for name in ("impact_fast", "impact_outstretched"):
        s = first_contacts[name][1].truth_summary()
        assert 20.0 < s["peak_force_n"] < 120.0, name
        assert 10.0 < s["force_duration_ms"] < 100.0, name


def test_impact_fast_loads_j1_only(first_contacts):
    ep = first_contacts["impact_fast"][1].truth_summary()["episodes"][0]
    thr = np.asarray(CFG.detection.thresholds_nm)
    tau = np.asarray(ep["peak_tau_ext_nm"])
    assert tau[0] > 2 * thr[0]
    assert np.all(tau[1:] < 0.5 * thr[1:])


def test_clamp_lever_arm(first_contacts):
    # tau_ext on J4 = F * 0.17 m: the J4 threshold of 8 Nm is 47 N of clamping force.
    node = first_contacts["clamp"][1]
    a = node.truth_arrays()
    f, tau4 = a["contact_force_n"][:, 0], a["tau_ext_nm"][:, 3]
    pressing = f > 5.0
    np.testing.assert_allclose(np.abs(tau4[pressing]) / f[pressing], 0.17, rtol=0.03)
