"""The STOP frame's reaction byte: the table's round trip, and a frame set from before it."""

import pytest

from drivers.codec import FrameCodec, default_codec
from drivers.errors import FrameValueError
from drivers.frameset import DEFAULT_DBC_PATH, compile_dbc_bytes
from drivers.tables import StopRelease, decode_reaction, encode_reaction


@pytest.mark.parametrize("category", [None, 0, 1, 2])
@pytest.mark.parametrize("release", list(StopRelease))
def test_reaction_round_trips(category, release):
    assert decode_reaction(encode_reaction(category, release)) == (category, release)


def test_zero_means_not_said_and_unknown_codes_read_safe():
    assert encode_reaction(None) == 0
    assert decode_reaction(0) == (None, StopRelease.NONE)
    assert decode_reaction(0xFF) == (None, StopRelease.NONE)


def test_the_shipped_stop_carries_it_in_byte_5():
    c = default_codec()
    assert c.stop_has_reaction
    data = c.encode_stop(1, 0b1000, 7, 0, reaction=encode_reaction(1, StopRelease.FLOAT))
    assert data[5] == 0x22 and data[4] == 0


def test_a_frame_set_without_the_reaction_still_loads_and_refuses_one():
    text = DEFAULT_DBC_PATH.read_bytes().decode("cp1252")
    text = text.replace(
        ' SG_ reserved : 32|8@1+ (1,0) [0|0] "" DRIVE_J1,DRIVE_J2,DRIVE_J3,DRIVE_J4,DRIVE_J5,'
        'DRIVE_J6,DRIVE_J7\n SG_ reaction : 40|8@1+ (1,0) [0|255] "" DRIVE_J1,DRIVE_J2,'
        "DRIVE_J3,DRIVE_J4,DRIVE_J5,DRIVE_J6,DRIVE_J7",
        ' SG_ reserved : 32|16@1+ (1,0) [0|0] "" DRIVE_J1,DRIVE_J2,DRIVE_J3,DRIVE_J4,DRIVE_J5,'
        "DRIVE_J6,DRIVE_J7",
    )
    assert "reaction :" not in text
    old = FrameCodec(compile_dbc_bytes(text.encode("cp1252"), DEFAULT_DBC_PATH))
    assert not old.stop_has_reaction
    # the bytes of a STOP without a reaction are the same in both layouts
    assert old.encode_stop(1, 0b1, 3, 2) == default_codec().encode_stop(1, 0b1, 3, 2)
    with pytest.raises(FrameValueError, match="reaction"):
        old.encode_stop(1, 0b1, 3, 2, reaction=0x12)
