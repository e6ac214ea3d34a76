"""The STOP's reaction on the cia402 profile: the stop category as the controlword's command
(disable voltage, quick stop, halt), the clamp release in the manufacturer object 0x2101 on the
drives' RPDO2 (one COB-ID, 0x37F, every drive consumes), both in the cycle of the STOP, no SDO;
the golden bytes of those frames, a reaction 0 that sends the STOP of before byte for byte, the
objects in the shipped EDS and written at start-up, and the simulated drives performing what
the frames ask. The issue's clamp end to end is tests/identification/test_clamp_release_cia402.py.
"""

from __future__ import annotations

import canopen
import pytest

from drivers.cia402 import (
    CLAMP_RELEASE_OBJECT,
    STOP_CATEGORY_CONTROLWORD,
    DriveState,
    controlword_stop_category,
)
from drivers.tables import StopRelease, encode_reaction
from rtdaemon.config import load_config
from rtdaemon.fieldbus.cia402 import release_cob_id
from sim_bus.controller import ControlMode
from tests.cia402.cia402rig import CONFIG, ROOT, Pair

CFG = load_config(CONFIG)
N = CFG.n_joints


@pytest.fixture
def pair():
    p = Pair(CFG, "free_motion")
    rep = p.fb.start()
    assert rep.ok, rep.why
    p.run(5)
    yield p
    p.close()


def _drain(bus) -> list[tuple[int, bytes]]:
    out = []
    while (msg := bus.recv(timeout=0)) is not None:
        out.append((msg.arbitration_id, bytes(msg.data)))
    return out


def _stop_frames(p: Pair, reaction: int | None) -> list[tuple[int, bytes]]:
    """The frames one STOP puts on the bus (seen by a third node), after ``reaction``."""
    _drain(p.bus_tool)
    if reaction is not None:
        p.fb.set_stop_reaction(reaction)
    assert p.fb.write_stop(1, 0b1, p.cycle)
    return _drain(p.bus_tool)


#: the STOP of before: quick stop (0x0002) to RPDO1 of every drive, then the stop SRDO pair
BEFORE = [(0x200 + j, b"\x02\x00") for j in range(1, N + 1)] + [
    (0x17F, b"\x01\x00"),
    (0x180, b"\xfe\xff"),
]


def test_the_shipped_eds_declares_the_reaction_objects():
    od = canopen.import_od(str(ROOT / "config" / "cia402_drive.eds"), 1)
    release = od[CLAMP_RELEASE_OBJECT]
    assert 0x2000 <= CLAMP_RELEASE_OBJECT <= 0x5FFF  # the manufacturer-specific area
    assert release.data_type == canopen.objectdictionary.UNSIGNED8 and release.pdo_mappable
    assert release.default == 0  # a drive never asked holds
    assert od[0x605D].name == "Halt option code"
    assert od[0x1401][1].default == 0x301 and od[0x1601][0].default == 0


def test_the_release_rpdo_is_mapped_and_written_at_start_up(pair):
    assert pair.fb.mapping["0x37F (every drive)"] == ["0x2101:00"]
    for j in range(1, N + 1):
        drive = pair.sim.local[j]
        assert drive.sdo[0x1401][1].raw == release_cob_id(CFG.cia402.daemon_node_id) == 0x37F
        assert drive.sdo[0x1401][2].raw == 255  # asynchronous: acted on receipt
        assert drive.sdo[0x1601][0].raw == 1 and drive.sdo[0x1601][1].raw == 0x21010008
        assert drive.sdo[0x605D].raw == 2  # halt on the quick stop ramp


def test_a_reaction_of_0_sends_the_stop_of_before_byte_for_byte(pair):
    assert _stop_frames(pair, None) == BEFORE  # never set
    assert _stop_frames(pair, 0) == BEFORE
    # category 1 without a release (the trip's own STOP) is the same frames too
    assert _stop_frames(pair, encode_reaction(1)) == BEFORE


@pytest.mark.parametrize(
    "category,release,cw,rel",
    [
        (0, StopRelease.NONE, b"\x00\x00", None),  # disable voltage
        (1, StopRelease.BACK_OFF, b"\x02\x00", b"\x01"),  # quick stop, back off
        (1, StopRelease.FLOAT, b"\x02\x00", b"\x02"),
        (2, StopRelease.BACK_OFF, b"\x0f\x01", b"\x01"),  # halt on enable operation
    ],
)
def test_golden_bytes_of_the_stop_with_a_reaction(pair, category, release, cw, rel):
    frames = _stop_frames(pair, encode_reaction(category, release))
    want = [(0x37F, rel)] if rel is not None else []  # the release first: read before the stop
    want += [(0x200 + j, cw) for j in range(1, N + 1)] + BEFORE[-2:]
    assert frames == want
    assert controlword_stop_category(int.from_bytes(cw, "little")) == category
    assert STOP_CATEGORY_CONTROLWORD[category] == int.from_bytes(cw, "little")


def _stop_and_run(p: Pair, reaction: int, cycles: int) -> None:
    p.fb.set_stop_reaction(reaction)
    for _ in range(cycles):
        p.fb.write_stop(1, 0b1, p.cycle)
        p.run(1)


def test_category_2_halts_the_drives_powered_and_the_daemon_confirms_it(pair):
    _stop_and_run(pair, encode_reaction(2), 30)
    sim = pair.sim
    assert sim.stop_category == 2 and sim.brake_reason == "stop"
    # the stop SRDO (the safety stop) quick-stops them too: powered either way
    assert all(s in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE) for s in sim.state)
    assert not [f for _, f in pair.faults if f[0] == "DRIVE_FAULT"], pair.faults
    assert pair.fb.drives_quick_stopped()


def test_category_0_removes_power_and_no_release_follows(pair):
    _stop_and_run(pair, encode_reaction(0), 30)
    sim = pair.sim
    assert sim.stop_category == 0
    assert all(s is DriveState.SWITCH_ON_DISABLED for s in sim.state)
    assert not [f for _, f in pair.faults if f[0] == "DRIVE_FAULT"], pair.faults
    _stop_and_run(pair, encode_reaction(0, StopRelease.FLOAT), 5)
    assert sim.release_asked_s is None  # no power, no release


def test_a_release_asked_later_is_taken_by_the_stopped_drives(pair):
    _stop_and_run(pair, encode_reaction(1), 200)  # the trip's STOP; the arm comes to hold
    sim = pair.sim
    assert sim.stop_category == 1 and sim.release_asked_s is None
    assert sim.controller.mode is ControlMode.HOLDING
    _stop_and_run(pair, encode_reaction(1, StopRelease.FLOAT), 3)
    assert sim.release_code == [int(StopRelease.FLOAT)] * N
    assert sim.release_mode == "float" and sim.controller.mode is ControlMode.FLOATING
    assert sim.truth_summary()["cia402"]["release_codes"] == [2] * N


def test_the_back_off_parameters_are_written_at_start_up_and_used_by_the_drives():
    import dataclasses

    from rtdaemon.config import replace

    cfg = replace(
        CFG, reaction=dataclasses.replace(CFG.reaction, back_off_m=0.02, release_time_s=0.1)
    )
    p = Pair(cfg, "free_motion")
    try:
        p.sim.back_off_m = p.sim.release_time_s = 0.5  # not the config's: what the drives hold
        assert p.fb.start().ok
        for j in range(1, N + 1):
            assert p.sim.local[j].sdo[0x2102].raw == 20  # mm
            assert p.sim.local[j].sdo[0x2103].raw == 100  # ms
        assert (p.sim.back_off_m, p.sim.release_time_s) == (0.02, 0.1)
    finally:
        p.close()
