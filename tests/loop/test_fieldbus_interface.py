"""The loop knows the Fieldbus interface, not the profile: a start-up failure keeps the daemon
STOPPED saying why (and a re-arm tries the start again), a fault only a profile can see
(``book.profile_fault``) trips with the code and detail the profile names."""

import time

from drivers import StopReason
from rtdaemon.audit import read_events
from rtdaemon.cycle.faults import FaultCode
from rtdaemon.cycle.loop import State
from rtdaemon.fieldbus.interface import Fieldbus, StartReport
from rtdaemon.fieldbus.native import NativeFieldbus


def _events(rig, kind, timeout_s=10.0):
    """The run's ``kind`` events on disk, waiting for the first one up to ``timeout_s``: the
    writer writes events at its next tick, not in the cycle (a few hundred lockstep cycles can
    take less than a tick)."""
    deadline = time.monotonic() + timeout_s
    while True:
        events, _ = read_events(rig.trail.run_dir)
        found = [e for e in events if e["event"] == kind]
        if found or time.monotonic() > deadline:
            return found
        time.sleep(0.01)


def test_the_native_profile_is_a_fieldbus(rig):
    r = rig()
    assert isinstance(r.loop.fieldbus, Fieldbus)
    assert r.loop.fieldbus.profile == "native"
    assert r.loop.collector is r.loop.fieldbus.book


def test_a_failed_start_keeps_the_daemon_stopped_and_a_rearm_tries_again(rig, monkeypatch):
    attempts = []

    def failing_start(self):
        attempts.append(1)
        if len(attempts) == 1:
            return StartReport(False, "SDO abort 0x06020000 at node 3, 0x1A00: no such object")
        return StartReport(True)

    monkeypatch.setattr(NativeFieldbus, "start", failing_start)
    r = rig()
    r.run(300)
    loop = r.loop
    assert loop.state is State.STOPPED
    trip = loop.trips[0]
    assert trip.reason is StopReason.DRIVE_FAULT
    assert trip.fields["code"] == "DRIVE_FAULT"
    assert "SDO abort 0x06020000" in str(trip.fields)
    (start,) = _events(r, "start")
    assert start["fieldbus"]["started"] is False
    assert "0x1A00" in start["fieldbus"]["why"]
    ok, why = loop.rearm()
    assert len(attempts) == 2  # the re-arm started the fieldbus again
    r.run(200)
    if not ok:  # the cause must have been absent for REARM_CLEAN_S first
        ok, why = loop.rearm()
    assert ok, why
    r.run(50)
    assert loop.state is State.ARMED


def test_a_profile_fault_trips_with_its_code_and_detail(rig, monkeypatch):
    read = NativeFieldbus.read

    def read_with_emcy(self, ev, window):
        read(self, ev, window)
        if ev.cycle >= 150:
            self.book.profile_fault = (
                "DRIVE_FAULT",
                {"node": 4, "emcy_code": "0x2310", "name": "continuous over-current"},
            )
        else:
            self.book.profile_fault = None

    monkeypatch.setattr(NativeFieldbus, "read", read_with_emcy)
    r = rig()
    r.run(300)
    loop = r.loop
    assert loop.state is State.STOPPED
    trip = loop.trips[0]
    assert trip.cycle == 150
    assert trip.reason is StopReason.DRIVE_FAULT
    assert trip.fields["code"] == FaultCode.DRIVE_FAULT.name
    assert trip.fields["emcy_code"] == "0x2310", trip.fields
