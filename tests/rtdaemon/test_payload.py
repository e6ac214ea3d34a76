"""The payload: in the model at run time, checked for plausibility, estimated at rest."""

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from rtdaemon.config import ConfigError, load_config
from rtdaemon.core.dynamics import RigidBodyModel, Terms, build_model, flange_frame_id
from rtdaemon.core.payload import (
    Payload,
    RestingPayloadEstimator,
    check_payload,
    payload_gravity_regressor,
)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
DCRA7 = load_config(CONFIG_DIR / "dcra7.yaml")
G = DCRA7.robot.gravity_m_s2


def _plain_model() -> pin.Model:
    """Today's model without a payload body: the URDF as Pinocchio reads it."""
    model = pin.buildModelFromUrdf(str(DCRA7.urdf_path))
    model.gravity.linear = np.asarray(G, dtype=float)
    return model


def _terms(model: pin.Model, q, qd, qdd):
    data = model.createData()
    return [
        pin.crba(model, data, q).copy(),
        pin.computeCoriolisMatrix(model, data, q, qd).copy(),
        pin.computeGeneralizedGravity(model, data, q).copy(),
        pin.rnea(model, data, q, qd, qdd).copy(),
        pin.computeMinverse(model, data, q).copy(),
    ]


def test_zero_payload_is_bit_identical_to_the_urdf_model():
    rng = np.random.default_rng(1)
    plain = _plain_model()
    dyn = RigidBodyModel(build_model(DCRA7.urdf_path, G), Terms.ALL)
    for _ in range(20):
        q, qd, qdd = (rng.uniform(-2, 2, 7) for _ in range(3))
        for a, b in zip(_terms(plain, q, qd, qdd), _terms(dyn.model, q, qd, qdd), strict=True):
            assert np.array_equal(a, b)
    # and again after a payload came and went
    dyn.set_payload(2.0, (0.01, 0.0, 0.08), (0.004, 0.004, 0.002))
    dyn.set_payload(0.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    q, qd, qdd = (rng.uniform(-2, 2, 7) for _ in range(3))
    for a, b in zip(_terms(plain, q, qd, qdd), _terms(dyn.model, q, qd, qdd), strict=True):
        assert np.array_equal(a, b)


def test_set_payload_in_place_equals_a_model_built_with_it():
    payload = Payload(2.0, (0.02, -0.01, 0.08), (0.004, 0.005, 0.003))
    built = RigidBodyModel(build_model(DCRA7.urdf_path, G, payload=payload), Terms.ALL)
    live = RigidBodyModel(build_model(DCRA7.urdf_path, G), Terms.ALL)
    data_before = live.data
    live.set_payload(payload.mass_kg, payload.com_m, payload.inertia_kgm2)
    assert live.data is data_before and live.payload == payload == built.payload
    rng = np.random.default_rng(2)
    for _ in range(10):
        q, qd, tau = (rng.uniform(-2, 2, 7) for _ in range(3))
        built.step(q, qd, tau)
        live.step(q, qd, tau)
        for name in ("p", "tau_p", "tau_a", "M", "m_inv"):
            np.testing.assert_allclose(getattr(live, name), getattr(built, name), atol=1e-12)


def test_point_mass_at_the_flange_origin_as_before():
    q = np.zeros(7)
    q[1] = np.pi / 2  # arm horizontal
    dyn = RigidBodyModel(build_model(DCRA7.urdf_path, G))
    bare = dyn.gravity(q)[1]
    dyn.set_payload(2.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert abs(dyn.gravity(q)[1]) - abs(bare) == pytest.approx(2 * 9.81 * 1.2, rel=1e-6)
    # the CoM 0.08 m further out along the flange z (outward when stretched) adds its lever
    dyn.set_payload(2.0, (0.0, 0.0, 0.08), (0.0, 0.0, 0.0))
    assert abs(dyn.gravity(q)[1]) - abs(bare) == pytest.approx(2 * 9.81 * 1.28, rel=1e-6)


@pytest.mark.parametrize(
    "args, why",
    [
        ((float("nan"), (0, 0, 0), (0, 0, 0)), "finite"),
        ((1.0, (0, 0, float("inf")), (0, 0, 0)), "finite"),
        ((-0.1, (0, 0, 0), (0, 0, 0)), "negative"),
        ((7.5, (0, 0, 0), (0, 0, 0)), "above the rated"),
        ((2.0, (0.2, 0.2, 0.2), (0, 0, 0)), "farther than"),
        ((2.0, (0, 0, 0), (-0.01, 0.01, 0.01)), "negative"),
        ((2.0, (0, 0, 0), (0.001, 0.001, 0.01)), "triangle"),
        ((2.0, (0, 0), (0, 0, 0)), "3 values"),
    ],
)
def test_implausible_payloads_are_refused_with_the_reason(args, why):
    reason = check_payload(*args, rated_kg=7.0, max_com_m=0.3)
    assert reason is not None and why in reason


def test_plausible_payloads_pass():
    assert check_payload(7.0, (0, 0, 0.3), (0.01, 0.01, 0.02), rated_kg=7.0, max_com_m=0.3) is None
    assert check_payload(0.0, (0, 0, 0), (0, 0, 0), rated_kg=7.0, max_com_m=0.3) is None


def _dcra7_data():
    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    data["robot"]["urdf"] = str(CONFIG_DIR / data["robot"]["urdf"])
    data["bus"]["dbc"] = str(CONFIG_DIR / data["bus"]["dbc"])
    return data


def _load(tmp_path, data):
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump(data))
    return load_config(path)


def test_config_payload_reaches_the_model(tmp_path):
    data = _dcra7_data()
    data["robot"]["payload"] = {
        "mass_kg": 2.0,
        "com_m": [0.0, 0.0, 0.08],
        "inertia_kgm2": [0.004, 0.004, 0.002],
    }
    dyn = RigidBodyModel.from_config(_load(tmp_path, data))
    assert dyn.payload == Payload(2.0, (0.0, 0.0, 0.08), (0.004, 0.004, 0.002))


@pytest.mark.parametrize(
    "robot, key, why",
    [
        ({"payload_kg": 1.0, "payload": {"mass_kg": 2.0}}, "robot.payload", "one payload only"),
        ({"payload": {"mass_kg": 8.0}}, "robot.payload", "above the rated"),
        ({"payload": {"mass_kg": 2.0, "com_m": [0, 0]}}, "robot.payload.com_m", "3 values"),
        (
            {"payload": {"mass_kg": 2.0, "inertia_kgm2": [0.001, 0.001, 0.01]}},
            "robot.payload",
            "triangle",
        ),
        ({"payload": {"mass_kg": 2.0, "colour": "red"}}, "robot.payload.colour", "unknown key"),
        ({"payload_kg": 9.0}, "robot.payload_kg", "above the rated"),
        ({"rated_payload_kg": None}, "robot.rated_payload_kg", ""),
    ],
)
def test_bad_payload_config_names_file_and_key(tmp_path, robot, key, why):
    data = _dcra7_data()
    data["robot"].update(robot)
    if data["robot"]["rated_payload_kg"] is None:
        del data["robot"]["rated_payload_kg"]
    with pytest.raises(ConfigError) as err:
        _load(tmp_path, data)
    assert err.value.key == key and str(tmp_path / "robot.yaml") in str(err.value)
    assert why in str(err.value)


def test_regressor_is_the_gravity_difference_of_two_models():
    rng = np.random.default_rng(4)
    payload = Payload(2.0, (0.03, -0.02, 0.08), (0.004, 0.004, 0.002))
    bare = build_model(DCRA7.urdf_path, G)
    loaded = build_model(DCRA7.urdf_path, G, payload=payload)
    y = np.zeros((7, 4))
    theta = np.array([payload.mass_kg, *(payload.mass_kg * np.array(payload.com_m))])
    for _ in range(10):
        q = rng.uniform(-2, 2, 7)
        diff = pin.computeGeneralizedGravity(
            loaded, loaded.createData(), q
        ) - pin.computeGeneralizedGravity(bare, bare.createData(), q)
        payload_gravity_regressor(bare, bare.createData(), q, flange_frame_id(bare), y)
        np.testing.assert_allclose(y @ theta, diff, atol=1e-10)


POSTURES = [
    np.array([0.0, 0.6, 0.0, -0.9, 0.0, 0.5, 0.0]),
    np.array([0.5, 1.0, 0.3, -0.5, 0.8, -0.7, 0.4]),
    np.array([-0.4, 0.3, -0.6, -1.4, -0.9, 1.1, -0.5]),
]


def _rest(est, truth_model, q, noise_nm, rng, cycles):
    """The residual a resting arm shows: the model's gravity minus the true arm's, plus noise."""
    g_model = pin.computeGeneralizedGravity(est.model, est.model.createData(), q).copy()
    g_true = pin.computeGeneralizedGravity(truth_model, truth_model.createData(), q).copy()
    qd = np.zeros(7)
    for _ in range(cycles):
        est.update(q, qd, g_model - g_true + rng.normal(0.0, noise_nm, 7))


def test_estimate_at_rest_recovers_a_2kg_payload_over_three_postures():
    truth = Payload(2.0, (0.02, -0.01, 0.08), (0.004, 0.004, 0.002))
    truth_model = build_model(DCRA7.urdf_path, G, payload=truth)
    model = build_model(DCRA7.urdf_path, G)
    est = RestingPayloadEstimator(model, flange_frame_id(model), rest_cycles=200)
    rng = np.random.default_rng(5)
    assert est.estimate() is None
    _rest(est, truth_model, POSTURES[0], 0.3, rng, 1000)
    one = est.estimate()
    # One posture: the CoM component along gravity is unseen, the rank says so.
    assert one.postures == 1 and one.rank < 4 and one.unobservable and not one.complete
    assert float("inf") in one.com_se_m
    for q in POSTURES[1:]:
        _rest(est, truth_model, q, 0.3, rng, 1000)
    e = est.estimate()
    assert e.postures == 3 and e.rank == 4 and e.complete and e.samples == 15
    assert e.mass_kg == pytest.approx(truth.mass_kg, rel=0.05)
    assert np.linalg.norm(np.subtract(e.com_m, truth.com_m)) < 0.01
    assert 0 < e.mass_se_kg < 0.05 and all(0 < s < 0.01 for s in e.com_se_m)


def test_estimate_ignores_motion_and_adds_to_the_model_payload():
    truth = Payload(2.0, (0.0, 0.02, 0.06))
    assumed = Payload(1.0, (0.0, 0.0, 0.1))
    truth_model = build_model(DCRA7.urdf_path, G, payload=truth)
    model = build_model(DCRA7.urdf_path, G, payload=assumed)
    est = RestingPayloadEstimator(
        model, flange_frame_id(model), rest_cycles=50, model_payload=assumed
    )
    rng = np.random.default_rng(6)
    moving = np.full(7, 0.5)
    for _ in range(500):  # moving: nothing accumulates
        est.update(POSTURES[0], moving, rng.normal(0.0, 5.0, 7))
    assert est.estimate() is None
    for q in POSTURES:
        _rest(est, truth_model, q, 0.0, rng, 60)  # one window each; the rest is dropped
    e = est.estimate()
    assert e.samples == 3 and e.postures == 3
    assert e.mass_kg == pytest.approx(2.0, abs=1e-9)
    np.testing.assert_allclose(e.com_m, truth.com_m, atol=1e-9)


# ---------------------------------------------------------------- the frames on the daemon's side


def _collector():
    from drivers import default_codec
    from rtdaemon.fieldbus.collect import FrameCollector

    return FrameCollector(default_codec(), 7, fd=True)


def test_collector_exposes_the_cycles_newest_valid_payload_and_clears_it():
    from drivers import default_codec

    codec = default_codec()
    c = _collector()
    c.begin_cycle()
    assert c.payload_announced is None
    for counter, mass in ((0, 1.0), (1, 2.0)):  # two in one cycle: a backlog, not a duplicate
        msg = codec.encode_payload(mass, (0.0, 0.001, 0.08), counter)
        assert c.accept(msg.arbitration_id, bytes(msg.data), 0.0) is False  # not a source
    mass, com = c.payload_announced
    assert mass == 2.0 and com == pytest.approx((0.0, 0.001, 0.08)) and c.payload_frames == 2
    assert not c.rejected and c.n_got == 0 and c.n_sources == 8
    c.end_cycle()
    c.begin_cycle()
    assert c.payload_announced is None  # cleared each cycle


@pytest.mark.parametrize(
    "spoil, reason",
    [
        (lambda d: d[:-1] + bytes((d[-1] ^ 0xFF,)), "bad_crc"),
        (lambda d: d[:8], "wrong_length"),
    ],
)
def test_collector_rejects_a_bad_payload_frame_by_the_usual_reasons(spoil, reason):
    from drivers import default_codec

    codec = default_codec()
    c = _collector()
    c.begin_cycle()
    msg = codec.encode_payload(2.0, (0.0, 0.0, 0.08), 0)
    c.accept(msg.arbitration_id, spoil(bytes(msg.data)), 0.0)
    assert c.payload_announced is None and c.rejected == {reason: 1}
    assert c.rejected_this_cycle == 1


def test_collector_rejects_a_repeated_payload_counter_and_a_foreign_speed_request():
    from drivers import default_codec

    codec = default_codec()
    c = _collector()
    c.begin_cycle()
    msg = codec.encode_payload(2.0, (0.0, 0.0, 0.08), 4)
    c.accept(msg.arbitration_id, bytes(msg.data), 0.0)
    c.end_cycle()
    c.begin_cycle()
    c.accept(msg.arbitration_id, bytes(msg.data), 0.0)  # the same counter again: a replay
    assert c.payload_announced is None and c.rejected == {"counter_repeated": 1}
    # a SPEED_REQUEST is the daemon's own: from anyone else it is a second master
    c.accept(codec.speed_request_id, codec.encode_speed_request(0.5, 1, 1, 0, 0), 0.0)
    assert c.rejected["foreign_master_frame"] == 1
    c.accept_own_frame(codec.speed_request_id)  # our own echo: counted, not rejected
    assert c.own_echoes == 1 and sum(c.rejected.values()) == 2


class _Bus:
    def __init__(self, fail: bool = False) -> None:
        self.sent: list = []
        self.fail = fail

    def recv(self, timeout=None):  # noqa: ANN001, ANN201
        return None

    def send(self, msg) -> None:  # noqa: ANN001
        if self.fail:
            raise OSError(100, "Network is down")
        self.sent.append(msg)


def test_send_speed_request_encodes_rate_limits_and_turns_errors_into_evidence():
    from drivers import default_codec
    from drivers.bustime import SPEED_REQUEST_MIN_INTERVAL_CYCLES
    from rtdaemon.fieldbus.native import NativeFieldbus

    codec = default_codec()
    bus = _Bus()
    fb = NativeFieldbus(bus, codec, fd=True)
    fb.begin_cycle(100)
    assert fb.send_speed_request(0.25, 0x08) is True
    (msg,) = bus.sent[1:]
    d = codec.decode_speed_request(bytes(msg.data))
    assert d.values == (64 / 255, 0x08, 1, 100)  # 0.25 * 255 = 63.75 -> 64; CONTACT; the cycle
    # inside the window: held, not sent, not a failure
    for k in range(1, SPEED_REQUEST_MIN_INTERVAL_CYCLES):
        fb.begin_cycle(100 + k)
        assert fb.send_speed_request(0.2, 0x08) is True
    assert len(bus.sent) == 1 + SPEED_REQUEST_MIN_INTERVAL_CYCLES
    assert fb.speed_requests_held == SPEED_REQUEST_MIN_INTERVAL_CYCLES - 1
    fb.begin_cycle(100 + SPEED_REQUEST_MIN_INTERVAL_CYCLES)
    assert fb.send_speed_request(1.0, 0) is True  # withdrawn: level NONE
    assert codec.decode_speed_request(bytes(bus.sent[-1].data)).values == (1.0, 0, 0, 110)
    assert codec.decode_speed_request(bytes(bus.sent[-1].data)).alive_counter == 1
    assert fb.send_failures == 0
    down = NativeFieldbus(_Bus(fail=True), codec, fd=True)
    assert down.send_speed_request(0.5, 1) is False
    assert down.send_failures == 1 and "Network is down" in down.last_send_error[1]
    assert down.last_send_error[0] == codec.speed_request_id


# ---------------------------------------------------------------- on the simulated arm

REST_SCENARIO = """
name: payload_at_rest
description: The arm rests in three postures carrying a 2 kg payload nobody announced.
duration_s: 5.6
initial_q_deg: [0.0, 20.0, 0.0, 90.0, 0.0, 40.0, 0.0]
trajectory:
  - {joint: 1, to_deg: 40.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 1.0}
  - {joint: 2, to_deg: 45.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 1.0}
  - {joint: 5, to_deg: 50.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 1.0}
  - {joint: 3, to_deg: -40.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 3.3}
  - {joint: 4, to_deg: 40.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 3.3}
  - {joint: 6, to_deg: -50.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 3.3}
  - {joint: 7, to_deg: 60.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 3.3}
contacts: []
plant:
  payload: {mass_kg: 2.0, com_m: [0.01, -0.02, 0.08], inertia_kgm2: [0.004, 0.004, 0.002],
            announce: false}
obey_stop: false   # a trip on the unmodelled load must not freeze the arm in its first posture
expect: {detect: false, link: null}
"""


def test_estimate_on_the_simulated_arm_recovers_an_unannounced_2kg_payload(tmp_path):
    """The daemon's own run (lockstep simulator, the residual of its pipeline, its trace) fed
    to the estimator: mass within 5 %, CoM within 1 cm, from the three rests."""
    from rtdaemon.audit.records import read_trace
    from rtdaemon.tools.simulate import simulate

    path = tmp_path / "payload_at_rest.yaml"
    path.write_text(REST_SCENARIO)
    # Collision and contact levels far above what the unmodelled 2 kg leave (25 Nm on J2 in
    # motion), fixed, no separate contact level: the daemon neither stops nor slows the arm
    # (the simulated controller obeys SPEED_REQUEST), so it reaches all three postures. That
    # reaction is tested elsewhere. No friction compensation: the simulated exact arm has no
    # link friction, and the shipped one (calibrated for the as-built arm) would be a residual
    # the arm does not have, mistaken for the payload's.
    data = _dcra7_data()
    data["detection"] = {"thresholds_nm": [100.0, 100.0, 60.0, 60.0, 20.0, 20.0, 20.0]}
    del data["compensation"]
    cfg = _load(tmp_path, data)
    entry = simulate(cfg, path, audit_parent=tmp_path, report=False)
    assert entry["detected_cycle"] is None
    trace, _ = read_trace(entry["run_dir"])
    model = build_model(DCRA7.urdf_path, G)  # the daemon's model: no payload
    est = RestingPayloadEstimator(model, flange_frame_id(model), rest_cycles=200)
    first_rest = None
    for i, row in enumerate(trace):
        est.update(
            row["q_rad"].astype(float),
            row["qd_rad_s"].astype(float),
            row["residual_nm"].astype(float),
        )
        if i == 999:  # the end of the first rest: one posture
            first_rest = est.estimate()
    assert first_rest.postures == 1 and first_rest.rank == 3 and not first_rest.complete
    # the open direction's CoM components are said to be unknown, not given a tiny error
    assert sum(se == float("inf") for se in first_rest.com_se_m) >= 1
    assert first_rest.mass_se_kg < 0.01
    assert first_rest.mass_kg == pytest.approx(2.0, rel=0.05)  # the mass is seen at once
    e = est.estimate()
    assert e is not None and e.postures == 3 and e.complete, e
    assert e.mass_kg == pytest.approx(2.0, rel=0.05), e
    assert np.linalg.norm(np.subtract(e.com_m, (0.01, -0.02, 0.08))) < 0.01, e


ANNOUNCED_SCENARIO = """
name: payload_announced
description: A 2 kg payload the robot controller announces in its PAYLOAD frame.
duration_s: 1.0
initial_q_deg: [0.0, 20.0, 0.0, 90.0, 0.0, 40.0, 0.0]
trajectory: []
contacts: []
plant:
  payload: {mass_kg: 2.0, com_m: [0.01, -0.02, 0.08], inertia_kgm2: [0.004, 0.004, 0.002],
            announce: true}
obey_stop: true
expect: {detect: false, link: null}
"""


def test_an_announced_payload_reaches_the_model_over_the_bus(tmp_path):
    """The simulated robot controller's PAYLOAD frame -> collector -> loop -> model: no trip
    with the shipped detection levels, and the residual at rest stays at noise. (Unannounced,
    the same 2 kg leave 15.0 Nm on J2 and 11.3 Nm on J4: against the paper's fixed 15 / 8 Nm,
    a trip in cycle 15.) Without the shipped friction compensation: the simulated exact arm
    has no link friction, so compensating one would leave a residual at rest that the
    payload's model has nothing to do with."""
    import json

    from rtdaemon.audit.records import read_trace
    from rtdaemon.tools.simulate import simulate

    path = tmp_path / "payload_announced.yaml"
    path.write_text(ANNOUNCED_SCENARIO)
    data = _dcra7_data()
    del data["compensation"]  # the schema's default: nothing compensated
    entry = simulate(_load(tmp_path, data), path, audit_parent=tmp_path, report=False)
    assert entry["detected_cycle"] is None
    events = [
        json.loads(line)
        for line in (Path(entry["run_dir"]) / "events.jsonl").read_text().splitlines()
    ]
    changed = [e for e in events if e["event"] == "payload_changed"]
    assert len(changed) == 1 and changed[0]["who"] == "bus", changed
    assert changed[0]["new"]["mass_kg"] == 2.0
    assert changed[0]["new"]["com_m"] == pytest.approx([0.01, -0.02, 0.08])
    trace, _ = read_trace(entry["run_dir"])
    assert np.abs(trace["residual_nm"][500:].mean(axis=0)).max() < 0.1
