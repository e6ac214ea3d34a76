"""Each kind of config error names the file, the key and what was wrong."""

from pathlib import Path

import pytest
import yaml

from rtdaemon.config import (
    SHIPPED_CONFIG_DIR,
    ConfigError,
    config_from_mapping,
    load_config,
    read_yaml_file,
)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.fixture
def dcra7():
    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    # the named files exist where the test writes the config
    data["robot"]["urdf"] = str(CONFIG_DIR / data["robot"]["urdf"])
    data["bus"]["dbc"] = str(CONFIG_DIR / data["bus"]["dbc"])
    return data


def _write(tmp_path, data, name="robot.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize("name", ["planar2.yaml", "dcra7.yaml"])
def test_shipped_configs_load(name):
    cfg = load_config(CONFIG_DIR / name)
    assert cfg.n_joints == len(cfg.observer.omega_o_rad_s) == len(cfg.detection.thresholds_nm)
    assert len(cfg.sha256) == 64
    assert cfg.urdf_path.is_file()


def test_hash_changes_with_content(tmp_path, dcra7):
    a = load_config(_write(tmp_path, dcra7, "a.yaml"))
    dcra7["observer"]["omega_o_rad_s"] = 150.0
    b = load_config(_write(tmp_path, dcra7, "b.yaml"))
    assert a.sha256 != b.sha256


def _error(tmp_path, data) -> ConfigError:
    path = _write(tmp_path, data)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)
    return info.value


def test_unknown_key_is_named(tmp_path, dcra7):
    dcra7["observer"]["omega_0_rad_s"] = 200.0  # a typo must not fall back to the default
    err = _error(tmp_path, dcra7)
    assert err.key == "observer.omega_0_rad_s"
    assert "unknown key" in err.message and "omega_o_rad_s" in err.message


def test_unknown_top_level_section(tmp_path, dcra7):
    dcra7["observers"] = {}
    assert _error(tmp_path, dcra7).key == "observers"


def test_out_of_range_number(tmp_path, dcra7):
    dcra7["observer"]["omega_o_rad_s"] = -3
    err = _error(tmp_path, dcra7)
    assert err.key == "observer.omega_o_rad_s[0]"
    assert "must be > 0, got -3" in err.message


def test_wrong_type(tmp_path, dcra7):
    dcra7["joints"][3]["stiffness_nm_rad"] = "stiff"
    err = _error(tmp_path, dcra7)
    assert err.key == "joints[3].stiffness_nm_rad"
    assert "must be a number" in err.message and "'stiff'" in err.message


def test_bool_is_not_a_number(tmp_path, dcra7):
    dcra7["cycle"]["period_s"] = True
    assert "must be a number" in _error(tmp_path, dcra7).message


def test_nan_rejected(tmp_path, dcra7):
    dcra7["joints"][0]["gear_ratio"] = float("nan")
    assert "finite" in _error(tmp_path, dcra7).message


def test_per_joint_length(tmp_path, dcra7):
    dcra7["detection"]["thresholds_nm"] = [15.0, 15.0, 8.0]
    err = _error(tmp_path, dcra7)
    assert err.key == "detection.thresholds_nm"
    assert "one value per joint (7), got 3" in err.message


def test_missing_required_key(tmp_path, dcra7):
    del dcra7["joints"][2]["stiffness_nm_rad"]
    err = _error(tmp_path, dcra7)
    assert err.key == "joints[2].stiffness_nm_rad" and "missing" in err.message


def test_thresholds_are_required_never_defaulted(tmp_path, dcra7):
    # a robot's thresholds are chosen for it: no section, or no key, is a named error
    del dcra7["detection"]["thresholds_nm"]
    err = _error(tmp_path, dcra7)
    assert err.key == "detection.thresholds_nm" and "missing" in err.message
    del dcra7["detection"]
    err = _error(tmp_path, dcra7)
    assert err.key == "detection.thresholds_nm" and "missing" in err.message


def test_an_omitted_per_joint_value_is_one_per_joint(tmp_path, dcra7):
    # omitted sections and per-joint keys take their defaults for every joint (an omitted key
    # once left a 1-value tuple that the cross-checks indexed past)
    dcra7.pop("compensation")
    del dcra7["observer"]["omega_o_rad_s"]
    del dcra7["detection"]["velocity_gain_nms_rad"]
    cfg = load_config(_write(tmp_path, dcra7))
    n = len(dcra7["joints"])
    assert cfg.compensation.friction.coulomb_nm == (0.0,) * n
    assert cfg.observer.omega_o_rad_s == (200.0,) * n
    assert cfg.detection.velocity_gain_nms_rad == (0.0,) * n


def test_literal_choice(tmp_path, dcra7):
    dcra7["observer"]["primary"] = "KALMAN"
    err = _error(tmp_path, dcra7)
    assert err.key == "observer.primary" and "'MESO'" in err.message


def test_threshold_beyond_sensor_range(tmp_path, dcra7):
    dcra7["detection"]["thresholds_nm"] = [15.0, 15.0, 8.0, 8.0, 3.0, 3.0, 300.0]
    err = _error(tmp_path, dcra7)
    assert err.key == "detection.thresholds_nm[6]" and "never trip" in err.message


def test_bandwidth_too_high_for_the_cycle(tmp_path, dcra7):
    dcra7["observer"]["omega_o_rad_s"] = 900.0  # 0.9 rad per 1 ms sample
    err = _error(tmp_path, dcra7)
    assert err.key == "observer.omega_o_rad_s[0]" and "too high for period" in err.message


def test_joint_limits_cross_check(tmp_path, dcra7):
    dcra7["joints"][1]["position_min_rad"] = 2.5
    assert "below position_max_rad" in _error(tmp_path, dcra7).message


def test_duplicate_joint_name(tmp_path, dcra7):
    dcra7["joints"][1]["name"] = "j1"
    assert "duplicate joint name" in _error(tmp_path, dcra7).message


def test_not_yaml(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("joints: [\n  {name: j1\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert "not valid YAML at line" in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "nope.yaml")
    assert "not found" in str(info.value)


def test_top_level_not_mapping():
    with pytest.raises(ConfigError, match="top level must be a mapping"):
        config_from_mapping([1, 2])


def test_substep_must_divide_period(tmp_path, dcra7):
    dcra7["sim"]["substep_s"] = 0.0003
    assert "whole sub-steps" in _error(tmp_path, dcra7).message


# --------------------------------------------------------------------------- fault bounds


def test_fault_bounds_are_split_into_timing_and_integrity():
    import dataclasses

    from rtdaemon.config import INTEGRITY_BOUNDS, TIMING_BOUNDS, FaultSection

    bounds = {f.name for f in dataclasses.fields(FaultSection)} - {"profile"}
    assert set(TIMING_BOUNDS) | set(INTEGRITY_BOUNDS) == bounds
    assert not set(TIMING_BOUNDS) & set(INTEGRITY_BOUNDS)
    assert set(INTEGRITY_BOUNDS) == {
        "bad_frame_consecutive",
        "bad_frame_window_cycles",
        "bad_frame_max_in_window",
    }


@pytest.mark.parametrize("profile", ["standard", "noisy_host", "emulated"])
def test_every_profile_value_has_a_reason_and_fits_its_field(profile):
    import dataclasses

    from rtdaemon.config import FAULT_PROFILES, TIMING_BOUNDS, FaultSection, SchemaBuilder

    table = FAULT_PROFILES[profile]
    assert set(table) == set(TIMING_BOUNDS)  # a profile sets every timing bound, nothing else
    meta = {f.name: f.metadata for f in dataclasses.fields(FaultSection)}
    for name, (value, reason) in table.items():
        assert len(reason) > 20, (name, reason)
        SchemaBuilder("FAULT_PROFILES").check_range(value, name, meta[name])


def test_shipped_configs_use_the_standard_profile():
    from rtdaemon.config import FAULT_PROFILES, INTEGRITY_VALUES

    for name in ("dcra7.yaml", "planar2.yaml"):
        f = load_config(CONFIG_DIR / name).faults
        assert f.profile == "standard"
        for key, (value, _) in FAULT_PROFILES["standard"].items():
            assert getattr(f, key) == value
        for key, (value, _) in INTEGRITY_VALUES.items():
            assert getattr(f, key) == value
    # the judge reads these attributes
    f = load_config(CONFIG_DIR / "dcra7.yaml").faults
    assert (f.missing_frame_cycles, f.stale_s, f.deadline_misses_max, f.lateness_max_s) == (
        3,
        0.005,
        5,
        0.002,
    )


def test_noisy_host_widens_timing_only(tmp_path, dcra7):
    from rtdaemon.config import FAULT_PROFILES, INTEGRITY_VALUES

    dcra7["faults"] = {"profile": "noisy_host"}
    f = load_config(_write(tmp_path, dcra7)).faults
    assert f.profile == "noisy_host"
    for key, (value, _) in FAULT_PROFILES["noisy_host"].items():
        assert getattr(f, key) == value
        assert value >= FAULT_PROFILES["standard"][key][0]  # wider, never tighter
    for key, (value, _) in INTEGRITY_VALUES.items():
        assert getattr(f, key) == value  # the shipped values


def test_no_faults_section_is_standard(tmp_path, dcra7):
    dcra7.pop("faults", None)
    assert load_config(_write(tmp_path, dcra7)).faults.profile == "standard"
    dcra7["faults"] = {}
    assert load_config(_write(tmp_path, dcra7)).faults.profile == "standard"


def test_unknown_profile(tmp_path, dcra7):
    dcra7["faults"] = {"profile": "relaxed"}
    err = _error(tmp_path, dcra7)
    assert err.key == "faults.profile"
    assert "'standard', 'noisy_host'" in err.message


@pytest.mark.parametrize(
    "key,value",
    [
        ("bad_frame_consecutive", 1000),
        ("bad_frame_window_cycles", 1000),
        ("bad_frame_max_in_window", 100000),
    ],
)
def test_integrity_bound_in_yaml_is_refused_as_fixed(tmp_path, dcra7, key, value):
    # even the shipped value: the key itself is not settable
    dcra7["faults"] = {"profile": "noisy_host", key: value}
    err = _error(tmp_path, dcra7)
    assert err.key == f"faults.{key}"
    assert "integrity bound, fixed at" in err.message
    assert "not settable from a file" in err.message
    assert "second sender" in err.message  # why


@pytest.mark.parametrize(
    "key,value",
    [
        ("lateness_max_s", 0.2),
        ("deadline_misses_max", 1000),
        ("missing_frame_cycles", 200),
        ("stale_s", 0.5),
        ("startup_frame_timeout_s", 5.0),
        ("heartbeat_consumer_s", 1.0),
    ],
)
def test_timing_bound_in_yaml_names_the_profile(tmp_path, dcra7, key, value):
    dcra7["faults"] = {key: value}
    err = _error(tmp_path, dcra7)
    assert err.key == f"faults.{key}"
    assert "timing bound" in err.message and "faults.profile" in err.message
    assert "noisy_host" in err.message


def test_unknown_fault_key(tmp_path, dcra7):
    dcra7["faults"] = {"profil": "standard"}
    err = _error(tmp_path, dcra7)
    assert err.key == "faults.profil" and "unknown key (known keys: profile)" in err.message


def test_faults_must_be_a_mapping(tmp_path, dcra7):
    dcra7["faults"] = "noisy_host"
    err = _error(tmp_path, dcra7)
    assert err.key == "faults" and "must be a mapping" in err.message


def test_integrity_bounds_cannot_be_changed_in_code_either():
    import dataclasses

    from rtdaemon.config import FaultSection

    with pytest.raises(ValueError, match="integrity bound, fixed at 3"):
        FaultSection(bad_frame_consecutive=1000)
    f = FaultSection.from_profile("noisy_host")
    with pytest.raises(ValueError, match="integrity bound"):
        dataclasses.replace(f, bad_frame_max_in_window=100000)
    # timing bounds may be set in code (tests of the judge do)
    assert dataclasses.replace(f, missing_frame_cycles=10).missing_frame_cycles == 10


# --------------------------------------------------------------------------- strict YAML (issue 9)


def _shipped_text(name="dcra7.yaml"):
    text = (CONFIG_DIR / name).read_text()
    # the named files exist where the test writes the config
    return text.replace("urdf: dcra7.urdf", f"urdf: {CONFIG_DIR / 'dcra7.urdf'}").replace(
        "dbc: dcra7.dbc", f"dbc: {CONFIG_DIR / 'dcra7.dbc'}"
    )


def _text_error(tmp_path, text) -> ConfigError:
    path = tmp_path / "robot.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(path) in str(info.value)
    return info.value


def _line_of(text, needle):
    return next(i for i, line in enumerate(text.splitlines(), 1) if line.startswith(needle))


def test_duplicate_section_names_both_lines(tmp_path):
    text = _shipped_text()
    first = _line_of(text, "cycle:")
    text += "\ncycle:\n  period_s: 0.002\n"  # a pasted second section: last would win
    second = len(text.splitlines()) - 1
    err = _text_error(tmp_path, text)
    assert err.key == "cycle"
    assert f"line {first}" in err.message and f"line {second}" in err.message
    assert "duplicate key" in err.message


def test_duplicate_key_in_a_joint_names_its_path(tmp_path):
    text = "joints:\n  - name: j1\n    gear_ratio: 100\n    gear_ratio: 50\n"
    err = _text_error(tmp_path, text)
    assert err.key == "joints[0].gear_ratio"
    assert "line 3" in err.message and "line 4" in err.message


def _read_text(tmp_path, text):
    p = tmp_path / "f.yaml"
    p.write_text(text)
    return read_yaml_file(p)[0]


def test_the_same_key_in_two_mappings_is_not_a_duplicate(tmp_path):
    assert _read_text(tmp_path, "a: {x: 1}\nb: {x: 2}\n") == {"a": {"x": 1}, "b": {"x": 2}}


@pytest.mark.parametrize(
    "text, value",
    [
        ("6e4", 6e4),
        ("1e-3", 1e-3),
        ("-2.5E+3", -2500.0),
        ("+1e2", 100.0),
        (".5e1", 5.0),
        ("1.5", 1.5),
        ("12", 12),
        ("0x1F", 31),
        ("1_000", 1000),
        ("e4", "e4"),
        ("6e", "6e"),
        ("'6e4'", "6e4"),
    ],
)
def test_yaml_12_numbers(tmp_path, text, value):
    got = _read_text(tmp_path, f"v: {text}\n")["v"]
    assert got == value and type(got) is type(value)


def test_exponent_float_in_a_config(tmp_path, dcra7):
    dcra7["joints"][0]["stiffness_nm_rad"] = "REPLACE"
    path = _write(tmp_path, dcra7)
    path.write_text(path.read_text().replace("REPLACE", "6e4"))
    assert load_config(path).joints[0].stiffness_nm_rad == 6e4


def test_missing_urdf_names_the_key(tmp_path, dcra7, capfd):
    dcra7["robot"]["urdf"] = "no_such_robot.urdf"
    err = _error(tmp_path, dcra7)
    assert err.key == "robot.urdf"
    assert "not found" in err.message and "no_such_robot.urdf" in err.message
    assert capfd.readouterr() == ("", "")  # nothing from urdfdom


def test_missing_dbc_names_the_key(tmp_path, dcra7):
    dcra7["bus"]["dbc"] = "no_such.dbc"
    err = _error(tmp_path, dcra7)
    assert err.key == "bus.dbc" and "not found" in err.message and "no_such.dbc" in err.message


def test_dbc_unset_is_the_shipped_one(tmp_path, dcra7):
    del dcra7["bus"]["dbc"]
    cfg = load_config(_write(tmp_path, dcra7))
    assert cfg.dbc_path == SHIPPED_CONFIG_DIR / "dcra7.dbc" and cfg.dbc_path.is_file()


def test_build_model_on_a_missing_urdf_says_not_found(tmp_path, capfd):
    from rtdaemon.core.dynamics import DynamicsError, build_model

    with pytest.raises(DynamicsError, match="not found"):
        build_model(tmp_path / "gone.urdf")
    assert capfd.readouterr() == ("", "")


def test_shipped_dir_is_the_repositorys_config():
    assert SHIPPED_CONFIG_DIR.resolve() == CONFIG_DIR.resolve()
