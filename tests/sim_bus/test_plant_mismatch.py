"""The "true robot" of a scenario's ``plant:`` section: schema, model errors, payload, link
friction, sensor errors, lost frames, ground truth, the shipped as-built arm."""

from __future__ import annotations

import copy
import math

import can
import numpy as np
import pinocchio as pin
import pytest
import yaml

from drivers import default_codec
from rtdaemon.config import SHIPPED_CONFIG_DIR, ConfigError, load_config
from sim_bus.node import PAYLOAD_PERIOD_S, SimNode
from sim_bus.plant import COULOMB_SMOOTHING_RAD_S, FlexibleJointPlant, LinkFriction
from sim_bus.plant_spec import build_plant_spec
from sim_bus.scenario import load_scenario, scenario_from_mapping
from sim_bus.sensors import JointSensors
from sim_bus.true_arm import TrueArm

CFG = load_config("config/dcra7.yaml")
PLANAR = load_config("config/planar2.yaml")
Q = np.radians([-30.0, 34.95, 10.0, 40.0, 20.0, -30.0, 15.0])

#: at rest at Q, nothing moves (the plant's truths are judged without controller motion)
STILL = {
    "name": "still",
    "description": "at rest",
    "duration_s": 0.3,
    "initial_q_deg": [float(v) for v in np.degrees(Q)],
    "obey_stop": True,
    "expect": {"detect": False},
}


def scenario(plant=None, **extra):
    data = copy.deepcopy(STILL)
    data.update(extra)
    if plant is not None:
        data["plant"] = plant
    return scenario_from_mapping(data, CFG, source_path="test.yaml")


def spec(plant):
    return build_plant_spec(
        plant, n_joints=CFG.n_joints, robot_name=CFG.robot.name, source_path="test.yaml"
    )


def urdf_model():
    """The URDF as Pinocchio reads it, built here independently of sim_bus and rtdaemon."""
    model = pin.buildModelFromUrdf(str(CFG.urdf_path))
    model.gravity.linear = np.array(CFG.robot.gravity_m_s2)
    return model


# ------------------------------------------------------------------ schema


@pytest.mark.parametrize(
    ("plant", "key", "words"),
    [
        ({"payload": {"mas_kg": 1.0}}, "plant.payload.mas_kg", "unknown key"),
        ({"payload": {"mass_kg": "1"}}, "plant.payload.mass_kg", "must be a number"),
        ({"payload": {"mass_kg": 60.0}}, "plant.payload.mass_kg", "<= 50"),
        ({"payload": {"mass_kg": 1.0, "com_m": [0, 0]}}, "plant.payload.com_m", "3 values"),
        (
            {"payload": {"mass_kg": 1.0, "inertia_kgm2": [1.0, 0.1, 0.1]}},
            "plant.payload.inertia_kgm2",
            "triangle",
        ),
        (
            {
                "payload": {
                    "changes": [{"at_s": 2.0, "mass_kg": 1.0}, {"at_s": 1.0, "mass_kg": 0.0}]
                }
            },
            "plant.payload.changes[1].at_s",
            "after the previous",
        ),
        (
            {"payload": {"changes": [{"mass_kg": 1.0}]}},
            "plant.payload.changes[0].at_s",
            "missing required key",
        ),
        ({"link_mass_scale": [1.0, 1.0]}, "plant.link_mass_scale", "one value per joint"),
        ({"link_mass_scale": 0.5}, "plant.link_mass_scale[0]", "> 0.5"),
        ({"link_inertia_scale": True}, "plant.link_inertia_scale[0]", "must be a number"),
        ({"link_com_offset_m": 0.2}, "plant.link_com_offset_m", "[-0.1, 0.1]"),
        (
            {"link_com_offset_m": [[0, 0, 0]] * 6 + [[0, 0]]},
            "plant.link_com_offset_m[6]",
            "[x, y, z]",
        ),
        ({"friction": {"coulomb_nm": -1.0}}, "plant.friction.coulomb_nm[0]", ">= 0"),
        (
            {"friction": {"stribeck_velocity_rad_s": 0.0}},
            "plant.friction.stribeck_velocity_rad_s[0]",
            "> 0",
        ),
        ({"friction": {"load_coefficient": 0.5}}, "plant.friction.load_coefficient[0]", "<= 0.2"),
        ({"torque_sensor": {"gain_error": 0.2}}, "plant.torque_sensor.gain_error[0]", "<= 0.1"),
        ({"torque_sensor": {"noise": 0.1}}, "plant.torque_sensor.noise", "unknown key"),
        ({"encoder": {"counts_per_rev": 1.5}}, "plant.encoder.counts_per_rev", "integer"),
        ({"lost_frames": {"probability": 0.9}}, "plant.lost_frames.probability", "<= 0.5"),
        ({"base": "nowhere.yaml"}, "plant.base", "not found"),
        ({"bogus": 1}, "plant.bogus", "unknown key"),
        ([], "plant", "mapping"),
    ],
)
def test_schema_errors_name_file_and_key(plant, key, words):
    with pytest.raises(ConfigError) as err:
        scenario(plant)
    msg = str(err.value)
    assert "test.yaml" in msg and key in msg and words in msg, msg


def test_a_bad_base_file_is_named_with_its_own_key(tmp_path):
    base = tmp_path / "arm.yaml"
    base.write_text("friction: {coulomb_nm: [1, 2]}\n")
    sc_file = tmp_path / "sc.yaml"
    sc_file.write_text(yaml.safe_dump({**STILL, "plant": {"base": "arm.yaml"}}))
    with pytest.raises(ConfigError) as err:
        load_scenario(sc_file, CFG)
    assert str(base) in str(err.value) and "friction.coulomb_nm" in str(err.value)


def test_keys_override_the_base_and_mappings_merge(tmp_path):
    (tmp_path / "arm.yaml").write_text(
        "link_mass_scale: 1.1\nfriction: {coulomb_nm: 2.0, viscous_nms_rad: 0.5}\n"
    )
    s = build_plant_spec(
        {"base": "arm.yaml", "friction": {"coulomb_nm": 1.0}},
        n_joints=7,
        robot_name="dcra7",
        source_path=str(tmp_path / "s.yaml"),
    )
    assert s.link_mass_scale == (1.1,) * 7
    assert s.friction.coulomb_nm == (1.0,) * 7 and s.friction.viscous_nms_rad == (0.5,) * 7


def test_no_plant_section_is_the_exact_arm():
    node = SimNode(CFG, scenario(), None)
    assert node.scenario.plant is None and node.arm is None
    assert node.plant.link_friction is None
    exact = urdf_model()
    for j in range(1, exact.njoints):
        assert node.plant.model.inertias[j] == exact.inertias[j]


# ------------------------------------------------------------------ model errors, payload


def _point_jacobian(model, data, q, frame, com_local):
    """The 3 x n Jacobian of a point fixed in ``frame`` (world-aligned), from the frame's."""
    pin.framesForwardKinematics(model, data, q)
    J = pin.computeFrameJacobian(model, data, q, frame, pin.LOCAL_WORLD_ALIGNED)
    r = data.oMf[frame].rotation @ np.asarray(com_local)
    return J[:3] - pin.skew(r) @ J[3:]


@pytest.mark.parametrize("com_m", [[0.0, 0.0, 0.0], [0.02, -0.03, 0.08]])
def test_payload_adds_exactly_jt_m_g(com_m):
    m = 2.5
    arm = TrueArm(CFG, spec({"payload": {"mass_kg": m, "com_m": com_m}}))
    data = arm.model.createData()
    g_true = pin.computeGeneralizedGravity(arm.model, data, Q).copy()
    exact = urdf_model()
    ed = exact.createData()
    g0 = pin.computeGeneralizedGravity(exact, ed, Q)
    flange = exact.getFrameId("flange")
    Jp = _point_jacobian(exact, ed, Q, flange, com_m)
    gravity = np.array(CFG.robot.gravity_m_s2)
    expected = g0 - Jp.T @ (m * gravity)  # holding torque: g(q) = -J^T F_gravity
    np.testing.assert_allclose(g_true, expected, rtol=0, atol=1e-10)
    assert abs(expected[1] - g0[1]) > 5.0  # the payload matters on J2 here


def test_link_mass_scale_scales_gravity():
    exact = urdf_model()
    g0 = pin.computeGeneralizedGravity(exact, exact.createData(), Q).copy()
    arm = TrueArm(CFG, spec({"link_mass_scale": 1.1}))
    g = pin.computeGeneralizedGravity(arm.model, arm.model.createData(), Q)
    np.testing.assert_allclose(g, 1.1 * g0, rtol=1e-12, atol=1e-12)
    # one link only: the difference is that link's extra mass at its CoM, J_c^T (0.5 m) g
    arm4 = TrueArm(CFG, spec({"link_mass_scale": [1, 1, 1, 1.5, 1, 1, 1]}))
    g4 = pin.computeGeneralizedGravity(arm4.model, arm4.model.createData(), Q)
    ed = exact.createData()
    link4 = exact.getFrameId("link4")
    Jc = _point_jacobian(exact, ed, Q, link4, exact.inertias[4].lever)
    m4 = exact.inertias[4].mass
    expected = g0 - Jc.T @ (0.5 * m4 * np.array(CFG.robot.gravity_m_s2))
    np.testing.assert_allclose(g4, expected, rtol=0, atol=1e-10)


def test_com_offset_and_inertia_scale_change_the_links():
    off = [[0.0, 0.0, 0.0]] * 6 + [[0.01, 0.0, -0.02]]
    arm = TrueArm(CFG, spec({"link_com_offset_m": off, "link_inertia_scale": 1.2}))
    exact = urdf_model()
    got, ref = arm.model.inertias[7], exact.inertias[7]
    np.testing.assert_allclose(got.lever, ref.lever + np.array(off[6]), atol=1e-15)
    np.testing.assert_allclose(got.inertia, 1.2 * ref.inertia, rtol=1e-12)
    assert got.mass == ref.mass


def test_payload_changes_at_run_time_in_place():
    plant = {
        "payload": {
            "mass_kg": 0.0,
            "changes": [
                {"at_s": 0.050, "mass_kg": 3.0, "com_m": [0, 0, 0.05]},
                {"at_s": 0.120, "mass_kg": 0.0},
            ],
        }
    }
    node = SimNode(CFG, scenario(plant), None)
    data = node.plant.data
    node.run_cycles(200)
    tr = node.truth_arrays()
    mass = tr["payload_mass_kg"]
    # truth index k is the state after cycle k (t = (k+1) T); the change applies in the cycle
    # that starts at or after at_s
    assert np.all(mass[:50] == 0.0) and np.all(mass[50:120] == 3.0) and np.all(mass[120:] == 0.0)
    assert node.plant.data is data  # nothing rebuilt
    exact = urdf_model()
    for j in range(1, exact.njoints):
        assert node.plant.model.inertias[j] == exact.inertias[j]  # put down: back to the URDF


def test_controller_holds_a_payload_it_does_not_know():
    # 3 kg the controller's model lacks: its integrator takes the gravity error, so the motors
    # settle on their reference; the link then sits off its reference by the spring's extra
    # deflection under the unknown load, (g_true - g_model) / K: what a motor-side controller
    # cannot see (0.46 mrad on J2 here, 0.3 mm at the TCP).
    # The wrist (Ki / Kp = 5 /s, coupled to the sagging shoulder) settles more slowly: its
    # motors are within 0.2 mrad after 3 s and keep closing in.
    node = SimNode(CFG, scenario({"payload": {"mass_kg": 3.0}}, duration_s=3.0), None)
    ctrl = node.controller
    assert ctrl.model.inertias[7].mass == pytest.approx(urdf_model().inertias[7].mass)
    node.run_cycles(3000)
    K = node.plant.K
    g_model = pin.computeGeneralizedGravity(ctrl.model, ctrl.model.createData(), Q)
    theta_d = Q + g_model / K
    motor_err = np.abs(node.plant.theta - theta_d)
    assert motor_err[:4].max() < 2e-6 and motor_err.max() < 2e-4, motor_err  # rad
    sag = (node.plant.gravity_nm(node.plant.q) - g_model) / K
    np.testing.assert_allclose((Q - node.plant.q)[:4], sag[:4], atol=2e-6)
    assert abs(sag[1]) > 3e-4  # the unknown payload's deflection is really there
    assert np.abs(Q - node.plant.q).max() < 1e-3


# ------------------------------------------------------------------ link friction


def _friction(**kw):
    n = 7
    base = dict(
        coulomb_nm=np.zeros(n),
        viscous_nms_rad=np.zeros(n),
        stribeck_nm=np.zeros(n),
        stribeck_velocity_rad_s=np.full(n, 0.05),
        load_coefficient=np.zeros(n),
    )
    base.update({k: np.full(n, v) for k, v in kw.items()})
    return LinkFriction(**base)


def test_friction_formula_and_sign():
    f = _friction(
        coulomb_nm=1.0,
        viscous_nms_rad=0.5,
        stribeck_nm=0.3,
        stribeck_velocity_rad_s=0.05,
        load_coefficient=0.01,
    )
    qd = np.array([-1.0, -0.05, -1e-3, 0.0, 1e-3, 0.05, 1.0])
    tau = np.array([100.0, -50.0, 0.0, 20.0, -20.0, 0.0, 10.0])
    got = f.torque_nm(qd, tau)
    level = 1.0 + 0.3 * np.exp(-((qd / 0.05) ** 2)) + 0.01 * np.abs(tau)
    want = level * np.tanh(qd / COULOMB_SMOOTHING_RAD_S) + 0.5 * qd
    np.testing.assert_allclose(got, want, rtol=1e-14)
    assert np.all(got * qd >= 0.0) and got[3] == 0.0  # it opposes motion, dissipates
    # at 1 rad/s the full level plus the viscous part; the load part grows with |tau|
    assert got[6] == pytest.approx(1.0 + 0.3 * math.exp(-400) + 0.1 + 0.5, rel=1e-9)


def _free_plant(link_friction):
    """planar2, no motor-side losses: only the link friction takes energy out."""
    model = pin.buildModelFromUrdf(str(PLANAR.urdf_path))
    model.gravity.linear = np.array(PLANAR.robot.gravity_m_s2)
    p = FlexibleJointPlant(
        model,
        stiffness_nm_rad=PLANAR.joint_array("stiffness_nm_rad"),
        motor_inertia_kgm2=PLANAR.joint_array("motor_inertia_kgm2"),
        motor_damping_nms_rad=np.zeros(2),
        substep_s=1e-4,
        link_friction=link_friction,
    )
    p.reset_to_equilibrium(np.array([0.3, -0.4]))
    p.set_state(p.q, np.array([1.5, -2.0]), p.theta, np.array([1.5, -2.0]))
    return p


def test_link_friction_dissipates_the_work_it_does():
    # No motor-side losses: dE/dt = tau_m . thetad - tau_f . qd, so the energy's change is
    # the motor's work less the friction's, which is positive (dissipated).
    f = LinkFriction(*(np.full(2, v) for v in (0.8, 0.2, 0.3, 0.05, 0.01)))
    p = _free_plant(f)
    tau_m = p.gravity_nm(np.array([0.3, -0.4]))
    e0 = p.energy_j()
    h = 2e-5
    w_f = w_m = 0.0
    prev_f, prev_m = float(np.dot(p.link_friction_nm(), p.qd)), float(np.dot(tau_m, p.thetad))
    for _ in range(10000):
        p.advance(tau_m, h)
        pf, pm = float(np.dot(p.link_friction_nm(), p.qd)), float(np.dot(tau_m, p.thetad))
        w_f += 0.5 * (prev_f + pf) * h
        w_m += 0.5 * (prev_m + pm) * h
        prev_f, prev_m = pf, pm
    assert w_f > 0.1  # joules: it did dissipate
    assert p.energy_j() - e0 == pytest.approx(w_m - w_f, abs=2e-3 * w_f)


def test_link_friction_is_in_the_slope():
    # Coulomb far above what gravity and the spring give a light planar arm: a spinning link
    # is stopped by it, and the same arm without it keeps swinging.
    p = _free_plant(LinkFriction(*(np.full(2, v) for v in (30.0, 0.0, 0.0, 0.05, 0.0))))
    p.advance(p.gravity_nm(p.q), 0.2)
    free = _free_plant(None)
    free.advance(free.gravity_nm(free.q), 0.2)
    assert np.abs(p.qd).max() < 0.2 * np.abs(free.qd).max()


# ------------------------------------------------------------------ sensors


def test_gauge_offset_gain_drift_read_as_specified():
    s = JointSensors(
        gear_ratio=np.full(3, 100.0),
        period_s=1e-3,
        torque_offset_nm=[0.5, -0.2, 0.0],
        torque_gain_error=[0.01, 0.0, -0.02],
        torque_drift_nm_per_min=[0.06, 0.0, -0.6],
    )
    tau = np.array([100.0, -40.0, 10.0])
    for t in (0.0, 30.0, 120.0):
        r = s.sample(t, np.zeros(3), tau)
        want = (
            tau * np.array([1.01, 1.0, 0.98])
            + np.array([0.5, -0.2, 0.0])
            + np.array([0.06, 0.0, -0.6]) * t / 60.0
        )
        np.testing.assert_allclose(r.joint_torque_nm, want, rtol=1e-14, atol=1e-12)


def test_plant_section_overrides_noise_and_encoder():
    s = JointSensors.from_config(
        CFG, spec({"torque_sensor": {"noise_nm": 0.0}, "encoder": {"counts_per_rev": 4096}})
    )
    assert s.torque_noise_nm == 0.0 and s.encoder_step_rad == pytest.approx(2 * math.pi / 4096)
    exact = JointSensors.from_config(CFG)
    assert exact.torque_noise_nm == CFG.sim.torque_noise_nm
    assert not exact.torque_offset_nm.any() and np.all(exact.torque_gain == 1.0)


# ------------------------------------------------------------------ bus: lost frames, payload


class _ListBus(can.BusABC):
    """Collects what the node sends; receives nothing."""

    def __init__(self):
        self.sent: list[can.Message] = []
        self.channel_info = "list"

    def send(self, msg, timeout=None):
        self.sent.append(msg)

    def _recv_internal(self, timeout):
        return None, False


def test_lost_frames_rate_within_binomial_bounds():
    p, cycles = 0.05, 2000
    bus = _ListBus()
    node = SimNode(
        CFG,
        scenario({"lost_frames": {"probability": p, "seed": 3}}, duration_s=2.0),
        bus,
        heartbeat_period_cycles=0,
    )
    codec = node.codec
    for _ in range(cycles):
        node.on_sync()
    per_cycle = CFG.n_joints + 1  # 7 encoder frames, one CAN FD torque frame
    slots = cycles * per_cycle
    lost = slots - len(bus.sent)
    mean, sd = slots * p, math.sqrt(slots * p * (1 - p))
    assert abs(lost - mean) < 5 * sd, (lost, mean, sd)
    tr = node.truth_arrays()
    assert int(tr["frames_lost"].sum()) == lost == node.truth_summary()["frames_lost"]
    # the alive counters ran on: a gap, not a repeat, after a lost encoder frame
    enc0 = [m for m in bus.sent if m.arbitration_id == codec.encoder_ids[0]]
    assert len(enc0) < cycles


def test_no_lost_frames_without_the_section():
    bus = _ListBus()
    node = SimNode(CFG, scenario(), bus, heartbeat_period_cycles=0)
    for _ in range(100):
        node.on_sync()
    assert len(bus.sent) == 100 * (CFG.n_joints + 1)
    assert node.truth_summary()["frames_lost"] == 0


class _PayloadCodec(type(default_codec())):
    """The codec with a PAYLOAD frame, as the payload engineer adds it (for this test)."""

    PAYLOAD_ID = 0x3F0

    def encode_payload(self, mass_kg, com_m, counter):
        self.calls.append((float(mass_kg), tuple(com_m), counter))
        return can.Message(arbitration_id=self.PAYLOAD_ID, data=bytes(8), is_extended_id=False)


def _payload_codec():
    c = copy.copy(default_codec())
    c.__class__ = _PayloadCodec
    c.calls = []
    return c


def test_announced_payload_is_published_cyclically():
    plant = {
        "payload": {
            "mass_kg": 1.0,
            "com_m": [0, 0, 0.05],
            "announce": True,
            "changes": [
                {"at_s": 0.250, "mass_kg": 2.0, "announce": True},
                {"at_s": 0.400, "mass_kg": 0.5},
            ],
        }
    }
    bus = _ListBus()
    codec = _payload_codec()
    node = SimNode(
        CFG, scenario(plant, duration_s=0.6), bus, codec=codec, heartbeat_period_cycles=0
    )
    cycles_sent = []
    for _ in range(600):
        before = len(codec.calls)
        node.on_sync()
        if len(codec.calls) > before:
            cycles_sent.append(node.cycle - 1)
    period = round(PAYLOAD_PERIOD_S / CFG.cycle.period_s)
    # initial at cycle 0, then every 100 ms; the change at 0.25 s (applied in cycle 250) goes
    # out in the next SYNC, then every 100 ms; the unannounced change at 0.4 s ends it
    assert cycles_sent == [0, period, 2 * period, 251, 351], cycles_sent
    masses = [c[0] for c in codec.calls]
    assert masses == [1.0, 1.0, 1.0, 2.0, 2.0]
    assert [c[2] for c in codec.calls] == [0, 1, 2, 3, 4]  # its alive counter
    assert codec.calls[3][1] == (0.0, 0.0, 0.05)  # com kept from the previous payload
    assert node.payload_frames_sent == 5


class _NoPayloadCodec:
    """A frame set without PAYLOAD: the shipped codec with ``encode_payload`` hidden."""

    def __init__(self):
        self._codec = default_codec()

    def __getattr__(self, name):
        if name == "encode_payload":
            raise AttributeError(name)
        return getattr(self._codec, name)


def test_no_payload_frame_without_announce_or_encode_payload():
    node = SimNode(
        CFG, scenario({"payload": {"mass_kg": 1.0}}), bus := _ListBus(), heartbeat_period_cycles=0
    )
    for _ in range(10):
        node.on_sync()
    assert node.payload_frames_sent == 0 and len(bus.sent) == 10 * (CFG.n_joints + 1)
    hidden = _NoPayloadCodec()
    assert not hasattr(hidden, "encode_payload")
    node = SimNode(
        CFG,
        scenario({"payload": {"mass_kg": 1.0, "announce": True}}),
        _ListBus(),
        codec=hidden,
        heartbeat_period_cycles=0,
    )
    for _ in range(10):
        node.on_sync()
    assert node.payload_frames_sent == 0


def test_the_shipped_codec_carries_the_announced_payload():
    codec = default_codec()
    if not hasattr(codec, "encode_payload"):
        pytest.fail("drivers' FrameCodec has no encode_payload")
    bus = _ListBus()
    node = SimNode(
        CFG,
        scenario({"payload": {"mass_kg": 1.234, "com_m": [0.01, -0.02, 0.05], "announce": True}}),
        bus,
        heartbeat_period_cycles=0,
    )
    node.on_sync()
    sensor_ids = set(codec.encoder_ids) | {m.arbitration_id for m in bus.sent[: CFG.n_joints + 1]}
    (msg,) = [m for m in bus.sent if m.arbitration_id not in sensor_ids]
    dec = codec.decode_payload(msg.data)
    assert dec.status.name == "OK"
    np.testing.assert_allclose(dec.values, (1.234, 0.01, -0.02, 0.05), atol=1e-4)


# ------------------------------------------------------------------ ground truth


def test_truth_tau_ext_is_the_contacts_only():
    contact = [{"kind": "step", "joint": 2, "start_s": 0.1, "end_s": 0.2, "amplitude_nm": 7.0}]
    plant = {
        "payload": {"mass_kg": 2.0},
        "friction": {"coulomb_nm": 1.0, "viscous_nms_rad": 0.5},
        "link_mass_scale": 1.05,
    }
    runs = {}
    for name, p in (("exact", None), ("true", plant)):
        node = SimNode(CFG, scenario(p, contacts=contact), None)
        node.run_cycles(300)
        runs[name] = node.truth_arrays()
    np.testing.assert_array_equal(runs["true"]["tau_ext_nm"], runs["exact"]["tau_ext_nm"])
    assert runs["true"]["tau_ext_nm"][150, 1] == 7.0
    assert np.all(runs["true"]["payload_mass_kg"] == 2.0)
    assert not runs["exact"]["link_friction_nm"].any()
    assert np.abs(runs["true"]["link_friction_nm"]).max() > 0.1  # it moved a little: friction


# ------------------------------------------------------------------ the shipped as-built arm


def test_as_built_loads_for_dcra7():
    s = spec({"base": "as_built"})
    raw = yaml.safe_load((SHIPPED_CONFIG_DIR / "plants" / "dcra7_as_built.yaml").read_text())
    assert s.payload is None  # scenarios add payloads
    assert s.link_mass_scale == tuple(raw["link_mass_scale"])
    assert s.friction.coulomb_nm == tuple(raw["friction"]["coulomb_nm"])
    assert s.encoder.counts_per_rev == 2**19
    assert 0.0 < s.lost_frames.probability <= 1e-4
    assert all(1.0 <= v <= 1.1 for v in s.link_mass_scale)  # CAD errors: a few %
    assert all(abs(c) <= 0.005 for link in s.link_com_offsets(7) for c in link)  # mm
    TrueArm(CFG, s)


@pytest.mark.parametrize(
    "name", ["free_motion", "impact_fast", "impact_outstretched", "clamp", "cushion"]
)
def test_shipped_scenarios_run_the_as_built_arm(name):
    sc = load_scenario(SHIPPED_CONFIG_DIR / "scenarios" / f"{name}.yaml", CFG)
    assert sc.plant is not None and sc.plant.base == "as_built"


# ------------------------------------------------------------------ speed request (optional)


def test_speed_request_slows_the_trajectory_time_base():
    from moving import MOVING

    from drivers import SpeedRequestLevel, make_message

    codec = default_codec()
    node = SimNode(CFG, scenario_from_mapping(copy.deepcopy(MOVING), CFG), None)
    node.run_cycles(300)  # J1 cruising at 75 deg/s
    v = math.radians(75.0)
    assert node._qd_d[0] == pytest.approx(v)

    def request(scale, alive):
        data = codec.encode_speed_request(
            scale, 0x7F, int(SpeedRequestLevel.CONTACT), node.cycle, alive
        )
        node.handle(make_message(codec.speed_request_id, data, fd=True))

    request(0.5, 0)
    node.run_cycles(1)
    assert 0.99 * v < node._qd_d[0] < v  # ramped, not stepped
    node.run_cycles(299)
    assert node.speed_requests == 1
    assert node._qd_d[0] == pytest.approx(0.5 * v, rel=0.01)  # 1/255 steps
    q_slow = node._q_d[0]
    node.run_cycles(100)
    assert node._q_d[0] - q_slow == pytest.approx(0.5 * v * 0.1, rel=0.02)
    request(1.0, 1)
    node.run_cycles(300)
    assert node._qd_d[0] == pytest.approx(v)
