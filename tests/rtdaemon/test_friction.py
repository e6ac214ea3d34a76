"""Link-side friction model: the formula, its linear regressor, the fit, and its config."""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from alloc_check import net_bytes

from rtdaemon.config import ConfigError, config_from_mapping
from rtdaemon.core.friction import REGRESSOR_COLUMNS, FrictionModel

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

FC = np.array([2.0, 1.5, 0.0])
FS = np.array([1.0, 0.5, 0.0])
VS = np.array([0.1, 0.2, 0.1])
FV = np.array([3.0, 0.0, 0.0])


def _model(**kw):
    return FrictionModel(
        3,
        coulomb_nm=FC,
        stribeck_nm=FS,
        stribeck_velocity_rad_s=VS,
        viscous_nms_rad=FV,
        smoothing_velocity_rad_s=0.01,
        **kw,
    )


def test_torque_is_the_documented_formula():
    m = _model()
    for qd in ([0.0, 0.0, 0.0], [0.5, -0.05, 1.0], [-2.0, 0.005, -0.3]):
        qd = np.array(qd)
        want = (FC + FS * np.exp(-((qd / VS) ** 2))) * np.tanh(qd / 0.01) + FV * qd
        assert np.allclose(m.torque(qd), want, rtol=0, atol=1e-12)
    # at rest it is zero (no chattering +-Fc on a joint standing still), far out Coulomb +
    # viscous (the Stribeck bump gone)
    assert np.all(m.torque(np.zeros(3)) == 0.0)
    far = m.torque(np.array([1.0, 1.0, 1.0]))
    assert np.allclose(far, FC + FV, atol=1e-9)


def test_regressor_times_coefficients_is_the_torque_and_the_fit_recovers_them():
    m = _model()
    assert REGRESSOR_COLUMNS == ("coulomb_nm", "stribeck_nm", "viscous_nms_rad")
    qd = np.array([0.3, -0.07, 0.02])
    phi = m.regressor(qd)
    assert phi.shape == (3, 3)
    coef = np.column_stack([FC, FS, FV])
    assert np.allclose(np.sum(phi * coef, axis=1), m.torque(qd), atol=1e-12)
    rng = np.random.default_rng(1)
    samples = rng.uniform(-1.5, 1.5, 4000)
    tau = m.joint_regressor(0, samples) @ np.array([FC[0], FS[0], FV[0]])
    tau += rng.normal(0.0, 0.05, samples.size)  # residual noise
    fit = m.fit(0, samples, tau)
    assert np.allclose(fit, [FC[0], FS[0], FV[0]], atol=0.05)


def test_all_zero_is_disabled_and_torque_allocates_nothing():
    assert not FrictionModel(7).enabled
    m = _model()
    assert m.enabled
    qd = np.array([0.3, -0.2, 0.1])
    # a kept per-call allocation would show as 20 000 x tens of bytes
    assert net_bytes(lambda: m.torque(qd)) < 2_000


def _dcra7():
    return yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())


def test_config_section_loads_per_joint_and_scalar():
    data = _dcra7()
    del data["compensation"]  # the schema's default: nothing compensated
    assert not FrictionModel.from_config(config_from_mapping(data, source_path="x.yaml")).enabled
    data["compensation"] = {
        "friction": {"coulomb_nm": 1.0, "viscous_nms_rad": [0.5, 0.5, 0.2, 0.2, 0.1, 0.1, 0.1]}
    }
    cfg = config_from_mapping(data, source_path="x.yaml")
    m = FrictionModel.from_config(cfg)
    assert m.enabled and np.all(m.coulomb_nm == 1.0) and m.viscous_nms_rad[2] == 0.2
    assert m.smoothing_velocity_rad_s == 0.01


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("coulomb_nm", -1.0, "must be >= 0"),
        ("viscous_nms_rad", [0.1, 0.2], "one value per joint"),
        ("smoothing_velocity_rad_s", 0.0, "must be > 0"),
        ("stribeck_velocity_rad_s", 0.0, "must be > 0"),
        ("typo_nm", 1.0, "unknown key"),
    ],
)
def test_bad_friction_config_names_file_and_key(key, value, message):
    data = copy.deepcopy(_dcra7())
    data["compensation"] = {"friction": {key: value}}
    with pytest.raises(ConfigError) as err:
        config_from_mapping(data, source_path="robot.yaml")
    assert err.value.file == "robot.yaml"
    assert err.value.key.startswith(f"compensation.friction.{key}")
    assert message in err.value.message
