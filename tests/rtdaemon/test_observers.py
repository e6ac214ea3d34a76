"""Observers against theory.

Unit-mass plant with the exact model first (the observer sees ``p' = tau_p + tau_ext``), then
the planar2 rigid-body model with noise: the step and ramp responses of each observer against
its continuous-time transfer function, and the structural claims of the paper (decoupling,
RESO = MESO for constant M, residuals at the noise level in free motion).
"""

import types
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from rtdaemon.config import load_config
from rtdaemon.core.dynamics import RigidBodyModel, Terms, build_model
from rtdaemon.core.observers import GM, MESO, RESO, make_observer

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

# Continuous-time theory (tau_ext step and ramp through the observer's transfer function):
#   GM    K/(s+K):          ramp delay 1/K,  10-90 % rise ln(9)/K
#   RESO, MESO w^2/(s+w)^2:  ramp delay 2/w,  rise 3.3577/w
#   ESO   w^3/(s+w)^3:       ramp delay 3/w,  rise 4.2198/w
THEORY = {
    "GM": (1 / 45, np.log(9) / 45),
    "MESO": (2 / 200, 3.3577 / 200),
    "RESO": (2 / 200, 3.3577 / 200),
    "ESO": (3 / 200, 4.2198 / 200),
}


def _unit_mass_response(kind, period_s, profile, duration_s=0.6, discretization="exact"):
    """Residual of one observer on q'' = tau_ext (M = 1, no gravity), integrated exactly."""
    ob = make_observer(
        kind, 1, period_s, omega_o_rad_s=200.0, gm_gain_1_s=45.0, discretization=discretization
    )
    dyn = types.SimpleNamespace(
        p=np.zeros(1), tau_p=np.zeros(1), M=np.eye(1), m_inv=np.eye(1), tau_a=np.zeros(1)
    )
    n = int(round(duration_s / period_s))
    q = v = 0.0
    res, ext = np.zeros(n), np.zeros(n)
    for k in range(n):
        f = profile(k * period_s)
        dyn.p[0] = v
        res[k] = ob.step(dyn, np.array([q]), np.array([v]))[0]
        ext[k] = f
        q += v * period_s + 0.5 * f * period_s**2
        v += f * period_s
    return np.arange(n) * period_s, res, ext


def _crossing(t, x, level):
    i = int(np.argmax(x >= level))
    return t[i - 1] + (level - x[i - 1]) / (x[i] - x[i - 1]) * (t[i] - t[i - 1])


@pytest.mark.parametrize("kind", ["GM", "ESO", "RESO", "MESO"])
@pytest.mark.parametrize("period_s", [1e-3, 2.5e-4])
def test_step_and_ramp_match_theory(kind, period_s):
    delay_s, rise_s = THEORY[kind]
    t, r, _ = _unit_mass_response(kind, period_s, lambda t: 1.0 * (t >= 0.1))
    rise = _crossing(t, r, 0.9) - _crossing(t, r, 0.1)
    assert rise == pytest.approx(rise_s, abs=0.3e-3)
    assert r[-1] == pytest.approx(1.0, abs=1e-6)  # unit DC gain
    t, r, ext = _unit_mass_response(kind, period_s, lambda t: 10.0 * max(0.0, t - 0.1))
    delay = (ext[-1] - r[-1]) / 10.0
    # the sample-and-hold costs at most one period against continuous time
    assert delay_s - 0.1e-3 <= delay <= delay_s + period_s


@pytest.mark.parametrize("kind", ["GM", "MESO", "RESO", "ESO"])
def test_euler_is_close_but_faster_and_lower(kind):
    _, r_exact, _ = _unit_mass_response(kind, 1e-3, lambda t: 1.0 * (t >= 0.1))
    t, r_euler, _ = _unit_mass_response(
        kind, 1e-3, lambda t: 1.0 * (t >= 0.1), discretization="euler"
    )
    rise_exact = THEORY[kind][1]
    rise_euler = _crossing(t, r_euler, 0.9) - _crossing(t, r_euler, 0.1)
    # Euler's poles sit at 1 - wT < e^{-wT}: a faster, slightly different response at 1 kHz
    assert rise_euler < rise_exact
    assert rise_euler == pytest.approx(rise_exact, rel=0.12)
    assert r_euler[-1] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("kind", ["GM", "MESO", "RESO", "ESO"])
def test_discrete_poles_are_the_image_of_the_continuous_ones(kind):
    ob = make_observer(
        kind, 3, 1e-3, omega_o_rad_s=[100.0, 200.0, 300.0], gm_gain_1_s=[20.0, 45.0, 80.0]
    )
    w = np.array([20.0, 45.0, 80.0]) if kind == "GM" else np.array([100.0, 200.0, 300.0])
    poles = ob.discrete_poles()
    for j in range(3):
        np.testing.assert_allclose(poles[j], np.exp(-w[j] * 1e-3), atol=2e-4)


def test_constant_tau_p_leaves_no_residual():
    # The plain ZOH of the observer would leave K T / (1 - e^{-KT}) - 1 = 2.3 % of tau_p here.
    for kind in ("GM", "MESO"):
        ob = make_observer(kind, 1, 1e-3)
        dyn = types.SimpleNamespace(p=np.zeros(1), tau_p=np.full(1, 50.0))
        p = 0.0
        for _ in range(500):
            dyn.p[0] = p
            r = ob.step(dyn, None, None)[0]
            p += 50.0 * 1e-3
        assert abs(r) < 1e-9


def test_gains_are_pole_placement_eq_29():
    ob = MESO(2, 1e-3, [200.0, 50.0])
    np.testing.assert_allclose(ob.beta(0), [400.0, 40000.0])
    np.testing.assert_allclose(ob.beta(1), [100.0, 2500.0])


def test_bad_parameters_raise():
    with pytest.raises(ValueError, match="unknown observer"):
        make_observer("KALMAN", 2, 1e-3)
    with pytest.raises(ValueError, match="bandwidth"):
        MESO(2, 1e-3, [200.0, -1.0])
    with pytest.raises(ValueError, match="period_s"):
        GM(2, 0.0, 45.0)


# ------------------------------------------------------------------ rigid-body simulations


def _rigid_run(
    dyn_model: pin.Model,
    observers,
    duration_s,
    tau_ext_fn,
    period_s=1e-3,
    substeps=20,
    noise_rad=0.0,
    seed=0,
    q0=None,
):
    """A rigid arm under PD + gravity compensation; returns residual histories per observer.

    The torque the observers read is the applied joint torque (a perfect torque sensor); the
    measured q carries uniform noise and qd is differenced from it, as a drive does.
    """
    rng = np.random.default_rng(seed)
    data = dyn_model.createData()
    n = dyn_model.nv
    q = np.zeros(n) if q0 is None else q0.copy()
    qd = np.zeros(n)
    dyn = RigidBodyModel(dyn_model, Terms.ALL)
    steps = int(round(duration_s / period_s))
    hist = {ob.name: np.zeros((steps, n)) for ob in observers}
    ext = np.zeros((steps, n))
    q_meas_prev = q.copy()
    h = period_s / substeps
    for k in range(steps):
        t = k * period_s
        q_meas = q + rng.uniform(-noise_rad, noise_rad, n)
        qd_meas = (q_meas - q_meas_prev) / period_s if k else np.zeros(n)
        q_meas_prev = q_meas
        q_ref = 0.3 * np.sin(2 * np.pi * 0.5 * t) * np.ones(n)
        tau = (
            pin.computeGeneralizedGravity(dyn_model, data, q_meas)
            + 400.0 * (q_ref - q_meas)
            - 40.0 * qd_meas
        )
        dyn.step(q_meas, qd_meas, tau)
        for ob in observers:
            hist[ob.name][k] = ob.step(dyn, q_meas, qd_meas)
        ext[k] = tau_ext_fn(t)
        for i in range(substeps):  # RK4, torque held over the period
            te = tau_ext_fn(t + i * h)

            def f(qq, vv, te=te, tau=tau):
                return vv, pin.aba(dyn_model, data, qq, vv, tau + te).copy()

            k1q, k1v = f(q, qd)
            k2q, k2v = f(q + 0.5 * h * k1q, qd + 0.5 * h * k1v)
            k3q, k3v = f(q + 0.5 * h * k2q, qd + 0.5 * h * k2v)
            k4q, k4v = f(q + h * k3q, qd + h * k3v)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
    return hist, ext


@pytest.fixture(scope="module")
def planar2_model():
    cfg = load_config(CONFIG_DIR / "planar2.yaml")
    return build_model(cfg.urdf_path, cfg.robot.gravity_m_s2)


def test_free_motion_residuals_at_noise_level(planar2_model):
    """With the exact model and no contact, the residual is the observer's response to the
    measurement noise and nothing more.

    The noise floor is computed, not guessed: the same observer fed only with the momentum
    noise that differenced position noise makes (M(q0) (n_k - n_{k-1}) / T) and no motion.
    """
    noise = 2.75e-5
    obs = [make_observer(k, 2, 1e-3) for k in ("GM", "MESO")]
    hist, _ = _rigid_run(planar2_model, obs, 1.5, lambda t: np.zeros(2), noise_rad=noise)
    m0 = RigidBodyModel(planar2_model).mass_matrix(np.zeros(2))
    rng = np.random.default_rng(0)
    n_pos = rng.uniform(-noise, noise, (1501, 2))
    for name in ("GM", "MESO"):
        ob = make_observer(name, 2, 1e-3)
        dyn = types.SimpleNamespace(p=np.zeros(2), tau_p=np.zeros(2))
        floor = np.zeros((1500, 2))
        for k in range(1500):
            dyn.p[:] = m0 @ (n_pos[k + 1] - n_pos[k]) / 1e-3
            floor[k] = ob.step(dyn, None, None)
        rms = np.sqrt(np.mean(hist[name][200:] ** 2, axis=0))
        rms_floor = np.sqrt(np.mean(floor[200:] ** 2, axis=0))
        np.testing.assert_allclose(rms, rms_floor, rtol=0.35)
    # and MESO at w = 200 is quieter than GM at K = 45 on the same noise (the paper's claim
    # turned around: at equal noise MESO has the higher bandwidth)
    rms_gm = np.sqrt(np.mean(hist["GM"][200:] ** 2))
    rms_meso = np.sqrt(np.mean(hist["MESO"][200:] ** 2))
    assert rms_meso < rms_gm
    # without noise only the sampling of a moving arm is left: T/2 |d tau_p / dt|, with
    # |d tau_p/dt| up to ~100 Nm/s in this motion: 0.05 Nm; bound 0.1 Nm
    obs = [make_observer(k, 2, 1e-3) for k in ("GM", "MESO")]
    hist, _ = _rigid_run(planar2_model, obs, 1.0, lambda t: np.zeros(2), noise_rad=0.0)
    for name in ("GM", "MESO"):
        assert np.max(np.abs(hist[name][100:])) < 0.1


def _step_leak(model, kind, period_s):
    """Joint 1's residual change after a 10 Nm step on joint 2 at t = 0.4 s."""
    ob = make_observer(kind, 2, period_s)
    hist, _ = _rigid_run(
        model,
        [ob],
        1.0,
        lambda t: np.array([0.0, 10.0 if t >= 0.4 else 0.0]),
        period_s=period_s,
        substeps=int(round(period_s / 5e-5)),
    )
    r = hist[kind]
    k = int(round(0.4 / period_s))
    return np.max(np.abs(r[k:, 0] - r[k - 1, 0])), r[-1, 1]


@pytest.mark.parametrize("kind", ["GM", "ESO", "RESO", "MESO"])
def test_decoupling_torque_on_one_joint_stays_off_the_other(planar2_model, kind):
    """A 10 Nm step on joint 2 only moves joint 1's residual by less than 2 % of it, and what
    leaks is sampling error: it shrinks when the rate goes from 1 kHz to 4 kHz.

    Bound: with the exact model the observers are decoupled by construction (eq. 31); what
    leaks is the sampling error of the inputs (M, C and g change within a period as the arm
    moves), of order T/2 |d tau_p/dt|: the step jerks joint 2 at ~30 rad/s^2, which moves
    joint 1's inputs by some 100 Nm/s for a few ms: ~0.05-0.12 Nm at 1 kHz. 0.2 Nm is 2 %.
    """
    leak_1k, final_1k = _step_leak(planar2_model, kind, 1e-3)
    assert leak_1k < 0.2
    assert final_1k == pytest.approx(10.0, abs=0.2)
    leak_4k, _ = _step_leak(planar2_model, kind, 2.5e-4)
    # ESO's small leak (0.02 Nm) is not a sampling effect and stays; the others shrink ~4x
    assert leak_4k < max(0.5 * leak_1k, 0.03)


def test_reso_and_meso_agree_when_m_is_constant(tmp_path):
    """One revolute joint: M is constant, so eq. 16 times M is eq. 24 and the residuals agree."""
    urdf = tmp_path / "pendulum.urdf"
    urdf.write_text("""<robot name="pendulum"><link name="base"/>
      <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
        <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="100" velocity="5"/></joint>
      <link name="l1"><inertial><origin xyz="0.5 0 0"/><mass value="2.0"/>
        <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
    </robot>""")
    model = build_model(urdf, (0.0, -9.81, 0.0))
    obs = [RESO(1, 1e-3, 200.0), MESO(1, 1e-3, 200.0)]
    hist, _ = _rigid_run(
        model,
        obs,
        1.0,
        lambda t: np.array([3.0 * np.sin(8 * t) if t > 0.3 else 0.0]),
        noise_rad=2.75e-5,
    )
    np.testing.assert_allclose(hist["RESO"], hist["MESO"], atol=1e-9)


def test_reso_and_meso_differ_when_m_varies(planar2_model):
    """The converse, so the test above can fail: planar2's M depends on q2."""
    obs = [make_observer(k, 2, 1e-3) for k in ("RESO", "MESO")]
    hist, _ = _rigid_run(
        planar2_model, obs, 1.0, lambda t: np.array([5.0 if t > 0.3 else 0.0, 0.0])
    )
    assert np.max(np.abs(hist["RESO"] - hist["MESO"])) > 1e-4
