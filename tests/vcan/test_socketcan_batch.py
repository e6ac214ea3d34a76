"""drivers.socketcan_batch on a real kernel (``vcan0``): recvmmsg gives what python-can gives.

Two sockets bound to vcan0 receive the same frames from a third: one read by python-can's
``recv``, one by :class:`drivers.socketcan_batch.BatchedRecv`. Every field must be equal,
the kernel's receive timestamp too (both sockets get clones of one skb). Behaviour only.
"""

from __future__ import annotations

import errno
import sys
from pathlib import Path

import can
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from vcanrig import CHANNEL, ip_link, socketcan_reason  # noqa: E402

from drivers import make_message, open_bus  # noqa: E402
from drivers.socketcan_batch import BatchedRecv, receive_function  # noqa: E402
from rtdaemon.fieldbus.bus_errors import CAN_ERR  # noqa: E402

_why = socketcan_reason()
pytestmark = [pytest.mark.vcan, pytest.mark.skipif(_why is not None, reason=str(_why))]

FIELDS = (
    "timestamp",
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
)


def _frames() -> list[can.Message]:
    out = []
    for k in range(150):  # more than two batches of 64
        n = (0, 1, 8, 12, 64)[k % 5]
        out.append(
            can.Message(
                arbitration_id=(0x100 + k) if k % 3 else (0x1ABCDE00 + k),
                is_extended_id=not k % 3,
                is_fd=True,
                bitrate_switch=bool(k % 2),
                error_state_indicator=not k % 7,
                data=bytes((k + i) & 0xFF for i in range(n)),
            )
        )
    out.append(make_message(0x123, b"\x01\x02", fd=False))  # classical, at the CAN MTU
    out.append(can.Message(arbitration_id=0x321, is_remote_frame=True, dlc=4, is_fd=False))
    out.append(can.Message(arbitration_id=int(CAN_ERR.BUSOFF), is_error_frame=True, data=bytes(8)))
    return out


def test_batched_recv_equals_python_can_recv_on_vcan0():
    sender = open_bus("socketcan", CHANNEL, fd=True)
    ref = open_bus("socketcan", CHANNEL, fd=True)
    ours = open_bus("socketcan", CHANNEL, fd=True)
    try:
        recv = receive_function(ours)
        assert isinstance(recv, BatchedRecv)
        sent = _frames()
        for m in sent:
            sender.send(m)
        want = []
        while (m := ref.recv(timeout=0)) is not None:
            want.append(m)
        got = []
        while (m := recv(0)) is not None:
            got.append(m)
        assert len(want) == len(sent) and len(got) == len(sent)
        for a, b in zip(got, want, strict=True):
            for field in FIELDS:
                assert getattr(a, field) == getattr(b, field), (field, a, b)
            assert bytes(a.data) == bytes(b.data)
        assert not any(m.is_rx for m in got)  # created on this host: MSG_DONTROUTE
        assert recv.calls == -(-len(sent) // 64) + 1  # 64 a call, then the empty queue
    finally:
        for b in (sender, ref, ours):
            b.shutdown()


def test_a_link_going_down_is_enetdown_as_with_python_can():
    ref = open_bus("socketcan", CHANNEL, fd=True)
    ours = open_bus("socketcan", CHANNEL, fd=True)
    recv = receive_function(ours)
    try:
        ip_link("set", CHANNEL, "down")
        with pytest.raises(can.CanOperationError) as theirs:
            ref.recv(timeout=0.1)
        with pytest.raises(can.CanOperationError) as mine:
            recv(0)
        assert theirs.value.error_code == mine.value.error_code == errno.ENETDOWN
    finally:
        ip_link("set", CHANNEL, "up")
        ref.shutdown()
        ours.shutdown()


def test_a_positive_timeout_waits_for_the_next_frame():
    sender = open_bus("socketcan", CHANNEL, fd=True)
    ours = open_bus("socketcan", CHANNEL, fd=True)
    recv = receive_function(ours)
    try:
        assert recv(0.05) is None  # nothing comes: None after the wait
        sender.send(make_message(0x555, b"\xaa", fd=True))
        m = recv(1.0)
        assert m is not None and m.arbitration_id == 0x555 and bytes(m.data) == b"\xaa"
    finally:
        sender.shutdown()
        ours.shutdown()
