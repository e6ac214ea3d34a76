"""PID + gravity compensation on the measured motor side: steps, saturation, anti-windup, stop."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rtdaemon.config import load_config
from sim_bus.controller import ControlMode, PidGravityController
from sim_bus.plant import FlexibleJointPlant
from sim_bus.sensors import JointSensors
from sim_bus.trajectory import TrapezoidProfile, deg

START = {
    "planar2": np.zeros(2),  # fully extended, horizontal: the paper's start
    "dcra7": np.array([0.0, 0.5, 0.0, 1.2, 0.0, 0.8, 0.0]),
}


def _closed_loop(cfg, reference, duration_s, q0=None, on_cycle=None):
    """Plant, sensors and controller in lockstep at the cycle period, as sim_bus runs them."""
    q0 = START[cfg.robot.name] if q0 is None else q0
    plant = FlexibleJointPlant.from_config(cfg, q0=q0)
    sensors = JointSensors.from_config(cfg)
    ctrl = PidGravityController.from_config(cfg)
    dt = cfg.cycle.period_s
    reading = sensors.sample(0.0, plant.theta, plant.joint_torque_nm)
    qs, taus = [], []
    for k in range(round(duration_s / dt)):
        if on_cycle is not None:
            on_cycle(k * dt, ctrl)
        q_d, qd_d = reference(k * dt)
        tau = ctrl.update(q_d, qd_d, reading.theta_rad, reading.thetad_rad_s, dt).copy()
        plant.advance(tau, dt)
        reading = sensors.sample(plant.t_s, plant.theta, plant.joint_torque_nm)
        qs.append(plant.q.copy())
        taus.append(tau)
    return np.arange(1, len(qs) + 1) * dt, np.array(qs), np.array(taus), plant, ctrl


@pytest.mark.parametrize(
    "path,step_rad", [("config/planar2.yaml", [0.2, -0.2]), ("config/dcra7.yaml", [0.1] * 7)]
)
def test_step_settles_within_0p35_s_without_large_overshoot(path, step_rad):
    cfg = load_config(path)
    q0 = START[cfg.robot.name]
    step = np.array(step_rad)
    target = q0 + step
    zero = np.zeros_like(q0)
    t, q, tau, _, _ = _closed_loop(cfg, lambda _t: (target, zero), 0.6)
    err = q - target
    band = 0.02 * np.abs(step)
    outside = np.abs(err) > band
    settle_s = np.array([t[np.nonzero(col)[0][-1]] if col.any() else 0.0 for col in outside.T])
    assert np.all(settle_s < 0.35), settle_s
    overshoot = np.max(np.sign(step) * err, axis=0) / np.abs(step)
    assert np.all(overshoot < 0.05), overshoot
    assert np.all(np.abs(err[-50:]) < band)


@pytest.mark.parametrize("path", ["config/planar2.yaml", "config/dcra7.yaml"])
def test_torque_saturation_respected(path):
    cfg = load_config(path)
    q0 = START[cfg.robot.name]
    target = q0 + 0.8  # far: every joint saturates
    zero = np.zeros_like(q0)
    _, _, tau, _, ctrl = _closed_loop(cfg, lambda _t: (target, zero), 0.1)
    peak = cfg.joint_array("peak_torque_nm")
    assert np.all(np.abs(tau) <= peak)
    assert np.all(np.isclose(np.abs(tau), peak).any(axis=0))  # each joint reached its limit


def test_holds_equilibrium_with_exact_gravity_torque():
    cfg = load_config("config/dcra7.yaml")
    plant = FlexibleJointPlant.from_config(cfg, q0=START["dcra7"])
    ctrl = PidGravityController.from_config(cfg)
    tau = ctrl.update(plant.q, np.zeros(7), plant.theta, np.zeros(7), 1e-3)
    np.testing.assert_allclose(tau, plant.gravity_nm(plant.q), atol=1e-9)


def test_integrator_does_not_wind_up():
    cfg = load_config("config/planar2.yaml")
    ctrl = PidGravityController.from_config(cfg)
    q_d, zero = np.array([0.3, -0.2]), np.zeros(2)
    theta_d = q_d + pin.computeGeneralizedGravity(ctrl.model, ctrl.data, q_d) / ctrl.K
    # A small error (inside the integral band) that saturates the output: no integrating
    # into the limit the drive is already at.
    ctrl.kp[:] = 1e7
    for _ in range(2000):
        tau = ctrl.update(q_d, zero, theta_d - 0.005, zero, 1e-3)
    assert np.all(ctrl.saturated)
    np.testing.assert_allclose(tau, cfg.joint_array("peak_torque_nm"))
    assert np.all(ctrl._integral == 0.0)
    # Inside the band and unsaturated, it integrates.
    ctrl.reset()
    ctrl.kp[:] = 0.0
    for _ in range(100):
        ctrl.update(q_d, zero, theta_d - 0.005, zero, 1e-3)
    np.testing.assert_allclose(ctrl._integral, 100 * 1e-3 * 0.005)
    # Outside the band (a step's transient) it does not.
    ctrl.reset()
    for _ in range(100):
        ctrl.update(q_d, zero, theta_d - 0.5, zero, 1e-3)
    assert np.all(ctrl._integral == 0.0)


def test_category1_brake_decelerates_then_holds():
    cfg = load_config("config/dcra7.yaml")
    q0 = START["dcra7"]
    q1 = q0.copy()
    q1[0] += deg(90.0)
    ref = TrapezoidProfile(q0, q1, deg(60.0), deg(280.0))
    t_stop = 0.6  # in the cruise phase at 60 deg/s
    seen = {}

    def stop(t, ctrl):
        if abs(t - t_stop) < 1e-9:
            ctrl.brake(1)
        if ctrl.mode is not ControlMode.FOLLOW and "t_braking" not in seen:
            seen["t_braking"] = t
        if ctrl.mode is ControlMode.HOLDING and "t_hold" not in seen:
            seen["t_hold"] = t

    t, q, tau, plant, ctrl = _closed_loop(cfg, ref.sample, 1.2, on_cycle=stop)
    v0 = float(deg(60.0))
    expected = v0 / ctrl.brake_decel_rad_s2[0]  # 0.105 s
    assert seen["t_hold"] - t_stop == pytest.approx(expected, abs=0.01)
    assert ctrl.mode is ControlMode.HOLDING
    # Standstill, short of where the reference would have gone, and held there.
    assert np.abs(plant.qd).max() < 1e-2
    travel = q[-1, 0] - q[round(t_stop / 1e-3), 0]
    assert 0.5 * v0 * expected * 0.8 < travel < 0.5 * v0 * expected * 1.3
    assert np.abs(q[-1] - q[-200]).max() < 1e-3  # friction and integrator: sub-mrad creep
    assert np.all(np.abs(tau) <= cfg.joint_array("peak_torque_nm"))
    # The first stop wins; a follow reference is ignored from now on.
    ctrl.brake(0)
    assert ctrl.mode is ControlMode.HOLDING


def test_category0_freezes_at_the_measured_position():
    cfg = load_config("config/planar2.yaml")
    ctrl = PidGravityController.from_config(cfg)
    zero = np.zeros(2)
    theta = np.array([0.1, 0.2])
    ctrl.brake(0)
    ctrl.update(np.array([1.0, 1.0]), np.array([2.0, 2.0]), theta, np.array([1.0, 1.0]), 1e-3)
    q_ref, qd_ref = ctrl.reference
    assert ctrl.mode is ControlMode.HOLDING
    np.testing.assert_array_equal(qd_ref, zero)
    assert np.abs(q_ref - theta).max() < 2e-3  # theta less the small gravity deflection


def test_unknown_stop_category_rejected():
    ctrl = PidGravityController.from_config(load_config("config/planar2.yaml"))
    with pytest.raises(ValueError):
        ctrl.brake(3)
