"""The flexible-joint plant: energy bookkeeping, equilibrium, stage callbacks, convergence."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from rtdaemon.config import load_config
from sim_bus.plant import FlexibleJointPlant

CONFIGS = ["config/planar2.yaml", "config/dcra7.yaml"]
POSES = {"planar2": np.array([0.3, 0.4]), "dcra7": np.array([0.3, 0.6, -0.2, 1.1, 0.4, -0.7, 0.2])}


def _cfg(path):
    return load_config(path)


def _lossless(cfg, substep_s=None):
    """The config's arm with D and friction removed: a conservative system."""
    p = FlexibleJointPlant.from_config(cfg)
    return FlexibleJointPlant(
        p.model,
        stiffness_nm_rad=p.K,
        motor_inertia_kgm2=p.B,
        motor_damping_nms_rad=np.zeros(p.n),
        substep_s=substep_s or cfg.sim.substep_s,
    )


@pytest.mark.parametrize("path", CONFIGS)
def test_energy_conserved_without_losses_or_inputs(path):
    cfg = _cfg(path)
    plant = _lossless(cfg)
    plant.reset_to_equilibrium(POSES[cfg.robot.name])
    zero = np.zeros(plant.n)
    e0 = plant.energy_j()
    drift = speed = 0.0
    # Motor torque off: the arm falls from its equilibrium and every mode swings for 2 s.
    for _ in range(2000):
        plant.advance(zero, 1e-3)
        drift = max(drift, abs(plant.energy_j() - e0))
        speed = max(speed, np.abs(plant.qd).max())
    assert speed > 1.0, "the test must actually move the arm"
    assert drift < 1e-7, f"energy drift {drift:.3e} J"


def test_constant_external_torque_does_its_work():
    # A constant tau_ext = c is conservative with potential -c.q: E - c.q stays constant.
    cfg = _cfg("config/planar2.yaml")
    plant = _lossless(cfg)
    plant.reset_to_equilibrium(POSES["planar2"])
    c = np.array([5.0, -3.0])
    zero = np.zeros(2)
    invariant0 = plant.energy_j() - c @ plant.q
    worst = 0.0
    for _ in range(1000):
        plant.advance(zero, 1e-3, lambda t, q, qd: c)
        worst = max(worst, abs(plant.energy_j() - c @ plant.q - invariant0))
    assert worst < 1e-7


def test_energy_decreases_with_damping_and_friction():
    cfg = _cfg("config/dcra7.yaml")  # has D, Coulomb and viscous friction
    plant = FlexibleJointPlant.from_config(cfg, q0=POSES["dcra7"])
    zero = np.zeros(plant.n)
    energies = [plant.energy_j()]
    for _ in range(500):
        plant.advance(zero, 1e-3)
        energies.append(plant.energy_j())
    e = np.array(energies)
    assert np.all(np.diff(e) <= 1e-9), f"energy rose by {np.diff(e).max():.3e} J"
    assert e[0] - e[-1] > 0.1


@pytest.mark.parametrize("path", CONFIGS)
def test_static_equilibrium_holds_still(path):
    cfg = _cfg(path)
    q0 = POSES[cfg.robot.name]
    plant = FlexibleJointPlant.from_config(cfg, q0=q0)
    np.testing.assert_allclose(plant.joint_torque_nm, plant.gravity_nm(q0), atol=1e-9)
    hold = plant.gravity_nm(q0)
    for _ in range(500):
        plant.advance(hold, 1e-3)
    assert plant.t_s == pytest.approx(0.5)
    np.testing.assert_allclose(plant.q, q0, atol=1e-9)
    np.testing.assert_allclose(plant.qd, 0.0, atol=1e-8)
    np.testing.assert_allclose(plant.thetad, 0.0, atol=1e-8)


def test_callback_sees_every_rk_stage():
    cfg = _cfg("config/planar2.yaml")
    plant = FlexibleJointPlant.from_config(cfg, q0=POSES["planar2"])
    seen = []

    def tau_ext(t, q, qd):
        seen.append((t, q.copy()))
        return np.zeros(2)

    tau = plant.gravity_nm(plant.q) + 50.0  # push, so the stage states differ
    plant.advance(tau, 1e-3, tau_ext)
    h = cfg.sim.substep_s
    steps = round(1e-3 / h)
    assert len(seen) == 4 * steps
    times = np.array([t for t, _ in seen]).reshape(steps, 4)
    np.testing.assert_allclose(times[:, 1] - times[:, 0], h / 2, rtol=1e-9)
    np.testing.assert_allclose(times[:, 3] - times[:, 0], h, rtol=1e-9)
    # Stage 2 and 3 share a time but not a state: the callback gets the stage's own q.
    assert not np.array_equal(seen[5][1], seen[6][1])


def test_advance_hits_the_duration_exactly():
    cfg = _cfg("config/planar2.yaml")
    plant = FlexibleJointPlant.from_config(cfg)
    plant.advance(plant.gravity_nm(plant.q), 0.00033)  # not a multiple of the sub-step
    assert plant.t_s == pytest.approx(0.00033, abs=1e-15)
    plant.advance(plant.gravity_nm(plant.q), 0.0)
    assert plant.t_s == pytest.approx(0.00033, abs=1e-15)


def _linear_modes_rad_s(plant, q):
    """Eigen-frequencies of the coupled link/motor system linearized about rest at q."""
    n = plant.n
    M = pin.crba(plant.model, plant.data, q).copy()
    M = np.triu(M) + np.triu(M, 1).T
    dg = pin.computeGeneralizedGravityDerivatives(plant.model, plant.data, q).copy()
    K = np.diag(plant.K)
    mass = np.block([[M, np.zeros((n, n))], [np.zeros((n, n)), np.diag(plant.B)]])
    stiff = np.block([[K + dg, -K], [-K, K]])
    w2 = np.linalg.eigvals(np.linalg.solve(mass, stiff)).real
    return np.sort(np.sqrt(np.abs(w2)))


@pytest.mark.parametrize(
    "path,expected_rad_s",
    [("config/planar2.yaml", (400.0, 600.0)), ("config/dcra7.yaml", (3500.0, 6000.0))],
)
def test_stiffest_mode_is_well_inside_rk4_accuracy(path, expected_rad_s):
    cfg = _cfg(path)
    plant = FlexibleJointPlant.from_config(cfg)
    top = max(_linear_modes_rad_s(plant, q)[-1] for q in (np.zeros(plant.n), POSES[cfg.robot.name]))
    lo, hi = expected_rad_s
    assert lo < top < hi
    # RK4 is stable to omega h < 2.83; the default is chosen for accuracy, far inside.
    assert top * cfg.sim.substep_s < 0.3


def _hard_motion(cfg, substep_s, duration_s=0.5):
    """Open-loop bang-bang at 80 % of peak torque, switching every 0.1 s: the hardest
    motion the drives can make, exciting every spring mode."""
    plant = FlexibleJointPlant.from_config(cfg, q0=POSES[cfg.robot.name])
    plant.substep_s = substep_s
    peak = cfg.joint_array("peak_torque_nm")
    g0 = plant.gravity_nm(plant.q)
    for k in range(round(duration_s / 1e-3)):
        sign = 1.0 if (k // 100) % 2 == 0 else -1.0
        plant.advance(np.clip(g0 + sign * 0.8 * peak, -peak, peak), 1e-3)
    return plant.q.copy(), plant.joint_torque_nm


@pytest.mark.parametrize(
    "path,q_tol_rad,tau_tol_nm",
    [("config/planar2.yaml", 1e-8, 1e-3), ("config/dcra7.yaml", 2e-5, 5e-3)],
)
def test_halving_the_substep_changes_little(path, q_tol_rad, tau_tol_nm):
    cfg = _cfg(path)
    h = cfg.sim.substep_s
    q1, tau1 = _hard_motion(cfg, h)
    q2, tau2 = _hard_motion(cfg, h / 2)
    assert np.abs(q1 - q2).max() < q_tol_rad
    assert np.abs(tau1 - tau2).max() < tau_tol_nm


def test_rk4_converges_at_fourth_order():
    cfg = _cfg("config/planar2.yaml")
    h = cfg.sim.substep_s
    _, t1 = _hard_motion(cfg, 2 * h)
    _, t2 = _hard_motion(cfg, h)
    _, t4 = _hard_motion(cfg, h / 2)
    ratio = np.abs(t1 - t2).max() / np.abs(t2 - t4).max()
    assert 10.0 < ratio < 25.0  # 2^4 = 16 in the asymptotic range
