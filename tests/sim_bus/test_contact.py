"""Contacts: the force law, tau_ext = J^T F by virtual work, the prescribed profiles."""

from __future__ import annotations

import numpy as np
import pytest

from rtdaemon.config import load_config
from sim_bus.contact import ContactError, ContactModel, ObstacleSpec, ProfileSpec, profile_value_nm
from sim_bus.plant import FlexibleJointPlant

CFG = load_config("config/dcra7.yaml")
Q = np.array([0.3, 0.6, -0.2, 1.1, 0.4, -0.7, 0.2])


@pytest.fixture(scope="module")
def model():
    return FlexibleJointPlant.from_config(CFG).model


def _plane(**kw):
    base = dict(
        kind="obstacle",
        name="wall",
        link="flange",
        point_m=(0.0, 0.0, 0.0),
        shape="plane",
        position_m=(0.0, 0.0, 0.0),
        normal=(0.0, 0.0, 1.0),
        stiffness_n_m=10000.0,
        damping_ns_m=100.0,
    )
    base.update(kw)
    return ObstacleSpec(**base)


def _contacts(model, *specs, period_s=1e-3):
    return ContactModel(model, list(specs), period_s=period_s, substep_s=5e-5)


def _at_gap(model, gap_m, **kw):
    """A plane whose surface is gap_m below the flange at Q (negative: penetrating)."""
    probe = _contacts(model, _plane())
    p = probe.point_position_m(0, Q)
    return _contacts(model, _plane(position_m=tuple(p - np.array([0, 0, gap_m])), **kw))


def test_no_force_outside_and_spring_force_inside(model):
    qd = np.zeros(7)
    c = _at_gap(model, 0.002)
    c.end_cycle(0.0, Q, qd, stepped=True)
    assert not c.active[0] and c.force_n[0] == 0.0 and not c.tau_ext_nm.any()
    c = _at_gap(model, -0.003)
    c.end_cycle(0.0, Q, qd, stepped=True)
    assert c.active[0]
    assert c.penetration_m[0] == pytest.approx(0.003)
    assert c.force_n[0] == pytest.approx(10000.0 * 0.003)


def test_damper_never_pulls(model):
    c = _at_gap(model, -0.001, damping_ns_m=1000.0)
    jac = c.point_jacobian(0, Q)
    # Withdraw fast along +z (out of the plane): k delta = 10 N, c delta' = -1000 * 0.1 = -100 N.
    qd = np.linalg.pinv(jac) @ np.array([0.0, 0.0, 0.1])
    c.end_cycle(0.0, Q, qd, stepped=True)
    assert c.active[0] and c.force_n[0] == 0.0
    assert not c.tau_ext_nm.any()
    # Approaching instead: the damper adds to the spring.
    c.end_cycle(0.0, Q, -qd, stepped=True)
    assert c.force_n[0] == pytest.approx(10.0 + 100.0, rel=1e-6)


def test_force_pushes_out_along_the_normal(model):
    c = _at_gap(model, -0.002, damping_ns_m=0.0)
    c.end_cycle(0.0, Q, np.zeros(7), stepped=True)
    jac = c.point_jacobian(0, Q)
    np.testing.assert_allclose(c.tau_ext_nm, jac.T @ np.array([0.0, 0.0, 20.0]), atol=1e-12)


def test_tau_ext_is_virtual_work_of_the_force(model):
    # tau . dq = F . dp for a small joint displacement: finite difference of the point.
    c = _at_gap(model, -0.004, damping_ns_m=0.0)
    c.end_cycle(0.0, Q, np.zeros(7), stepped=True)
    force = np.array([0.0, 0.0, c.force_n[0]])
    eps = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        dp = (c.point_position_m(0, Q + dq) - c.point_position_m(0, Q - dq)) / (2 * eps)
        assert c.tau_ext_nm[j] == pytest.approx(force @ dp, abs=1e-6)


def test_sphere_pushes_radially(model):
    probe = _contacts(model, _plane())
    p = probe.point_position_m(0, Q)
    centre = p + np.array([0.1, 0.0, 0.0])
    c = _contacts(
        model,
        ObstacleSpec(
            kind="obstacle",
            link="flange",
            point_m=(0, 0, 0),
            shape="sphere",
            position_m=tuple(centre),
            radius_m=0.105,
            stiffness_n_m=1000.0,
        ),
    )
    c.end_cycle(0.0, Q, np.zeros(7), stepped=True)
    assert c.force_n[0] == pytest.approx(5.0)
    np.testing.assert_allclose(
        c.tau_ext_nm, c.point_jacobian(0, Q).T @ np.array([-5.0, 0, 0]), atol=1e-9
    )


def test_mounted_body_takes_the_impulse_and_moves_away(model):
    # A free body (no mount) hit by the arm: its momentum equals the contact impulse, and it
    # moves only along the push direction (the contact never pulls).
    plant = FlexibleJointPlant.from_config(CFG, Q)
    probe = _contacts(model, _plane())
    col = probe.point_jacobian(0, Q)[:, 3]
    ahead = -col / np.linalg.norm(col)  # the flange's direction of motion as q4 decreases
    p = probe.point_position_m(0, Q) + 0.0005 * ahead
    c = _contacts(
        model,
        _plane(position_m=tuple(p), normal=tuple(-ahead), body_mass_kg=2.0, damping_ns_m=50.0),
        period_s=1e-4,
    )
    tau_m = plant.gravity_nm(plant.q) + np.array([0, 0, 0, -30.0, 0, 0, 0])
    impulse = 0.0
    for _ in range(400):
        fn = c.begin_cycle(plant.t_s, plant.q, plant.qd)
        plant.advance(tau_m, 1e-4, fn)
        c.end_cycle(plant.t_s, plant.q, plant.qd, stepped=fn is not None)
        impulse += c.force_n[0] * 1e-4
    _, v = c.body_state(0)
    assert impulse > 0.01, "the arm must have pushed the body"
    speed = float(v @ ahead)
    np.testing.assert_allclose(v, speed * ahead, atol=1e-9)
    assert 2.0 * speed == pytest.approx(impulse, rel=0.03)


def test_profiles_shapes():
    def p(kind, **kw):
        return ProfileSpec(kind=kind, joint=1, start_s=1.0, end_s=3.0, amplitude_nm=4.0, **kw)

    step, ramp = p("step"), p("ramp")
    square, tri = p("square", period_s=1.0), p("triangle", period_s=1.0)
    assert [profile_value_nm(step, t) for t in (0.99, 1.0, 2.99, 3.0)] == [0, 4, 4, 0]
    assert [profile_value_nm(ramp, t) for t in (1.0, 2.0, 2.5, 3.0)] == [0, 2, 3, 0]
    assert [profile_value_nm(square, t) for t in (1.0, 1.49, 1.5, 2.0, 2.6)] == [4, 4, 0, 4, 0]
    assert [profile_value_nm(tri, t) for t in (1.0, 1.25, 1.5, 1.75, 2.25)] == [0, 2, 4, 2, 2]


def test_profiles_add_on_their_joint_and_skip_outside_their_window(model):
    c = _contacts(
        model,
        ProfileSpec(kind="step", joint=3, start_s=0.5, end_s=1.0, amplitude_nm=2.0),
        ProfileSpec(kind="step", joint=3, start_s=0.0, end_s=2.0, amplitude_nm=1.0),
    )
    q = np.zeros(7)
    c.end_cycle(0.7, q, q, stepped=True)
    np.testing.assert_allclose(c.tau_ext_nm, [0, 0, 3.0, 0, 0, 0, 0])
    c2 = _contacts(
        model, ProfileSpec(kind="step", joint=3, start_s=0.5, end_s=1.0, amplitude_nm=2.0)
    )
    assert c2.begin_cycle(0.2, q, q) is None
    assert c2.begin_cycle(0.4995, q, q) is c2


def test_unknown_link_named(model):
    with pytest.raises(ContactError, match=r"contacts\[0\]\.link.*'wrist'"):
        _contacts(model, _plane(link="wrist"))
