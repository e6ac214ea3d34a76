"""The native profile: this project's DBC frame set on a python-can bus.

:class:`NativeFieldbus` is the :class:`rtdaemon.fieldbus.interface.Fieldbus` of the frame set
the DBC describes (``bus.dbc``): :meth:`~NativeFieldbus.begin_cycle` sends SYNC,
:meth:`~NativeFieldbus.read` drains the receive queue into the frame collector
(:class:`rtdaemon.fieldbus.collect.FrameCollector`, its :class:`SourceBook`),
:meth:`~NativeFieldbus.write_stop` and :meth:`~NativeFieldbus.write_heartbeat` send the
daemon's frames, :meth:`~NativeFieldbus.send_speed_request` asks the robot controller to slow
down. Nothing the bus raises leaves this class: a receive that raises (python-can's
``CanOperationError`` for a udp datagram it cannot unpack, ``OSError`` ENETDOWN from SocketCAN,
anything else a driver throws) is an error text in the cycle's evidence, which the fault judge
turns into BUS_ERROR; a refused send returns False and says why. The loop keeps cycling and
keeps trying to send STOP whatever the bus does.

Every frame, received or sent, is handed to the audit trail; a sent frame with the time it was
handed to the bus (``time.time()``, the base python-can stamps received frames with) and the
channel received frames carry, so the bus log's time line is one monotonic line in both
directions.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from drivers import DriveStatus, FrameCodec, SpeedRequestLevel, make_message, next_counter
from drivers.bustime import SPEED_REQUEST_MIN_INTERVAL_CYCLES
from drivers.errors import FrameSetError
from drivers.socketcan_batch import receive_function, receive_many_function
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.fieldbus.batch import FLUSH_KERNEL, BatchCollector
from rtdaemon.fieldbus.bus_errors import ReceiveDrops, error_frame_self_test
from rtdaemon.fieldbus.collect import FrameCollector
from rtdaemon.fieldbus.drain import DrainResult, drain, error_text
from rtdaemon.fieldbus.interface import (
    ReadEvidence,
    ReadWindow,
    StartReport,
)
from rtdaemon.kernels import load_kernel

__all__ = [
    "BATCH_MIN_SOURCES",
    "NativeFieldbus",
    "bus_interface",
    "frame_budget_per_cycle",
    "local_frames_policy",
    "log_channel",
]

_QUICK_STOP = int(DriveStatus.QUICK_STOP_ACTIVE)

#: From this many sources (encoders + torque frames) up the batch check is the default where its
#: compiled kernel is not built (with it, the batch is the default at every size: dcra7's 8
#: frames cost ~2 µs a cycle in it, ~30 µs frame by frame; benchmarks/cycle_decode.py). Below
#: it, the batch's ~30 numpy calls per cycle cost what the frames' CPython does: measured with
#: ``python benchmarks/cycle_decode.py --calls 3000 --rounds 2 [--joints N]`` at load ~8, p50
#: per cycle reference / batch: 8 sources (dcra7 FD) 42 / 44 µs, 10 (dcra7 classical) 59 / 60,
#: 11 (10 joints FD) 70 / 59, 13 (12 joints) 73 / 52, 17 (16 joints) 100 / 65.
BATCH_MIN_SOURCES = 11


def frame_budget_per_cycle(n_sources: int) -> int:
    """Frames one cycle reads at most: four times what it expects (its sources, a heartbeat,
    echoes), at least 64. More cannot come from healthy nodes on a real bus in one period (a
    1 Mbit/s CAN bus carries ~20 frames per ms); the rest of a flood is left unread."""
    return max(64, 4 * (n_sources + 2))


#: python-can bus class -> the interface name of the config
_BUS_CLASS_INTERFACE = {
    "SocketcanBus": "socketcan",
    "VirtualBus": "virtual",
    "InProcessBus": "inprocess",
    "UdpMulticastBus": "udp_multicast",
}


def bus_interface(bus: can.BusABC) -> str:
    """The live interface ``bus`` is (by its class), or its class name (a replay, a test double)."""
    name = type(bus).__name__
    return _BUS_CLASS_INTERFACE.get(name, name)


def log_channel(bus: can.BusABC) -> str | int | None:
    """The channel received frames carry on ``bus``, for stamping the daemon's own sent frames
    so a bus log has one channel: ``virtual`` and ``inprocess`` stamp their channel id,
    ``socketcan`` the interface name; ``udp_multicast`` passes on the sender's (our peers send
    none), so None."""
    kind = bus_interface(bus)
    channel = (
        getattr(bus, "channel_id", None)
        if kind in ("virtual", "inprocess")
        else getattr(bus, "channel", None)
        if kind == "socketcan"
        else None
    )
    return channel if isinstance(channel, (str, int)) else None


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


class NativeFieldbus:
    """SYNC, STOP and heartbeat out, frames in, on one python-can bus; never raises.

    ``log_frame``: the audit's raw log of one frame; ``log_frames``: of a list of them (the
    drain's batches; None: ``log_frame`` per frame).
    ``motor_position_rad``, ``motor_velocity_rad_s``, ``torque_nm``: where the collector
    decodes the values (views of the θ→q estimator's input buffer), else its own arrays;
    ``plausibility``: the bounds the collector judges values by (None: not judged);
    ``batch``: True: the cycle's source frames are checked together
    (:class:`~rtdaemon.fieldbus.batch.BatchCollector`); False: one by one by the reference
    :class:`~rtdaemon.fieldbus.collect.FrameCollector` (also kept for a frame set the batch
    cannot view: :attr:`batch_refused` says why); None (the default): the batch from
    :data:`BATCH_MIN_SOURCES` sources up, or at every size where the batch's compiled kernel
    is chosen (``kernels``: ``auto``, ``compiled``, ``python``, :mod:`rtdaemon.kernels`)."""

    profile = "native"

    def __init__(
        self,
        bus: can.BusABC,
        codec: FrameCodec,
        *,
        fd: bool,
        log_frame: Callable[[can.Message], None] | None = None,
        log_frames: Callable[[list[can.Message]], None] | None = None,
        motor_position_rad: np.ndarray | None = None,
        motor_velocity_rad_s: np.ndarray | None = None,
        torque_nm: np.ndarray | None = None,
        plausibility: PlausibilityBounds | None = None,
        batch: bool | None = None,
        kernels: str = "auto",
    ) -> None:
        self.bus = bus
        self.codec = codec
        self.fd = fd
        self._log_frame = log_frame
        self._log_frames = log_frames
        n = codec.n_joints
        values: dict[str, Any] = {
            "fd": fd,
            "motor_position_rad": motor_position_rad,
            "motor_velocity_rad_s": motor_velocity_rad_s,
            "torque_nm": torque_nm,
            "plausibility": plausibility,
        }
        #: why the per-frame path runs although the batch was asked for (None: it was not)
        self.batch_refused: str | None = None
        collector: FrameCollector | None = None
        n_sources = n + (1 if fd else len(codec.torque_ids))
        if batch is None:
            batch = n_sources >= BATCH_MIN_SOURCES or load_kernel(FLUSH_KERNEL, kernels) is not None
        if batch:
            try:
                collector = BatchCollector(codec, n, kernels=kernels, **values)
            except FrameSetError as exc:
                self.batch_refused = str(exc)
        if collector is None:
            collector = FrameCollector(codec, n, **values)
        self.book = self.collector = collector
        self._batch = isinstance(collector, BatchCollector)
        self._flush = collector.flush if isinstance(collector, BatchCollector) else None
        # what _accept / _gather end in for an ordinary received frame, for the drain to call
        # directly (rtdaemon.fieldbus.drain: error and local frames still go through them)
        self._accept_data = (
            collector.gather if isinstance(collector, BatchCollector) else collector.accept
        )
        # and a whole drain batch of them in one call: the batch's compiled gather
        self._accept_many = getattr(collector, "gather_many", None)
        #: the CANopen nodes whose heartbeats are consumed: the drives and the DAQ
        self.node_ids: tuple[int, ...] = tuple(range(1, n + 1)) + (codec.daq_node_id,)
        self.frame_budget = frame_budget_per_cycle(self.book.n_sources)
        self._drop_local, self.local_policy = local_frames_policy(bus)
        # SocketCAN: frames the kernel dropped on a full receive buffer are lost frames, said
        # as a receive error (BUS_ERROR), never absorbed. The counter is read only after a
        # cycle that read more than its own frames: a buffer overflows only behind a backlog
        # of hundreds of frames (~200 kB of buffer), which the next read drains up to the
        # frame budget; a normal cycle costs no system call for it.
        self._kernel_drops = ReceiveDrops(bus, bus_interface(bus))
        self._drops_check_above = self.book.n_sources + 2
        #: frames the kernel dropped on this socket (its receive buffer full), in total
        self.frames_dropped = 0
        self.last_wait_s = 0.0
        self.wait_spins = True  # the drain polls an empty queue (interface)
        self.t_last_fresh = float("nan")
        self._drained = DrainResult()
        # on SocketCAN, a cycle's frames in one recvmmsg (drivers.socketcan_batch); elsewhere
        # the bus's own recv
        self._recv = receive_function(bus)
        # and a cycle's queued frames in one call where the transport hands them over so
        # (rtdaemon.fieldbus.drain: one receive, clock reading and log call per batch)
        self._recv_many = receive_many_function(self._recv, bus)
        self._send = bus.send
        self.channel = log_channel(bus)
        self._sync_counter = 0
        self._stop_counter = 0
        self._stop_reaction = 0  # set_stop_reaction: 0 = not said (the drives' own stop)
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

    # ------------------------------------------------------------------ start

    def start(self) -> StartReport:
        """Nothing to configure: the native nodes speak the frame set from power-on."""
        return StartReport(fields={"frame_budget_per_cycle": self.frame_budget})

    def self_test(self) -> tuple[bool, str]:
        """Error frames enabled on SocketCAN (see :func:`error_frame_self_test`)."""
        return error_frame_self_test(self.bus, bus_interface(self.bus))

    def describe(self) -> dict[str, Any]:
        if self._batch:
            check = "batch"
        elif self.batch_refused:
            check = f"per frame (no batch: {self.batch_refused})"
        else:
            check = "per frame"
        return {"profile": self.profile, "local_frames": self.local_policy, "frame_check": check}

    # ------------------------------------------------------------------ receive

    def read(self, ev: ReadEvidence, window: ReadWindow) -> None:
        """The cycle's frames into the collector (:func:`rtdaemon.fieldbus.drain.drain`: until
        every source answered, the window's deadline passed or the frame budget is spent; bus
        exceptions become evidence), then the kernel's drop count after a backlog."""
        collector = self.collector
        collector.begin_cycle()
        r = drain(
            self._recv,
            ev,
            window,
            self.frame_budget,
            collector,
            self._gather if self._batch else self._accept,
            self._log_frame,
            self._drained,
            self._flush,
            self._accept_data,
            self._recv_many,
            self._log_frames,
            self._accept_many,
        )
        self.receive_errors += r.receive_errors
        if r.frames_read > self._drops_check_above and self._kernel_drops.readable:
            lost = self._kernel_drops.new_drops()
            if lost:
                self.frames_dropped += lost
                ev.receive_errors.append(
                    f"receive buffer overflow: the kernel dropped {lost} frame(s) "
                    f"({self.frames_dropped} in all): frames lost"
                )
        self.last_wait_s = r.wait_s
        collector.end_cycle()
        self.t_last_fresh = r.t_last_fresh

    def _accept(self, msg: can.Message, t_rx: float) -> bool:
        """One frame into the collector; True when it brought fresh values for a source."""
        collector = self.collector
        if msg.is_error_frame or not msg.is_rx:
            # one test on the hot path for the rare cases
            if msg.is_error_frame:
                collector.accept_error_frame(msg.arbitration_id, msg.data)
                return False
            if self._drop_local:
                collector.accept_own_frame(msg.arbitration_id)
                return False
        return collector.accept(msg.arbitration_id, msg.data, t_rx)

    def _gather(self, msg: can.Message, t_rx: float) -> bool:
        """:meth:`_accept` for the batch: a source frame is gathered, checked at the flush;
        True when a flush it caused brought fresh values."""
        collector = self.collector
        assert isinstance(collector, BatchCollector)  # _gather is the batch's accept only
        if msg.is_error_frame or not msg.is_rx:
            if msg.is_error_frame:
                fresh = collector.flush()
                collector.accept_error_frame(msg.arbitration_id, msg.data)
                return fresh
            if self._drop_local:
                fresh = collector.flush()
                collector.accept_own_frame(msg.arbitration_id)
                return fresh
        return collector.gather(msg.arbitration_id, msg.data, t_rx)

    def drives_quick_stopped(self) -> bool:
        c = self.collector
        return c.complete and all(int(s) == _QUICK_STOP for s in c.drive_status)

    # ------------------------------------------------------------------ send

    def _put(self, can_id: int, data: bytes) -> bool:
        msg = make_message(can_id, data, fd=self.fd)
        msg.is_rx = False  # the log says which frames were the daemon's own
        try:
            self._send(msg)
        except Exception as exc:  # noqa: BLE001 - a refused frame is evidence, not a crash
            self.send_failures += 1
            self.last_send_error = (can_id, error_text(exc))
            return False
        msg.timestamp = time.time()  # handed to the bus now; the peers' copies are already out
        msg.channel = self.channel
        if self._log_frame is not None:
            self._log_frame(msg)
        return True

    def begin_cycle(self, cycle: int) -> bool:
        """SYNC with the cycle number and its alive counter."""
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
            self.last_send_error = (self.codec.speed_request_id or -1, error_text(exc))
            return False
        can_id = self.codec.speed_request_id
        assert can_id is not None  # a frame set without SPEED_REQUEST cannot encode one (above)
        ok = self._put(can_id, data)
        self._speed_counter = next_counter(self._speed_counter)
        self._speed_sent_cycle = self._cycle
        return ok

    def set_stop_reaction(self, reaction: int) -> None:
        """The reaction byte every following STOP carries (drivers.tables.encode_reaction);
        a frame set whose STOP has no reaction byte sends none (the drives' own stop)."""
        self._stop_reaction = int(reaction) if self.codec.stop_has_reaction else 0

    def write_stop(self, reason_code: int, joint_mask: int, trip_cycle: int) -> bool:
        ok = self._put(
            self.codec.stop_id,
            self.codec.encode_stop(
                reason_code,
                joint_mask,
                trip_cycle & 0xFFFF,
                self._stop_counter,
                reaction=self._stop_reaction,
            ),
        )
        self._stop_counter = next_counter(self._stop_counter)
        return ok

    def write_heartbeat(self, nmt_state: int) -> bool:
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
            return error_text(exc)
        return None

    def counters(self) -> dict[str, int]:
        return {
            "send_failures": self.send_failures,
            "receive_errors": self.receive_errors,
            "speed_requests_held": self.speed_requests_held,
            "frames_dropped_by_kernel": self.frames_dropped,
        }
