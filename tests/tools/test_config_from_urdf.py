"""`rtdaemon config from-urdf`: configs for the Panda and the UR5 of example-robot-data.

What a URDF gives must come out unchanged (checked against Pinocchio's own reading of the
URDF, not against the tool's parser); everything else must be marked `# assumed:`; the
written pair must load and build the reduced model the daemon uses.
"""

from __future__ import annotations

import importlib.metadata
import re
import shutil
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from rtdaemon.config import ConfigError, load_config
from rtdaemon.core.dynamics import RigidBodyModel
from rtdaemon.tools.cli import main
from rtdaemon.tools.output import EXIT_BAD_INPUT, EXIT_OK

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
PANDA_LOCKS = ("panda_finger_joint1", "panda_finger_joint2")
#: keys whose value is the URDF's, and the comment that says so
FROM_URDF = {
    "peak_torque_nm": "the URDF's effort",
    "max_velocity_rad_s": "the URDF's velocity",
    "position_min_rad": "the URDF's lower limit",
    "position_max_rad": "the URDF's upper limit",
}


def _urdf(tail: str) -> Path:
    # the wheel ships the URDFs as data, not as an importable module: find them through it
    files = importlib.metadata.files("example-robot-data") or []
    found = [f for f in files if str(f).endswith(tail)]
    assert found, f"example-robot-data has no {tail}"
    return Path(str(found[0].locate()))


PANDA = _urdf("robots/panda_description/urdf/panda.urdf")
UR5 = _urdf("robots/ur_description/urdf/ur5_robot.urdf")


def _from_urdf(urdf: Path, out: Path, locks=(), *extra: str) -> int:
    argv = ["config", "from-urdf", str(urdf), "--out", str(out), *extra]
    for j in locks:
        argv += ["--lock", j]
    return main(argv)


@pytest.fixture(scope="module", params=["panda", "ur5"])
def generated(request, tmp_path_factory):
    urdf, locks, n = {"panda": (PANDA, PANDA_LOCKS, 7), "ur5": (UR5, (), 6)}[request.param]
    out = tmp_path_factory.mktemp(request.param) / f"{request.param}.yaml"
    assert _from_urdf(urdf, out, locks) == EXIT_OK
    return urdf, locks, n, out


def test_the_config_loads_and_builds_the_reduced_model(generated):
    urdf, locks, n, out = generated
    cfg = load_config(out)
    dyn = RigidBodyModel.from_config(cfg)
    assert dyn.n == dyn.model.nv == dyn.model.nq == n == cfg.n_joints
    assert [dyn.model.names[i] for i in range(1, dyn.model.njoints)] == [j.name for j in cfg.joints]
    assert dict(cfg.robot.locked_joints) == dict.fromkeys(locks, 0.0)
    assert cfg.dbc_path == out.with_suffix(".dbc") and cfg.dbc_path.is_file()


def test_limits_velocities_and_efforts_are_the_urdfs(generated):
    urdf, _, _, out = generated
    full = pin.buildModelFromUrdf(str(urdf))  # Pinocchio's reading, all joints
    for j in load_config(out).joints:
        jid = full.getJointId(j.name)
        iq, iv = full.joints[jid].idx_q, full.joints[jid].idx_v
        assert j.position_min_rad == full.lowerPositionLimit[iq]
        assert j.position_max_rad == full.upperPositionLimit[iq]
        assert j.max_velocity_rad_s == full.velocityLimit[iv]
        assert j.peak_torque_nm == full.effortLimit[iv]


def test_every_value_is_the_urdfs_or_marked_assumed(generated):
    _, locks, _, out = generated
    n_assumed = 0
    for line in out.read_text().splitlines():
        m = re.match(r"\s*(?:- )?(\w+): (\S.*)$", line)
        if not m or m.group(2).startswith("#"):
            continue  # a comment or a section header
        key, rest = m.groups()
        if key in FROM_URDF:
            assert f"# {FROM_URDF[key]}" in rest, line
        elif key in locks:
            assert "# --lock" in rest, line
        elif key in ("name", "urdf", "dbc"):
            assert "#" in rest, line  # says where it comes from
        else:
            assert "# assumed: " in rest and len(rest.split("# assumed: ")[1]) >= 8, line  # a why
            n_assumed += 1
    assert n_assumed > 60


def test_the_rules_hold(generated):
    """Thresholds 10 % of effort, range 2 x effort, the motor's resonance above omega_o."""
    cfg = load_config(generated[3])
    for i, j in enumerate(cfg.joints):
        assert cfg.detection.thresholds_nm[i] == pytest.approx(0.1 * j.peak_torque_nm, rel=1e-3)
        assert j.torque_sensor_range_nm == pytest.approx(2 * j.peak_torque_nm, rel=1e-3)
        omega_motor = (j.stiffness_nm_rad / j.motor_inertia_kgm2) ** 0.5
        assert omega_motor == pytest.approx(2 * cfg.observer.omega_o_rad_s[i], rel=1e-3)
    ratio = cfg.cycle.period_s / cfg.sim.substep_s
    assert ratio == round(ratio)


def test_an_existing_file_is_not_overwritten_without_force(tmp_path, capfd):
    out = tmp_path / "ur5.yaml"
    assert _from_urdf(UR5, out) == EXIT_OK
    out.write_text(out.read_text() + "# calibrated by hand\n")
    capfd.readouterr()
    assert _from_urdf(UR5, out) == EXIT_BAD_INPUT
    assert "exists; --force" in capfd.readouterr().err
    assert out.read_text().endswith("# calibrated by hand\n")
    assert _from_urdf(UR5, out, (), "--force") == EXIT_OK
    assert "calibrated by hand" not in out.read_text()


def test_the_pair_moves_together(tmp_path):
    """The config names its URDF relative to itself: copy both, the copy loads."""
    a = tmp_path / "a"
    (a / "urdf").mkdir(parents=True)
    shutil.copy(CONFIG_DIR / "planar2.urdf", a / "urdf" / "arm.urdf")
    assert _from_urdf(a / "urdf" / "arm.urdf", a / "cfg" / "arm.yaml") == EXIT_OK
    assert (
        yaml.safe_load((a / "cfg" / "arm.yaml").read_text())["robot"]["urdf"] == "../urdf/arm.urdf"
    )
    b = tmp_path / "b"
    shutil.move(a, b)
    assert load_config(b / "cfg" / "arm.yaml").urdf_path == b / "cfg" / ".." / "urdf" / "arm.urdf"


def test_stdout_gives_the_urdfs_absolute_path(tmp_path, capfd):
    assert (
        main(
            [
                "config",
                "from-urdf",
                str(PANDA),
                "--lock",
                "panda_finger_joint1",
                "--lock",
                "panda_finger_joint2",
            ]
        )
        == EXIT_OK
    )
    out, err = capfd.readouterr()
    path = tmp_path / "elsewhere" / "panda.yaml"
    path.parent.mkdir()
    path.write_text(out)
    cfg = load_config(path)  # 7 joints: the shipped 7-joint frame set fits while bus.dbc unset
    assert cfg.urdf_path == PANDA.resolve() and cfg.bus.dbc is None
    assert "lines marked `# assumed:`" in err


def test_a_missing_urdf_says_not_found_and_nothing_else(tmp_path, capfd):
    assert (
        main(
            ["config", "from-urdf", str(tmp_path / "gone.urdf"), "--out", str(tmp_path / "x.yaml")]
        )
        == EXIT_BAD_INPUT
    )
    out, err = capfd.readouterr()
    assert out == "" and err == f"rtdaemon: config from-urdf: {tmp_path / 'gone.urdf'}: not found\n"
    assert not (tmp_path / "x.yaml").exists()


@pytest.mark.parametrize(
    "lock, message",
    [
        (
            "panda_joint9",
            "--lock panda_joint9: no joint of that name (movable joints: panda_joint1",
        ),
        ("panda_hand_joint", "--lock panda_hand_joint: a fixed joint"),
        ("panda_finger_joint1=abc", "'abc' is not a number"),
        (
            "panda_finger_joint1=0.05",
            "--lock panda_finger_joint1=0.05: 0.05 m is outside the joint's range [0, 0.04] m",
        ),
    ],
)
def test_bad_locks_are_refused(tmp_path, capfd, lock, message):
    assert _from_urdf(PANDA, tmp_path / "p.yaml", (lock,)) != EXIT_OK
    assert message in capfd.readouterr().err
    assert not (tmp_path / "p.yaml").exists()


def test_a_lock_with_a_position(tmp_path):
    out = tmp_path / "p.yaml"
    assert (
        _from_urdf(PANDA, out, ("panda_finger_joint1=0.02", "panda_finger_joint2=0.02")) == EXIT_OK
    )
    cfg = load_config(out)
    assert dict(cfg.robot.locked_joints) == {
        "panda_finger_joint1": 0.02,
        "panda_finger_joint2": 0.02,
    }
    assert RigidBodyModel.from_config(cfg).n == 7


def test_without_locks_the_fingers_are_prismatic_joints(tmp_path):
    out = tmp_path / "p.yaml"
    assert _from_urdf(PANDA, out) == EXIT_OK
    cfg = load_config(out)
    assert [j.name for j in cfg.joints][-2:] == list(PANDA_LOCKS)
    assert cfg.joints[-1].position_max_rad == 0.04 and cfg.joints[-1].peak_torque_nm == 100.0
    assert "# the URDF's prismatic joint: positions in m" in out.read_text()


def test_a_continuous_joint_gets_one_turn_each_way(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        (CONFIG_DIR / "planar2.urdf")
        .read_text()
        .replace('<joint name="j2" type="revolute">', '<joint name="j2" type="continuous">')
    )
    out = tmp_path / "arm.yaml"
    assert _from_urdf(urdf, out) == EXIT_OK
    assert "position_max_rad: 6.283   # assumed: continuous: one turn each way" in out.read_text()
    cfg = load_config(out)
    dyn = RigidBodyModel.from_config(cfg)
    assert dyn.model.nq == dyn.model.nv == 2  # an angle, not Pinocchio's (cos, sin)


def test_a_wider_limit_than_the_urdfs_is_refused(tmp_path):
    out = tmp_path / "ur5.yaml"
    assert _from_urdf(UR5, out) == EXIT_OK
    out.write_text(out.read_text().replace("peak_torque_nm: 28.0", "peak_torque_nm: 30.0", 1))
    with pytest.raises(ConfigError) as info:
        load_config(out)
    err = info.value
    assert err.key == "joints[3].peak_torque_nm"
    assert (
        "30 Nm is wider than the effort limit of joint 'wrist_1_joint' in ur5_robot.urdf "
        "(28 Nm)" in err.message
    )


def test_the_drives_damping_fits_the_1_ms_hold(generated):
    """Kd T / B <= 0.5: the drive's velocity feedback through the cycle's zero-order hold
    (to the file's rounding of B and Kd to four significant digits)."""
    cfg = load_config(generated[3])
    for i, j in enumerate(cfg.joints):
        assert cfg.sim.kd_nms_rad[i] * cfg.cycle.period_s / j.motor_inertia_kgm2 <= 0.5 * (1 + 1e-3)


def test_the_simulated_arm_holds_its_postures_still(generated):
    """At rest in three postures inside the range the generated arm stays put: with
    Kd = 0.08 Kp (Kd T / B up to 3.2 on these light arms) it swung by ~2 mrad at every posture
    and diverged at some; the bound here is 20x under that swing's 1/100."""
    from sim_bus.node import SimNode
    from sim_bus.scenario import scenario_from_mapping

    cfg = load_config(generated[3])
    lo = np.array([j.position_min_rad for j in cfg.joints])
    hi = np.array([j.position_max_rad for j in cfg.joints])
    rng = np.random.default_rng(3)
    for _ in range(3):
        q0 = lo + (hi - lo) * (0.25 + 0.5 * rng.random(cfg.n_joints))
        rest = scenario_from_mapping(
            {
                "name": "rest",
                "description": "at rest",
                "duration_s": 0.5,
                "initial_q_deg": [float(np.degrees(x)) for x in q0],
                "obey_stop": True,
                "expect": {"detect": False, "link": None},
            },
            cfg,
            source_path="<rest>",
        )
        node = SimNode(cfg, rest, None)
        node.run_cycles(500)
        q = node.truth_arrays()["q_rad"][-200:]
        swing_rad = float((q.max(axis=0) - q.min(axis=0)).max())
        assert swing_rad < 1e-6 * 20, (np.degrees(q0), swing_rad)
