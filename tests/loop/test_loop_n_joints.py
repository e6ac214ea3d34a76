"""n joints on the bus, end to end: planar2 (2 joints) and a 6-joint arm made from dcra7, each
with the frame set `rtdaemon frameset` writes for it, simulated in lockstep on python-can
``virtual`` (classical CAN and CAN FD) and replayed from the recorded frames."""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np
import pytest
import yaml

from rtdaemon.audit import read_events
from rtdaemon.config import SHIPPED_CONFIG_DIR, ConfigError, load_config, read_yaml_file
from rtdaemon.tools.cli import main
from rtdaemon.tools.replay import replay_log
from rtdaemon.tools.simulate import simulate

SCENARIOS = Path(__file__).resolve().parent / "scenarios"


def _planar2(tmp_path: Path, *, fd: bool) -> Path:
    """The shipped planar2.yaml, its files named absolutely, on a classical or an FD bus."""
    data, _ = read_yaml_file(SHIPPED_CONFIG_DIR / "planar2.yaml")
    data["robot"]["urdf"] = str(SHIPPED_CONFIG_DIR / "planar2.urdf")
    data["bus"] = {"dbc": str(SHIPPED_CONFIG_DIR / "planar2.dbc"), "fd": fd}
    path = tmp_path / f"planar2_{'fd' if fd else 'classical'}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("fd", [False, True], ids=["classical", "fd"])
def test_planar2_runs_on_the_bus_no_false_alarm_and_a_contact_detected(tmp_path, fd):
    cfg = load_config(_planar2(tmp_path, fd=fd))
    free = simulate(cfg, SCENARIOS / "planar2_free.yaml", audit_parent=tmp_path, report=False)
    assert free["expect"]["ok"], free["expect"]
    assert free["detected_cycle"] is None and free["stop_sent_s"] is None and free["faults"] == []
    push = simulate(cfg, SCENARIOS / "planar2_push.yaml", audit_parent=tmp_path, report=True)
    assert push["expect"]["ok"], push["expect"]
    assert push["link"] == 2 == push["truth_link"] and push["stop_cycle_lag"] == 0
    assert (Path(push["run_dir"]) / "report.md").is_file()

    # the start event names the configured frame set and the hash of its bytes
    events, _ = read_events(push["run_dir"])
    start = next(e for e in events if e["event"] == "start")
    dbc = SHIPPED_CONFIG_DIR / "planar2.dbc"
    assert start["software"]["frame_set"] == {
        "path": str(dbc),
        "sha256": hashlib.sha256(dbc.read_bytes()).hexdigest(),
    }
    assert start["n_joints"] == 2

    # the recording replays through the same decision path, to the same first STOP
    result = replay_log(push["run_dir"], cfg)
    assert result["agreement"]["same"], result["agreement"]
    assert [t["joints"] for t in result["trips"]][:1] == [[2]]
    assert not any("frame set" in note for note in result["notes"])


def test_planar2_from_the_command_line(tmp_path, capsys):
    cfg = _planar2(tmp_path, fd=False)
    rc = main(
        [
            "simulate",
            "--config",
            str(cfg),
            "--scenario",
            str(SCENARIOS / "planar2_push.yaml"),
            "--out",
            str(tmp_path / "runs"),
        ]
    )
    assert rc == 0, capsys.readouterr()
    run = next((tmp_path / "runs").glob("*planar2_push"))
    assert main(["replay", str(run), "--config", str(cfg)]) == 0
    assert "same in the replay" in capsys.readouterr().out


# --------------------------------------------------------------------------- a 6-joint arm


def _six_joint_arm(tmp_path: Path) -> Path:
    """dcra7 with its last joint fixed in a copy of the URDF (not a DCRA any more): 6 joints,
    every per-joint list cut to 6, and the frame set written by `rtdaemon frameset`."""
    urdf = (SHIPPED_CONFIG_DIR / "dcra7.urdf").read_text()
    fixed, count = re.subn(
        r'<joint name="j7" type="revolute">', '<joint name="j7" type="fixed">', urdf
    )
    assert count == 1
    (tmp_path / "arm6.urdf").write_text(fixed)
    data, _ = read_yaml_file(SHIPPED_CONFIG_DIR / "dcra7.yaml")

    def cut(node):
        if isinstance(node, dict):
            return {k: cut(v) for k, v in node.items()}
        if (
            isinstance(node, list)
            and len(node) == 7
            and all(isinstance(x, (int, float)) for x in node)
        ):
            return node[:6]
        return node

    data = cut(data)
    data["joints"] = data["joints"][:6]
    ident = data["identification"]  # the body regions of links 1..6 only
    ident["body_regions"] = [r for r in ident["body_regions"] if r["link"] <= 6]
    data["robot"]["name"] = "arm6"
    data["robot"]["urdf"] = "arm6.urdf"
    data["bus"]["dbc"] = "arm6.dbc"
    path = tmp_path / "arm6.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    assert main(["frameset", str(path), "--out", str(tmp_path / "arm6.dbc")]) == 0
    return path


SIX_FREE = """
name: arm6_free
description: six joints, J1 and J4 moving at once; no alarm expected.
duration_s: 1.2
initial_q_deg: [0.0, 30.0, 0.0, -60.0, 0.0, 20.0]
trajectory:
  - {joint: 1, to_deg: 45.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 0.1}
  - {joint: 4, to_deg: -20.0, velocity_deg_s: 50.0, acceleration_deg_s2: 280.0, start_s: 0.1}
obey_stop: true
expect: {detect: false, link: null, max_delay_ms: null}
"""

SIX_PUSH = """
name: arm6_push
description: six joints, J1 moving; a 40 Nm external step on J4 at 0.6 s; detected on link 4.
duration_s: 1.0
initial_q_deg: [0.0, 30.0, 0.0, -60.0, 0.0, 20.0]
trajectory:
  - {joint: 1, to_deg: 45.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 0.1}
contacts:
  - {kind: step, name: push, joint: 4, start_s: 0.6, end_s: 0.9, amplitude_nm: 40.0}
obey_stop: true
expect: {detect: true, link: 4, max_delay_ms: 50.0}
"""


def test_six_joint_arm_runs_on_the_bus(tmp_path):
    cfg = load_config(_six_joint_arm(tmp_path))
    assert cfg.n_joints == 6
    for name, text in (("arm6_free", SIX_FREE), ("arm6_push", SIX_PUSH)):
        (tmp_path / f"{name}.yaml").write_text(text)
        entry = simulate(cfg, tmp_path / f"{name}.yaml", audit_parent=tmp_path, report=False)
        assert entry["expect"]["ok"], (name, entry["expect"], entry["faults"])
    assert entry["link"] == 4 and entry["stop_cycle_lag"] == 0


def test_a_seven_joint_dbc_for_a_six_joint_arm_is_refused(tmp_path):
    path = _six_joint_arm(tmp_path)
    text = path.read_text().replace("dbc: arm6.dbc", f"dbc: {SHIPPED_CONFIG_DIR / 'dcra7.dbc'}")
    path.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.key == "bus.dbc"
    assert "dcra7.dbc" in err.value.message and "7 joints" in err.value.message
    assert "rtdaemon frameset" in err.value.message


# --------------------------------------------------------------------------- more than 8 joints


def _chain_urdf(n: int) -> str:
    """n revolute joints in a chain, 0.1 m apart along x, axes alternating z and y, 1 kg each."""
    parts = ['<?xml version="1.0"?>', '<robot name="chain">', '  <link name="base"/>']
    parent = "base"
    for i in range(1, n + 1):
        axis = "0 0 1" if i % 2 else "0 1 0"
        parts += [
            f'  <joint name="j{i}" type="revolute">',
            f'    <parent link="{parent}"/>',
            f'    <child link="l{i}"/>',
            f'    <origin xyz="{0.0 if i == 1 else 0.1} 0 0" rpy="0 0 0"/>',
            f'    <axis xyz="{axis}"/>',
            '    <limit lower="-3.1416" upper="3.1416" effort="80" velocity="5"/>',
            "  </joint>",
            f'  <link name="l{i}"><inertial><origin xyz="0.05 0 0" rpy="0 0 0"/>'
            '<mass value="1.0"/><inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" '
            'izz="1e-3"/></inertial></link>',
        ]
        parent = f"l{i}"
    parts += [
        '  <link name="flange"/>',
        '  <joint name="flange_fixed" type="fixed">',
        f'    <parent link="{parent}"/>',
        '    <child link="flange"/>',
        '    <origin xyz="0.1 0 0" rpy="0 0 0"/>',
        "  </joint>",
        "</robot>",
    ]
    return "\n".join(parts) + "\n"


def test_a_ten_joint_arm_stops_with_a_16_bit_joint_mask(tmp_path):
    from rtdaemon.config import frame_codec
    from rtdaemon.cycle.clock import LockstepClock
    from rtdaemon.tools.rig import Rig
    from sim_bus.responder import torque_offset

    n = 10
    (tmp_path / "chain.urdf").write_text(_chain_urdf(n))
    data, _ = read_yaml_file(SHIPPED_CONFIG_DIR / "planar2.yaml")
    joint = data["joints"][1]  # planar2's J2: 80 Nm peak, 160 Nm sensor range
    data["joints"] = [{**joint, "name": f"j{i + 1}"} for i in range(n)]
    for section in ("detection", "sim"):
        for key, v in list(data[section].items()):
            if isinstance(v, list):
                data[section][key] = v[-1]
    for key, v in list(data["compensation"]["friction"].items()):
        if isinstance(v, list):
            data["compensation"]["friction"][key] = v[-1]
    data["robot"].update(name="chain10", urdf="chain.urdf", gravity_m_s2=[0.0, 0.0, -9.81])
    data["bus"] = {"dbc": "chain10.dbc"}
    path = tmp_path / "chain10.yaml"
    path.write_text(yaml.safe_dump(data))
    assert main(["frameset", str(path), "--out", str(tmp_path / "chain10.dbc")]) == 0
    cfg = load_config(path)
    codec = frame_codec(cfg)
    assert codec.n_joints == n and len(codec.torque_ids) == 4  # 3 + 3 + 3 + 1

    # the DAQ reports 20 Nm more on joint 10 from cycle 50: a collision the daemon names
    with Rig(
        cfg,
        hold_q=np.zeros(n),
        tamper=torque_offset(n - 1, 50, 20.0, fd=False, codec=codec),
        clock=LockstepClock,
        audit_parent=tmp_path,
        run_name="chain10",
    ) as rig:
        rig.start()
        rig.run(120)
        run_dir = rig.trail.run_dir
        assert rig.loop.fieldbus.send_failures == 0  # every STOP encoded and on the bus
        assert rig.node.stops_seen > 0
    events, _ = read_events(run_dir)
    collision = next(e for e in events if e["event"] == "collision")
    assert collision["joints"] == [n] and collision["link"] == n
    stop = next(e for e in events if e["event"] == "stop_sent")
    assert stop["joint_mask"] == 1 << (n - 1)  # bit 9: only a 16-bit mask carries it
    assert not [e for e in events if e["event"] == "fault"]
