"""CAN error frames: what the controller says about the bus, and whether the daemon hears it.

SocketCAN reports bus trouble as *error frames* (``CAN_ERR_FLAG`` in the id; python-can's
``Message.is_error_frame``). The id's low bits are the error class, the payload the details
(``linux/can/error.h``). This module decodes them into the classes below and says which ones
stop the arm at once:

* **bus-off** (``CAN_ERR_BUSOFF``): the controller has left the bus; nothing we send arrives.
* **error-passive** (``CAN_ERR_CRTL`` with an ``*_PASSIVE`` bit in ``data[1]``): the
  controller's error counters passed 127; it may no longer signal errors, and bus-off is next.
* **no ACK** (``CAN_ERR_ACK``): nobody acknowledged our frame: the drives are not on the bus
  (or our transceiver is not), so a STOP we send would not be heard either.

Every other class (protocol violations, lost arbitration, warnings, restarts...) counts toward
the bad-frame rate of :class:`rtdaemon.cycle.faults.FaultMonitor`: one is noise, many are a doubt.

The start-up self-test (:func:`error_frame_self_test`) refuses to arm on ``socketcan`` unless
error frames are actually requested on the socket, and says plainly that the simulation
interfaces (``virtual``, ``udp_multicast``) have none.

A frame can also be lost without any error frame: when the daemon's socket receive buffer is
full, the kernel drops what arrives and counts it (:class:`ReceiveDrops`).
"""

from __future__ import annotations

import socket
import struct
from enum import IntFlag
from typing import Any

__all__ = [
    "CAN_ERR",
    "CAN_ERR_CRTL",
    "TRIP_CLASSES",
    "ErrorFrame",
    "ReceiveDrops",
    "decode_error_frame",
    "error_frame_self_test",
]


class CAN_ERR(IntFlag):  # noqa: N801 - named after linux/can/error.h
    """Error classes in the error frame's id (``linux/can/error.h``, ``CAN_ERR_*``)."""

    TX_TIMEOUT = 0x001  #: TX timeout (by netdevice driver)
    LOSTARB = 0x002  #: lost arbitration; data[0]: bit number
    CRTL = 0x004  #: controller problems; data[1]: CAN_ERR_CRTL
    PROT = 0x008  #: protocol violations; data[2], data[3]
    TRX = 0x010  #: transceiver status; data[4]
    ACK = 0x020  #: received no ACK on transmission
    BUSOFF = 0x040  #: bus off
    BUSERROR = 0x080  #: bus error (may flood!)
    RESTARTED = 0x100  #: controller restarted


class CAN_ERR_CRTL(IntFlag):  # noqa: N801 - named after linux/can/error.h
    """Controller problems in ``data[1]`` of a ``CAN_ERR_CRTL`` frame."""

    UNSPEC = 0x00
    RX_OVERFLOW = 0x01  #: RX buffer overflow
    TX_OVERFLOW = 0x02  #: TX buffer overflow
    RX_WARNING = 0x04  #: reached warning level for RX errors
    TX_WARNING = 0x08  #: reached warning level for TX errors
    RX_PASSIVE = 0x10  #: reached error passive status RX
    TX_PASSIVE = 0x20  #: reached error passive status TX (at least one error counter > 127)
    ACTIVE = 0x40  #: recovered to error active state


#: the error class bits of the id (``CAN_ERR_MASK`` is 0x1FFFFFFF; the classes use the low 9)
_CLASS_MASK = 0x1FF
_PASSIVE = CAN_ERR_CRTL.RX_PASSIVE | CAN_ERR_CRTL.TX_PASSIVE

#: what trips at once, by the name the fault detail uses
TRIP_CLASSES = ("bus_off", "error_passive", "no_ack")


class ErrorFrame:
    """One decoded error frame: its classes by name, and the one that trips (or None)."""

    __slots__ = ("can_id", "classes", "trip", "crtl")

    def __init__(
        self, can_id: int, classes: tuple[str, ...], trip: str | None, crtl: tuple[str, ...]
    ) -> None:
        self.can_id = can_id
        self.classes = classes
        self.trip = trip
        self.crtl = crtl

    def as_fields(self) -> dict[str, Any]:
        return {
            "error_class": self.trip or (self.classes[0] if self.classes else "unknown"),
            "classes": list(self.classes),
            "controller": list(self.crtl),
            "can_id": f"0x{self.can_id:X}",
        }


def _name(flag: IntFlag) -> str:
    """A flag member's name in lower case. Iterating a Flag class yields its one-bit members,
    each named; only a combination of bits has no name, and it reads as its value (this
    decoder never raises)."""
    return (flag.name or f"0x{flag.value:x}").lower()


def decode_error_frame(can_id: int, data: bytes | bytearray = b"") -> ErrorFrame:
    """Decode an error frame's class (id) and controller state (``data[1]``); never raises.

    A truncated payload (a log that lost it, a fuzzer) reads as zeros: the class in the id still
    counts, only the controller detail is unknown.
    """
    bits = can_id & _CLASS_MASK
    classes = tuple(_name(c) for c in CAN_ERR if bits & c) if bits else ("unspecified",)
    crtl: tuple[str, ...] = ()
    trip = None
    if bits & CAN_ERR.BUSOFF:
        trip = "bus_off"
    if bits & CAN_ERR.CRTL:
        b1 = data[1] if len(data) > 1 else 0
        crtl = tuple(_name(c) for c in CAN_ERR_CRTL if c and b1 & c)
        if trip is None and b1 & _PASSIVE:
            trip = "error_passive"
    if trip is None and bits & CAN_ERR.ACK:
        trip = "no_ack"
    return ErrorFrame(can_id, classes, trip, crtl)


# linux/can/raw.h: SOL_CAN_RAW = SOL_CAN_BASE + CAN_RAW, CAN_RAW_ERR_FILTER = 2
_SOL_CAN_RAW = 101
_CAN_RAW_ERR_FILTER = 2


def error_frame_self_test(bus: Any, interface: str) -> tuple[bool, str]:
    """Whether this bus delivers error frames; ``(ok to arm, what to say in the start event)``.

    On ``socketcan`` the daemon hears bus-off, error-passive and missing ACKs only through error
    frames, so it refuses to arm unless they are requested: :func:`drivers.open_bus` passes
    ``ignore_rx_error_frames=False``, with which python-can sets ``CAN_RAW_ERR_FILTER`` to every
    class (and only *logs* if that fails). So read the filter back from the socket with
    ``getsockopt`` (``linux/can/raw.h``: ``SOL_CAN_RAW`` 101, ``CAN_RAW_ERR_FILTER`` 2); a
    socket we cannot read is a doubt, and refused. Any other bus class (a log replay, a test
    double) has no error frames of its own and is reported by its class name.
    ``virtual`` and ``udp_multicast`` carry no error frames at all: said, and arming proceeds.
    """
    if interface != "socketcan":
        return True, f"not available on {interface} (simulation)"
    getsockopt = getattr(getattr(bus, "socket", None), "getsockopt", None)
    if getsockopt is None:
        return False, "socketcan bus without a readable socket: cannot verify CAN_RAW_ERR_FILTER"
    try:
        raw = getsockopt(_SOL_CAN_RAW, _CAN_RAW_ERR_FILTER, 4)
    except OSError as exc:
        return False, f"getsockopt(CAN_RAW_ERR_FILTER) failed: {exc}"
    (mask,) = struct.unpack("=I", raw[:4].ljust(4, b"\0"))
    needed = int(CAN_ERR.BUSOFF | CAN_ERR.CRTL | CAN_ERR.ACK)
    if mask & needed != needed:
        return False, (
            f"CAN_RAW_ERR_FILTER is 0x{mask:X}: bus-off, controller and no-ACK "
            f"error frames (0x{needed:X}) not requested"
        )
    return True, f"enabled (CAN_RAW_ERR_FILTER 0x{mask:X})"


# asm-generic/socket.h: SO_MEMINFO 55; linux/sock_diag.h: SK_MEMINFO_DROPS is the 9th of the
# u32 values it returns (SK_MEMINFO_VARS 9 since Linux 4.6)
_SO_MEMINFO = 55
_SK_MEMINFO_DROPS = 8
_SK_MEMINFO_SIZE = 9 * 4


class ReceiveDrops:
    """Frames the kernel dropped because this socket's receive buffer was full (``socketcan``).

    The kernel counts them per socket (``sk_drops``): the count ``SO_RXQ_OVFL`` attaches to
    each received frame. python-can's receive keeps exactly one ancillary message (the
    timestamp; a second one is cut off), so the same counter is read with ``getsockopt``
    ``SO_MEMINFO`` instead. Any other bus class has no such counter: :attr:`readable` False,
    :meth:`new_drops` always 0.
    """

    __slots__ = ("_getsockopt", "_last", "readable", "total")

    def __init__(self, bus: Any, interface: str) -> None:
        sock = getattr(bus, "socket", None) if interface == "socketcan" else None
        self._getsockopt = getattr(sock, "getsockopt", None)
        first = self._read()
        #: whether the counter can be read on this bus
        self.readable = first is not None
        self._last = first or 0
        #: drops seen since this object was made
        self.total = 0

    def _read(self) -> int | None:
        if self._getsockopt is None:
            return None
        try:
            raw = self._getsockopt(socket.SOL_SOCKET, _SO_MEMINFO, _SK_MEMINFO_SIZE)
        except OSError:
            return None
        if len(raw) < _SK_MEMINFO_SIZE:
            return None
        return int(struct.unpack_from("=I", raw, 4 * _SK_MEMINFO_DROPS)[0])

    def new_drops(self) -> int:
        """Frames dropped since the last call (the kernel's u32 counter may wrap)."""
        now = self._read()
        if now is None:
            return 0
        lost = (now - self._last) & 0xFFFFFFFF
        self._last = now
        self.total += lost
        return lost
