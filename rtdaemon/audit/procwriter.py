"""The audit writer process: ``python -m rtdaemon.audit.procwriter <socket fd>``.

Started by :class:`rtdaemon.audit.proctrail.ProcessAuditTrail`, one per run. It runs an
:class:`~rtdaemon.audit.trail.AuditTrail` on the run directory the loop's process made, so every
behaviour of the thread writer is the same code (segments and rollover, BLF per segment,
retention, ``audit_degraded`` / ``audit_recovered``, a trip's events first, flight dumps, the
exact loss counts in ``shutdown`` and ``audit_closed``); only its inputs differ:

* record streams and frames come from shared-memory rings (:mod:`.shmring`), drained at each
  tick with the thread writer's seqlock arithmetic;
* events, dumps, wake-ups and requests come over an ``AF_UNIX`` ``SOCK_SEQPACKET`` socket
  (one message per datagram, pickled), read by this process's main thread.

Parent death: the socket's EOF (the kernel closes a SIGKILLed process's descriptors) is the
signal; this process then drains every ring, writes ``audit_parent_lost``, closes the files as
at a normal close (BLF, index, ``audit_closed``) and exits. Not ``PR_SET_PDEATHSIG``: it fires
when the parent *thread* that started the child exits, not only the process. SIGINT and SIGTERM
are ignored: a Ctrl-C or a ``systemctl stop`` reaches the whole process group / cgroup at once,
and the writer must outlive the loop's shutdown event; it ends on the parent's ``close`` or EOF
(systemd's final SIGKILL ends it regardless).
"""

from __future__ import annotations

import collections
import os
import pickle
import signal
import socket
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from .events import EventLog
from .records import RecordFile, _dtype_from_json
from .shmring import (
    COMMITTED,
    CTL_BOOSTED,
    CTL_DUMPS_FAILED,
    CTL_DUMPS_WRITTEN,
    CTL_EVENTS_LOST,
    CTL_EVENTS_SHED,
    CTL_EVENTS_WRITTEN,
    MAX_MESSAGE_BYTES,
    ConsumerStream,
    Mailbox,
    SharedRing,
)
from .trail import URGENT_EVENTS, AuditError, AuditTrail, _os_reason


class _CountingEventLog(EventLog):
    """An EventLog that knows which of its lines came from the loop's process, so that process
    can count its own events exactly if this one dies (:data:`CTL_EVENTS_WRITTEN`)."""

    def __init__(self, run_dir: Path, ctl: memoryview) -> None:
        super().__init__(run_dir, None)
        self._ctl = ctl
        #: one flag per queued or unwritten line, oldest first: True = the loop's
        self._origin: collections.deque[bool] = collections.deque()

    def put(self, kind: str, cycle: int | None, fields: dict[str, Any]) -> None:
        super().put(kind, cycle, fields)
        self._origin.append(False)

    def put_remote(self, item: tuple[Any, ...]) -> None:
        self._queue.append(item)
        self._origin.append(True)

    def _pop(self, n: int, slot: int) -> None:
        k = 0
        for _ in range(min(n, len(self._origin))):
            k += self._origin.popleft()
        self._ctl[slot] += k

    def render(self) -> int:
        lost = self.lost
        n = super().render()
        self._pop(self.lost - lost, CTL_EVENTS_SHED)  # shed from the front: the oldest lines
        return n

    def flush(self) -> int:
        n = super().flush()
        self._pop(n, CTL_EVENTS_WRITTEN)
        return n


class ChildTrail(AuditTrail):
    """The thread writer's AuditTrail, fed from shared rings and the control socket."""

    def __init__(
        self, run_dir: Path, *, ctl: SharedRing, frames: SharedRing, **options: Any
    ) -> None:
        self._ctl_ring = ctl
        self._ctl = ctl.counters
        self._facts = Mailbox(ctl)
        self._frames_shared = frames
        self._frame_src: ConsumerStream | None = None
        self.reader_tid: int | None = None
        super().__init__(run_dir, **options)
        if self._framelog is not None:
            self._frame_src = ConsumerStream(self._framelog.file, frames)

    def _make_events(self, run_dir: Path, clock: Any) -> EventLog:
        # the loop's events are stamped in its process, on its clock; this one has none
        return _CountingEventLog(run_dir, self._ctl)

    # frames handed over: the loop's count, from the ring
    @property  # type: ignore[override]
    def _frames_in(self) -> int:
        return int(self._frames_shared.counters[COMMITTED])

    @_frames_in.setter
    def _frames_in(self, value: int) -> None:
        pass

    def _write_frames(self, events_between: bool) -> None:
        src = self._frame_src
        if src is None:
            return
        # one drain of the whole ring: this process has no loop to yield the GIL to; a
        # refusing disk is retried at the tick (the writer's wait paces it, see AuditTrail._run)
        self._attempt("frames", src._drain)
        if events_between:
            self._events_between()

    def _unboost(self) -> None:
        # the loop's process raised this writer (and the socket reader) for a trip's events:
        # back to normal once they are on disk
        if self._ctl[CTL_BOOSTED] and not self._events.pending:
            self._ctl[CTL_BOOSTED] = 0
            for tid in (self._thread.native_id, self.reader_tid):
                if tid is not None:
                    try:
                        os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                    except OSError:
                        pass

    def _publish(self) -> None:
        """After every tick: what the loop's process cannot count itself, for its stats()
        (which must never wait for this process)."""
        self._ctl[CTL_DUMPS_WRITTEN] = self.flight.dumps_written
        self._ctl[CTL_DUMPS_FAILED] = self.flight.dumps_failed
        self._facts.put(
            {
                "events_written": self._events.written,
                "events_shed": self._events.lost,
                "writer_errors": self._errors,
                "last_writer_error": self._last_error[:2000],
                "degraded_onsets": self._degraded_onsets,
                "degraded_now": sorted(self._failing),
                "segments_closed": len(self._segments),
                "segments_deleted": len(self._deleted),
                "bytes_deleted": self._deleted_bytes,
            }
        )

    def _tick(self) -> None:
        super()._tick()
        self._publish()

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        src = self._frame_src
        if src is not None:
            loss = src.loss()
            out["frames_written"] = loss["written"]
            out["frames_dropped"] = loss["dropped_rows"]
            out["frames_unwritten"] = loss["unwritten_rows"]
            out["frames_lost"] = loss["lost_rows"]
        out["events_lost"] += int(self._ctl[CTL_EVENTS_LOST])  # the socket was full
        out["complete"] = (
            not any(s["lost_rows"] for s in out["streams"].values())
            and out["frames_lost"] == 0
            and out["events_lost"] == 0
            and out["flight_dumps_unwritten"] == 0
            and out["flight_dumps_failed"] == 0
        )
        out["writer"] = "process"
        out["writer_pid"] = os.getpid()
        return out

    # ------------------------------------------------------------------ requests

    def open_shared_stream(
        self, name: str, dtype: np.dtype, meta: dict[str, Any], ring: SharedRing
    ) -> None:
        file = RecordFile(self.run_dir, name, dtype, meta)
        stream = ConsumerStream(file, ring)
        self._streams = (*self._streams, stream)
        if name == "trace":
            self.trace = stream
            self.flight.trace = stream

    def take_dump(
        self, reason: str, cycle: int, t_mono: float, t_wall: float, trace_n: int, frames_n: int
    ) -> None:
        """Snapshot the dump's rows and frames out of the rings now (they are overwritten a
        few flush periods later) and queue it for the writer thread."""
        records = None
        if isinstance(self.trace, ConsumerStream):
            records = self.trace.rows_ending_at(trace_n, self.flight.cycles)
        n_frames = self.flight.frames.maxlen or 0
        fr_src = ConsumerStream.rows_ending_at
        view = _RingView(self._frames_shared)
        frames = fr_src(view, frames_n, n_frames)  # type: ignore[arg-type]
        self.flight._pending.append((reason, cycle, t_mono, records, frames))
        self._trip_q.append((cycle, reason, t_wall))
        self._wake.set()

    def writer_tid(self) -> int | None:
        return self._thread.native_id


class _RingView:
    """Just what :meth:`ConsumerStream.rows_ending_at` reads, for the frame ring."""

    def __init__(self, ring: SharedRing) -> None:
        self.capacity_rows = ring.capacity
        self._ring = ring.array
        self._c = ring.counters


def _recv(sock: socket.socket) -> tuple[Any, list[int]] | None:
    data, fds, _flags, _addr = socket.recv_fds(sock, MAX_MESSAGE_BYTES, 8)
    if not data:
        return None
    return pickle.loads(data), fds


def _reply(sock: socket.socket, req_id: int, ok: bool, value: Any) -> None:
    sock.sendall(pickle.dumps(("reply", req_id, ok, value), protocol=pickle.HIGHEST_PROTOCOL))


def serve(sock: socket.socket) -> int:
    """Read the control socket until ``close`` or EOF; returns the exit status."""
    got = _recv(sock)
    if got is None:
        return 1
    (kind, req_id, init), fds = got
    assert kind == "init"
    ctl = SharedRing.attach(init["ctl"], fds[0])
    frames = SharedRing.attach(init["frames"], fds[1])
    for fd in fds:
        os.close(fd)  # the mappings stay
    try:
        trail = ChildTrail(Path(init["run_dir"]), ctl=ctl, frames=frames, **init["options"])
    except OSError as exc:
        _reply(sock, req_id, False, f"audit directory {init['run_dir']}: {_os_reason(exc)}")
        return 1
    except Exception as exc:  # noqa: BLE001 - said to the loop's process, which raises
        _reply(sock, req_id, False, repr(exc))
        return 1
    trail.reader_tid = _tid()
    _reply(sock, req_id, True, {"writer_tid": trail.writer_tid(), "reader_tid": _tid()})
    events = trail._events
    assert isinstance(events, _CountingEventLog)
    while True:
        try:
            got = _recv(sock)
        except OSError:
            got = None
        if got is None:
            # EOF: the loop's process is gone (SIGKILL, a crash) without closing the trail
            events.put("audit_parent_lost", None, {"stats": trail.stats()})
            trail.close()
            trail._thread.join()  # nobody is waiting: finish every file (the last BLF too)
            return 0
        msg, fds = got
        kind = msg[0]
        if kind == "e":
            events.put_remote(msg[1:])
            if msg[1] in URGENT_EVENTS:
                trail._wake.set()
        elif kind == "w":
            trail._wake.set()
        elif kind == "dump":
            trail.take_dump(*msg[1:])
        elif kind == "stream":
            _k, req_id, name, descr, meta, spec = msg
            ring = SharedRing.attach(spec, fds[0])
            os.close(fds[0])
            try:
                trail.open_shared_stream(name, _dtype_from_json(descr), meta, ring)
                _reply(sock, req_id, True, None)
            except OSError as exc:
                _reply(sock, req_id, False, f"audit directory {trail.run_dir}: {_os_reason(exc)}")
            except Exception as exc:  # noqa: BLE001
                _reply(sock, req_id, False, repr(exc))
        elif kind == "stats":
            _reply(sock, msg[1], True, trail.stats())
        elif kind == "close":
            # the whole close, however long the last BLF takes: exiting earlier would cut the
            # writer thread off mid-file (the loop's process bounds its own wait)
            trail.close(timeout_s=float(msg[2]))
            trail._thread.join()
            try:
                _reply(sock, msg[1], True, trail.stats())
            except OSError:
                pass
            return 0


def _tid() -> int | None:
    return threading.get_native_id()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # a file-size limit (RLIMIT_FSIZE) must be a refused write (EFBIG: audit_degraded), not
    # the writer's death
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    # started from a loop already at SCHED_FIFO, this process would inherit it and compete
    # with the loop for the CPU: it runs at normal priority, raised only for a trip's events
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    sock = socket.socket(fileno=int(args[0]))
    try:
        return serve(sock)
    except AuditError as exc:
        sys.stderr.write(f"rtdaemon audit writer: {exc}\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
