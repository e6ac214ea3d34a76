"""State-dependent detection levels: defaults are the fixed thresholds, the velocity and
acceleration terms, the filter's lag, the cap and the guard against an impact masking itself,
gaps, and the config."""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from alloc_check import net_bytes

from rtdaemon.config import ConfigError, config_from_mapping
from rtdaemon.core.thresholds import StateThresholds
from tests.detection_settings import paper_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
T = 1e-3
STATIC = np.array([15.0, 8.0])


def _levels(**kw):
    return StateThresholds(STATIC, T, **kw)


def test_defaults_are_the_fixed_thresholds_whatever_the_motion():
    th = _levels()
    rng = np.random.default_rng(0)
    for k in range(500):
        qd = np.array([np.sin(k * 0.05) * 2.0, rng.normal(0, 1.0)])
        th.update(qd, np.zeros(2))
        assert np.array_equal(th.collision_nm, STATIC)
        assert np.array_equal(th.contact_nm, STATIC)
    # a config that sets only the static thresholds (and a contact fraction): the schema's
    # default gains are zero, so its levels are those thresholds, fixed
    cfg = paper_config(contact_fraction=0.6)
    assert set(cfg.detection.velocity_gain_nms_rad) == {0.0}
    assert set(cfg.detection.acceleration_gain_nms2_rad) == {0.0}
    from_cfg = StateThresholds.from_config(cfg)
    assert from_cfg.fixed and np.array_equal(from_cfg.collision_nm, cfg.detection.thresholds_nm)
    assert np.allclose(from_cfg.contact_nm, 0.6 * np.array(cfg.detection.thresholds_nm))
    # and without a contact_fraction, no separate contact level
    alone = StateThresholds.from_config(paper_config())
    assert np.array_equal(alone.contact_nm, alone.collision_nm)


def test_velocity_term_and_contact_fraction():
    th = _levels(velocity_gain_nms_rad=[2.0, 0.5], contact_fraction=0.6)
    th.update(np.array([1.5, -2.0]), np.zeros(2))
    assert np.allclose(th.collision_nm, STATIC + [3.0, 1.0])
    assert np.allclose(th.contact_nm, 0.6 * (STATIC + [3.0, 1.0]))


def _ramp_response(filter_hz, accel=5.0, cycles=400):
    """qd ramping at ``accel`` from cycle 100: the estimate's 50 % crossing delay, ms, and its
    noise (std, rad/s^2) with a 1e-3 rad/s velocity noise at rest."""
    th = _levels(
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=100.0,
        acceleration_filter_hz=filter_hz,
    )
    est = []
    for k in range(cycles):
        qd = max(0, k - 100) * T * accel
        th.update(np.array([qd, 0.0]), np.zeros(2))
        est.append(th.qdd_estimate_rad_s2[0])
    est = np.array(est)
    half = int(np.argmax(est >= 0.5 * accel)) - 100
    noisy = _levels(
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=100.0,
        acceleration_filter_hz=filter_hz,
    )
    rng = np.random.default_rng(3)
    n = []
    for _ in range(2000):
        noisy.update(np.array([rng.normal(0, 1e-3), 0.0]), np.zeros(2))
        n.append(noisy.qdd_estimate_rad_s2[0])
    return half * T * 1e3, float(np.std(n[200:])), est[-1]


def test_acceleration_estimate_lag_and_noise_of_the_filter():
    # the trade-off the cutoff sets: measured here, printed with -s
    rows = {hz: _ramp_response(hz) for hz in (5.0, 20.0, 50.0, 200.0)}
    for hz, (lag_ms, noise, final) in rows.items():
        print(
            f"acceleration filter {hz:5.0f} Hz: 50 % of a step in qdd after {lag_ms:4.0f} ms, "
            f"noise {noise:6.3f} rad/s^2 at 1e-3 rad/s velocity noise"
        )
        assert final == pytest.approx(5.0, rel=0.02)  # a steady acceleration: no bias
    # the shipped 20 Hz: a step in acceleration half-seen within 6 ms (first order: ln 2 /
    # (2 pi 20 Hz) = 5.5 ms), at under a fifth of the noise of the 200 Hz one
    assert rows[20.0][0] <= 6.0
    assert rows[20.0][1] < 0.2 * rows[200.0][1]


def test_acceleration_term_is_capped():
    th = _levels(
        acceleration_gain_nms2_rad=[1.0, 1.0],
        acceleration_term_max_nm=[4.0, 2.0],
        acceleration_filter_hz=200.0,
    )
    for k in range(200):
        th.update(np.array([k * T * 50.0, -k * T * 1.0]), np.zeros(2))  # 50 and 1 rad/s^2
    assert np.allclose(th.collision_nm, STATIC + [4.0, 1.0], atol=0.01)


def test_a_joint_above_its_contact_level_cannot_raise_its_own_level():
    # an impact decelerates the link: its qdd would raise the level it has to cross
    kw = dict(
        acceleration_gain_nms2_rad=[1.0, 1.0],
        acceleration_term_max_nm=[10.0, 10.0],
        acceleration_filter_hz=50.0,
        contact_fraction=0.6,
    )
    guarded, free = _levels(**kw), _levels(**kw)
    residual = np.zeros(2)
    levels = []
    for k in range(300):
        if k >= 100:
            residual[0] = 12.0  # above 0.6 x 15 from cycle 100 on
        qd = np.array([0.0 if k < 100 else -(k - 100) * T * 20.0, 0.0])  # -20 rad/s^2
        guarded.update(qd, residual)
        free.update(qd, np.zeros(2))
        levels.append(guarded.collision_nm[0])
    assert max(levels[100:]) == pytest.approx(STATIC[0])  # held at the level before
    assert free.collision_nm[0] > STATIC[0] + 9.0  # what it would have been
    # the guard lets it fall: after the contact is gone, the level may rise again
    for _ in range(100):
        guarded.update(np.zeros(2), np.zeros(2))
    assert guarded.collision_nm[0] == pytest.approx(STATIC[0], abs=0.1)


def test_a_gap_differences_over_the_elapsed_time():
    th = _levels(
        acceleration_gain_nms2_rad=1.0, acceleration_term_max_nm=100.0, acceleration_filter_hz=20.0
    )
    for k in range(300):
        th.update(np.array([k * T * 5.0, 0.0]), np.zeros(2))
    steady = th.qdd_estimate_rad_s2[0]
    th.skip()
    th.skip()  # two cycles without a measurement: qd moved three periods' worth
    th.update(np.array([302 * T * 5.0, 0.0]), np.zeros(2))
    assert th.qdd_estimate_rad_s2[0] == pytest.approx(steady, rel=1e-6)


def test_update_allocates_nothing():
    th = _levels(
        velocity_gain_nms_rad=1.0,
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=5.0,
        contact_fraction=0.5,
    )
    qd, r = np.array([0.2, -0.1]), np.array([1.0, 9.0])
    assert net_bytes(lambda: th.update(qd, r)) < 2_000


def _dcra7():
    return yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())


def test_config_keys_load():
    data = _dcra7()
    data["detection"].update(
        velocity_gain_nms_rad=2.0,
        acceleration_gain_nms2_rad=0.1,
        acceleration_term_max_nm=[5.0] * 7,
        contact_fraction=0.5,
    )
    th = StateThresholds.from_config(config_from_mapping(data, source_path="x.yaml"))
    assert not th.fixed and np.all(th.velocity_gain_nms_rad == 2.0)
    assert th.contact_fraction == 0.5


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("contact_fraction", 0.0, "must be > 0"),
        ("contact_fraction", 1.5, "must be <= 1"),
        ("velocity_gain_nms_rad", [1.0, 2.0], "one value per joint"),
        ("acceleration_gain_nms2_rad", -1.0, "must be >= 0"),
        ("acceleration_filter_hz", 0.0, "must be > 0"),
        ("acceleration_term_max_nm", "big", "must be a number"),
    ],
)
def test_bad_detection_config_names_file_and_key(key, value, message):
    data = copy.deepcopy(_dcra7())
    data["detection"][key] = value
    with pytest.raises(ConfigError) as err:
        config_from_mapping(data, source_path="robot.yaml")
    assert err.value.file == "robot.yaml" and err.value.key.startswith(f"detection.{key}")
    assert message in err.value.message
