"""drivers.socketcan_batch against python-can's own parser, on this host.

``recvmmsg`` works on any datagram socket. A pair of AF_UNIX datagram sockets with
``SO_TIMESTAMPNS`` carries ``canfd_frame`` bytes exactly as a CAN_RAW socket hands them over
(72 bytes for CAN FD, 16 for classical, the kernel's receive timestamp in a control message), so
the same random frames sent to two pairs are read once by python-can's ``capture_message`` and
once by :class:`BatchedRecv`: the messages must be equal field for field. On a real kernel the
same is checked on vcan0 (tests/vcan/test_socketcan_batch.py).
"""

from __future__ import annotations

import socket
import struct

import can
import pytest
from can.interfaces.socketcan.socketcan import capture_message
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import open_bus
from drivers.socketcan_batch import (
    BatchedRecv,
    BatchReceiver,
    receive_function,
    receive_many_function,
)

SO_TIMESTAMPNS = 35
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


class _PairBus:
    """What BatchedRecv needs of a python-can SocketCAN bus: its socket and channel."""

    def __init__(self, sock: socket.socket, channel: str) -> None:
        self.socket = sock
        self.channel = channel


def _pair() -> tuple[socket.socket, socket.socket]:
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    b.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    b.setblocking(False)
    return a, b


@st.composite
def frames(draw) -> bytes:
    """One canfd_frame or can_frame as the kernel hands it over (flags in the id word)."""
    fd = draw(st.booleans())
    ext = draw(st.booleans())
    ident = draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF))
    word = ident | (CAN_EFF_FLAG if ext else 0)
    if not fd and draw(st.integers(0, 9)) == 0:
        word |= CAN_RTR_FLAG
    if draw(st.integers(0, 9)) == 0:
        word |= CAN_ERR_FLAG
    if fd:
        n = draw(st.sampled_from(FD_LENGTHS))
        flags = draw(st.integers(0, 3))  # BRS, ESI
    else:
        n = draw(st.integers(0, 8))
        flags = 0
    data = draw(st.binary(min_size=n, max_size=n))
    size = 64 if fd else 8
    return struct.pack("<IBBBB", word, n, flags, 0, 0) + data.ljust(size, b"\0")


def _same(a: can.Message, b: can.Message) -> None:
    """Equal but for the timestamp: two socket pairs, two receive times (on vcan0 both
    sockets get the same frame's stamp, and there it is compared exactly)."""
    assert abs(a.timestamp - b.timestamp) < 5.0
    for field in (
        "arbitration_id",
        "is_extended_id",
        "is_remote_frame",
        "is_error_frame",
        "is_fd",
        "is_rx",
        "bitrate_switch",
        "error_state_indicator",
        "dlc",
        "channel",
    ):
        assert getattr(a, field) == getattr(b, field), field
    assert bytes(a.data) == bytes(b.data)


@settings(max_examples=60, deadline=None)
@given(st.lists(frames(), min_size=0, max_size=150))
def test_batched_frames_equal_python_cans_capture_message(batch):
    ref_tx, ref_rx = _pair()
    our_tx, our_rx = _pair()
    try:
        for raw in batch:
            ref_tx.send(raw)
            our_tx.send(raw)
        recv = BatchedRecv(_PairBus(our_rx, "vcan0"), capacity=64)
        got = []
        while (m := recv(0)) is not None:
            got.append(m)
        assert len(got) == len(batch)
        for m in got:
            want = capture_message(ref_rx)
            assert want is not None
            want.channel = "vcan0"  # python-can's recv stamps the bus's channel the same way
            _same(m, want)
        # one call per 64 frames, and one that finds the queue empty
        assert recv.calls == -(-len(batch) // 64) + 1
        assert recv.frames == len(batch)
    finally:
        for s in (ref_tx, ref_rx, our_tx, our_rx):
            s.close()


@settings(max_examples=40, deadline=None)
@given(st.lists(frames(), min_size=0, max_size=150), st.integers(1, 100))
def test_many_gives_the_frames_recv_gives_a_batch_at_a_time(batch, max_frames):
    """``many(k)``: the same messages as ``recv(0)`` one by one, in order, at most ``k`` and
    at most one ``recvmmsg`` batch per call (the drain looks at its clock between them)."""
    one_tx, one_rx = _pair()
    many_tx, many_rx = _pair()
    try:
        for raw in batch:
            one_tx.send(raw)
            many_tx.send(raw)
        one = BatchedRecv(_PairBus(one_rx, "vcan0"), capacity=64)
        many = BatchedRecv(_PairBus(many_rx, "vcan0"), capacity=64)
        want = []
        while (m := one(0)) is not None:
            want.append(m)
        got: list[can.Message] = []
        while part := many.many(max_frames):
            assert len(part) <= min(max_frames, 64)
            got.extend(part)
        assert len(got) == len(want) == len(batch)
        for a, b in zip(got, want, strict=True):
            _same(a, b)
        assert many.frames == len(batch)
        assert receive_many_function(many, _PairBus(many_rx, "vcan0")) == many.many
    finally:
        for s in (one_tx, one_rx, many_tx, many_rx):
            s.close()


def test_timestamps_are_the_kernels_receive_times_in_order():
    tx, rx = _pair()
    try:
        for k in range(5):
            tx.send(struct.pack("<IBBBB", 0x100 + k, 1, 0, 0, 0) + bytes([k]).ljust(8, b"\0"))
        r = BatchReceiver(rx.fileno(), capacity=8)
        assert r.fill() == 5
        ts = r.timestamps_s(5)
        # python-can's arithmetic on the same timespec, bit for bit
        for i in range(5):
            sec, nsec = (int(x) for x in r._ts[i])
            assert ts[i] == sec + nsec * 1e-9
        assert all(ts[i] <= ts[i + 1] for i in range(4)) and ts[0] > 1e9  # wall clock, seconds
        assert list(r.can_id[:5]) == [0x100 + k for k in range(5)]
        assert list(r.mtu[:5]) == [16] * 5
        assert r.fill() == 0  # empty: EAGAIN is 0 frames, not an error
    finally:
        tx.close()
        rx.close()


def test_a_socket_without_timestamps_is_refused_not_misread():
    """python-can sets SO_TIMESTAMPNS on its socket; a frame without the control message
    would read as time 0: the receiver says so instead."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    try:
        a.send(bytes(16))
        with pytest.raises(can.CanOperationError, match="SO_TIMESTAMPNS"):
            BatchReceiver(b.fileno()).fill()
    finally:
        a.close()
        b.close()


def test_a_failing_call_is_python_cans_error_with_the_errno():
    import errno

    tx, rx = _pair()
    r = BatchReceiver(rx.fileno())
    tx.close()
    rx.close()  # the descriptor is gone: EBADF, as a vanished socket would give
    with pytest.raises(can.CanOperationError) as info:
        r.fill()
    assert info.value.error_code == errno.EBADF


def test_every_other_bus_keeps_its_own_recv():
    bus = open_bus("virtual", "socketcan_batch_test", fd=True)
    try:
        assert receive_function(bus) == bus.recv
    finally:
        bus.shutdown()
