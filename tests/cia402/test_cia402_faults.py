"""The fault matrix's CANopen rows, through the daemon's loop on a lockstep rig (the judge's
verdict and the STOP as the trip says it) and at the profile (what it hands the judge)."""

from __future__ import annotations

import struct
from typing import Any

import pytest
from cia402rig import scenario  # noqa: I001  (tests/cia402, on sys.path by conftest.py)

from drivers import StopReason
from drivers.cia402 import Command
from rtdaemon.cycle.loop import State
from rtdaemon.fieldbus.cia402 import Cia402Rejection
from rtdaemon.tools.rig import Rig
from sim_bus.cia402 import EMCY_HEARTBEAT_ERROR

N = 200  #: the cycle a fault is injected in (the daemon is armed by then)


class Inject:
    """A peer of the rig: at cycle N (after the drives answered SYNC N), do ``what``."""

    def __init__(self, what: Any, at: int = N) -> None:
        self.what = what
        self.at = at
        self.done = False

    def __call__(self, rig: Rig) -> bool:
        if not self.done and rig.loop.clock.cycle >= self.at:
            self.done = True
            self.what(rig)
            return True
        return False


def _run(cfg, tmp_path, inject: Any, cycles: int = N + 120):
    rig = Rig(
        cfg,
        scenario=scenario(cfg),
        sniffer=True,
        peers=[Inject(inject)],
        audit_parent=tmp_path,
    )
    with rig:
        rig.run(cycles)
        trip = rig.loop.supervisor.trip
        state = rig.loop.supervisor.state
        node = rig.node
        stops = node.quick_stops
    return trip, state, node, stops


def _send(rig: Rig, can_id: int, data: bytes) -> None:
    import can

    assert rig.bus_sniffer is not None
    rig.bus_sniffer.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=False))


def test_the_rig_arms_and_runs_clean(cfg, tmp_path):
    trip, state, node, stops = _run(cfg, tmp_path, lambda rig: None)
    assert trip is None and state is State.ARMED and stops == 0


def test_emcy_trips_drive_fault_with_the_code_named(cfg, tmp_path):
    trip, state, node, stops = _run(cfg, tmp_path, lambda rig: rig.node.inject_fault(3, 0x2310))
    assert state is State.STOPPED and trip.reason is StopReason.DRIVE_FAULT
    assert trip.cycle == N  # the EMCY is read in the cycle it came
    assert trip.fields["emcy_code"] == "0x2310"
    assert trip.fields["emcy_name"] == "Continuous over current"
    assert trip.fields["node"] == 3
    assert stops == cfg.n_joints - 1  # every drive but the faulted one quick-stopped


def test_heartbeat_consumer_timeout(cfg, tmp_path):
    def silence(rig: Rig) -> None:
        rig.node._hb_ms[8] = 0  # the DAQ's heartbeat producer stops

    trip, state, node, stops = _run(cfg, tmp_path, silence, cycles=N + 600)
    assert trip.reason is StopReason.DRIVE_FAULT
    assert trip.fields["heartbeat"] == "silent" and trip.fields["node"] == 8
    consumer = cfg.faults.heartbeat_consumer_s
    # silent since its last heartbeat (at most one 100 ms period before N) for the consumer time
    assert N + consumer * 1e3 - 100 <= trip.cycle <= N + consumer * 1e3 + 2


@pytest.mark.parametrize(
    "state, why", [(127, "not OPERATIONAL"), (4, "not OPERATIONAL"), (0, "restarted")]
)
def test_nmt_state_change_and_unexpected_boot_up(cfg, tmp_path, state, why):
    trip, st, node, stops = _run(cfg, tmp_path, lambda rig: _send(rig, 0x705, bytes((state,))))
    assert trip.reason is StopReason.DRIVE_FAULT and trip.cycle == N
    assert trip.fields["heartbeat"] == "state" and trip.fields["node"] == 5
    assert why in trip.fields["why"]


def test_a_second_producer_of_a_cob_id_trips(cfg, tmp_path):
    trip, state, node, stops = _run(cfg, tmp_path, lambda rig: _send(rig, 0x182, bytes(8)))
    assert trip.reason is StopReason.E2E_FAULT and trip.cycle == N
    assert trip.fields["reason"] == Cia402Rejection.SECOND_PRODUCER
    assert trip.fields["cob_id"] == "0x182"


def test_pdos_of_the_wrong_length_are_rejected_and_a_run_of_them_trips(cfg, tmp_path):
    many = cfg.faults.bad_frame_max_in_window + 1

    def short(rig: Rig) -> None:
        for _ in range(many):
            _send(rig, 0x281, bytes(3))  # drive 1's status TPDO is 4 bytes

    trip, state, node, stops = _run(cfg, tmp_path, short)
    assert trip.reason is StopReason.E2E_FAULT and trip.cycle == N
    assert trip.fields["counts"] == {"wrong_length": many}


def test_a_foreign_sync_is_a_foreign_master(cfg, tmp_path):
    trip, state, node, stops = _run(cfg, tmp_path, lambda rig: _send(rig, 0x080, b""))
    assert trip is not None and trip.fault.name == "FOREIGN_MASTER" and trip.cycle == N
    assert trip.fields["cob_id"] == "0x080"


def test_quick_stop_reaches_every_drive_in_the_trip_cycle(cfg, tmp_path):
    trip, state, node, stops = _run(cfg, tmp_path, lambda rig: _send(rig, 0x706, bytes((127,))))
    assert trip.cycle == N
    assert stops == cfg.n_joints
    assert node.brake_reason == "stop" and node.stop_received_s == pytest.approx(
        (N + 1) * cfg.cycle.period_s
    )


# ---------------------------------------------------------------- at the profile


def test_quick_stop_not_confirmed_is_a_fault(pair, cfg):
    p = pair()
    assert p.fb.start().ok
    p.run(5)
    p.sim._quick_stop = lambda j: None  # the drives take the command but do not stop
    orig = p.sim._controlword

    def deaf(j: int, word: int) -> None:
        if word != int(Command.QUICK_STOP):
            orig(j, word)

    p.sim._controlword = deaf
    p.fb.write_stop(int(StopReason.OPERATOR), 0x7F, p.cycle)
    p.run(10)
    bound = p.fb._confirm_cycles
    assert p.faults, "no fault"
    cycle, (code, detail) = p.faults[0]
    assert code == "DRIVE_FAULT" and detail["why"] == "quick stop not confirmed"
    assert detail["drives"] == list(range(1, 8))
    # sent after cycle 4's read (as the loop sends it in the cycle it trips): judged from 4 on
    assert cycle == 4 + bound + 1
    assert not p.fb.drives_quick_stopped()


def test_quick_stop_confirmed_in_time_is_no_fault(pair):
    p = pair()
    assert p.fb.start().ok
    p.run(5)
    p.fb.write_stop(int(StopReason.OPERATOR), 0x7F, p.cycle)
    p.run(10)
    assert p.faults == [] and p.fb.drives_quick_stopped()


def test_emcy_of_wrong_length_and_error_reset(pair):
    p = pair()
    assert p.fb.start().ok

    def frames(q) -> None:
        import can

        q.bus_tool.send(can.Message(arbitration_id=0x083, data=bytes(7), is_extended_id=False))
        reset = struct.pack("<HB5s", 0, 0, bytes(5))
        q.bus_tool.send(can.Message(arbitration_id=0x083, data=reset, is_extended_id=False))

    p.run(1, before_read=frames)
    assert p.fb.book.rejected["wrong_length"] == 1
    assert p.faults == []


def test_the_drives_brake_on_their_own_when_the_daemon_goes_silent(pair, cfg):
    p = pair()
    assert p.fb.start().ok
    p.run(5)
    # SYNCs go on, the daemon's heartbeat stops: the drives' consumer time (0x1016, 30 ms)
    for _ in range(40):
        p.fb.begin_cycle(p.cycle)
        p.sim.service()
        p.cycle += 1
    assert p.sim.brake_reason == "daemon_heartbeat_lost"
    assert p.sim.emcy_sent >= cfg.n_joints
    assert p.sim.heartbeat_lost_s == pytest.approx(
        p.sim.plant.t_s - (40 - 30) * cfg.cycle.period_s, abs=2 * cfg.cycle.period_s
    )
    assert EMCY_HEARTBEAT_ERROR == 0x8130


def test_a_backlog_pdo_is_superseded_not_a_second_producer(pair):
    """A PDO queued before this cycle's SYNC (the previous cycle's, read late) and this
    cycle's: the newer replaces it; one stamped after the SYNC would be a second producer."""
    import can

    p = pair()
    assert p.fb.start().ok
    p.run(3)
    late = can.Message(arbitration_id=0x182, data=bytes(8), is_extended_id=False)
    p.bus_tool.send(late)  # stamped now, before the next SYNC
    p.run(1)
    book = p.fb.book
    assert p.faults == [] and book.superseded == 1 and book.complete
    assert book.motor_position_rad[1] != 0.0  # the drive's own value, not the late zeros
    p.run(1, before_read=lambda q: q.bus_tool.send(late))  # after this SYNC: two producers
    assert p.faults and p.faults[0][1][1]["reason"] == "second_producer"
