"""rtdaemon calibrate: the identification maths on synthetic data (friction, offsets, payload
recovered; the payload regressor equal to Pinocchio's gravity of a payload body), the envelope,
the refusals (a collision, a contact in the ground truth, too short, too little motion), and end
to end on the simulated as-built arm: the fragment loads merged into the config and a held-out
free motion on the same arm raises no alarm in the live loop with it."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rtdaemon.config import load_config, merge_mappings
from rtdaemon.core.dynamics import RigidBodyModel
from rtdaemon.core.friction import FrictionModel
from rtdaemon.tools import calibrate as cal
from rtdaemon.tools.output import EXIT_BAD_INPUT, EXIT_CHECK_FAILED, EXIT_OK

CONFIG = Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml"
CFG = load_config(CONFIG)
N = CFG.n_joints
T = CFG.cycle.period_s


# --------------------------------------------------------------------------- synthetic maths


def test_friction_features_are_the_friction_models_regressor():
    qd = np.linspace(-2.0, 2.0, 401)
    fm = FrictionModel(N, stribeck_velocity_rad_s=0.07, smoothing_velocity_rad_s=0.01)
    for j in (0, 4):
        assert np.allclose(
            cal.friction_features(qd, 0.07, 0.01), fm.joint_regressor(j, qd), rtol=0, atol=1e-15
        )


def test_payload_regressor_is_the_gravity_of_a_payload_body():
    """Y(q) [m, m c] equals the gravity difference of the daemon's model with the payload set."""
    rng = np.random.default_rng(3)
    reg = cal.PayloadRegressor(CFG)
    bare = RigidBodyModel.from_config(CFG)
    loaded = RigidBodyModel.from_config(CFG)
    m, com = 2.5, np.array([0.03, -0.02, 0.08])
    loaded.set_payload(m, com, np.array([0.01, 0.01, 0.01]))
    for _ in range(5):
        q = rng.uniform(-1.5, 1.5, N)
        want = loaded.gravity(q) - bare.gravity(q)
        got = reg(q) @ np.concatenate([[m], m * com])
        assert np.allclose(got, want, atol=1e-9), (got, want)


def _synthetic(rng, samples=20000):
    """Raw residuals of a known friction, offset and payload: r = -(tau_f + o + Y theta)."""
    t = np.arange(samples) * T
    w = rng.uniform(0.3, 0.9, N)
    q = 0.8 * np.sin(w[None, :] * t[:, None] + rng.uniform(0, 6, N)) + 0.3
    qd = 0.8 * w * np.cos(w[None, :] * t[:, None] + rng.uniform(0, 6, N))
    # every joint moves both ways well above MOVING_RAD_S
    qd = qd * (1.6 / np.abs(qd).max(axis=0))
    fc = np.array([2.0, 1.8, 1.0, 0.9, 0.3, 0.25, 0.2])
    fs = np.array([0.6, 0.5, 0.3, 0.2, 0.1, 0.1, 0.05])
    fv = np.array([0.8, 0.7, 0.4, 0.4, 0.1, 0.1, 0.08])
    vs = np.full(N, 0.05)
    fm = FrictionModel(
        N, coulomb_nm=fc, stribeck_nm=fs, stribeck_velocity_rad_s=vs, viscous_nms_rad=fv
    )
    tau_f = np.stack([fm.torque(row).copy() for row in qd])
    offset = np.array([0.4, -0.3, 0.2, -0.2, 0.06, -0.05, 0.05])
    m, com = 1.2, np.array([0.01, -0.02, 0.06])
    y = cal.payload_gravity_regressor(CFG, q)
    g_pl = y @ np.concatenate([[m], m * com])
    r = -(tau_f + offset + g_pl) + rng.uniform(-0.02, 0.02, (samples, N))
    return q, qd, y, r, dict(fc=fc, fs=fs, fv=fv, vs=vs, offset=offset, m=m, com=com)


def test_identify_recovers_friction_offset_and_payload():
    rng = np.random.default_rng(7)
    q, qd, y, r, truth = _synthetic(rng)
    idn = cal.identify(qd, y, r, 0.01, T)
    assert np.all(idn.stribeck_velocity_rad_s == 0.05)
    assert np.allclose(idn.coulomb_nm, truth["fc"], atol=0.02)
    assert np.allclose(idn.stribeck_nm, truth["fs"], atol=0.03)
    assert np.allclose(idn.viscous_nms_rad, truth["fv"], atol=0.02)
    assert np.allclose(idn.offset_nm, truth["offset"], atol=0.02)
    assert idn.payload_mass_kg == pytest.approx(truth["m"], abs=0.03)
    assert np.allclose(idn.payload_com_m, truth["com"], atol=0.005)
    # standard errors are stated and small against the values
    assert 0 < idn.payload_mass_se_kg < 0.05
    assert np.all(idn.rms_after_nm < 0.05) and np.all(idn.rms_before_nm > 0.2)
    assert cal.payload_significant(idn)


def test_identify_names_a_joint_that_does_not_move():
    rng = np.random.default_rng(7)
    q, qd, y, r, _ = _synthetic(rng)
    qd[:, 4] = 0.01
    with pytest.raises(cal.CalibrationError, match="joint j5: too little motion"):
        cal.identify(qd, y, r, 0.01, T, joint_names=[j.name for j in CFG.joints])


def test_envelope_covers_every_sample_with_the_margin_and_keeps_the_noise_floor():
    rng = np.random.default_rng(1)
    s = 30000
    qd = np.zeros((s, N))
    qd[10000:] = rng.uniform(-2, 2, (s - 10000, N))
    qdd = np.zeros((s, N))
    qdd[20000:] = rng.uniform(-20, 20, (s - 20000, N))
    r = 0.2 * rng.standard_normal((s, N)) + 0.8 * np.abs(qd) + 0.05 * np.abs(qdd)
    env = cal.envelope(r, qd, qdd, 1.5, T)
    level = env.level(qd, qdd)
    assert np.all(level >= 1.5 * np.abs(r) - 1e-9)
    assert np.all(env.velocity_gain_nms_rad > 0.8 * 1.5 * 0.9)
    assert np.all(env.acceleration_gain_nms2_rad > 0)
    # a residual at rest far below the sensor noise still gets the floor
    quiet = cal.envelope(1e-6 * r, qd, qdd, 1.5, T)
    assert np.all(quiet.static_nm >= quiet.floor_nm) and np.all(quiet.floor_nm > 0)


def test_merge_mappings_merges_sections_and_replaces_lists():
    base = {"detection": {"thresholds_nm": [1, 2], "isolation_fraction": 0.5}, "a": 1}
    frag = {"detection": {"thresholds_nm": [3, 4]}, "compensation": {"friction": {}}}
    got = merge_mappings(base, frag)
    assert got == {
        "detection": {"thresholds_nm": [3, 4], "isolation_fraction": 0.5},
        "a": 1,
        "compensation": {"friction": {}},
    }


# --------------------------------------------------------------------------- simulated arm


def _motion(name, duration_s, phase):
    """Every joint back and forth on the as-built arm; ``phase`` shifts starts and dwells."""
    moves = [(40, 60), (35, 40), (40, 70), (25, 80), (50, 100), (60, 100), (60, 120)]
    return {
        "name": name,
        "description": "all joints back and forth",
        "duration_s": duration_s,
        "initial_q_deg": [0, 20, 0, 60, 0, 30, 0],
        "trajectory": [
            {
                "joint": j + 1,
                "to_deg": to,
                "velocity_deg_s": v,
                "acceleration_deg_s2": 300.0,
                "start_s": 0.1 + phase * (j + 1),
                "back_and_forth": True,
                "dwell_s": 0.15 + phase,
            }
            for j, (to, v) in enumerate(moves)
        ],
        "contacts": [],
        "plant": {"base": "as_built"},
        "obey_stop": False,
        "expect": {"detect": False},
    }


def _simulate(cfg, mapping, parent):
    from rtdaemon.tools.simulate import simulate
    from sim_bus.scenario import scenario_from_mapping

    sc = scenario_from_mapping(mapping, cfg, source_path=str(CONFIG))
    return simulate(cfg, sc, audit_parent=parent, report=False)


@pytest.fixture(scope="module")
def calibration_run(tmp_path_factory):
    parent = tmp_path_factory.mktemp("calruns")
    return Path(_simulate(CFG, _motion("calibrate_me", 8.0, 0.0), parent)["run_dir"])


def test_end_to_end_fragment_loads_and_a_held_out_motion_has_no_alarm(
    calibration_run, tmp_path, capsys
):
    frag = tmp_path / "fragment.yaml"
    assert cal.command([str(calibration_run)], str(CONFIG), 1.5, str(frag)) == EXIT_OK
    table = capsys.readouterr().out
    assert "| j1 |" in table and "FA margin" in table
    text = frag.read_text()
    sha = cal.hashlib.sha256((calibration_run / "trace.bin").read_bytes()).hexdigest()
    assert f"{calibration_run}  {sha}" in text and "margin 1.5" in text
    assert "\n#   payload:" in text or "none identified" in text  # a proposal, commented
    merged = cal.load_config_with_fragment(CONFIG, frag)
    assert merged.detection.thresholds_nm != CFG.detection.thresholds_nm
    assert any(merged.compensation.friction.coulomb_nm)
    assert merged.robot.payload == CFG.robot.payload  # never applied silently
    # the identified link friction is near the as-built arm's (config/plants), which the
    # compensation must remove: Coulomb within 0.5 Nm on the big joints
    fc = np.array(merged.compensation.friction.coulomb_nm)
    assert np.all(np.abs(fc[:4] - np.array([1.0, 1.0, 0.6, 0.6])) < 0.5), fc
    # held out: other phases, start times and dwells, the live loop with the merged config
    held = _simulate(merged, _motion("held_out", 6.0, 0.07), tmp_path)
    assert held["detected_cycle"] is None, held
    assert not held["faults"]


def test_refuses_a_run_with_a_collision(calibration_run, tmp_path, capsys):
    bad = tmp_path / "with_collision"
    shutil.copytree(calibration_run, bad)
    with (bad / "events.jsonl").open("a") as f:
        f.write(json.dumps({"event": "collision", "cycle": 1234, "joints": [2]}) + "\n")
    assert cal.command([str(bad)], str(CONFIG), 1.5, None) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert str(bad) in err and "collision at cycle 1234" in err


def test_refuses_a_run_whose_ground_truth_has_a_contact(tmp_path, capsys):
    from rtdaemon.tools.simulate import simulate

    run = Path(simulate(CFG, "impact_fast", audit_parent=tmp_path, report=False)["run_dir"])
    # the live daemon's collision event is dropped: the ground truth alone must refuse it
    events = [
        ln
        for ln in (run / "events.jsonl").read_text().splitlines()
        if json.loads(ln).get("event") != "collision"
    ]
    (run / "events.jsonl").write_text("\n".join(events) + "\n")
    assert (
        cal.command([str(run)], str(CONFIG), 1.5, None, accept_false_alarms=True) == EXIT_BAD_INPUT
    )
    err = capsys.readouterr().err
    assert str(run) in err and "ground truth has a contact" in err


def test_refuses_a_short_run(calibration_run, tmp_path, capsys):
    short = tmp_path / "short"
    shutil.copytree(calibration_run, short)
    raw = (short / "trace.bin").read_bytes()
    meta = json.loads((short / "trace.dtype.json").read_text())
    (short / "trace.bin").write_bytes(raw[: meta["itemsize"] * 1500])
    assert cal.command([str(short)], str(CONFIG), 1.5, None) == EXIT_BAD_INPUT
    assert "too short" in capsys.readouterr().err


def test_identification_failure_is_exit_1_naming_the_joint(
    calibration_run, tmp_path, capsys, monkeypatch
):
    """A run in which J7 stands still cannot give J7's friction: exit 1, J7 named."""
    still = tmp_path / "j7_still"
    shutil.copytree(calibration_run, still)
    from rtdaemon.audit.records import read_trace

    trace, _ = read_trace(still)
    trace["qd_rad_s"][:, 6] = 0.0
    trace["q_rad"][:, 6] = trace["q_rad"][0, 6]
    trace.tofile(still / "trace.bin")
    assert cal.command([str(still)], str(CONFIG), 1.5, None) == EXIT_CHECK_FAILED
    assert "joint j7: too little motion" in capsys.readouterr().err
