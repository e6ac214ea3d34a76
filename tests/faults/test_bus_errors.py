"""Error frames decoded by class (linux/can/error.h), which ones trip, how they are counted, and
the start-up self-test of error-frame reception."""

from __future__ import annotations

import sys
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from faultrig import FakeErrFilterSocket  # noqa: E402

from drivers import default_codec  # noqa: E402
from rtdaemon.cycle.loop import State  # noqa: E402
from rtdaemon.fieldbus.bus_errors import (  # noqa: E402
    CAN_ERR,
    CAN_ERR_CRTL,
    decode_error_frame,
    error_frame_self_test,
)
from rtdaemon.fieldbus.collect import FrameCollector  # noqa: E402


def test_class_table_is_linux_can_error_h():
    # golden values from linux/can/error.h
    assert {c.name: int(c) for c in CAN_ERR} == {
        "TX_TIMEOUT": 0x1,
        "LOSTARB": 0x2,
        "CRTL": 0x4,
        "PROT": 0x8,
        "TRX": 0x10,
        "ACK": 0x20,
        "BUSOFF": 0x40,
        "BUSERROR": 0x80,
        "RESTARTED": 0x100,
    }
    assert int(CAN_ERR_CRTL.RX_PASSIVE) == 0x10 and int(CAN_ERR_CRTL.TX_PASSIVE) == 0x20
    assert int(CAN_ERR_CRTL.RX_WARNING) == 0x04 and int(CAN_ERR_CRTL.TX_WARNING) == 0x08


@pytest.mark.parametrize(
    "can_id,data,trip,classes",
    [
        (0x040, b"", "bus_off", ("busoff",)),
        (0x020, b"", "no_ack", ("ack",)),
        (0x004, bytes([0, 0x10]), "error_passive", ("crtl",)),
        (0x004, bytes([0, 0x20]), "error_passive", ("crtl",)),
        (0x004, bytes([0, 0x08]), None, ("crtl",)),  # TX warning: counts, no trip
        (0x004, b"", None, ("crtl",)),  # truncated: class counts, detail unknown
        (0x008, bytes(8), None, ("prot",)),
        (0x080, bytes(8), None, ("buserror",)),
        (0x100, bytes(8), None, ("restarted",)),
        (0x001, bytes(8), None, ("tx_timeout",)),
        (0x064, bytes(8), "bus_off", ("crtl", "ack", "busoff")),  # several classes: bus-off wins
        (0x000, bytes(8), None, ("unspecified",)),
    ],
)
def test_decode(can_id, data, trip, classes):
    ef = decode_error_frame(can_id, data)
    assert ef.trip == trip and ef.classes == classes
    assert ef.as_fields()["error_class"] == (trip or classes[0])


def test_collector_counts_by_class_and_flags_only_trip_classes():
    c = FrameCollector(default_codec(), 7, fd=True)
    c.begin_cycle()
    c.accept_error_frame(0x008, bytes(8))
    c.accept_error_frame(0x004, bytes([0, 0x04]))
    assert c.bus_error is None and c.rejected["error_frame"] == 2
    c.accept_error_frame(0x040)
    assert c.bus_error is not None and c.bus_error.trip == "bus_off"
    assert dict(c.error_classes) == {"prot": 1, "crtl": 1, "busoff": 1}
    c.begin_cycle()
    assert c.bus_error is None and c.error_frames == 3


class _Sock:
    def __init__(self, mask: int | None) -> None:
        self.mask = mask

    def getsockopt(self, level: int, option: int, size: int) -> bytes:
        if self.mask is None:
            raise OSError(92, "Protocol not available")
        return self.mask.to_bytes(4, "little")


class _Bus:
    def __init__(self, sock: object) -> None:
        self.socket = sock


def test_self_test():
    assert error_frame_self_test(None, "virtual") == (True, "not available on virtual (simulation)")
    assert error_frame_self_test(None, "udp_multicast")[1] == (
        "not available on udp_multicast (simulation)"
    )
    ok, text = error_frame_self_test(_Bus(_Sock(0x1FFFFFFF)), "socketcan")
    assert ok and "0x1FFFFFFF" in text
    for sock in (_Sock(0), _Sock(0x8), _Sock(None), None):
        ok, text = error_frame_self_test(_Bus(sock), "socketcan")
        assert not ok and "CAN_RAW_ERR_FILTER" in text, text
    assert isinstance(FakeErrFilterSocket(0).getsockopt(101, 2, 4), bytes)


def test_virtual_start_event_says_no_error_frames(fault_rig):
    from rtdaemon.audit import read_events

    r = fault_rig(tap=False)
    r.run(20)
    assert r.loop.state is State.ARMED
    r.close()
    start = read_events(r.trail.run_dir)[0][0]
    assert start["error_frames"] == "not available on virtual (simulation)"
    assert start["self_test_passed"] is True
    assert start["plausibility_bounds"]["torque_nm"][4] == 60.0


def test_open_bus_socketcan_requests_error_frames(monkeypatch):
    """What drivers.open_bus passes to python-can's socketcan: ignore_rx_error_frames=False
    (so CAN_RAW_ERR_FILTER is set); checked without a kernel by catching the call."""
    from drivers import open_bus

    seen = {}

    class Fake(can.BusABC):
        def __init__(self, channel, **kw):
            seen.update(kw)
            self._can_protocol = can.CanProtocol.CAN_FD
            super().__init__(channel)

        def send(self, msg, timeout=None):
            pass

        def _recv_internal(self, timeout):
            return None, False

    import drivers.bus as db

    monkeypatch.setattr(db, "_backend_class", lambda interface: Fake)
    bus = open_bus("socketcan", "can0", fd=True)
    bus.shutdown()
    assert seen["ignore_rx_error_frames"] is False
    assert seen["receive_own_messages"] is False
