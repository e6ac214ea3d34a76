"""The native profile: today's DBC frame set on a python-can bus, as the cycle uses it.

The cycle talks to the bus only through :class:`NativeFieldbus`: :meth:`~NativeFieldbus.read`
one frame, :meth:`~NativeFieldbus.send_sync`, :meth:`~NativeFieldbus.send_stop`,
:meth:`~NativeFieldbus.send_heartbeat`, :meth:`~NativeFieldbus.send_speed_request` (to the robot
controller), :meth:`~NativeFieldbus.shutdown`. Nothing the bus raises
leaves this class: a receive that raises (python-can's ``CanOperationError`` for a udp datagram
it cannot unpack, ``OSError`` ENETDOWN from SocketCAN, anything else a driver throws) is
returned as an error text the fault judge turns into BUS_ERROR; a refused send returns False and
says why. The loop keeps cycling and keeps trying to send STOP whatever the bus does.

Every frame the daemon sends is handed to the audit trail with the time it was handed to the
bus (``time.time()``, the base python-can stamps received frames with) and the channel received
frames carry, so the bus log's time line is one monotonic line in both directions.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import can

from drivers import FrameCodec, SpeedRequestLevel, make_message, next_counter
from drivers.bustime import SPEED_REQUEST_MIN_INTERVAL_CYCLES

__all__ = ["NativeFieldbus", "bus_interface", "local_frames_policy"]

#: python-can bus class -> the interface name of the config
_BUS_CLASS_INTERFACE = {
    "SocketcanBus": "socketcan",
    "VirtualBus": "virtual",
    "UdpMulticastBus": "udp_multicast",
}


def bus_interface(bus: can.BusABC) -> str:
    """The live interface ``bus`` is (by its class), or its class name (a replay, a test double)."""
    name = type(bus).__name__
    return _BUS_CLASS_INTERFACE.get(name, name)


def local_frames_policy(bus: can.BusABC) -> tuple[bool, str]:
    """Whether frames with ``is_rx False`` are dropped on this bus, and why.

    python-can marks a received frame ``is_rx=False`` when it was created on this host:

    * ``virtual``: only the echo of this very bus object's own send (with
      ``receive_own_messages=True``); every peer's frame is ``is_rx=True``.
    * ``socketcan``: ``is_rx`` is ``not MSG_DONTROUTE``, and the kernel sets ``MSG_DONTROUTE`` on
      every frame sent *by any socket of this host*. ``CAN_RAW_RECV_OWN_MSGS`` (python-can's
      ``receive_own_messages``, kept false in production) delivers a socket's own frames back to
      it; ``CAN_RAW_LOOPBACK`` (``local_loopback``, on by default) delivers a socket's frames to
      the *other* sockets of the host. On a physical link (``can0``) the drives are on the wire,
      so a sensor frame created on this host is a forgery or a misrouted tool: dropped. On a
      virtual netdev (``vcan0``) every frame is local, the simulator's too, so ``is_rx`` says
      nothing there and nothing is dropped by it.
    * ``udp_multicast``: never receives its own messages; ``is_rx`` is True.
    """
    if bus_interface(bus) == "socketcan":
        channel = str(getattr(bus, "channel", "") or "")
        real = os.path.realpath(f"/sys/class/net/{channel}")
        if real.startswith("/sys/devices/virtual/"):
            return False, f"{channel} is a virtual netdev: every frame is local, none dropped"
    return True, "frames created on this host (is_rx False) are dropped, never decoded"


def _error_text(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"[:300]


class NativeFieldbus:
    """SYNC, STOP and heartbeat out, frames in, on one python-can bus; never raises."""

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        *,
        fd: bool,
        log_frame: Callable[[can.Message], None] | None = None,
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.fd = fd
        self._log_frame = log_frame
        self._recv = bus.recv
        self._send = bus.send
        # the channel received frames carry, so a log has one channel: virtual stamps its
        # channel id, socketcan the interface name; udp_multicast passes on the sender's (our
        # peers send none)
        kind = bus_interface(bus)
        self.channel: Any = (
            getattr(bus, "channel_id", None)
            if kind == "virtual"
            else getattr(bus, "channel", None)
            if kind == "socketcan"
            else None
        )
        if not isinstance(self.channel, (str, int)):
            self.channel = None
        self._sync_counter = 0
        self._stop_counter = 0
        self._hb_counter = 0
        self._speed_counter = 0
        self._cycle = 0  # SYNCs sent: the speed request's rate limit counts cycles
        self._speed_sent_cycle: int | None = None
        #: speed requests held back by the rate limit (not failures: the bus was not asked)
        self.speed_requests_held = 0
        self._hb_id = codec.heartbeat_ids[codec.daemon_node_id]
        #: the mask bits that are joints (bit i = joint i+1; the DBC refuses any other)
        self._joint_bits = (1 << codec.n_joints) - 1
        self._hb_node = codec.daemon_node_id
        #: totals: frames the bus refused, receive calls that raised (saturating not needed:
        #: Python ints do not overflow)
        self.send_failures = 0
        self.receive_errors = 0
        #: the last send failure: (can_id, error text), for the evidence of this cycle
        self.last_send_error: tuple[int, str] | None = None

    # ------------------------------------------------------------------ receive

    def read(self) -> tuple[can.Message | None, str | None]:
        """One frame from the receive queue without waiting: ``(msg, None)``, ``(None, None)``
        when the queue is empty, ``(None, error text)`` when the bus raised."""
        try:
            return self._recv(0), None
        except Exception as exc:  # noqa: BLE001 - anything from the bus is evidence, not a crash
            self.receive_errors += 1
            return None, _error_text(exc)

    # ------------------------------------------------------------------ send

    def _put(self, can_id: int, data: bytes) -> bool:
        msg = make_message(can_id, data, fd=self.fd)
        msg.is_rx = False  # the log says which frames were the daemon's own
        try:
            self._send(msg)
        except Exception as exc:  # noqa: BLE001 - a refused frame is evidence, not a crash
            self.send_failures += 1
            self.last_send_error = (can_id, _error_text(exc))
            return False
        msg.timestamp = time.time()  # handed to the bus now; the peers' copies are already out
        msg.channel = self.channel
        if self._log_frame is not None:
            self._log_frame(msg)
        return True

    def send_sync(self, cycle: int) -> bool:
        ok = self._put(
            self.codec.sync_id, self.codec.encode_sync(cycle & 0xFFFF, self._sync_counter)
        )
        self._sync_counter = next_counter(self._sync_counter)
        self._cycle = cycle
        return ok

    def send_speed_request(self, scale: float, joint_mask: int) -> bool:
        """Ask the robot controller to scale its speed (0 hold .. 1 programmed speed) for a
        contact-level residual on the joints of ``joint_mask``; ``scale`` 1 with an empty mask
        withdraws the request (level NONE). False only when the bus refused the frame (or the
        frame set has none): that is evidence, like a refused STOP.

        At most one goes out per ``SPEED_REQUEST_MIN_INTERVAL_CYCLES`` SYNCs (the bus budget
        counts it so): a call inside that window sends nothing, is counted in
        :attr:`speed_requests_held` and returns True; the loop's next call carries the
        newest request. The value is clipped into 0..1 (a scale is a request, not data)."""
        sent = self._speed_sent_cycle
        if sent is not None and self._cycle - sent < SPEED_REQUEST_MIN_INTERVAL_CYCLES:
            self.speed_requests_held += 1
            return True
        level = (
            SpeedRequestLevel.NONE
            if joint_mask == 0 and scale >= 1.0
            else SpeedRequestLevel.CONTACT
        )
        try:
            data = self.codec.encode_speed_request(
                scale,
                joint_mask & self._joint_bits,
                level,
                self._cycle & 0xFFFF,
                self._speed_counter,
                allow_clipping=True,
            )
        except Exception as exc:  # noqa: BLE001 - a frame set without it, a NaN: evidence
            self.send_failures += 1
            self.last_send_error = (self.codec.speed_request_id or -1, _error_text(exc))
            return False
        can_id = self.codec.speed_request_id
        assert can_id is not None  # a frame set without SPEED_REQUEST cannot encode one (above)
        ok = self._put(can_id, data)
        self._speed_counter = next_counter(self._speed_counter)
        self._speed_sent_cycle = self._cycle
        return ok

    def send_stop(self, reason_code: int, joint_mask: int, trip_cycle: int) -> bool:
        ok = self._put(
            self.codec.stop_id,
            self.codec.encode_stop(
                reason_code, joint_mask, trip_cycle & 0xFFFF, self._stop_counter
            ),
        )
        self._stop_counter = next_counter(self._stop_counter)
        return ok

    def send_heartbeat(self, nmt_state: int) -> bool:
        ok = self._put(
            self._hb_id, self.codec.encode_heartbeat(self._hb_node, nmt_state, self._hb_counter)
        )
        self._hb_counter = next_counter(self._hb_counter)
        return ok

    def is_stop(self, can_id: int) -> bool:
        return can_id == self.codec.stop_id

    # ------------------------------------------------------------------ shutdown

    def shutdown(self) -> str | None:
        """Close the bus; the error text if closing raised (then it is said, not raised)."""
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001
            return _error_text(exc)
        return None

    def counters(self) -> dict[str, int]:
        return {
            "send_failures": self.send_failures,
            "receive_errors": self.receive_errors,
            "speed_requests_held": self.speed_requests_held,
        }
