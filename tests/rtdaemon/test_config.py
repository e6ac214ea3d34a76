"""Each kind of config error names the file, the key and what was wrong."""

from pathlib import Path

import pytest
import yaml

from rtdaemon.config import ConfigError, config_from_mapping, load_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.fixture
def dcra7():
    return yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())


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
    assert "cannot read" in str(info.value)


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
    assert set(INTEGRITY_BOUNDS) == {"bad_frame_consecutive", "bad_frame_window_cycles",
                                     "bad_frame_max_in_window"}


@pytest.mark.parametrize("profile", ["standard", "noisy_host"])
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
    assert (f.missing_frame_cycles, f.stale_s, f.deadline_misses_max, f.lateness_max_s) == \
        (3, 0.005, 5, 0.002)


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


@pytest.mark.parametrize("key,value", [("bad_frame_consecutive", 1000),
                                       ("bad_frame_window_cycles", 1000),
                                       ("bad_frame_max_in_window", 100000)])
def test_integrity_bound_in_yaml_is_refused_as_fixed(tmp_path, dcra7, key, value):
    # even the shipped value: the key itself is not settable
    dcra7["faults"] = {"profile": "noisy_host", key: value}
    err = _error(tmp_path, dcra7)
    assert err.key == f"faults.{key}"
    assert "integrity bound, fixed at" in err.message
    assert "not settable from a file" in err.message
    assert "second sender" in err.message  # why


@pytest.mark.parametrize("key,value", [("lateness_max_s", 0.2), ("deadline_misses_max", 1000),
                                       ("missing_frame_cycles", 200), ("stale_s", 0.5),
                                       ("startup_frame_timeout_s", 5.0),
                                       ("heartbeat_consumer_s", 1.0)])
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
