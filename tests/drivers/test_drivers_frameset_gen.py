"""The generated frame set: dcra7's is the shipped wire, and every n from 1 to MAX_JOINTS
compiles, round-trips and keeps the layout rules (drivers/frameset_gen.py)."""

from __future__ import annotations

import dataclasses
import math
import random
from dataclasses import dataclass
from pathlib import Path

import pytest

from drivers import FrameCodec, FrameKind, load_frame_set
from drivers.frameset import DEFAULT_DBC_PATH, compile_dbc_bytes
from drivers.frameset_gen import MAX_JOINTS, FrameSetGenError, generate_dbc, torque_step_nm

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
FD_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)


@dataclass(frozen=True)
class Joint:
    torque_sensor_range_nm: float = 300.0
    gear_ratio: float = 100.0
    max_velocity_rad_s: float = 2.0
    position_min_rad: float = -2.9
    position_max_rad: float = 2.9


def _compile(text: str):
    return compile_dbc_bytes(text.encode("ascii"), Path("<generated>"))


def _layouts(frame_set):
    """Everything a layout is, the struct by its format (Struct has no value equality)."""
    return [
        tuple(
            (f.name, m.struct.format if f.name == "struct" else getattr(m, f.name))
            for f in dataclasses.fields(m)
        )
        for m in frame_set.messages
    ]


@pytest.fixture(scope="module")
def dcra7_joints():
    from rtdaemon.config import load_config

    return load_config(CONFIG_DIR / "dcra7.yaml").joints


def test_dcra7_generated_compiles_to_the_shipped_layouts(dcra7_joints):
    generated = _compile(generate_dbc("dcra7", dcra7_joints))
    assert _layouts(generated) == _layouts(load_frame_set(DEFAULT_DBC_PATH))


def test_dcra7_generated_encodes_the_same_bytes(dcra7_joints):
    shipped = FrameCodec(load_frame_set(DEFAULT_DBC_PATH))
    gen = FrameCodec(_compile(generate_dbc("dcra7", dcra7_joints)))
    rng = random.Random(9)
    for counter in range(15):
        torques = [rng.uniform(-300, 300) for _ in range(7)]
        for fd in (False, True):
            assert gen.encode_torques(torques, 2, counter, fd=fd) == shipped.encode_torques(
                torques, 2, counter, fd=fd
            )
        for j in range(7):
            args = (j, rng.uniform(-290, 290), rng.uniform(-600, 600), 1, counter)
            assert gen.encode_encoder(*args) == shipped.encode_encoder(*args)
        mask = rng.randrange(128)
        assert gen.encode_stop(1, mask, 4242, counter) == shipped.encode_stop(
            1, mask, 4242, counter
        )
        assert gen.encode_sync(counter * 1000, counter) == shipped.encode_sync(
            counter * 1000, counter
        )
        assert gen.encode_speed_request(0.4, mask, 1, 77, counter) == shipped.encode_speed_request(
            0.4, mask, 1, 77, counter
        )
        for node in (*range(1, 9), 127):
            assert gen.encode_heartbeat(node, 5, counter) == shipped.encode_heartbeat(
                node, 5, counter
            )
        assert (
            gen.encode_payload(2.5, (0.01, -0.02, 0.1), counter).data
            == shipped.encode_payload(2.5, (0.01, -0.02, 0.1), counter).data
        )


@pytest.mark.parametrize("n", range(1, MAX_JOINTS + 1))
def test_every_joint_count_compiles_and_round_trips(n):
    fs = _compile(generate_dbc(f"arm{n}", [Joint()] * n))
    codec = FrameCodec(fs)
    assert fs.n_joints == codec.n_joints == n
    ids = [m.frame_id for m in fs.messages]
    assert len(set(ids)) == len(ids) and max(ids) < 0x800
    classical = fs.of_kind(FrameKind.TORQUE)
    assert len(classical) == math.ceil(n / 3)
    assert [m.length for m in classical[:-1]] == [8] * (len(classical) - 1)
    assert classical[-1].length == 2 * (n - 3 * (len(classical) - 1)) + 2
    fd = fs.of_kind(FrameKind.TORQUE_FD)[0]
    assert fd.length in FD_LENGTHS and fd.length >= 2 * n + 2
    heartbeat_nodes = sorted(m.index for m in fs.of_kind(FrameKind.HEARTBEAT))
    assert heartbeat_nodes == [*range(1, n + 2), 127]  # drives, DAQ n + 1, daemon
    for name in ("STOP", "SPEED_REQUEST"):
        mask = next(v for v in fs.by_name(name).values if v.name == "joint_mask")
        assert mask.raw_max == 2**n - 1  # n bits, no more: a bit beyond the arm cannot go out
        assert fs.by_name(name).length == 8

    rng = random.Random(n)
    torques = [round(rng.uniform(-300, 300), 2) for _ in range(n)]
    for fd_bus in (False, True):
        frames = codec.encode_torques(torques, 0, 3, fd=fd_bus)
        got = [0.0] * n
        for can_id, data in frames:
            d = codec.decode(can_id, data).raise_for_status()
            got[d.index : d.index + len(d.values)] = d.values
        assert got == pytest.approx(torques, abs=0.005)
    mask = 2**n - 1
    d = codec.decode(codec.stop_id, codec.encode_stop(1, mask, 9, 0)).raise_for_status()
    assert d.values == (1, mask, 9, 0)  # reaction 0: not said
    d = codec.decode(codec.stop_id, codec.encode_stop(1, mask, 9, 0, reaction=0x23))
    assert d.raise_for_status().values == (1, mask, 9, 0x23)  # byte 5 in both mask widths
    for j in range(n):
        d = codec.decode(codec.encoder_ids[j], codec.encode_encoder(j, 1.5, -3.0, 0, 1))
        assert d.raise_for_status().values == pytest.approx((1.5, -3.0))


def test_a_mask_bit_beyond_the_joints_cannot_be_encoded():
    codec = FrameCodec(_compile(generate_dbc("planar", [Joint()] * 2)))
    from drivers import FrameValueError

    with pytest.raises(FrameValueError):
        codec.encode_stop(1, 0b100, 0, 0)


@pytest.mark.parametrize("n", [0, MAX_JOINTS + 1])
def test_joint_counts_beyond_the_limit_are_refused(n):
    with pytest.raises(FrameSetGenError) as err:
        generate_dbc("arm", [Joint()] * n)
    assert err.value.key == "joints" and str(MAX_JOINTS) in err.value.message


@pytest.mark.parametrize(
    "range_nm,step",
    [
        (60.0, "0.01"),
        (327.67, "0.01"),
        (327.68, "0.02"),
        (500.0, "0.02"),
        (1000.0, "0.05"),
        (3000.0, "0.1"),
        (6000.0, "0.2"),
        (20000.0, "1"),
    ],
)
def test_torque_step_is_the_finest_1_2_5_step_that_holds_the_range(range_nm, step):
    assert str(torque_step_nm(range_nm)) == step
    fs = _compile(generate_dbc("big", [Joint(), Joint(torque_sensor_range_nm=range_nm)]))
    for kind in (FrameKind.TORQUE, FrameKind.TORQUE_FD):
        j2 = [v for m in fs.of_kind(kind) for v in m.values][1]
        assert j2.scale == float(step) and j2.maximum >= range_nm and -j2.minimum >= range_nm
        j1 = [v for m in fs.of_kind(kind) for v in m.values][0]
        assert j1.scale == 0.01  # each joint keeps its own resolution


def test_encoder_step_coarsens_for_a_motor_range_the_shipped_step_cannot_hold():
    fs = _compile(
        generate_dbc("geared", [Joint(), Joint(gear_ratio=1000.0, max_velocity_rad_s=0.5)])
    )
    pos, vel = fs.by_name("ENCODER_J1").values
    # 2.9 rad x 1000 = 2900 motor rad > 2147 at 1e-6; 2 x 0.5 x 1000 = 1000 rad/s > 655 at 0.02
    assert pos.scale == 2e-6 and pos.maximum >= 2900
    assert vel.scale == 0.05 and vel.maximum >= 1000
    assert fs.by_name("ENCODER_J2").values[0].scale == pos.scale  # one step for all encoders


def test_shipped_planar2_dbc_is_what_the_generator_writes():
    from rtdaemon.config import load_config

    cfg = load_config(CONFIG_DIR / "planar2.yaml")
    text = generate_dbc(cfg.robot.name, cfg.joints, source="planar2.yaml")
    assert (CONFIG_DIR / "planar2.dbc").read_text() == text


@pytest.mark.parametrize("seed", range(20))
def test_random_arms_compile_and_carry_their_full_ranges(seed):
    """Any joints (ranges, gears, speeds drawn at random): the frame set compiles, each torque
    signal holds its sensor range at the rule's step, and the extremes survive the wire."""
    rng = random.Random(seed)
    joints = [
        Joint(
            torque_sensor_range_nm=10 ** rng.uniform(0, 4.5),
            gear_ratio=10 ** rng.uniform(0, 3),
            max_velocity_rad_s=rng.uniform(0.1, 10),
            position_min_rad=-rng.uniform(0.1, 6.3),
            position_max_rad=rng.uniform(0.1, 6.3),
        )
        for _ in range(rng.randint(1, MAX_JOINTS))
    ]
    codec = FrameCodec(_compile(generate_dbc("random", joints)))
    torques = [j.torque_sensor_range_nm * rng.choice((-1, 1)) for j in joints]
    got = [0.0] * len(joints)
    for can_id, data in codec.encode_torques(torques, 0, 0, fd=False):
        d = codec.decode(can_id, data).raise_for_status()
        got[d.index : d.index + len(d.values)] = d.values
    for j, (want, value) in enumerate(zip(torques, got, strict=True)):
        step = float(torque_step_nm(joints[j].torque_sensor_range_nm))
        assert value == pytest.approx(want, abs=step / 2 + 1e-9)
        assert step == 0.01 or 32767 * step / 2.5 < joints[j].torque_sensor_range_nm * 1.0001
    for i, j in enumerate(joints):
        theta = max(abs(j.position_min_rad), abs(j.position_max_rad)) * j.gear_ratio
        omega = 2 * j.max_velocity_rad_s * j.gear_ratio
        d = codec.decode(codec.encoder_ids[i], codec.encode_encoder(i, -theta, omega, 0, 0))
        pos_lsb, vel_lsb = codec.encoder_resolution()
        assert d.raise_for_status().values == pytest.approx(
            (-theta, omega), abs=max(pos_lsb, vel_lsb)
        )
