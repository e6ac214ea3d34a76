"""Golden byte tables: one hand-checked frame per message type.

Payload bytes were derived by hand from the layout (little-endian raw = value / factor); the
CRC byte is CRC-8/SAE-J1850 over (id low, id high, payload) and is re-checked here with the
bit-by-bit reference of test_drivers_crc8.
"""

import pytest
from test_drivers_crc8 import crc_bitwise

from drivers.codec import default_codec
from drivers.frameset import FrameKind
from drivers.status import FrameStatus

C = default_codec()

#: (id, encoder call, expected hex, decoded values, status nibble, alive counter)
GOLDEN = [
    # STOP COLLISION, joint 4 (bit 3), cycle 0x1234, alive 5
    (
        0x010,
        lambda: C.encode_stop(1, 0x08, 0x1234, 5),
        "01 08 34 12 00 00 05 C4",
        (1, 0x08, 0x1234, 0),
        0,
        5,
    ),
    # the same STOP asking category 1 (code 2) and a back-off release (1 in the high nibble):
    # byte 5, the reaction, 0x12; every other byte but the CRC as above
    (
        0x010,
        lambda: C.encode_stop(1, 0x08, 0x1234, 5, reaction=0x12),
        "01 08 34 12 00 12 05 E8",
        (1, 0x08, 0x1234, 0x12),
        0,
        5,
    ),
    (0x080, lambda: C.encode_sync(0xBEEF, 14), "EF BE 0E 64", (0xBEEF,), 0, 14),
    # 1.234567 rad = 1234567 = 0x0012D687; -12.34 rad/s / 0.02 = -617 = 0xFD97
    (
        0x181,
        lambda: C.encode_encoder(0, 1.234567, -12.34, 0, 3),
        "87 D6 12 00 97 FD 03 62",
        (1.234567, -12.34),
        0,
        3,
    ),
    # -1e-6 rad = -1; 655.34 rad/s = 32767 = 0x7FFF; FAULT (4) in the high nibble
    (
        0x187,
        lambda: C.encode_encoder(6, -0.000001, 655.34, 4, 0),
        "FF FF FF FF FF 7F 40 D5",
        (-0.000001, 655.34),
        4,
        0,
    ),
    # 150 = 0x0096, -225 = 0xFF1F, 10000 = 0x2710
    (
        0x191,
        lambda: C.encode_torque(0, [1.5, -2.25, 100.0], 0, 7),
        "96 00 1F FF 10 27 07 90",
        (1.5, -2.25, 100.0),
        0,
        7,
    ),
    (
        0x192,
        lambda: C.encode_torque(1, [0.0, 0.0, 0.0], 2, 1),
        "00 00 00 00 00 00 21 9D",
        (0.0, 0.0, 0.0),
        2,
        1,
    ),
    (0x193, lambda: C.encode_torque(2, [-327.68], 0, 9), "00 80 09 C2", (-327.68,), 0, 9),
    (
        0x198,
        lambda: C.encode_torque_fd([1, 2, 3, 4, 5, 6, 7], 0, 2),
        "64 00 C8 00 2C 01 90 01 F4 01 58 02 BC 02 02 AC",
        (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0),
        0,
        2,
    ),
    # SPEED_REQUEST 0.5 -> 127.5 / 255 steps -> 128 = 0x80 (round half even: 127.50000000000001),
    # joint 4 (bit 3), CONTACT (1), cycle 0x1234, alive 5
    (
        0x020,
        lambda: C.encode_speed_request(0.5, 0x08, 1, 0x1234, 5),
        "80 08 01 34 12 00 05 D2",
        (128 / 255, 0x08, 1, 0x1234),
        0,
        5,
    ),
    # SPEED_REQUEST withdrawn: scale 1 = 255 = 0xFF, no joints, NONE, cycle 0, alive 14
    (
        0x020,
        lambda: C.encode_speed_request(1.0, 0, 0, 0, 14),
        "FF 00 00 00 00 00 0E 13",
        (1.0, 0, 0, 0),
        0,
        14,
    ),
    # PAYLOAD 2 kg = 2000 g = 0x07D0; CoM 12.3 mm = 123 = 0x007B, -4.5 mm = -45 = 0xFFD3,
    # 80 mm = 800 = 0x0320 (0.1 mm steps); reserved 0; alive 3
    (
        0x289,
        lambda: bytes(C.encode_payload(2.0, (0.0123, -0.0045, 0.08), 3).data),
        "D0 07 7B 00 D3 FF 20 03 00 00 03 FB",
        (2.0, 0.0123, -0.0045, 0.08),
        0,
        3,
    ),
    (0x703, lambda: C.encode_heartbeat(3, 5, 10), "05 0A DA", (5,), 0, 10),
    (0x708, lambda: C.encode_heartbeat(8, 127, 0), "7F 00 C7", (127,), 0, 0),
    (0x77F, lambda: C.encode_heartbeat(127, 0, 0), "00 00 40", (0,), 0, 0),
]


@pytest.mark.parametrize(
    ("can_id", "encode", "expected", "values", "nibble", "alive"),
    GOLDEN,
    ids=[f"0x{g[0]:03X}" for g in GOLDEN],
)
def test_golden(can_id, encode, expected, values, nibble, alive):
    data = encode()
    assert data.hex(" ").upper() == expected
    assert crc_bitwise(bytes((can_id & 0xFF, can_id >> 8)) + data[:-1]) == data[-1]
    decoded = C.decode(can_id, bytearray(data))
    assert decoded.status is FrameStatus.OK
    assert decoded.values == pytest.approx(values, abs=1e-12)
    assert (decoded.status_nibble, decoded.alive_counter) == (nibble, alive)
    # cantools agrees on every byte
    db = C.frame_set.database
    assert db.decode_message(can_id, data, decode_choices=False)["crc8"] == data[-1]


def test_every_message_has_a_golden_frame():
    assert {g[0] for g in GOLDEN} >= {C.stop_id, C.sync_id, C.torque_fd_id, *C.torque_ids}
    kinds = {C.layout_of(g[0]).kind for g in GOLDEN}
    assert kinds == set(FrameKind)


def test_ids_and_indices():
    assert C.encoder_ids == tuple(range(0x181, 0x188))
    assert C.torque_ids == (0x191, 0x192, 0x193)
    assert (C.daq_node_id, C.daemon_node_id) == (8, 127)
    assert C.heartbeat_ids[C.daemon_node_id] == 0x77F
    assert C.decode(0x185, C.encode_encoder(4, 0.0, 0.0, 0, 0)).index == 4
    assert C.decode(0x192, C.encode_torque(1, [0, 0, 0], 0, 0)).index == 3
    assert C.decode(0x705, C.encode_heartbeat(5, 5, 0)).index == 5


def test_payload_is_a_ready_fd_frame_and_refuses_what_it_cannot_carry():
    from drivers.errors import FrameValueError

    msg = C.encode_payload(7.0, (0.0, 0.0, 0.3), 0)
    assert (msg.arbitration_id, msg.is_fd, msg.is_extended_id, len(msg.data)) == (
        C.payload_id,
        True,
        False,
        12,
    )
    assert C.decode_payload(msg.data).values == pytest.approx((7.0, 0.0, 0.0, 0.3), abs=1e-12)
    for mass, com in (
        (-0.001, (0, 0, 0)),
        (66.0, (0, 0, 0)),
        (1.0, (0, 0, 3.3)),
        (float("nan"), (0, 0, 0)),
    ):
        with pytest.raises(FrameValueError):
            C.encode_payload(mass, com, 0)
    with pytest.raises(FrameValueError, match="com_m"):
        C.encode_payload(1.0, (0, 0), 0)
    with pytest.raises(FrameValueError):
        C.encode_speed_request(1.2, 0, 0, 0, 0)
    bad = bytearray(msg.data)
    bad[0] ^= 1
    assert C.decode_payload(bad).status is FrameStatus.BAD_CRC
    assert C.decode_payload(bytes(msg.data)[:8]).status is FrameStatus.WRONG_LENGTH
    assert C.decode_speed_request(C.encode_speed_request(0.0, 0x7F, 1, 7, 2)).values == (
        0.0,
        0x7F,
        1,
        7,
    )
