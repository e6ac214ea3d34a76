"""A config is checked against its URDF on load; locked joints go through the reduced model."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from rtdaemon.config import ConfigError, config_from_mapping, load_config
from rtdaemon.core.dynamics import DynamicsError, RigidBodyModel, model_from_config
from rtdaemon.tools.frameset import frameset_for_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
DCRA7_URDF = CONFIG_DIR / "dcra7.urdf"


@pytest.fixture
def dcra7():
    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    data["robot"]["urdf"] = str(DCRA7_URDF)
    data["bus"]["dbc"] = str(CONFIG_DIR / data["bus"]["dbc"])
    return data


def _write(tmp_path, data, name="robot.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _error(tmp_path, data) -> ConfigError:
    with pytest.raises(ConfigError) as info:
        load_config(_write(tmp_path, data))
    return info.value


def _urdf_with(tmp_path, old: str, new: str) -> Path:
    text = DCRA7_URDF.read_text()
    assert text.count(old) == 1
    path = tmp_path / "arm.urdf"
    path.write_text(text.replace(old, new))
    return path


@pytest.mark.parametrize(
    "joint, key, value, message",
    [
        (
            0,
            "peak_torque_nm",
            160.0,
            "160 Nm is wider than the effort limit of joint 'j1' in dcra7.urdf (150 Nm)",
        ),
        (
            2,
            "max_velocity_rad_s",
            2.5,
            "2.5 rad/s is wider than the velocity limit of joint 'j3' in dcra7.urdf (2 rad/s)",
        ),
        (
            1,
            "position_min_rad",
            -2.1,
            "-2.1 rad is wider than the lower limit of joint 'j2' in dcra7.urdf (-2 rad)",
        ),
        (
            6,
            "position_max_rad",
            3.0,
            "3 rad is wider than the upper limit of joint 'j7' in dcra7.urdf (2.9 rad)",
        ),
    ],
)
def test_a_limit_wider_than_the_urdfs_names_both_values(
    tmp_path, dcra7, joint, key, value, message
):
    dcra7["joints"][joint][key] = value
    err = _error(tmp_path, dcra7)
    assert err.key == f"joints[{joint}].{key}"
    assert message in err.message


def test_narrower_than_the_urdf_is_fine(tmp_path, dcra7):
    j = dcra7["joints"][0]
    j.update(
        peak_torque_nm=100.0, max_velocity_rad_s=1.0, position_min_rad=-1.0, position_max_rad=1.0
    )
    assert load_config(_write(tmp_path, dcra7)).joints[0].peak_torque_nm == 100.0


def test_what_the_urdf_does_not_limit_is_not_checked(tmp_path, dcra7):
    """effort and velocity 0, no lower/upper: nothing to be wider than."""
    dcra7["robot"]["urdf"] = str(
        _urdf_with(
            tmp_path,
            '<limit lower="-2.9" upper="2.9" effort="150" velocity="2.0"/>',
            '<limit effort="0" velocity="0"/>',
        )
    )
    dcra7["joints"][0].update(
        peak_torque_nm=200.0, max_velocity_rad_s=10.0, position_min_rad=-6.0, position_max_rad=6.0
    )
    assert load_config(_write(tmp_path, dcra7)).joints[0].peak_torque_nm == 200.0


def test_the_shipped_configs_fit_their_urdfs():
    for name in ("dcra7.yaml", "planar2.yaml"):
        load_config(CONFIG_DIR / name)


def test_a_joint_not_in_the_urdf(tmp_path, dcra7):
    dcra7["joints"][3]["name"] = "elbow"
    err = _error(tmp_path, dcra7)
    assert err.key == "joints[3].name"
    assert "'elbow': no joint of that name in dcra7.urdf (movable joints: j1, j2" in err.message


def test_a_urdf_joint_neither_driven_nor_locked(tmp_path, dcra7):
    dcra7["robot"]["urdf"] = str(
        _urdf_with(
            tmp_path,
            '<joint name="flange_fixed" type="fixed">',
            '<joint name="flange_fixed" type="revolute"><limit effort="5" velocity="1"/>',
        )
    )
    err = _error(tmp_path, dcra7)
    assert err.key == "joints"
    assert (
        "moves flange_fixed too: list each in joints, or fix it in robot.locked_joints"
        in err.message
    )


def test_a_urdf_that_is_not_xml_names_the_key_and_prints_nothing(tmp_path, dcra7, capfd):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link")
    dcra7["robot"]["urdf"] = str(bad)
    err = _error(tmp_path, dcra7)
    assert err.key == "robot.urdf" and "not valid XML" in err.message
    assert capfd.readouterr() == ("", "")


# --------------------------------------------------------------------------- locked joints


def _six_joints_j6_locked(tmp_path, dcra7, position=0.5) -> Path:
    """dcra7 driven on j1..j5 and j7, j6 locked; its frame set generated for 6 joints."""
    dcra7["robot"]["locked_joints"] = {"j6": position}
    del dcra7["joints"][5]
    for section in ("detection", "compensation", "sim"):
        body = dcra7[section] if section != "compensation" else dcra7[section]["friction"]
        for v in body.values():
            if isinstance(v, list) and len(v) == 7:
                del v[5]
    # the body regions are per driven link: j6's goes, j7's link is the sixth now
    regions = dcra7.get("identification", {}).get("body_regions", [])
    kept = [dict(r) for r in regions if r["link"] != 6]
    for r in kept:
        r["link"] = r["link"] - 1 if r["link"] > 6 else r["link"]
    if regions:
        dcra7["identification"]["body_regions"] = kept
    dcra7["bus"]["dbc"] = "arm.dbc"
    path = tmp_path / "arm.yaml"
    cfg = config_from_mapping(dcra7, source_path=str(path))
    (tmp_path / "arm.dbc").write_text(frameset_for_config(cfg))
    path.write_text(yaml.safe_dump(dcra7))
    return path


def test_a_locked_joint_is_fixed_in_the_reduced_model(tmp_path, dcra7):
    cfg = load_config(_six_joints_j6_locked(tmp_path, dcra7, position=0.5))
    assert dict(cfg.robot.locked_joints) == {"j6": 0.5}
    dyn = RigidBodyModel.from_config(cfg)
    assert dyn.n == 6
    assert [dyn.model.names[i] for i in range(1, 7)] == ["j1", "j2", "j3", "j4", "j5", "j7"]
    # The reduced arm is the full arm with j6 held at 0.5 rad: the same M and gravity torques
    full = pin.buildModelFromUrdf(str(DCRA7_URDF))
    full.gravity.linear = np.array(cfg.robot.gravity_m_s2)
    q = np.array([0.3, -0.7, 0.4, 1.1, -0.5, 0.9])
    keep = [0, 1, 2, 3, 4, 6]
    q_full = np.r_[q[:5], 0.5, q[5]]
    g_full = pin.computeGeneralizedGravity(full, full.createData(), q_full)
    m_full = pin.crba(full, full.createData(), q_full)
    np.testing.assert_allclose(dyn.gravity(q), g_full[keep], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        dyn.mass_matrix(q), m_full[np.ix_(keep, keep)], rtol=1e-12, atol=1e-12
    )
    # ... and not the arm with j6 at 0 (the position is used)
    g_zero = pin.computeGeneralizedGravity(full, full.createData(), np.r_[q[:5], 0.0, q[5]])
    assert np.abs(g_zero[keep] - g_full[keep]).max() > 1e-3


def _locked_error(tmp_path, dcra7, locked: dict) -> ConfigError:
    path = _six_joints_j6_locked(tmp_path, dcra7)
    data = yaml.safe_load(path.read_text())
    data["robot"]["locked_joints"] = locked
    path.write_text(yaml.safe_dump(data))
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return info.value


@pytest.mark.parametrize(
    "locked, key, message",
    [
        (
            {"j6": 0.0, "j9": 0.0},
            "robot.locked_joints.j9",
            "no joint of that name in dcra7.urdf (movable joints: j1, j2, j3, j4, j5, j6, j7)",
        ),
        (
            {"j6": 0.0, "flange_fixed": 0.0},
            "robot.locked_joints.flange_fixed",
            "a fixed joint, nothing to lock",
        ),
        (
            {"j6": 0.0, "j3": 0.0},
            "robot.locked_joints.j3",
            "also listed in joints (joints[2]): a joint is either driven or locked",
        ),
        (
            {"j6": 2.5},
            "robot.locked_joints.j6",
            "2.5 rad is outside the joint's range in dcra7.urdf [-2, 2] rad",
        ),
        ({}, "joints", "dcra7.urdf moves j6 too"),
        ({"j6": "open"}, "robot.locked_joints.j6", "must be a number"),
    ],
)
def test_locked_joint_errors_name_the_key(tmp_path, dcra7, locked, key, message):
    err = _locked_error(tmp_path, dcra7, locked)
    assert err.key == key and message in err.message


def test_locked_joints_must_be_a_mapping(tmp_path, dcra7):
    dcra7["robot"]["locked_joints"] = ["j7"]
    err = _error(tmp_path, dcra7)
    assert err.key == "robot.locked_joints" and "must be a mapping" in err.message


def test_joint_order_is_the_models(tmp_path, dcra7):
    """Names and limits fit (j5 and j7 have the same), the order does not: said on build."""
    dcra7["joints"][4]["name"], dcra7["joints"][6]["name"] = "j7", "j5"
    cfg = load_config(_write(tmp_path, dcra7))
    with pytest.raises(DynamicsError, match=re.escape("do not match the config's joints")):
        model_from_config(cfg)


def test_a_continuous_joint_is_an_angle_with_the_revolute_dynamics(tmp_path, dcra7):
    dcra7["robot"]["urdf"] = str(
        _urdf_with(
            tmp_path, '<joint name="j1" type="revolute">', '<joint name="j1" type="continuous">'
        )
    )
    dcra7["joints"][0].update(position_min_rad=-6.0, position_max_rad=6.0)  # not bounded
    cont = RigidBodyModel.from_config(load_config(_write(tmp_path, dcra7)))
    assert cont.model.nq == cont.model.nv == 7
    rev = RigidBodyModel.from_config(load_config(CONFIG_DIR / "dcra7.yaml"))
    q = np.array([2.5, -0.7, 0.4, 1.1, -0.5, 0.9, 0.2])
    np.testing.assert_array_equal(cont.mass_matrix(q), rev.mass_matrix(q))
    np.testing.assert_array_equal(cont.gravity(q), rev.gravity(q))
