"""Many SocketCAN frames in one system call: ``recvmmsg(2)`` beside python-can's socket.

python-can's ``SocketcanBus.recv`` costs one ``select`` and one ``recvmsg`` per frame, and the
daemon's read polls with ``recv(0)``: every frame of a cycle, and every look at an empty queue,
is two system calls and their Python around them. The kernel offers ``recvmmsg``, which fills
an array of message headers in one call; Python's :mod:`socket` does not wrap it, so this module
calls libc's through :mod:`ctypes`, on python-can's own socket (its filters, ``CAN_RAW_FD_FRAMES``,
error-frame mask, loopback options and ``SO_TIMESTAMPNS`` stay exactly as python-can set them).

:class:`BatchReceiver` owns, built once, the header array, one 72-byte ``canfd_frame`` buffer
and one control buffer per slot, and NumPy views over them; :meth:`BatchReceiver.fill` is one
non-blocking ``recvmmsg`` (``MSG_DONTWAIT``) that returns how many frames arrived, their
identifiers, flags, lengths and payloads as array views, their kernel timestamps and
``MSG_DONTROUTE`` (sent on this host) on request. :class:`BatchedRecv` is a drop-in
``recv(timeout)`` for the daemon's drain: it hands out the frames of the last batch as
:class:`can.Message` objects equal to the ones ``capture_message`` builds (field for field:
tests/vcan prove it on a real kernel), and calls the kernel again only when the batch is used
up. Measured (``python benchmarks/socketcan_recv.py``): a cycle's drain costs about 0.9 of
python-can's; the rest is the per-frame ``can.Message``, which a decoder reading the arrays
would not need.

Errors are python-can's: a failing call raises :class:`can.CanOperationError` with the errno
(an interface that went down is ``ENETDOWN``), so the daemon's evidence does not change.

Linux only (``recvmmsg`` since 2.6.33); :func:`receive_function` falls back to ``bus.recv`` on
any other bus, and on a socketcan bus whose libc lacks the call. The native profile reads with
it; the cia402 profile does not yet: its start-up (and a re-arm's) reads the same bus through
canopen's ``can.Notifier``, and frames left in a batch would then come after the ones the
notifier read.
"""

from __future__ import annotations

import ctypes
import errno as errno_mod
import os
import select
import socket
from collections.abc import Callable
from typing import Any

import can
import numpy as np

__all__ = [
    "BatchReceiver",
    "BatchedRecv",
    "receive_function",
    "receive_many_function",
    "BATCH_FRAMES",
]

#: frames one ``recvmmsg`` may return: more than a cycle of the largest frame set (16 joints,
#: classical CAN: 16 encoders, 6 torque frames, heartbeats) and small enough to stay in cache
BATCH_FRAMES = 64

# linux/can.h
_CANFD_MTU = 72
_CAN_MTU = 16
_CAN_EFF_FLAG = 0x80000000
_CAN_RTR_FLAG = 0x40000000
_CAN_ERR_FLAG = 0x20000000
_CANFD_BRS = 0x01
_CANFD_ESI = 0x02
# asm-generic/socket.h (x86_64 and arm64 alike)
_SO_TIMESTAMPNS = 35
_MSG_DONTWAIT = 0x40


class _Iovec(ctypes.Structure):
    _fields_ = [("iov_base", ctypes.c_void_p), ("iov_len", ctypes.c_size_t)]


class _Msghdr(ctypes.Structure):
    _fields_ = [
        ("msg_name", ctypes.c_void_p),
        ("msg_namelen", ctypes.c_uint32),
        ("msg_iov", ctypes.POINTER(_Iovec)),
        ("msg_iovlen", ctypes.c_size_t),
        ("msg_control", ctypes.c_void_p),
        ("msg_controllen", ctypes.c_size_t),
        ("msg_flags", ctypes.c_int),
    ]


class _Mmsghdr(ctypes.Structure):
    _fields_ = [("msg_hdr", _Msghdr), ("msg_len", ctypes.c_uint)]


class _Cmsghdr(ctypes.Structure):
    _fields_ = [
        ("cmsg_len", ctypes.c_size_t),
        ("cmsg_level", ctypes.c_int),
        ("cmsg_type", ctypes.c_int),
    ]


#: CMSG_SPACE(sizeof(struct timespec)): the header, then the two 8-byte fields, aligned
_TIMESPEC_BYTES = 16
_CMSG_HEADER_BYTES = ctypes.sizeof(_Cmsghdr)
_CONTROL_BYTES = _CMSG_HEADER_BYTES + _TIMESPEC_BYTES


def _libc_recvmmsg() -> Any | None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.recvmmsg
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


_RECVMMSG = _libc_recvmmsg()


class BatchReceiver:
    """``recvmmsg`` on one CAN_RAW socket into preallocated arrays (module docstring).

    After :meth:`fill` returned ``k``, rows ``0..k-1`` of :attr:`can_id` (the raw 32-bit word,
    flags included), :attr:`length`, :attr:`fd_flags`, :attr:`data` and :attr:`mtu` (72: CAN
    FD, 16: classical) hold the frames, oldest first; :meth:`timestamps_s` and :meth:`local`
    (MSG_DONTROUTE: sent on this host) give the rest. The next :meth:`fill` overwrites them."""

    def __init__(self, fd: int, capacity: int = BATCH_FRAMES) -> None:
        if _RECVMMSG is None:
            raise OSError(errno_mod.ENOSYS, "this libc has no recvmmsg")
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.fd = fd
        self.capacity = capacity
        self._frames = np.zeros((capacity, _CANFD_MTU), dtype=np.uint8)
        self._control = np.zeros((capacity, _CONTROL_BYTES), dtype=np.uint8)
        self._iov = (_Iovec * capacity)()
        self._hdrs = (_Mmsghdr * capacity)()
        frames_base = self._frames.ctypes.data
        control_base = self._control.ctypes.data
        for i in range(capacity):
            self._iov[i].iov_base = frames_base + i * _CANFD_MTU
            self._iov[i].iov_len = _CANFD_MTU
            h = self._hdrs[i].msg_hdr
            h.msg_iov = ctypes.pointer(self._iov[i])
            h.msg_iovlen = 1
            h.msg_control = control_base + i * _CONTROL_BYTES
        # NumPy views of the fields the kernel writes, and of msg_controllen, which it sets to
        # what it wrote: kept at the full size between calls (reset after each, for the
        # headers that call used)
        size = ctypes.sizeof(_Mmsghdr)
        raw = np.ctypeslib.as_array(
            (ctypes.c_uint8 * (size * capacity)).from_address(ctypes.addressof(self._hdrs))
        ).reshape(capacity, size)
        off_controllen = _Msghdr.msg_controllen.offset
        off_flags = _Msghdr.msg_flags.offset
        off_len = _Mmsghdr.msg_len.offset
        self._controllen = raw[:, off_controllen : off_controllen + 8].view(np.uint64)[:, 0]
        self._controllen[:] = _CONTROL_BYTES
        self._msg_flags = raw[:, off_flags : off_flags + 4].view(np.int32)[:, 0]
        self.mtu = raw[:, off_len : off_len + 4].view(np.uint32)[:, 0]
        self.can_id = self._frames[:, 0:4].view("<u4")[:, 0]
        self.length = self._frames[:, 4]
        self.fd_flags = self._frames[:, 5]
        self.data = self._frames[:, 8:]
        head = _CMSG_HEADER_BYTES
        self._ts = self._control[:, head:].view("<i8")  # (sec, nsec) per frame
        # the control message each frame must carry, as bytes: its length, level and type
        self._cmsg = self._control[:, :head]
        one = _Cmsghdr(head + _TIMESPEC_BYTES, socket.SOL_SOCKET, _SO_TIMESTAMPNS)
        self._want_cmsg = bytes(one) * capacity
        self._want_controllen = np.full(capacity, _CONTROL_BYTES, dtype=np.uint64).tobytes()
        self._addr = ctypes.addressof(self._hdrs)
        self._fn = _RECVMMSG

    def fill(self) -> int:
        """One non-blocking ``recvmmsg``: how many frames arrived (0: none queued).

        Every frame must carry its ``SO_TIMESTAMPNS`` control message (python-can sets the
        option; without it a frame would read as time 0): else CanOperationError."""
        k = self._fn(self.fd, self._addr, self.capacity, _MSG_DONTWAIT, None)
        if k <= 0:
            if k == 0:
                return 0
            err = ctypes.get_errno()
            if err in (errno_mod.EAGAIN, errno_mod.EINTR):
                return 0
            raise can.CanOperationError(f"Error receiving: {os.strerror(err)}", err)
        controllen = self._controllen[:k]
        ok = (
            controllen.tobytes() == self._want_controllen[: 8 * k]
            and self._cmsg[:k].tobytes()
            == self._want_cmsg[: len(self._want_cmsg) // self.capacity * k]
        )
        controllen[:] = _CONTROL_BYTES  # for the next call
        if not ok:
            raise can.CanOperationError(
                "recvmmsg: a frame without its SO_TIMESTAMPNS timestamp (is it set on the socket?)"
            )
        return k

    def timestamps_s(self, k: int) -> list[float]:
        """The kernel's receive times of the last batch's ``k`` frames, as python-can computes
        them (seconds + nanoseconds * 1e-9)."""
        return [sec + nsec * 1e-9 for sec, nsec in self._ts[:k].tolist()]

    def local(self, k: int) -> list[bool]:
        """Whether each of the last batch's frames was sent on this host (MSG_DONTROUTE)."""
        return [bool(f & socket.MSG_DONTROUTE) for f in self._msg_flags[:k].tolist()]


class BatchedRecv:
    """``recv(timeout) -> can.Message | None`` for a python-can SocketCAN bus, served from one
    ``recvmmsg`` batch at a time (module docstring). ``timeout`` 0 never blocks; a positive one
    waits on the socket with ``select`` only when no frame is queued."""

    def __init__(self, bus: can.BusABC, capacity: int = BATCH_FRAMES) -> None:
        sock = bus.socket  # type: ignore[attr-defined]
        self.bus = bus
        # python-can stamps its own channel on every frame of a bus bound to one interface
        # (a bus bound to all, channel "", reads the sender's from the address: not here)
        self.channel: str | None = getattr(bus, "channel", None) or None
        self._sock = sock
        self.receiver = BatchReceiver(sock.fileno(), capacity)
        self._next = 0
        self._count = 0
        # the batch as Python values, taken once per batch (indexing NumPy per frame costs
        # more than the frame's whole Message)
        self._rows: list[tuple[Any, ...]] = []
        self._raw = b""
        #: recvmmsg calls made, and frames they returned (the batching's effect)
        self.calls = 0
        self.frames = 0

    def _fill(self, timeout: float | None) -> int:
        r = self.receiver
        k = r.fill()
        self.calls += 1
        if k == 0 and timeout != 0:
            try:
                ready, _, _ = select.select([self._sock], [], [], timeout)
            except OSError as error:
                raise can.CanOperationError(
                    f"Failed to receive: {error.strerror}", error.errno
                ) from error
            if ready:
                k = r.fill()
                self.calls += 1
        if k:
            self._raw = r._frames[:k].tobytes()
            self._rows = list(
                zip(
                    r.can_id[:k].tolist(),
                    r.length[:k].tolist(),
                    r.fd_flags[:k].tolist(),
                    r.mtu[:k].tolist(),
                    r.timestamps_s(k),
                    r.local(k),
                    range(0, k * _CANFD_MTU, _CANFD_MTU),
                    strict=True,
                )
            )
        self.frames += k
        self._count = k
        self._next = 0
        return k

    def __call__(self, timeout: float | None = None) -> can.Message | None:
        if self._next >= self._count and self._fill(timeout) == 0:
            return None
        return self._message()

    def many(self, max_frames: int) -> list[can.Message]:
        """Without waiting, up to ``max_frames`` frames: the rest of the current batch, or a
        new ``recvmmsg`` batch when it is used up (the drain's one call per batch)."""
        out: list[can.Message] = []
        while len(out) < max_frames:
            if self._next >= self._count and self._fill(0) == 0:
                break
            out.append(self._message())
            if self._next >= self._count:
                break  # one recvmmsg per call: the caller looks at the clock between them
        return out

    def _message(self) -> can.Message:
        word, n, flags, mtu, t, local, at = self._rows[self._next]
        self._next += 1
        ext = bool(word & _CAN_EFF_FLAG)
        return can.Message(
            timestamp=t,
            channel=self.channel,
            arbitration_id=word & (0x1FFFFFFF if ext else 0x7FF),
            is_extended_id=ext,
            is_remote_frame=bool(word & _CAN_RTR_FLAG),
            is_error_frame=bool(word & _CAN_ERR_FLAG),
            is_fd=mtu == _CANFD_MTU,
            is_rx=not local,
            bitrate_switch=bool(flags & _CANFD_BRS),
            error_state_indicator=bool(flags & _CANFD_ESI),
            dlc=n,
            data=self._raw[at + 8 : at + 8 + n],
        )


def receive_many_function(
    receive: Callable[..., can.Message | None], bus: can.BusABC
) -> Callable[[int], list[can.Message]] | None:
    """The batch receive beside ``receive`` (what :func:`receive_function` gave for ``bus``):
    ``many(max_frames) -> frames`` without waiting, where the transport has one (the
    ``recvmmsg`` batch, the in-process bus); None: the drain reads one frame per call."""
    if isinstance(receive, BatchedRecv):
        return receive.many
    many = getattr(bus, "recv_many", None)
    return many if callable(many) else None


def receive_function(bus: can.BusABC) -> Callable[..., can.Message | None]:
    """The daemon's receive call for ``bus``: :class:`BatchedRecv` on a python-can SocketCAN
    bus (when libc has ``recvmmsg``), else ``bus.recv`` unchanged."""
    from can.interfaces.socketcan import SocketcanBus

    if isinstance(bus, SocketcanBus) and _RECVMMSG is not None:
        return BatchedRecv(bus)
    return bus.recv
