"""Shared-memory rings between the loop's process and the audit writer process.

One ring is one ``memfd`` (anonymous, no name in ``/dev/shm``: nothing to leak or unlink, it
vanishes with the last process that maps it), passed to the writer over its control socket
(``SCM_RIGHTS``). Layout::

    [0, 64)                 eight little-endian u64 counters (COMMITTED .. DROPPED below)
    [64, 64 + cap * isz)    ``cap`` fixed-size records of one numpy dtype

The producer (the loop) copies one record into slot ``n % cap`` and then publishes
``COMMITTED = n + 1``; the consumer (the writer process) reads up to ``COMMITTED`` and publishes
how far it got. Single producer, single consumer, no lock. Ordering: the record's bytes are
stored before the counter, and x86-64 keeps stores in order (TSO) and aligned 8-byte stores
whole, so a consumer that sees ``COMMITTED = n + 1`` sees record ``n``. The consumer detects a
lap (the producer overwrote a slot it had not yet written) with the same counter arithmetic as
the thread writer (:meth:`rtdaemon.audit.records.RecordStream._drain`), so a half-overwritten
row never reaches the disk and every overwritten one is counted.

Two ring users: record streams (:class:`ProducerStream` loop side, :class:`ConsumerStream`
writer side, both a :class:`~rtdaemon.audit.records.RecordStream` whose ring and counters are
the shared ones) and the raw frame log (:class:`FrameRing`: ``can.Message`` packed straight into
a :func:`~rtdaemon.audit.framelog.frame_dtype` record with one ``struct.pack_into``, so the
writer never touches a Message and the loop pays ~1 µs per frame instead of the writer's
~10 µs of conversion under the loop's GIL).
"""

from __future__ import annotations

import mmap
import os
import pickle
import struct
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np
from can.util import channel2int

from rtdaemon.kernels import describe, load_kernel

from .framelog import BRS, ERROR, ESI, EXTENDED, FD, NO_CHANNEL, REMOTE, RX
from .records import RecordFile, RecordStream
from .rowpack import PACK_KERNEL

HEADER_BYTES = 64
#: counter slots of a ring's header
COMMITTED = 0  # records committed (producer)
WRITTEN = 1  # records consumed: written or counted dropped (consumer)
COPIED = 2  # records copied out for the write in progress (consumer)
FILE_ROWS = 3  # records in the file(s), every segment (consumer)
DROPPED = 4  # records overwritten before the consumer got them (consumer)

#: Bytes of the control block's record area: the writer's facts (a Mailbox) for stats()
CTL_BYTES = 64 << 10
#: counter slots of the control block (a SharedRing of CTL_BYTES u1 records)
CTL_EVENTS_LOST = 0  # loop side: events the socket refused (full), lost
CTL_EVENTS_SENT = 1  # loop side: events handed to the socket
CTL_EVENTS_WRITTEN = 2  # writer: the loop's events in events.jsonl
CTL_EVENTS_SHED = 3  # writer: the loop's events shed unwritten (disk refused too long)
CTL_DUMPS_WRITTEN = 4  # writer
CTL_DUMPS_FAILED = 5  # writer
CTL_DUMPS_SENT = 6  # loop side
CTL_BOOSTED = 7  # loop side sets it with the boost, the writer clears it with the unboost

#: Largest control message (a pickled event or request): the socket's datagram limit.
MAX_MESSAGE_BYTES = 1 << 20


class SharedRing:
    """A memfd of a counter header and ``capacity`` records of ``dtype``, mapped here."""

    def __init__(self, dtype: np.dtype, capacity: int, fd: int | None = None) -> None:
        self.dtype = np.dtype(dtype)
        self.capacity = int(capacity)
        size = HEADER_BYTES + self.capacity * self.dtype.itemsize
        if fd is None:
            fd = os.memfd_create("rtdaemon-audit-ring", os.MFD_CLOEXEC)
            os.ftruncate(fd, size)
        self.fd = fd
        self._mm = mmap.mmap(fd, size)
        #: the header's u64 counters (index with COMMITTED, WRITTEN, ...)
        self.counters = memoryview(self._mm)[:HEADER_BYTES].cast("Q")
        self.array = np.frombuffer(self._mm, self.dtype, self.capacity, HEADER_BYTES)
        self.buffer = memoryview(self._mm)[HEADER_BYTES:]

    def spec(self) -> dict[str, Any]:
        """What the other process needs to map it (with the fd itself, sent alongside)."""
        return {"descr": self.dtype.descr, "capacity": self.capacity}

    @classmethod
    def attach(cls, spec: dict[str, Any], fd: int) -> SharedRing:
        descr = [tuple(d) if len(d) == 2 else (d[0], d[1], tuple(d[2])) for d in spec["descr"]]
        return cls(np.dtype(descr), spec["capacity"], fd=fd)

    def close_fd(self) -> None:
        """Close the descriptor (the mapping stays valid); once it is in the other process."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1


class Mailbox:
    """The latest of a small picklable value, in a ring's record area: one writer, any reader,
    a seqlock (the counter is odd while the value is being written), so a reader never waits
    and never takes a half-written value (it gets the previous one, or None)."""

    def __init__(self, ring: SharedRing) -> None:
        if ring.capacity * ring.dtype.itemsize < 1024:
            raise ValueError("a mailbox needs at least 1 KiB")
        self._hdr = ring.buffer[:16].cast("Q")  # sequence, length
        self._data = ring.buffer[16 : ring.capacity * ring.dtype.itemsize]

    def put(self, value: Any) -> bool:
        blob = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        if len(blob) > len(self._data):
            return False
        seq = self._hdr[0]
        self._hdr[0] = seq + 1
        self._data[: len(blob)] = blob
        self._hdr[1] = len(blob)
        self._hdr[0] = seq + 2
        return True

    def get(self) -> Any:
        for _ in range(8):
            seq = self._hdr[0]
            if seq == 0:
                return None
            if seq & 1:
                continue
            blob = bytes(self._data[: self._hdr[1]])
            if self._hdr[0] == seq:
                return pickle.loads(blob)
        return None


class _RemoteFile:
    """What the loop side of a stream knows of its file: name, dtype, rows the writer wrote."""

    def __init__(self, name: str, dtype: np.dtype, counters: memoryview) -> None:
        self.name = name
        self.dtype = dtype
        self._c = counters

    @property
    def rows_written(self) -> int:
        return int(self._c[FILE_ROWS])


class ProducerStream(RecordStream):
    """Loop side of a record stream whose ring is shared with the writer process.

    The same hot path as :class:`RecordStream` (staging row, one memcpy per commit) plus one
    counter store; ``loss()`` reads the writer's counters from the ring header."""

    def __init__(
        self,
        name: str,
        ring: SharedRing,
        *,
        lossless: bool = False,
        wake: Callable[[], None] | None = None,
        writer_alive: Callable[[], bool] | None = None,
    ) -> None:
        self._c = ring.counters
        super().__init__(
            _RemoteFile(name, ring.dtype, ring.counters),  # type: ignore[arg-type]
            ring.capacity,
            lossless=lossless,
        )
        self.shared = ring
        self._ring = ring.array
        self._ring_mv = ring.buffer
        self._wake_fn = wake
        self._writer_alive = writer_alive or (lambda: False)

    # the writer's counters, read from the shared header (setters: the base class's __init__)
    @property  # type: ignore[override]
    def _n_written(self) -> int:
        return int(self._c[WRITTEN])

    @_n_written.setter
    def _n_written(self, value: int) -> None:
        pass

    @property  # type: ignore[override]
    def _n_copied(self) -> int:
        return int(self._c[COPIED])

    @_n_copied.setter
    def _n_copied(self, value: int) -> None:
        pass

    @property  # type: ignore[override]
    def dropped_rows(self) -> int:
        return int(self._c[DROPPED])

    @dropped_rows.setter
    def dropped_rows(self, value: int) -> None:
        pass

    def commit(self) -> None:
        """Copy the staging row into the shared ring and publish it. Never blocks unless the
        stream is lossless."""
        n = self._n
        if n - self._c[WRITTEN] >= self._kick_rows:
            self._backlog(n)
        off = (n % self.capacity_rows) * self._isz
        self._ring_mv[off : off + self._isz] = self._stage_mv
        self._n = n + 1
        self._c[COMMITTED] = n + 1

    def _backlog(self, n: int) -> None:
        if self._wake_fn is not None:
            self._wake_fn()
        if self.lossless:
            while n - self._c[WRITTEN] >= self.capacity_rows and self._writer_alive():
                time.sleep(0.0002)

    def _drain(self) -> int:
        raise RuntimeError("the writer process drains this stream")


class ConsumerStream(RecordStream):
    """Writer-process side of a shared ring: :meth:`RecordStream._drain` into ``file``, its
    counters in the shared header so the loop's process sees them."""

    def __init__(self, file: RecordFile, ring: SharedRing) -> None:
        self._c = ring.counters
        super().__init__(file, ring.capacity)
        self.shared = ring
        self._ring = ring.array
        self._ring_mv = ring.buffer

    @property  # type: ignore[override]
    def _n(self) -> int:
        return int(self._c[COMMITTED])

    @_n.setter
    def _n(self, value: int) -> None:
        pass  # the producer's

    @property  # type: ignore[override]
    def _n_written(self) -> int:
        return int(self._c[WRITTEN])

    @_n_written.setter
    def _n_written(self, value: int) -> None:
        self._c[WRITTEN] = value

    @property  # type: ignore[override]
    def _n_copied(self) -> int:
        return int(self._c[COPIED])

    @_n_copied.setter
    def _n_copied(self, value: int) -> None:
        self._c[COPIED] = value

    @property  # type: ignore[override]
    def dropped_rows(self) -> int:
        return int(self._c[DROPPED])

    @dropped_rows.setter
    def dropped_rows(self, value: int) -> None:
        self._c[DROPPED] = value

    def _drain(self) -> int:
        try:
            return super()._drain()
        finally:
            self._c[FILE_ROWS] = self.file.rows_written

    def rows_ending_at(self, end: int, count: int) -> np.ndarray:
        """A copy of the ``count`` records before ``end`` still in the ring (a flight dump's
        snapshot, taken by the writer process as soon as the dump is asked for)."""
        cap = self.capacity_rows
        start = max(0, end - min(count, cap))
        idx = np.arange(start, end) % cap
        rows = self._ring[idx]
        lapped = int(self._c[COMMITTED]) - cap - start  # overwritten while we copied
        return rows[max(0, lapped) :] if lapped > 0 else rows


_FRAME_FORMATS: dict[int, struct.Struct] = {}
#: FrameRing.append reads the writer's progress every _CHECK_MASK + 1 frames
_CHECK_MASK = 63


def frame_struct(data_bytes: int) -> struct.Struct:
    """The ``struct`` of one :func:`~rtdaemon.audit.framelog.frame_dtype` record."""
    s = _FRAME_FORMATS.get(data_bytes)
    if s is None:
        s = _FRAME_FORMATS[data_bytes] = struct.Struct(f"<dIBBB{data_bytes}s")
    return s


class FrameRing:
    """Loop side of the frame ring: :meth:`append` packs a ``can.Message`` into the next slot.

    The record is the one :func:`~rtdaemon.audit.framelog.messages_to_records` makes (a
    property test holds them equal). In lossless mode (lockstep) a full ring waits for the
    writer, as the record streams do; otherwise the oldest unwritten frames are overwritten and
    counted by the writer."""

    def __init__(
        self,
        ring: SharedRing,
        *,
        lossless: bool = False,
        wake: Callable[[], None] | None = None,
        writer_alive: Callable[[], bool] | None = None,
        kernels: str = "auto",
    ) -> None:
        self.shared = ring
        self._c = ring.counters
        self._buf = ring.buffer
        self.capacity = ring.capacity
        self._width = int(ring.dtype["data"].shape[0])
        self._pack = frame_struct(self._width).pack_into
        self._isz = ring.dtype.itemsize
        if frame_struct(self._width).size != self._isz:
            raise ValueError("frame dtype and struct disagree")
        if self.capacity < 4 * (_CHECK_MASK + 1):
            raise ValueError("a frame ring holds at least 256 frames")
        self._kick = self.capacity // 2
        self._n = 0
        self.lossless = lossless
        self._wake_fn = wake
        self._writer_alive = writer_alive or (lambda: False)
        self._chans: dict[Any, int] = {None: NO_CHANNEL}
        # a batch of frames packed in one call (rtdaemon.audit._pack_kernel), the channel
        # codes from the same cache; None: append() per frame, the reference
        kernel = load_kernel(PACK_KERNEL, kernels)
        self.kernel_path = describe(kernel)
        self._packer = (
            None
            if kernel is None
            else kernel.FramePacker(
                self._buf,
                self.capacity,
                self._isz,
                self._width,
                self._chans,
                (EXTENDED, REMOTE, ERROR, FD, BRS, ESI, RX),
                _CHECK_MASK,
            )
        )

    def _channel(self, ch: Any) -> int:
        c = channel2int(ch)
        out = NO_CHANNEL if c is None or not 0 <= c < NO_CHANNEL else c
        self._chans[ch] = out
        return out

    def append(self, msg: can.Message) -> None:
        """Loop side: one frame into the ring (the daemon's own frames; a drain's batch goes
        through :meth:`append_many`): in the kernel where it is built, else the reference."""
        packer = self._packer
        if packer is None:
            self._append_reference(msg)
            return
        n = self._n
        if not n & _CHECK_MASK:
            self._backlog(n)
        if not packer.pack_one(msg, n):
            self._channel(msg.channel)  # its code into the cache, then packed
            packer.pack_one(msg, n)
        self._n = n + 1
        self._c[COMMITTED] = n + 1

    def _append_reference(self, msg: can.Message) -> None:
        """The reference of :meth:`append`: a few attribute reads and one pack_into."""
        n = self._n
        if not n & _CHECK_MASK:  # the writer's progress, every 64 frames (see _backlog)
            self._backlog(n)
        ch = msg.channel
        c = self._chans.get(ch)
        if c is None:
            c = self._channel(ch)
        flags = (
            (EXTENDED if msg.is_extended_id else 0)
            | (REMOTE if msg.is_remote_frame else 0)
            | (ERROR if msg.is_error_frame else 0)
            | (FD if msg.is_fd else 0)
            | (BRS if msg.bitrate_switch else 0)
            | (ESI if msg.error_state_indicator else 0)
            | (RX if msg.is_rx else 0)
        )
        dlc = msg.dlc
        self._pack(
            self._buf,
            (n % self.capacity) * self._isz,
            msg.timestamp,
            msg.arbitration_id,
            flags,
            dlc if dlc < 255 else 255,
            c,
            msg.data,
        )
        self._n = n + 1
        self._c[COMMITTED] = n + 1

    def append_many(self, msgs: list[can.Message]) -> None:
        """:meth:`append` for each of ``msgs``, in order, in one kernel call where it is
        built (the drain's batches). The kernel stops where the reference looks at the
        writer's progress (every 64 frames) and at a channel it has no code for yet; both
        are done here, as :meth:`append` does them, and it goes on."""
        packer = self._packer
        if packer is None:
            for msg in msgs:
                self._append_reference(msg)
            return
        if msgs.__class__ is not list:
            msgs = list(msgs)
        k, end = 0, len(msgs)
        checked = -1  # the frame number whose progress check is done
        while k < end:
            n = self._n
            if n != checked and not n & _CHECK_MASK:
                self._backlog(n)
                checked = n
            packed = packer.pack(msgs, k, n)
            if packed:
                self._n = n + packed
                k += packed
            else:  # a channel not seen before: its code into the cache, then packed
                self._channel(msgs[k].channel)
        self._c[COMMITTED] = self._n

    def _backlog(self, n: int) -> None:
        # Every 64th frame: half a ring behind wakes the writer; lossless, the next 64 slots
        # must be free before they are written (the ring is >= 256 slots).
        if n - self._c[WRITTEN] < self._kick:
            return
        if self._wake_fn is not None:
            self._wake_fn()
        if self.lossless:
            while n + _CHECK_MASK + 1 - self._c[WRITTEN] > self.capacity and self._writer_alive():
                time.sleep(0.0002)

    @property
    def committed(self) -> int:
        return self._n
