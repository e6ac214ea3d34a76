"""bus.dbc is honoured: loading a config compiles its frame set and checks it against the
joints; `rtdaemon frameset` writes the frame set a config needs."""

from __future__ import annotations

import copy
from pathlib import Path

import pytest
import yaml

from rtdaemon.config import (
    SHIPPED_CONFIG_DIR,
    ConfigError,
    config_from_mapping,
    frame_codec,
    load_config,
    read_yaml_file,
)
from rtdaemon.tools.cli import main
from rtdaemon.tools.output import EXIT_BAD_INPUT

PLANAR2_DBC = SHIPPED_CONFIG_DIR / "planar2.dbc"


@pytest.fixture
def planar2():
    data, _ = read_yaml_file(SHIPPED_CONFIG_DIR / "planar2.yaml")
    data["robot"]["urdf"] = str(SHIPPED_CONFIG_DIR / "planar2.urdf")
    data["bus"]["dbc"] = str(PLANAR2_DBC)
    return data


def _write(tmp_path: Path, data: dict, name: str = "robot.yaml") -> Path:
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _load_error(tmp_path: Path, data: dict) -> ConfigError:
    with pytest.raises(ConfigError) as err:
        load_config(_write(tmp_path, data))
    return err.value


def test_the_shipped_configs_carry_their_frame_sets():
    assert load_config(SHIPPED_CONFIG_DIR / "planar2.yaml").dbc_path == PLANAR2_DBC
    assert frame_codec(load_config(SHIPPED_CONFIG_DIR / "planar2.yaml")).n_joints == 2
    assert frame_codec(load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")).n_joints == 7


def test_missing_dbc_names_bus_dbc(tmp_path, planar2):
    planar2["bus"]["dbc"] = "nowhere.dbc"
    err = _load_error(tmp_path, planar2)
    assert err.key == "bus.dbc" and "nowhere.dbc" in err.message and "not found" in err.message
    # an in-memory config (no file check on load) fails the same way when a codec is asked for
    cfg = config_from_mapping(planar2, source_path=str(tmp_path / "robot.yaml"))
    with pytest.raises(ConfigError, match="bus.dbc: .*nowhere.dbc: not found"):
        frame_codec(cfg)


def test_a_dbc_that_does_not_compile_names_bus_dbc_the_file_and_why(tmp_path, planar2):
    bad = tmp_path / "bad.dbc"
    bad.write_text("this is not a DBC\n")
    planar2["bus"]["dbc"] = str(bad)
    err = _load_error(tmp_path, planar2)
    assert err.key == "bus.dbc" and str(bad) in err.message and "cannot load DBC" in err.message

    # a DBC that parses but breaks a layout rule: the rule is named
    broken = tmp_path / "broken.dbc"
    broken.write_text(
        PLANAR2_DBC.read_text().replace(
            "SG_ motor_velocity_rad_s : 32|16@1-", "SG_ motor_velocity_rad_s : 33|15@1-", 1
        )
    )
    planar2["bus"]["dbc"] = str(broken)
    err = _load_error(tmp_path, planar2)
    assert err.key == "bus.dbc" and str(broken) in err.message
    assert "ENCODER_J1.motor_velocity_rad_s" in err.message


def test_unset_dbc_on_a_two_joint_robot_says_the_shipped_one_has_seven(tmp_path, planar2):
    del planar2["bus"]["dbc"]
    err = _load_error(tmp_path, planar2)
    assert err.key == "bus.dbc"
    assert "shipped dcra7.dbc" in err.message and "7 joints" in err.message
    assert "the config 2" in err.message and "rtdaemon frameset" in err.message


def test_a_torque_range_the_frame_set_cannot_carry_is_refused(tmp_path, planar2):
    planar2["joints"][0]["torque_sensor_range_nm"] = 400.0  # planar2.dbc: +-327.67 Nm
    err = _load_error(tmp_path, planar2)
    assert err.key == "joints[0].torque_sensor_range_nm"
    assert "400 Nm" in err.message and "torque_j1_nm" in err.message and "327.67" in err.message

    # the frame set written for that config carries it (0.02 Nm steps)
    cfg_path = _write(tmp_path, {**planar2, "bus": {"dbc": "robot.dbc"}})
    assert main(["frameset", str(cfg_path), "--out", str(tmp_path / "robot.dbc")]) == 0
    codec = frame_codec(load_config(cfg_path))
    assert codec.layout_of(codec.torque_ids[0]).values[0].scale == 0.02


def test_frame_codec_is_compiled_once_per_file_content(tmp_path, planar2):
    dbc = tmp_path / "p2.dbc"
    dbc.write_bytes(PLANAR2_DBC.read_bytes())
    planar2["bus"]["dbc"] = str(dbc)
    a = load_config(_write(tmp_path, planar2, "a.yaml"))
    b = load_config(_write(tmp_path, planar2, "b.yaml"))
    before = frame_codec(a)
    assert before is frame_codec(b)
    dbc.write_text(dbc.read_text() + 'CM_ BO_ 16 "edited";\n')
    edited = frame_codec(a)  # compiled again: another sha256; b names the same file
    assert edited is not before and edited is frame_codec(b)
    assert edited.frame_set.sha256 != before.frame_set.sha256
    assert (
        before.frame_set.sha256
        == frame_codec(load_config(SHIPPED_CONFIG_DIR / "planar2.yaml")).frame_set.sha256
    )


def test_frameset_command_prints_the_shipped_planar2_dbc(capsys):
    assert main(["frameset", str(SHIPPED_CONFIG_DIR / "planar2.yaml")]) == 0
    assert capsys.readouterr().out == PLANAR2_DBC.read_text()


def _n_joint_mapping(planar2: dict, n: int) -> dict:
    data = copy.deepcopy(planar2)
    data["joints"] = [{**planar2["joints"][i % 2], "name": f"j{i + 1}"} for i in range(n)]
    for section in ("detection", "compensation", "sim"):
        for key, v in list(data[section].items()):
            if isinstance(v, list):
                data[section][key] = v[0]
        for key, v in list(data[section].get("friction", {}).items()):
            if isinstance(v, list):
                data[section]["friction"][key] = v[0]
    return data


def test_frameset_command_refuses_more_joints_than_a_frame_set_carries(tmp_path, planar2, capsys):
    path = _write(tmp_path, _n_joint_mapping(planar2, 17))
    assert main(["frameset", str(path)]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert f"{path}: joints: 17 joints" in err and "1..16" in err
    # 16 is the limit, and a 16-bit mask then holds every joint
    path = _write(tmp_path, _n_joint_mapping(planar2, 16))
    assert main(["frameset", str(path), "--out", str(tmp_path / "j16.dbc")]) == 0
    assert "SG_ joint_mask : 8|16@1+ (1,0) [0|65535]" in (tmp_path / "j16.dbc").read_text()


def test_the_bus_budget_counts_the_configured_frame_set():
    from rtdaemon.fieldbus.budget import bus_budget

    frames = {
        f.name: f for f in bus_budget(load_config(SHIPPED_CONFIG_DIR / "planar2.yaml")).frames
    }
    # planar2.dbc: two encoders, one 6-byte torque frame (dcra7.dbc's TORQUE_A has 8 bytes)
    assert [n for n in frames if n.startswith(("ENCODER", "TORQUE"))] == [
        "ENCODER_J1",
        "ENCODER_J2",
        "TORQUE_A",
    ]
    assert frames["TORQUE_A"].dlc_bytes == 6
    assert {"HEARTBEAT_J1", "HEARTBEAT_J2", "HEARTBEAT_DAQ", "HEARTBEAT_DAEMON"} <= set(frames)
