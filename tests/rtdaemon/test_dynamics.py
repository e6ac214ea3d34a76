"""The rigid-body terms: the paper's closed form for planar2, Property 1, and eq. 22."""

from pathlib import Path

import numpy as np
import pytest

from rtdaemon.config import load_config
from rtdaemon.core.dynamics import DynamicsError, RigidBodyModel, Terms, build_model

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.fixture(scope="module", params=["planar2", "dcra7"])
def model(request):
    cfg = load_config(CONFIG_DIR / f"{request.param}.yaml")
    return RigidBodyModel.from_config(cfg, Terms.ALL)


def test_planar2_matches_eq_33():
    cfg = load_config(CONFIG_DIR / "planar2.yaml")
    dyn = RigidBodyModel.from_config(cfg)
    m1, m2, l1, l2, g0 = 3.1, 2.1, 0.4, 0.4, 9.81
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.uniform(-3, 3, 2)
        qd = rng.uniform(-2, 2, 2)
        c2 = np.cos(q[1])
        m11 = (m1 + m2) * l1**2 + m2 * l2**2 + 2 * m2 * l1 * l2 * c2
        m12 = m2 * l2**2 + m2 * l1 * l2 * c2
        m22 = m2 * l2**2
        np.testing.assert_allclose(dyn.mass_matrix(q), [[m11, m12], [m12, m22]], atol=1e-5)
        c12 = m2 * l1 * l2 * np.sin(q[1])
        cq = np.array([-c12 * qd[1] * qd[0] - c12 * (qd[0] + qd[1]) * qd[1], c12 * qd[0] ** 2])
        np.testing.assert_allclose(dyn.coriolis_matrix(q, qd) @ qd, cq, atol=1e-9)
        # eq. 32 writes gravity loosely as m g; the full form for a vertical plane:
        grav = g0 * np.array(
            [
                (m1 + m2) * l1 * np.cos(q[0]) + m2 * l2 * np.cos(q[0] + q[1]),
                m2 * l2 * np.cos(q[0] + q[1]),
            ]
        )
        np.testing.assert_allclose(dyn.gravity(q), grav, atol=1e-9)


def test_property_1_mdot_is_c_plus_ct(model):
    rng = np.random.default_rng(7)
    h = 1e-6
    for _ in range(10):
        q = rng.uniform(-1.5, 1.5, model.n)
        qd = rng.uniform(-2, 2, model.n)
        m_dot = (model.mass_matrix(q + h * qd) - model.mass_matrix(q - h * qd)) / (2 * h)
        c = model.coriolis_matrix(q, qd)
        np.testing.assert_allclose(m_dot, c + c.T, atol=1e-6)
        # and so M_dot - 2C is skew-symmetric
        s = m_dot - 2 * c
        np.testing.assert_allclose(s, -s.T, atol=1e-6)


def test_step_fills_eq_22_and_inverse(model):
    rng = np.random.default_rng(11)
    q, qd, tau = (rng.uniform(-1, 1, model.n) for _ in range(3))
    model.step(q, qd, tau)
    m = model.mass_matrix(q)
    c = model.coriolis_matrix(q, qd)
    g = model.gravity(q)
    np.testing.assert_allclose(model.p, m @ qd, atol=1e-12)
    np.testing.assert_allclose(model.tau_p, tau + c.T @ qd - g, atol=1e-12)
    np.testing.assert_allclose(model.tau_a, tau - c @ qd - g, atol=1e-10)
    np.testing.assert_allclose(model.m_inv @ m, np.eye(model.n), atol=1e-9)


def test_generic_inverse_agrees(model):
    rng = np.random.default_rng(5)
    q, qd, tau = (rng.uniform(-1, 1, model.n) for _ in range(3))
    lapack = RigidBodyModel(model.model, Terms.ALL, inverse="lapack")
    model.step(q, qd, tau)
    lapack.step(q, qd, tau)
    np.testing.assert_allclose(lapack.m_inv, model.m_inv, atol=1e-9)


def test_step_writes_in_place(model):
    before = [id(a) for a in (model.p, model.tau_p, model.m_inv, model.tau_a)]
    model.step(np.zeros(model.n), np.ones(model.n), np.zeros(model.n))
    assert before == [id(a) for a in (model.p, model.tau_p, model.m_inv, model.tau_a)]


def test_urdf_joint_mismatch_is_reported(tmp_path):
    import dataclasses

    cfg = load_config(CONFIG_DIR / "planar2.yaml")
    swapped = dataclasses.replace(cfg, joints=tuple(reversed(cfg.joints)))
    with pytest.raises(DynamicsError, match="do not match"):
        RigidBodyModel.from_config(swapped)


def test_bad_urdf(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'/><joint")
    with pytest.raises(DynamicsError, match="cannot build"):
        build_model(bad)


def test_payload_adds_gravity_torque():
    cfg = load_config(CONFIG_DIR / "dcra7.yaml")
    q = np.zeros(7)
    q[1] = np.pi / 2  # arm horizontal
    bare = RigidBodyModel(build_model(cfg.urdf_path, cfg.robot.gravity_m_s2, 0.0))
    loaded = RigidBodyModel(build_model(cfg.urdf_path, cfg.robot.gravity_m_s2, 7.0))
    extra = abs(loaded.gravity(q)[1]) - abs(bare.gravity(q)[1])
    # 7 kg at the flange frame, 1.2 m from the shoulder axis
    assert extra == pytest.approx(7 * 9.81 * 1.2, rel=1e-6)


@pytest.mark.parametrize("name", ["planar2", "dcra7"])
def test_payload_frame_sits_at_the_flange_whatever_the_heap_held(name, monkeypatch):
    """The payload frame's placement is the flange's, read before ``addFrame`` grows
    ``model.frames``: a reference into the old storage read after it is whatever the freed
    memory then holds. The allocations here (every size up to 64 kB, filled, freed) overwrite
    that memory between the two frames, so such a read is seen every time, not by chance."""
    import rtdaemon.core.dynamics as dynamics

    orig = dynamics.payload_inertia

    def scribbling(payload):
        junk = [bytearray(b"\xa5" * size) for size in range(64, 65536, 64)]
        del junk
        return orig(payload)

    monkeypatch.setattr(dynamics, "payload_inertia", scribbling)
    cfg = load_config(CONFIG_DIR / f"{name}.yaml")
    for _ in range(3):
        model = dynamics.model_from_config(cfg)
        flange = model.frames[dynamics.flange_frame_id(model)].placement
        payload = model.frames[model.getFrameId(dynamics.PAYLOAD_FRAME)].placement
        assert np.array_equal(payload.homogeneous, flange.homogeneous)
