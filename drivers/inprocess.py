"""An in-process CAN channel for lockstep runs that costs what a frame costs, not a deep copy.

python-can's ``virtual`` bus ``deepcopy``s every message for every receiver (~11 µs a frame
here, the largest single item of a profiled daemon cycle), takes a ``queue.Queue`` lock on each
put and get, and logs every receive through ``BusABC.recv``. That is right for what it tests
(thread-safe delivery between any python-can users) and is kept for those tests; a benchmark of
the daemon's cycle must not measure it. :class:`InProcessBus` is a python-can bus
(``send``/``recv``/``shutdown``, filters honoured) on a named in-process channel:

* ``send`` gives each receiver its own :class:`can.Message` built slot by slot (the payload
  copied into a fresh ``bytearray``: no receiver can change what another one sees), stamped
  with the time of sending, the channel name and ``is_rx`` as ``virtual`` does (False only on
  the echo of a bus with ``receive_own_messages``);
* each receiver's queue is a bounded :class:`collections.deque` (``append`` and ``popleft`` are
  atomic in CPython, so one producer thread and one consumer thread need no lock); a full
  queue drops the frame and ``send`` raises :class:`can.CanOperationError`, as ``virtual``
  does when a recipient's queue is full;
* ``recv(0)`` is a ``popleft`` (past the frames a filter drops); ``recv`` with a timeout waits
  on a condition the senders notify only when a receiver is waiting; ``recv_many(k)`` takes up
  to ``k`` queued frames in one call (the daemon's drain).

``open_bus("inprocess", channel, fd=...)`` opens one (:mod:`drivers.bus`).
"""

from __future__ import annotations

import collections
import threading
import time
from typing import Any

import can

__all__ = ["InProcessBus"]

#: frames a receiver's queue holds before a send to it fails (a lockstep peer drains every
#: cycle; this bounds a stalled one's memory)
QUEUE_MAX_FRAMES = 1 << 16

_new_message = can.Message.__new__
_Message = can.Message

#: the open buses of each channel name (guarded by _CHANNELS_LOCK; senders read a snapshot)
_CHANNELS: dict[str, tuple[InProcessBus, ...]] = {}
_CHANNELS_LOCK = threading.Lock()


class InProcessBus(can.BusABC):
    """One member of an in-process channel (see the module docstring)."""

    def __init__(
        self,
        channel: str,
        *,
        fd: bool = False,
        receive_own_messages: bool = False,
        can_filters: Any = None,
        **kwargs: Any,
    ) -> None:
        self.channel = channel
        self.channel_id = channel
        self.channel_info = f"in-process channel {channel!r}"
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        self.receive_own_messages = receive_own_messages
        self._queue: collections.deque[can.Message] = collections.deque()
        self._waiting = False
        self._cond = threading.Condition()
        self._open = True
        # python-can's constructor last (it marks the bus open), then join the channel
        super().__init__(channel, can_filters=can_filters, **kwargs)
        with _CHANNELS_LOCK:
            _CHANNELS[channel] = (*_CHANNELS.get(channel, ()), self)

    # ------------------------------------------------------------------ send

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._open:
            raise can.CanOperationError("in-process bus is shut down")
        stamp = time.time()
        channel = self.channel
        full = False
        for peer in _CHANNELS.get(channel, ()):
            own = peer is self
            if own and not self.receive_own_messages:
                continue
            queue = peer._queue
            if len(queue) >= QUEUE_MAX_FRAMES:
                full = True
                continue
            m = _new_message(_Message)
            m.timestamp = stamp
            m.arbitration_id = msg.arbitration_id
            m.is_extended_id = msg.is_extended_id
            m.is_remote_frame = msg.is_remote_frame
            m.is_error_frame = msg.is_error_frame
            m.channel = channel
            m.dlc = msg.dlc
            m.data = bytearray(msg.data)
            m.is_fd = msg.is_fd
            m.is_rx = not own
            m.bitrate_switch = msg.bitrate_switch
            m.error_state_indicator = msg.error_state_indicator
            queue.append(m)
            if peer._waiting:
                with peer._cond:
                    peer._cond.notify()
        if full:
            raise can.CanOperationError("could not send message to one or more recipients")

    # ------------------------------------------------------------------ receive

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        queue = self._queue
        if queue:
            return queue.popleft(), False
        if timeout == 0:
            return None, False
        with self._cond:
            self._waiting = True
            try:
                end = None if timeout is None else time.monotonic() + timeout
                while not queue:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return None, False
                    self._cond.wait(left)
            finally:
                self._waiting = False
        return queue.popleft(), False

    def recv(self, timeout: float | None = None) -> can.Message | None:
        """A frame, or None; ``recv(0)`` (the daemon's per-frame call) is one ``popleft``."""
        if not self._open:
            raise can.CanOperationError("in-process bus is shut down")
        queue = self._queue
        if timeout == 0:
            # every queued frame is looked at: python-can's recv(0) would give up after the
            # first one a filter drops, leaving a matching one behind it for the next call
            while queue:
                msg = queue.popleft()
                if self._filters is None or self._matches_filters(msg):
                    return msg
            return None
        return super().recv(timeout)

    def recv_many(self, max_frames: int) -> list[can.Message]:
        """Every queued frame a filter passes, at most ``max_frames``, without waiting: the
        daemon's drain takes a cycle's frames in one call instead of one ``recv(0)`` each.
        What it leaves queued (past ``max_frames``) stays for the next call."""
        if not self._open:
            raise can.CanOperationError("in-process bus is shut down")
        queue = self._queue
        out: list[can.Message] = []
        take = queue.popleft
        filtered = self._filters is not None
        while queue and len(out) < max_frames:
            msg = take()
            if not filtered or self._matches_filters(msg):
                out.append(msg)
        return out

    # ------------------------------------------------------------------ shutdown

    def shutdown(self) -> None:
        if not self._open:
            return
        self._open = False
        with _CHANNELS_LOCK:
            rest = tuple(b for b in _CHANNELS.get(self.channel, ()) if b is not self)
            if rest:
                _CHANNELS[self.channel] = rest
            else:
                _CHANNELS.pop(self.channel, None)
        super().shutdown()
