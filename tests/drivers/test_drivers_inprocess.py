"""drivers.inprocess: the in-process bus delivers what python-can's ``virtual`` delivers (ids,
payloads, flags, ``is_rx``, channel, own messages), without sharing a message between
receivers, bounded, with filters and timeouts; and a lockstep daemon on it decides exactly what
it decides on ``virtual``."""

import itertools
import threading

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import open_bus
from drivers.inprocess import QUEUE_MAX_FRAMES, InProcessBus

_names = itertools.count()


def _channel() -> str:
    return f"test-inprocess-{next(_names)}"


def _frame(can_id: int, data: bytes, fd: bool) -> can.Message:
    return can.Message(
        arbitration_id=can_id, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd
    )


def _drain(bus: can.BusABC) -> list[tuple]:
    out = []
    while (m := bus.recv(0)) is not None:
        out.append(
            (
                m.arbitration_id,
                bytes(m.data),
                m.dlc,
                m.is_fd,
                m.bitrate_switch,
                m.is_rx,
                m.is_error_frame,
                m.is_remote_frame,
            )
        )
    return out


frames = st.lists(
    st.tuples(
        st.sampled_from(["a", "b"]),  # the sender
        st.integers(0, 0x7FF),
        st.binary(min_size=0, max_size=8),
    ),
    max_size=40,
)


@settings(max_examples=60, deadline=None)
@given(frames, st.booleans())
def test_it_delivers_what_virtual_delivers(sent, own):
    got = {}
    for interface in ("virtual", "inprocess"):
        ch = _channel()
        a = open_bus(interface, ch, fd=False, receive_own_messages=own)
        b = open_bus(interface, ch, fd=False)
        try:
            for who, can_id, data in sent:
                (a if who == "a" else b).send(_frame(can_id, data, False))
            got[interface] = (_drain(a), _drain(b))
        finally:
            a.shutdown()
            b.shutdown()
    assert got["inprocess"] == got["virtual"]


def test_each_receiver_gets_its_own_message_stamped_with_the_channel():
    ch = _channel()
    a, b, c = (InProcessBus(ch, fd=True) for _ in range(3))
    try:
        sent = _frame(0x181, bytes(range(8)), True)
        a.send(sent)
        mb, mc = b.recv(0), c.recv(0)
        assert mb is not mc and mb is not sent
        assert mb.data is not mc.data
        mb.data[0] = 0xFF  # a receiver's change is its own
        assert mc.data[0] == 0 and sent.data[0] == 0
        assert mb.channel == ch and mb.is_rx and mb.timestamp > 1e9
        assert a.recv(0) is None  # no own messages unless asked
        assert a.protocol is can.CanProtocol.CAN_FD
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_a_full_receiver_refuses_like_virtual_and_a_shut_bus_leaves_the_channel():
    ch = _channel()
    a, b = InProcessBus(ch), InProcessBus(ch)
    try:
        msg = _frame(0x100, b"\x01", False)
        for _ in range(QUEUE_MAX_FRAMES):
            a.send(msg)
        with pytest.raises(can.CanOperationError):
            a.send(msg)
        assert len(_drain(b)) == QUEUE_MAX_FRAMES
        b.shutdown()
        a.send(msg)  # nobody left to receive: no error, nothing queued anywhere
        with pytest.raises(can.CanOperationError):
            b.recv(0)
    finally:
        a.shutdown()
        b.shutdown()


def test_filters_and_a_blocking_receive_from_another_thread():
    ch = _channel()
    a = InProcessBus(ch)
    b = InProcessBus(ch, can_filters=[{"can_id": 0x181, "can_mask": 0x7FF}])
    try:
        a.send(_frame(0x100, b"", False))
        a.send(_frame(0x181, b"\x02", False))
        assert b.recv(0).arbitration_id == 0x181
        assert b.recv(0) is None
        assert b.recv(0.01) is None  # times out
        t = threading.Timer(0.05, lambda: a.send(_frame(0x181, b"\x03", False)))
        t.start()
        got = b.recv(5.0)
        t.join()
        assert got is not None and bytes(got.data) == b"\x03"
    finally:
        a.shutdown()
        b.shutdown()


def test_a_lockstep_daemon_decides_the_same_on_both_transports(tmp_path):
    from pathlib import Path

    from rtdaemon.audit import read_frames, read_trace
    from rtdaemon.config import load_config
    from rtdaemon.tools.rig import Rig
    from sim_bus.responder import torque_offset

    cfg = load_config(Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml")
    out = {}
    for transport in ("virtual", "inprocess"):
        with Rig(
            cfg,
            hold_q=np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0]),
            tamper=torque_offset(3, 100, -20.0),
            audit_parent=tmp_path / transport,
            transport=transport,
        ) as r:
            r.run(300)
            trips = [(t.cycle, t.reason, t.joint_mask) for t in r.loop.trips]
        trace, _ = read_trace(r.trail.run_dir)
        out[transport] = (trips, trace["residual_nm"].copy(), trace["state"].copy())
        # the daemon's own frames carry the channel received ones do: one channel in the log
        frames = read_frames(r.trail.run_dir)
        assert len(set(frames["channel"].tolist())) == 1, transport
    assert out["virtual"][0] and out["inprocess"][0] == out["virtual"][0]
    np.testing.assert_array_equal(out["inprocess"][1], out["virtual"][1])
    np.testing.assert_array_equal(out["inprocess"][2], out["virtual"][2])
