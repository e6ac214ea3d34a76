"""CANopen Safety (EN 50325-5) on the cia402 profile (``cia402.srdo``): the STOP and the joint
torques as SRDOs, a frame and its bitwise inverse; SCT and SRVT on the simulated drives."""

from __future__ import annotations

import dataclasses

import can
import pytest
from cia402rig import Pair

from drivers.cia402 import DriveState
from rtdaemon.config import replace
from rtdaemon.fieldbus.cia402 import SRDO_STOP_COB_IDS, Cia402Rejection, srdo_ids


@pytest.fixture
def srdo_pair(cfg):
    on = replace(cfg, cia402=dataclasses.replace(cfg.cia402, srdo=True))
    made = []

    def make() -> Pair:
        p = Pair(on)
        made.append(p)
        assert p.fb.start().ok, p.fb.start_report.why if p.fb.start_report else ""
        return p

    yield make
    for p in made:
        p.close()


def _frame(can_id: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_the_torques_come_as_srdo_pairs_and_the_daq_tpdos_are_off(srdo_pair):
    p = srdo_pair()
    seen: list[int] = []
    p.run(3, before_read=lambda q: None)
    book = p.fb.book
    assert book.complete and not book.rejected
    assert any("SRDO" in k for k in p.fb.start_report.fields["pdo_mapping"])
    # what is on the wire: the DAQ's SRDO pairs, no DAQ TPDO
    p.fb.begin_cycle(p.cycle)
    p.sim.service()
    while (m := p.bus_tool.recv(0)) is not None:
        seen.append(m.arbitration_id)
    assert {*srdo_ids(8, 0), *srdo_ids(8, 1)} <= set(seen)
    assert 0x188 not in seen and 0x288 not in seen
    assert p.sim.srdo_valid > 0  # the drives took the daemon's "run" refreshes


def test_a_corrupt_torque_srdo_pair_is_a_fault(srdo_pair):
    p = srdo_pair()
    p.run(2)
    normal, inverted = srdo_ids(8, 0)

    def corrupt(q: Pair) -> None:
        q.bus_tool.send(_frame(normal, bytes(8)))
        q.bus_tool.send(_frame(inverted, bytes(8)))  # not the inverse of zeros

    p.run(1, before_read=corrupt)
    assert p.faults, "no fault"
    code, detail = p.faults[0][1]
    assert code == "BAD_FRAMES" and detail["reason"] == Cia402Rejection.SRDO_INVALID
    assert "bitwise inverse" in detail["why"]


def test_the_stop_srdo_stops_the_drives_on_its_own(srdo_pair):
    p = srdo_pair()
    p.run(3)
    # the drives lose every RPDO quick stop: only the SRDO path is left
    p.sim._rpdo_of = {}
    p.fb.write_stop(1, 0x7F, p.cycle)
    p.run(3)
    assert p.sim.srdo_stops >= 1
    assert set(p.sim.state) == {DriveState.QUICK_STOP_ACTIVE}
    assert p.fb.drives_quick_stopped() and p.faults == []
    assert SRDO_STOP_COB_IDS == (0x17F, 0x180)


def test_no_stop_srdo_within_the_sct_brakes_the_arm(srdo_pair, cfg):
    p = srdo_pair()
    p.run(3)
    p.fb._send_stop_srdo = lambda command: True  # heartbeats go on, the SRDO refresh stops
    p.run(40)
    assert p.sim.brake_reason == "srdo_sct_expired"
    sct_cycles = round(cfg.cia402.srdo_stop_sct_ms * 1e-3 / cfg.cycle.period_s)
    assert p.sim.brake_applied_s == pytest.approx((2 + sct_cycles) * cfg.cycle.period_s, abs=2e-3)


def test_an_invalid_stop_srdo_puts_the_drives_in_their_safe_state(srdo_pair):
    p = srdo_pair()
    p.run(3)
    normal, inverted = SRDO_STOP_COB_IDS
    p.bus_tool.send(_frame(normal, b"\x00\x00"))
    p.bus_tool.send(_frame(inverted, b"\x00\x00"))  # not the inverse
    p.sim.service()
    assert p.sim.brake_reason == "srdo_invalid"
    assert p.sim.invalid_frames["srdo_invalid"] == 1
