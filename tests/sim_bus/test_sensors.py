"""Encoders and strain gauges: noise bounds, differenced velocity, quantization, seeding."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rtdaemon.config import load_config
from sim_bus.sensors import JointSensors


def _sensors(**kw):
    args = dict(
        gear_ratio=np.array([100.0, 50.0]), period_s=1e-3, encoder_noise_rad=2.75e-5, seed=7
    )
    args.update(kw)
    return JointSensors(**args)


def _run(sensors, n, theta_fn=lambda k: np.array([0.2, -0.1]), tau=None):
    tau = np.zeros(2) if tau is None else tau
    pos, vel, torque = [], [], []
    for k in range(n):
        r = sensors.sample(k * sensors.period_s, theta_fn(k), tau)
        pos.append(r.motor_position_rad.copy())
        vel.append(r.motor_velocity_rad_s.copy())
        torque.append(r.joint_torque_nm.copy())
    return np.array(pos), np.array(vel), np.array(torque)


def test_encoder_noise_is_uniform_within_the_scaled_bound():
    s = _sensors()
    pos, _, _ = _run(s, 20000)
    err = pos - np.array([0.2 * 100.0, -0.1 * 50.0])
    bound = 2.75e-5 * np.array([100.0, 50.0])  # link-side bound scaled to the motor side
    assert np.all(np.abs(err) <= bound)
    assert np.all(np.abs(err).max(axis=0) > 0.99 * bound)  # it fills the bound
    np.testing.assert_allclose(err.std(axis=0), bound / math.sqrt(3), rtol=0.03)


def test_link_side_values_are_the_motor_ones_over_the_ratio():
    s = _sensors()
    r = s.sample(0.0, np.array([0.2, -0.1]), np.zeros(2))
    np.testing.assert_allclose(r.theta_rad, r.motor_position_rad / r.gear_ratio)
    np.testing.assert_allclose(np.abs(r.theta_rad - [0.2, -0.1]), 0.0, atol=2.75e-5)


@pytest.mark.parametrize("period_s", [1e-3, 2.5e-4])
def test_differenced_velocity_noise_scales_with_one_over_period(period_s):
    s = _sensors(period_s=period_s)
    _, vel, _ = _run(s, 20000)
    a = 2.75e-5 * np.array([100.0, 50.0])
    # difference of two independent uniforms: triangular, std a sqrt(2/3), bound 2a
    np.testing.assert_allclose(vel[1:].std(axis=0), a * math.sqrt(2 / 3) / period_s, rtol=0.03)
    assert np.all(np.abs(vel) <= 2 * a / period_s)


def test_differenced_velocity_follows_a_ramp():
    s = _sensors(encoder_noise_rad=0.0)
    omega = np.array([0.5, -1.5])  # link rad/s
    _, vel, _ = _run(s, 50, theta_fn=lambda k: omega * k * 1e-3)
    assert np.all(vel[0] == 0.0)  # no previous reading yet
    np.testing.assert_allclose(vel[1:], np.tile(omega * [100.0, 50.0], (49, 1)), rtol=1e-9)


def test_quantization_to_counts():
    counts = 4096
    s = _sensors(encoder_noise_rad=0.0, encoder_counts_per_rev=counts)
    step = 2 * math.pi / counts
    theta = np.array([0.2, -0.1])
    pos, vel, _ = _run(s, 3, theta_fn=lambda k: theta)
    np.testing.assert_allclose(pos / step, np.round(pos / step), atol=1e-9)
    assert np.all(np.abs(pos - theta * [100.0, 50.0]) <= step / 2 + 1e-12)
    # a slow motion moves in whole counts, so the velocity comes in multiples of step / period
    slow = _sensors(encoder_noise_rad=0.0, encoder_counts_per_rev=counts)
    _, vel, _ = _run(slow, 200, theta_fn=lambda k: np.array([1e-6, 1e-6]) * k)
    np.testing.assert_allclose(vel * 1e-3 / step, np.round(vel * 1e-3 / step), atol=1e-9)
    assert set(np.unique(np.round(vel[:, 0] * 1e-3 / step))) <= {0.0, 1.0}


def test_torque_noise_bound_and_full_scale_clip():
    s = _sensors(torque_noise_nm=0.5, torque_range_nm=np.array([10.0, 10.0]))
    _, _, torque = _run(s, 5000, tau=np.array([3.0, 40.0]))
    assert np.all(np.abs(torque[:, 0] - 3.0) <= 0.5)
    assert np.abs(torque[:, 0] - 3.0).max() > 0.49
    assert np.all(torque[:, 1] == 10.0)


def test_seeded_and_reproducible():
    a = _run(_sensors(seed=3), 100)
    b = _run(_sensors(seed=3), 100)
    c = _run(_sensors(seed=4), 100)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_from_config_dcra7():
    cfg = load_config("config/dcra7.yaml")
    s = JointSensors.from_config(cfg)
    assert s.period_s == cfg.cycle.period_s
    np.testing.assert_allclose(s.encoder_noise_motor_rad, cfg.sim.encoder_noise_rad * 100.0)
    assert s.encoder_step_rad == pytest.approx(2 * math.pi / cfg.sim.encoder_counts_per_rev)
