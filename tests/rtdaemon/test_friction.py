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


def _reference_torque(m: FrictionModel, qd_rad_s: np.ndarray) -> np.ndarray:
    """FrictionModel.torque as it was, one numpy call per step on its own arrays: the
    formula the stacked version must reproduce bit for bit."""
    n = m.n
    a, b, out = np.zeros(n), np.zeros(n), np.zeros(n)
    np.multiply(qd_rad_s, 1.0 / m.stribeck_velocity_rad_s, out=a)
    np.square(a, out=a)
    np.negative(a, out=a)
    np.exp(a, out=a)
    np.multiply(a, m.stribeck_nm, out=a)
    np.add(a, m.coulomb_nm, out=a)
    np.multiply(qd_rad_s, 1.0 / m.smoothing_velocity_rad_s, out=b)
    np.tanh(b, out=b)
    np.multiply(a, b, out=out)
    np.multiply(qd_rad_s, m.viscous_nms_rad, out=a)
    np.add(out, a, out=out)
    return out


@pytest.mark.parametrize("n", [1, 3, 7, 9, 16])
def test_torque_is_the_reference_formula_bit_for_bit(n):
    """Random coefficients and velocities (at rest, within the Stribeck and smoothing bands,
    far out, huge, inf, NaN), every joint count the SIMD loops split differently: the stacked
    torque equals the one-call-per-step formula to the last bit, sign of zero included."""
    rng = np.random.default_rng(n)
    for _ in range(200):
        m = FrictionModel(
            n,
            coulomb_nm=rng.uniform(0, 5, n) * (rng.random(n) < 0.8),
            stribeck_nm=rng.uniform(0, 3, n) * (rng.random(n) < 0.8),
            stribeck_velocity_rad_s=rng.uniform(0.01, 0.5, n),
            viscous_nms_rad=rng.uniform(0, 2, n) * (rng.random(n) < 0.8),
            smoothing_velocity_rad_s=float(rng.uniform(1e-3, 0.1)),
        )
        for scale in (0.0, 1e-3, 0.05, 1.0, 5.0, 1e200):
            qd = rng.normal(0, 1, n) * scale
            if rng.random() < 0.2:
                qd[rng.integers(n)] = rng.choice([np.inf, -np.inf, np.nan, -0.0])
            with np.errstate(all="ignore"):
                want = _reference_torque(m, qd)
                got = m.torque(qd)
            assert np.array_equal(got, want, equal_nan=True)
            real = ~np.isnan(want)  # a NaN's sign bit means nothing
            assert np.array_equal(np.signbit(got[real]), np.signbit(want[real]))
