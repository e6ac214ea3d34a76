"""The simulated line datagram by datagram, without a socket: the addressing and working-counter
rules, the EEPROM registers, the AL state machine, the mailbox SyncManagers, CoE SDO (expedited,
complete access, segmented) and an LRW through the FMMUs, as ETG.1000 and SOEM expect them."""

from __future__ import annotations

import struct

import pytest

from rtdaemon.config import load_config
from sim_bus.ecat import datagram as dg
from sim_bus.ecat.esc import (
    AL_INVALID_STATE_CHANGE,
    MBX_SIZE,
    MBX_START,
    AlState,
    Esc,
    Identity,
    ObjectDictionary,
    build_sii,
)
from sim_bus.ecat.network import DRIVE_PRODUCT, VENDOR_ID, Faults, Line
from sim_bus.scenario import load_scenario
from tests.ethercat.netns import CONFIG, SCENARIOS

ETH = b"\xff" * 6 + b"\x02" * 6 + b"\x88\xa4"


@pytest.fixture(scope="module")
def cfg():
    return load_config(CONFIG)


@pytest.fixture()
def line(cfg):
    return Line(cfg, load_scenario(SCENARIOS / "free_motion.yaml", cfg))


def send(line: Line, *datagrams: dg.Datagram) -> list[dg.Datagram]:
    buf = bytearray(ETH + dg.encode(list(datagrams)))
    assert line.process(buf)
    return dg.decode(buf[14:])


def addressed(line: Line) -> None:
    """Station addresses 0x1001.. as SOEM's config_init gives them."""
    for k in range(len(line.escs)):
        send(
            line, dg.Datagram(dg.Cmd.APWR, 0, (-k) & 0xFFFF, 0x0010, struct.pack("<H", 0x1001 + k))
        )


def test_broadcast_read_counts_every_subdevice_and_ors_the_data(line) -> None:
    (d,) = send(line, dg.Datagram(dg.Cmd.BRD, 1, 0, 0x0000, b"\x00\x00"))
    assert d.wkc == 8 and d.adp == 8  # every subdevice incremented adp
    assert d.data[0] == 0x11  # ESC type, ORed


def test_auto_increment_addresses_one_subdevice_by_position(line) -> None:
    (d,) = send(line, dg.Datagram(dg.Cmd.APWR, 0, (-2) & 0xFFFF, 0x0010, b"\x03\x10"))
    assert d.wkc == 1 and d.adp == (-2 + 8) & 0xFFFF
    assert [e.mem[0x10] | e.mem[0x11] << 8 for e in line.escs[:4]] == [0, 0, 0x1003, 0]
    # APRW: the old value back, the new one written, WKC 3
    (d,) = send(line, dg.Datagram(dg.Cmd.APRW, 0, (-2) & 0xFFFF, 0x0010, b"\x33\x10"))
    assert d.wkc == 3 and d.data == b"\x03\x10"


def test_configured_address_and_unknown_address(line) -> None:
    addressed(line)
    (a, b) = send(
        line,
        dg.Datagram(dg.Cmd.FPRD, 0, 0x1004, 0x0010, b"\x00\x00"),
        dg.Datagram(dg.Cmd.FPRD, 0, 0x2222, 0x0010, b"\x00\x00"),
    )
    assert (a.wkc, a.data) == (1, b"\x04\x10")
    assert b.wkc == 0


def test_sii_identity_through_the_eeprom_registers(line) -> None:
    addressed(line)
    # SOEM: read command (0x0100) for word 0x0008 (vendor id), then 8 data bytes
    send(line, dg.Datagram(dg.Cmd.FPWR, 0, 0x1001, 0x0502, struct.pack("<HHH", 0x0100, 0x0008, 0)))
    (st, data) = send(
        line,
        dg.Datagram(dg.Cmd.FPRD, 0, 0x1001, 0x0502, b"\x00\x00"),
        dg.Datagram(dg.Cmd.FPRD, 0, 0x1001, 0x0508, b"\x00" * 8),
    )
    (status,) = struct.unpack("<H", st.data)
    assert not status & 0x8000 and status & 0x0040  # not busy, 8-byte reads
    assert struct.unpack("<II", data.data) == (VENDOR_ID, DRIVE_PRODUCT)


def _esc() -> Esc:
    ident = Identity(1, 2, 3, 4, "x")
    od = ObjectDictionary()
    od.add_array(0x1018, "I", [1, 2, 3, 4])
    od.add(0x1008, 0, "s", b"A" * 200)  # longer than one mailbox: a segmented upload
    od.add(0x2000, 0, "H", 7, writable=True)
    od.add(0x2001, 0, "H", 7)
    return Esc(ident, od, build_sii(ident, [], []))


def _mailbox_sms(esc: Esc) -> None:
    sm = struct.pack("<HHBBBB", MBX_START, MBX_SIZE, 0x26, 0, 1, 0)
    sm += struct.pack("<HHBBBB", MBX_START + MBX_SIZE, MBX_SIZE, 0x22, 0, 1, 0)
    buf = bytearray(16)
    assert esc.write(0x0800, sm)
    esc.read(0x0800, buf, 0, 16)


def test_al_state_machine_checks_and_error_acknowledge() -> None:
    esc = _esc()
    esc.write(0x0120, b"\x08\x00")  # INIT -> OP: refused
    assert esc.al_state == AlState.INIT and esc.al_error and esc.al_code == AL_INVALID_STATE_CHANGE
    esc.write(0x0120, b"\x02\x00")  # without acknowledge: ignored while the error stands
    assert esc.al_error
    esc.write(0x0120, b"\x12\x00")  # PRE-OP + ack, but no mailbox SMs yet
    assert esc.al_state == AlState.INIT and esc.al_code == 0x0016
    _mailbox_sms(esc)
    esc.write(0x0120, b"\x12\x00")
    assert esc.al_state == AlState.PRE_OP and not esc.al_error
    buf = bytearray(6)
    esc.read(0x0130, buf, 0, 6)
    assert struct.unpack("<HHH", buf) == (0x02, 0, 0)


def _sdo(esc: Esc, cmd: int, index: int, sub: int, payload: bytes = b"\x00" * 4) -> bytes:
    body = struct.pack("<HBHB", 0x2000, cmd, index, sub) + payload
    msg = struct.pack("<HHBB", len(body), 0, 0, 0x03 | (1 << 4)) + body
    assert esc.write(MBX_START, msg.ljust(MBX_SIZE, b"\x00"))
    # a second request before the subdevice took the first: the full SM0 takes nothing
    assert not esc.write(MBX_START, msg.ljust(MBX_SIZE, b"\x00"))
    esc.end_of_frame()
    out = bytearray(MBX_SIZE)
    assert esc.read(MBX_START + MBX_SIZE, out, 0, MBX_SIZE)
    assert not esc.read(MBX_START + MBX_SIZE, out, 0, MBX_SIZE)  # read once: empty now
    (length,) = struct.unpack_from("<H", out, 0)
    return bytes(out[6 : 6 + length])


def test_coe_sdo_expedited_complete_access_segmented_and_aborts() -> None:
    esc = _esc()
    _mailbox_sms(esc)
    esc.write(0x0120, b"\x02\x00")
    r = _sdo(esc, 0x40, 0x1018, 1)
    assert r[2] == 0x43 and struct.unpack_from("<I", r, 6)[0] == 1  # 4 bytes, expedited
    r = _sdo(esc, 0x50, 0x1018, 0)  # complete access from subindex 0
    (size,) = struct.unpack_from("<I", r, 6)
    assert size == 2 + 16 and r[10:12] == b"\x04\x00"  # subindex 0 padded to 16 bits
    assert struct.unpack_from("<4I", r, 12) == (1, 2, 3, 4)
    r = _sdo(esc, 0x40, 0x1008, 0)  # 200 bytes: normal response, then segments
    (size,) = struct.unpack_from("<I", r, 6)
    got, toggle = r[10:], 0
    assert size == 200
    while len(got) < size:
        seg = _sdo(esc, 0x60 | toggle, 0x1008, 0)
        assert seg[2] & 0x10 == toggle
        got += seg[3:]
        toggle ^= 0x10
    assert got[:200] == b"A" * 200 and seg[2] & 0x01  # the last segment says so
    r = _sdo(esc, 0x2B, 0x2000, 0, b"\x09\x00\x00\x00")  # expedited download, 2 bytes
    assert r[2] == 0x60 and esc.od.get(0x2000, 0) == 9
    r = _sdo(esc, 0x2B, 0x2001, 0, b"\x09\x00\x00\x00")
    assert r[2] == 0x80 and struct.unpack_from("<I", r, 6)[0] == 0x06010002  # read only
    r = _sdo(esc, 0x40, 0x7777, 0)
    assert r[2] == 0x80 and struct.unpack_from("<I", r, 6)[0] == 0x06020000  # no object


def test_lrw_through_the_fmmus_counts_inputs_and_outputs(line) -> None:
    addressed(line)
    esc = line.escs[0]
    esc.al_state = AlState.PRE_OP
    _mailbox_sms(esc)
    # SM2 outputs (2 bytes at 0x1100), SM3 inputs (12 at 0x1180), FMMU0 out, FMMU1 in
    esc.write(0x0810, struct.pack("<HHBBBB", 0x1100, 2, 0x64, 0, 1, 0))
    esc.write(0x0818, struct.pack("<HHBBBB", 0x1180, 12, 0x20, 0, 1, 0))
    esc.write(0x0600, struct.pack("<IHBBHBBB3x", 0, 2, 0, 7, 0x1100, 0, 2, 1))
    esc.write(0x0610, struct.pack("<IHBBHBBB3x", 2, 12, 0, 7, 0x1180, 0, 1, 1))
    esc.write(0x0120, b"\x04\x00")
    assert esc.al_state == AlState.SAFE_OP
    (d,) = send(line, dg.Datagram(dg.Cmd.LRW, 0, 0, 0, b"\x06\x00" + b"\x00" * 12))
    assert d.wkc == 1  # SAFE-OP: inputs read, outputs not taken
    esc.write(0x0120, b"\x08\x00")
    (d,) = send(line, dg.Datagram(dg.Cmd.LRW, 0, 0, 0, b"\x06\x00" + b"\x00" * 12))
    assert d.wkc == 3  # OP: +1 inputs, +2 outputs
    assert esc.mem[0x1100:0x1102] == b"\x06\x00"
    # the frame carried the statusword latched before it (Switch On Disabled); the drive
    # obeyed the shutdown (0x0006) after it and latched Ready To Switch On for the next frame
    assert struct.unpack_from("<H", d.data, 2)[0] == 0x0240
    assert line.drives[0].state.name == "READY_TO_SWITCH_ON"
    assert esc.mem[0x1180:0x1182] == b"\x31\x02"


def test_injected_faults_parse_and_refuse_nonsense() -> None:
    f = Faults.parse(["wkc@5:3", "lose@7", "noquickstop"])
    assert f.wkc == {5: 3} and f.lose == {7} and f.no_quick_stop
    with pytest.raises(ValueError):
        Faults.parse(["wkc"])
    with pytest.raises(ValueError):
        Faults.parse(["melt@3"])
