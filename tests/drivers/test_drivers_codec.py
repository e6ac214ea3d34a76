"""Codec behaviour: strictness, rejections, and equality with cantools (Hypothesis)."""

import math
import os
import random

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.codec import default_codec
from drivers.errors import FrameRejectedError, FrameValueError
from drivers.frameset import FrameKind
from drivers.status import FrameStatus

C = default_codec()
DB = C.frame_set.database
LAYOUTS = C.frame_set.messages

#: Random frames fed to decode by the fuzz test; raise it for a soak (env or edit).
FUZZ_FRAMES = int(os.environ.get("DRIVERS_FUZZ_FRAMES", 10_000))


# ---------------------------------------------------------------- strict encoding


def test_out_of_range_raises_naming_the_signal():
    with pytest.raises(FrameValueError, match=r"TORQUE_FD: torque_j1_nm = 400.0 outside"):
        C.encode_torque_fd([400.0] + [0.0] * 6, 0, 0)
    with pytest.raises(FrameValueError, match="motor_velocity_rad_s"):
        C.encode_encoder(0, 0.0, 700.0, 0, 0)
    with pytest.raises(FrameValueError, match="cycle"):
        C.encode_sync(65536, 0)
    with pytest.raises(FrameValueError, match="joint_mask"):
        C.encode_stop(1, 0x80, 0, 0)  # bit 7 is reserved


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_nan_and_inf_refused(bad):
    with pytest.raises(FrameValueError):
        C.encode_encoder(0, bad, 0.0, 0, 0)


def test_clipping_is_opt_in_and_saturates():
    data = C.encode_torque_fd([400.0, -1e9, math.inf, 0, 0, 0, 0], 0, 0, allow_clipping=True)
    assert C.decode(C.torque_fd_id, data).values[:3] == (327.67, -327.68, 327.67)
    with pytest.raises(FrameValueError, match="NaN"):
        C.encode_torque_fd([math.nan] * 7, 0, 0, allow_clipping=True)


def test_counter_and_nibbles_are_never_clipped():
    with pytest.raises(FrameValueError, match="alive_counter"):
        C.encode_encoder(0, 0.0, 0.0, 0, 15, allow_clipping=True)
    with pytest.raises(FrameValueError, match="drive_status"):
        C.encode_encoder(0, 0.0, 0.0, 16, 0, allow_clipping=True)
    with pytest.raises(FrameValueError, match="joint_index"):
        C.encode_encoder(7, 0.0, 0.0, 0, 0)
    with pytest.raises(FrameValueError, match="node_id"):
        C.encode_heartbeat(9, 5, 0)


def test_rounding_at_the_edge():
    # 327.674 rounds to raw 32767: representable, accepted; 327.676 is not
    assert C.decode(0x193, C.encode_torque(2, [327.674], 0, 0)).values == (327.67,)
    with pytest.raises(FrameValueError):
        C.encode_torque(2, [327.676], 0, 0)


def test_encode_torques_classical_and_fd():
    torques = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]
    classical = C.encode_torques(torques, 0, 4, fd=False)
    assert [cid for cid, _ in classical] == [0x191, 0x192, 0x193]
    joined = sum((C.decode(cid, d).values for cid, d in classical), ())
    assert joined == pytest.approx(torques)
    ((cid, data),) = C.encode_torques(torques, 0, 4, fd=True)
    assert cid == 0x198 and C.decode(cid, data).values == pytest.approx(torques)
    with pytest.raises(FrameValueError, match="torques_nm"):
        C.encode_torques(torques[:6], 0, 0, fd=True)


# ---------------------------------------------------------------- strict decoding


def test_rejections_have_statuses():
    good = C.encode_encoder(2, 1.0, 2.0, 0, 5)
    assert C.decode(0x183, good).status is FrameStatus.OK
    assert C.decode(0x183, good[:-1]).status is FrameStatus.WRONG_LENGTH
    assert C.decode(0x183, good + b"\x00").status is FrameStatus.WRONG_LENGTH
    flipped = bytes([good[0] ^ 0x01]) + good[1:]
    assert C.decode(0x183, flipped).status is FrameStatus.BAD_CRC
    assert C.decode(0x184, good).status is FrameStatus.BAD_CRC  # right bytes, wrong data id
    assert C.decode(0x555, good).status is FrameStatus.UNKNOWN_ID
    assert C.decode(0x183, "8 chars!").status is FrameStatus.NOT_BYTES
    assert C.decode(0x183, None).status is FrameStatus.NOT_BYTES
    assert C.decode(0x183, [1000] * 8).status is FrameStatus.NOT_BYTES


def test_counter_15_rejected_even_with_good_crc():
    from drivers.e2e import e2e_p01_crc

    body = bytes.fromhex("0000000000000F")
    frame = body + bytes((e2e_p01_crc(0x181, body),))
    assert C.decode(0x181, frame).status is FrameStatus.BAD_COUNTER


def test_raise_for_status():
    good = C.encode_sync(1, 1)
    assert C.decode(C.sync_id, good).raise_for_status().values == (1,)
    with pytest.raises(FrameRejectedError) as info:
        C.decode(C.sync_id, good[:2]).raise_for_status()
    assert info.value.status is FrameStatus.WRONG_LENGTH and info.value.can_id == 0x080


def test_fuzz_decode_never_raises():
    rng = random.Random(20240601)
    ids = [m.frame_id for m in LAYOUTS]
    counts = dict.fromkeys(FrameStatus, 0)
    for _ in range(FUZZ_FRAMES):
        can_id = rng.choice(ids) if rng.random() < 0.8 else rng.randrange(0x800)
        data = rng.randbytes(rng.randrange(65))
        decoded = C.decode(can_id, data)
        assert isinstance(decoded.status, FrameStatus)
        if decoded.status is not FrameStatus.OK:
            assert decoded.values == ()
        counts[decoded.status] += 1
    assert counts[FrameStatus.WRONG_LENGTH] and counts[FrameStatus.UNKNOWN_ID]


def test_fuzz_right_length_mostly_bad_crc():
    rng = random.Random(7)
    counts = dict.fromkeys(FrameStatus, 0)
    for _ in range(FUZZ_FRAMES // 4):
        layout = rng.choice(LAYOUTS)
        counts[C.decode(layout.frame_id, rng.randbytes(layout.length)).status] += 1
    # ~1/256 random frames pass the CRC; of those ~1/16 carry counter 15
    assert counts[FrameStatus.BAD_CRC] > 0.95 * (FUZZ_FRAMES // 4)


# ---------------------------------------------------------------- equal to cantools


def _signal_values(layout, draw):
    values = []
    for field in layout.values:
        raw = draw(st.integers(field.raw_min, field.raw_max))
        values.append(raw * field.scale + field.offset)
    return values


@st.composite
def physical_frames(draw):
    layout = draw(st.sampled_from(LAYOUTS))
    values = _signal_values(layout, draw)
    status = draw(st.integers(0, layout.status_max))
    alive = draw(st.integers(0, layout.alive_max))
    return layout, values, status, alive


def _encode(layout, values, status, alive):
    kind = layout.kind
    if kind is FrameKind.ENCODER:
        return C.encode_encoder(layout.index, *values, status, alive)
    if kind is FrameKind.TORQUE:
        return C.encode_torque(C.torque_ids.index(layout.frame_id), values, status, alive)
    if kind is FrameKind.TORQUE_FD:
        return C.encode_torque_fd(values, status, alive)
    if kind is FrameKind.STOP:  # reason, mask, cycle and (the shipped layout) the reaction
        return C.encode_stop(*values[:3], alive, reaction=values[3] if len(values) > 3 else 0)
    if kind is FrameKind.SYNC:
        return C.encode_sync(*values, alive)
    if kind is FrameKind.PAYLOAD:
        return bytes(C.encode_payload(values[0], values[1:], alive).data)
    if kind is FrameKind.SPEED_REQUEST:
        return C.encode_speed_request(*values, alive)
    return C.encode_heartbeat(layout.index, *values, alive)


@settings(max_examples=300, deadline=None)
@given(physical_frames())
def test_encode_then_cantools_decode(frame):
    layout, values, status, alive = frame
    data = _encode(layout, values, status, alive)
    message = DB.get_message_by_frame_id(layout.frame_id)
    assert message.is_fd == layout.is_fd
    decoded = DB.decode_message(layout.frame_id, data, decode_choices=False)
    for field, value in zip(layout.values, values, strict=True):
        assert decoded[field.name] == pytest.approx(value, rel=1e-12, abs=1e-12)
    assert decoded["alive_counter"] == alive
    if layout.status_signal:
        assert decoded[layout.status_signal] == status
    # and cantools, given the same physical values and our CRC, builds the same bytes
    signals = dict(decoded)
    assert DB.encode_message(layout.frame_id, signals, strict=True) == data


@st.composite
def raw_frames(draw):
    """Random payloads of the right length with a valid E2E trailer."""
    from drivers.e2e import e2e_p01_crc

    layout = draw(st.sampled_from(LAYOUTS))
    body = bytearray(draw(st.binary(min_size=layout.length - 1, max_size=layout.length - 1)))
    body[-1] = (body[-1] & 0xF0) | draw(st.integers(0, 14))
    return layout, bytes(body) + bytes((e2e_p01_crc(layout.frame_id, bytes(body)),))


@settings(max_examples=500, deadline=None)
@given(raw_frames())
def test_decode_equals_cantools(frame):
    layout, data = frame
    decoded = C.decode(layout.frame_id, data)
    assert decoded.status is FrameStatus.OK
    reference = DB.decode_message(layout.frame_id, data, decode_choices=False)
    assert decoded.values == tuple(reference[f.name] for f in layout.values)  # exact
    assert decoded.alive_counter == reference["alive_counter"]
    if layout.status_signal:
        assert decoded.status_nibble == reference[layout.status_signal]


def test_sync_fast_encoder_is_encode():
    """encode_sync's fast path (drivers.codec._IntegerFrame) gives _encode's bytes for every
    counter over the cycle range, and anything outside it goes to _encode with its errors."""
    from drivers.codec import _encode

    layout = C._sync
    assert C._sync_fast is not None  # the shipped SYNC is such a frame
    for cycle in [*range(0, 65536, 97), 65535]:
        for counter in range(15):
            assert C.encode_sync(cycle, counter) == _encode(layout, (cycle,), 0, counter, False)
    assert C.encode_sync(7.0, 3) == _encode(layout, (7,), 0, 3, False)  # a float: _encode
    for cycle, counter in ((65536, 0), (-1, 0), (0, 15), (0, -1), (float("nan"), 0)):
        with pytest.raises(FrameValueError):
            C.encode_sync(cycle, counter)


@settings(max_examples=500, deadline=None)
@given(raw_frames())
def test_decode_values_are_the_scaled_slots_bit_for_bit(frame):
    """decode's values (the two-value fast path of the encoder frames too) are exactly the
    reference's: the struct's value slots, each times its scale plus its offset, in order."""
    layout, data = frame
    raw = layout.struct.unpack(data)
    want = tuple(raw[v.slot] for v in layout.values)
    if any(v.scale != 1 for v in layout.values):
        want = tuple(x * v.scale for x, v in zip(want, layout.values, strict=True))
    if any(v.offset != 0 for v in layout.values):
        want = tuple(x + v.offset for x, v in zip(want, layout.values, strict=True))
    got = C.decode(layout.frame_id, data)
    assert got.status is FrameStatus.OK
    assert got.values == want
    assert [type(x) for x in got.values] == [type(x) for x in want]
