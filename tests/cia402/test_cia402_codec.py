"""The compiled PDO codecs: golden byte tables, and equal to canopen's own PDO decoding."""

from __future__ import annotations

import struct
from pathlib import Path

import canopen
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.cia402_codec import PdoLayoutError, compile_layout, compile_pdo
from rtdaemon.fieldbus.cia402 import DRIVE_RPDOS, DRIVE_TPDOS, daq_tpdos

ROOT = Path(__file__).resolve().parents[2]

DRIVE_EDS = str(ROOT / "config" / "cia402_drive.eds")
DAQ_EDS = str(ROOT / "config" / "cia402_daq.eds")


def _mapped(eds: str, node_id: int, pdos, tx: bool = True):
    """canopen's PdoMaps for the profile's mapping, built offline (no bus)."""
    node = canopen.RemoteNode(node_id, eds)
    maps = node.tpdo if tx else node.rpdo
    out = []
    for k, objs in enumerate(pdos):
        m = maps[k + 1]
        m.clear()
        for index, sub in objs:
            m.add_variable(index, sub)
        m.cob_id = (0x180 if tx else 0x200) + 0x100 * k + node_id
        out.append(m)
    return out


ALL = (
    [("drive", m) for m in _mapped(DRIVE_EDS, 3, DRIVE_TPDOS)]
    + [("rpdo", m) for m in _mapped(DRIVE_EDS, 3, DRIVE_RPDOS, tx=False)]
    + [("daq", m) for m in _mapped(DAQ_EDS, 8, daq_tpdos(7))]
)


# golden: (COB-ID, frame bytes, raw values in frame order)
GOLDEN = [
    # TPDO1 of drive 3: position actual -123456 inc, velocity actual 7890123 inc/s
    (0x183, bytes.fromhex("c01dfeffcb647800"), (-123456, 7890123)),
    # TPDO2 of drive 3: statusword 0x0237 (operation enabled), torque actual -250 per mille
    (0x283, bytes.fromhex("370206ff"), (0x0237, -250)),
    # RPDO1 of drive 3: controlword 0x0002 (quick stop)
    (0x203, bytes.fromhex("0200"), (0x0002,)),
    # DAQ TPDO1: torques 1-4 in 10 mNm: 1.00, -2.56, 327.67, -327.68 Nm
    (0x188, bytes.fromhex("640000ffff7f0080"), (100, -256, 32767, -32768)),
    # DAQ TPDO2: torques 5-7 and the DAQ status (2: overrange)
    (0x288, bytes.fromhex("0100feff000002"), (1, -2, 0, 2)),
]


@pytest.mark.parametrize("cob, data, values", GOLDEN, ids=[f"0x{g[0]:03X}" for g in GOLDEN])
def test_golden_bytes(cob, data, values):
    codecs = {m.cob_id: compile_pdo(m) for _, m in ALL}
    codec = codecs[cob]
    assert codec.decode(data) == values
    assert codec.encode(*values) == data


@pytest.mark.parametrize("kind, m", ALL, ids=[f"{k}-0x{m.cob_id:03X}" for k, m in ALL])
def test_wrong_length_is_refused(kind, m):
    codec = compile_pdo(m)
    assert codec.decode(bytes(codec.length)) is not None
    assert codec.decode(bytes(codec.length - 1)) is None
    assert codec.decode(bytes(codec.length + 1)) is None


@pytest.mark.parametrize("kind, m", ALL, ids=[f"{k}-0x{m.cob_id:03X}" for k, m in ALL])
@settings(max_examples=200, deadline=None)
@given(data=st.data())
def test_compiled_decoding_equals_canopens(kind, m, data):
    codec = compile_pdo(m)
    frame = data.draw(st.binary(min_size=codec.length, max_size=codec.length))
    m.on_message(m.cob_id, bytearray(frame), 0.0)
    theirs = tuple(var.raw for var in m.map if var.length)
    assert codec.decode(frame) == theirs


def test_layouts_that_are_not_byte_exact_are_refused():
    with pytest.raises(PdoLayoutError, match="byte-aligned"):
        compile_layout(0x181, [(0x6041, 0, 4, 16, 0x06)])
    with pytest.raises(PdoLayoutError, match="data type"):
        compile_layout(0x181, [(0x6041, 0, 0, 24, 0x06)])
    with pytest.raises(PdoLayoutError, match="8"):
        compile_layout(0x181, [(0x6064, 0, 8 * k, 32, 0x04) for k in range(0, 12, 4)])


def test_a_gap_in_the_mapping_is_padding():
    codec = compile_layout(0x181, [(0x6041, 0, 0, 16, 0x06), (0x6064, 0, 32, 32, 0x04)])
    assert codec.length == 8
    assert codec.decode(struct.pack("<HHi", 0x27, 0xFFFF, -5)) == (0x27, -5)
