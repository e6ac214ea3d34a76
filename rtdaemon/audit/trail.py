"""One run's audit directory and the single background thread that writes all of it.

Layout of ``<parent>/<UTC yyyymmddThhmmssZ>-<name>/``::

    events.jsonl                  structured events, one JSON object per line   (.events)
    trace.bin, trace.dtype.json   per-cycle records                              (.records)
    frames.bin, frames.dtype.json every CAN frame, crash-safe                    (.framelog)
    frames.blf                    the same frames for can.player (complete only after close)
    <stream>.bin, .dtype.json     other record streams, e.g. sim_truth           (.records)
    flight_<cycle>_<reason>.npz   flight-recorder dumps                          (.recorder)
    segments/<NNNNNN>/            closed segments: the record files and a finished frames.blf
    index.json                    segments, trips, retention deletions           (.segments)

The record files roll over together into ``segments/`` every ``segment_max_bytes`` or
``segment_max_s`` (the top level always holds the newest segment), and a retention pass at
start and at every rollover keeps the parent directory within its budget (:mod:`.segments`).
A rollover is the writer's: it renames the files it owns and opens new ones between two
ticks, then builds the closed segment's BLF a chunk per tick (:mod:`.blf`), draining the
rings in between; the loop sees none of it.

Threads: the loop thread calls ``event``, ``frame``, ``dump`` and its streams' ``next_record``
/ ``commit``; each is a deque append or a memcpy. The writer thread owns every file. It ticks
every ``min(trace_flush_s / 2, 50 ms)`` (sooner when a ring is half full, at once when a trip's
event -- ``fault``, ``collision``, ``stop_sent`` -- or a dump is queued) and at each tick
writes everything pending with plain ``write()`` calls, yielding the GIL between batches.
Events go first, and again between every stream, every frame batch and before every flight
dump: a SIGKILL right after a trip finds the trip's events on disk even when the dump (the
slowest write) is not. :meth:`AuditTrail.set_writer_priority` puts the writer at SCHED_FIFO
just below the loop. ``audit.writer: process`` runs this same writer in a process of its own
instead (:mod:`.proctrail`, :mod:`.procwriter`): no second thread at the loop's GIL.

A disk that refuses writes (ENOSPC, EIO, EROFS) never stops the loop nor the writer: each
target (a stream, ``frames``, ``events``, ``flight_dump``) says so once per failure onset with
an ``audit_degraded`` event (kept in memory until events.jsonl takes writes again) and a line
on stderr, and ``audit_recovered`` when it writes again. Appends are all-or-nothing (no torn
record mid-file). Rows wait in their ring and frames in a bounded backlog until the disk is
back; what is lost is counted exactly (:meth:`AuditTrail.stats`: per stream ``lost_rows`` =
committed - rows in the file, ``frames_lost`` = frames logged - frames in frames.bin), and
those counts are final in the ``shutdown`` event (rendered after the streams are drained) and
in ``audit_closed`` (after the very last write).

Loss bound on SIGKILL: whatever was committed/queued more than ``trace_flush_s`` before the
kill is in the files (the kernel keeps written data; no fsync is needed for that). Not covered:
power loss or a kernel crash (the page cache); ``close()`` fsyncs.
"""

from __future__ import annotations

import atexit
import collections
import errno
import os
import re
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from .blf import blf_steps
from .events import EventLog
from .framelog import BLF_FILE, FRAMES_NAME, FrameLog, frame_dtype, messages_to_records
from .recorder import FlightRecorder
from .records import RecordFile, RecordStream, read_rows, ring_capacity, trace_dtype
from .segments import (
    INDEX_FORMAT,
    RetentionPolicy,
    retention_pass,
    segment_dir_name,
    tree_bytes,
    write_index,
)

if TYPE_CHECKING:
    from rtdaemon.config import Config

#: Frames handled between GIL yields in the writer: ~10 µs each, so the loop thread waits at
#: most a few hundred µs for the GIL if the writer holds it when the loop wakes.
_FRAMES_PER_BATCH = 32
#: Frames the writer may fall behind before the oldest are dropped (and counted): ~10 s of a
#: 7-joint arm at 1 kHz. Bounds memory if the disk stalls.
_FRAME_QUEUE_MAX = 100_000
#: Events that wake the writer at once: the trip's record must not wait for a tick.
URGENT_EVENTS = frozenset({"fault", "collision", "stop_sent"})
#: SCHED_FIFO priorities the writer stays below the loop (see set_writer_priority).
WRITER_PRIORITY_MARGIN = 10
#: Writer time per tick spent building a closed segment's BLF (the rest drains the rings):
#: a chunk is ~10 ms, the frames of a 1 kHz arm take ~40 ms of it a second.
_BLF_BUDGET_S = 0.02


class AuditError(Exception):
    """The audit directory cannot be used: one line naming the path and the OS reason."""


def _os_reason(exc: OSError) -> str:
    e = exc.errno
    if e in (errno.EACCES, errno.EPERM, errno.EROFS):
        what = "not writable"
    elif e in (errno.ENOTDIR, errno.EEXIST, errno.ENOENT):
        what = "cannot be created"
    elif e in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left"
    else:
        what = "unusable"
    return f"{what} ({exc.strerror or exc})"


def _run_dir(parent: Path, run_name: str | None) -> Path:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", run_name or "run").strip("._") or "run"
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    try:
        if parent.exists() and not parent.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, os.strerror(errno.ENOTDIR))
        parent.mkdir(parents=True, exist_ok=True)
        for k in range(1, 10_000):
            path = parent / (f"{stamp}-{name}" if k == 1 else f"{stamp}-{name}-{k}")
            try:
                path.mkdir()
                return path
            except FileExistsError:
                continue
    except OSError as exc:
        raise AuditError(f"audit directory {parent}: {_os_reason(exc)}") from exc
    raise AuditError(f"audit directory {parent}: no free run directory name")


def _say(text: str) -> None:
    """One line on stderr at once (the journal reads it); never raises."""
    try:
        sys.stderr.write(f"rtdaemon audit: {text}\n")
        sys.stderr.flush()
    except Exception:  # noqa: BLE001, S110 - a closed stderr must not cost the writer
        pass


class AuditTrail:
    """A run directory and its writer thread. Make one with :meth:`create`."""

    def __init__(
        self,
        run_dir: Path,
        *,
        trace_flush_s: float = 0.2,
        flight_recorder_cycles: int = 2000,
        raw_bus_log: bool = True,
        frame_data_bytes: int = 8,
        frames_per_cycle: int = 16,
        lossless: bool = False,
        clock: Callable[[], float] | None = None,
        segment_max_bytes: int = 64 << 20,
        segment_max_s: float = 600.0,
        retention: RetentionPolicy | None = None,
    ) -> None:
        self.run_dir = run_dir
        self.segment_max_bytes = int(segment_max_bytes)
        self.segment_max_s = float(segment_max_s)
        self.retention = retention
        #: closed segments (index.json entries), oldest first; writer thread only
        self._segments: list[dict[str, Any]] = []
        self._seg_t0_mono = time.monotonic()
        self._seg_t0_wall = time.time()
        #: (cycle, reason, wall time) of each dump, loop side; the writer moves them to _trips
        self._trip_q: collections.deque[tuple[int, str, float]] = collections.deque()
        self._trips: list[dict[str, Any]] = []
        self._deleted: list[dict[str, Any]] = []
        self._deleted_bytes = 0
        #: (segment entry, BLF generator) of closed segments whose BLF is being built
        self._blf_jobs: collections.deque[tuple[dict[str, Any], Any]] = collections.deque()
        self.trace_flush_s = float(trace_flush_s)
        self.lossless = lossless
        self.raw_bus_log = raw_bus_log
        self._tick_s = min(self.trace_flush_s / 2.0, 0.05)
        self._events = self._make_events(run_dir, clock)
        try:
            self._framelog = (
                FrameLog(run_dir, frame_data_bytes, blf=False, blf_at_close=True)
                if raw_bus_log
                else None
            )
        except BaseException:
            self._events.close()
            raise
        self._events.shutdown_extra = self.stats
        self._events.before_shutdown = self._drain_data
        # maxlen=0 when not logging: the append is still O(1) and keeps frame() branch-free.
        self._frame_q: collections.deque[can.Message] = collections.deque(
            maxlen=_FRAME_QUEUE_MAX if raw_bus_log else 0
        )
        self._frames_in = 0  # loop side: frames handed over
        self._frames_out = 0  # writer: frames in frames.bin
        # writer: converted frames frames.bin refused so far (retried each tick, bounded)
        self._frame_pending: collections.deque[np.ndarray] = collections.deque()
        self._frame_pending_n = 0
        self.flight = FlightRecorder(
            run_dir, flight_recorder_cycles, frames_per_cycle, frame_dtype(frame_data_bytes)
        )
        self._flight_ring = self.flight.frames
        self._streams: tuple[RecordStream, ...] = ()
        self.trace: RecordStream | None = None
        self._errors = 0
        self._last_error = ""
        #: target -> monotonic time of the failure onset, for every target now refusing writes
        self._failing: dict[str, float] = {}
        self._degraded_onsets = 0
        self._writer_sched: dict[str, Any] = {}
        self._boost_prio = 0  # SCHED_FIFO priority of the writer while urgent events wait
        self._boosted = False
        #: times the writer was raised for a trip's events
        self.boosts = 0
        self._closed = False
        self._close_lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rtdaemon-audit-writer", daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # ------------------------------------------------------------------ construction

    def _make_events(self, run_dir: Path, clock: Callable[[], float] | None) -> EventLog:
        # a hook: the writer process's trail counts which lines came from the loop's process
        return EventLog(run_dir, clock)

    @classmethod
    def create(
        cls, parent_dir: str | Path, run_name: str | None = None, **options: Any
    ) -> AuditTrail:
        """Make ``parent_dir/<UTC timestamp>-<run_name>/`` (unique) and start its writer.

        ``options``: ``trace_flush_s``, ``flight_recorder_cycles``, ``raw_bus_log``,
        ``frame_data_bytes`` (8, or 64 for CAN FD), ``frames_per_cycle`` (flight recorder frame
        ring = cycles x this), ``lossless`` (streams wait for the writer instead of dropping
        rows; for lockstep runs only), ``clock`` (the daemon's clock, stamped on events as
        ``t_clock_s``), ``segment_max_bytes`` / ``segment_max_s`` (rollover),
        ``retention`` (a :class:`~rtdaemon.audit.segments.RetentionPolicy` for the parent
        directory; None: no deletion).

        Raises :class:`AuditError` (one line: the path and the OS reason) when the directory
        cannot be created or written.
        """
        run_dir = _run_dir(Path(parent_dir), run_name)
        try:
            return cls(run_dir, **options)
        except OSError as exc:
            raise AuditError(f"audit directory {run_dir}: {_os_reason(exc)}") from exc

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        run_name: str | None = None,
        *,
        parent_dir: str | Path | None = None,
        lossless: bool | None = None,
        clock: Callable[[], float] | None = None,
        extra_fields: Iterable[tuple[Any, ...]] = (),
        writer: str | None = None,
    ) -> AuditTrail:
        """A trail set up from the config, with its trace already open.

        ``extra_fields``: trace columns beyond the common ones (the loop passes its
        ``TRACE_EXTRA_FIELDS``; the audit package does not import the cycle). ``writer``:
        ``thread`` or ``process`` (default: ``audit.writer``); ``process`` gives a
        :class:`~rtdaemon.audit.proctrail.ProcessAuditTrail`, the same public API.
        """
        kind = resolve_writer(cfg, writer)
        make: Callable[..., Any] = cls.create if kind == "thread" else WRITERS[kind]
        # the process writer's frame ring packs batches in the compiled kernel (cycle.kernels)
        own = {} if kind == "thread" else {"kernels": cfg.cycle.kernels}
        trail: AuditTrail = make(
            parent_dir if parent_dir is not None else cfg.audit.directory,
            run_name or cfg.robot.name,
            trace_flush_s=cfg.audit.trace_flush_s,
            flight_recorder_cycles=cfg.audit.flight_recorder_cycles,
            raw_bus_log=cfg.audit.raw_bus_log,
            frame_data_bytes=64 if cfg.bus.fd else 8,
            lossless=(cfg.cycle.clock == "lockstep") if lossless is None else lossless,
            clock=clock,
            segment_max_bytes=cfg.audit.segment_max_bytes,
            segment_max_s=cfg.audit.segment_max_s,
            retention=RetentionPolicy(
                cfg.audit.retention_max_bytes,
                cfg.audit.retention_max_age_s,
                cfg.audit.retention_trip_margin_s,
            ),
            **own,
        )
        trail.open_trace(
            [j.name for j in cfg.joints],
            cfg.detection.thresholds_nm,
            cfg.cycle.period_s,
            extra_fields=extra_fields,
            meta={
                "config_sha256": cfg.sha256,
                "config_path": cfg.source_path,
                "robot": cfg.robot.name,
                "clock": cfg.cycle.clock,
                "observer": cfg.observer.primary,
                "shadow_observer": cfg.observer.shadow,
            },
        )
        return trail

    def open_stream(
        self,
        name: str,
        dtype: np.dtype,
        *,
        period_s: float,
        meta: Mapping[str, Any] | None = None,
        keep_rows: int = 0,
        capacity_rows: int | None = None,
    ) -> RecordStream:
        """A new record stream ``<name>.bin`` (setup time: writes its sidecar)."""
        if any(s.name == name for s in self._streams) or not re.fullmatch(r"[A-Za-z0-9_]+", name):
            raise ValueError(f"bad or duplicate stream name {name!r}")
        try:
            file = RecordFile(
                self.run_dir,
                name,
                dtype,
                {"period_s": period_s, "trace_flush_s": self.trace_flush_s, **dict(meta or {})},
            )
        except OSError as exc:
            raise AuditError(f"audit directory {self.run_dir}: {_os_reason(exc)}") from exc
        cap = capacity_rows or ring_capacity(period_s, self.trace_flush_s, keep_rows)
        stream = RecordStream(file, cap, lossless=self.lossless)
        stream._wake = self._wake
        stream._writer_alive = lambda: self._thread.is_alive() and not self._stopping.is_set()
        self._streams = (*self._streams, stream)  # replaced whole: the writer reads a snapshot
        return stream

    def open_trace(
        self,
        joint_names: Sequence[str],
        thresholds_nm: Iterable[float],
        period_s: float,
        *,
        extra_fields: Iterable[tuple[Any, ...]] = (),
        meta: Mapping[str, Any] | None = None,
    ) -> RecordStream:
        """The per-cycle trace (``trace.bin``); its ring doubles as the flight recorder's."""
        names = list(joint_names)
        stream = self.open_stream(
            "trace",
            trace_dtype(len(names), extra_fields),
            period_s=period_s,
            keep_rows=self.flight.cycles,
            meta={
                "n_joints": len(names),
                "joint_names": names,
                "thresholds_nm": [float(x) for x in thresholds_nm],
                **dict(meta or {}),
            },
        )
        self.trace = stream
        self.flight.trace = stream
        return stream

    # ------------------------------------------------------------------ hot path (loop thread)

    def event(self, kind: str, cycle: int | None = None, **fields: Any) -> None:
        """Queue a structured event; the writer renders it. Arrays are copied here.

        A trip's events (:data:`URGENT_EVENTS`) also wake the writer, which writes them
        before anything else."""
        self._events.put(kind, cycle, fields)
        if kind in URGENT_EVENTS:
            self._boost()
            self._wake.set()

    def frame(self, msg: can.Message) -> None:
        """Log a frame sent or received. ``msg`` must not be mutated afterwards.

        The daemon's own frames: ``is_rx=False``, ``timestamp=time.time()`` right after the
        send, ``channel`` as on the frames received from that bus."""
        self._frame_q.append(msg)
        self._flight_ring.append(msg)
        self._frames_in += 1

    def frames(self, msgs: list[can.Message]) -> None:
        """:meth:`frame` for each of ``msgs``, in order, in one call (the drain's batches)."""
        self._frame_q.extend(msgs)
        self._flight_ring.extend(msgs)
        self._frames_in += len(msgs)

    def dump(self, reason: str, cycle: int) -> None:
        """Flight-recorder dump of the last N cycles; the writer writes the file (after the
        events queued so far)."""
        self.flight.dump(reason, cycle)
        self._trip_q.append((cycle, reason, time.time()))  # a trip: the index names it
        self._wake.set()

    def urgent(self) -> None:
        """Wake the writer now: whatever is queued (events first) goes to disk at once."""
        self._wake.set()

    # ------------------------------------------------------------------ setup (service)

    def set_writer_priority(
        self, rt_priority: int, margin: int = WRITER_PRIORITY_MARGIN
    ) -> dict[str, Any]:
        """Let the writer thread run at SCHED_FIFO ``max(1, rt_priority - margin)``, below the
        loop, whenever a trip's events (:data:`URGENT_EVENTS`) are to be written.

        ``rt_priority`` is the loop's SCHED_FIFO priority (0: the loop is not realtime; the
        writer is then left alone). A writer at normal priority can be starved for seconds by
        other realtime work on the box, and a starved writer is what loses a trip's events; a
        writer at a realtime priority *all the time*, though, competes with the loop for the
        CPU and the GIL on every tick (measured on a 2-core VM: the loop's wake-up lateness p99
        doubled, 270 → 580-730 µs, and its deadline misses 2-4x). So the boost is on demand:
        queuing a trip's event raises the writer (one syscall in the trip's cycle), and the
        writer drops back to normal once those events are on disk. The priority is tried once
        here, so the start event says whether the boost is granted. Failure is not fatal:
        ``writer_tid``, ``writer_sched_fifo`` (the boost priority, or False), ``writer_boost``
        and, on failure, ``writer_sched_error``.
        """
        tid = self._thread.native_id
        out: dict[str, Any] = {
            "writer_tid": tid,
            "writer_sched_fifo": False,
            "writer_boost": "while a trip's events are written",
        }
        loop = int(rt_priority)
        prio = max(1, loop - int(margin))
        if loop <= 0:
            out["writer_sched_error"] = "not requested (loop rt_priority 0)"
        elif prio >= loop:
            out["writer_sched_error"] = (
                f"loop priority {loop} leaves no SCHED_FIFO priority below it (>= 1)"
            )
        elif tid is None or not self._thread.is_alive():
            out["writer_sched_error"] = "writer thread not running"
        else:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(prio))
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                out["writer_sched_fifo"] = prio
                self._boost_prio = prio
            except (OSError, AttributeError, ValueError) as exc:
                out["writer_sched_error"] = f"{type(exc).__name__}: {exc}"
        self._writer_sched = out
        return dict(out)

    def _boost(self) -> None:
        """Loop thread, on a trip's event: the writer to its realtime priority now."""
        tid = self._thread.native_id
        if self._boost_prio and not self._boosted and tid is not None:
            try:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self._boost_prio))
                self._boosted = True
                self.boosts += 1
            except (OSError, ValueError, TypeError):
                pass

    def _unboost(self) -> None:
        """Writer thread, after a tick: back to normal once the urgent events are written."""
        if self._boosted and not self._events.pending:
            self._boosted = False
            try:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            except OSError:
                pass

    # ------------------------------------------------------------------ status and shutdown

    def stats(self) -> dict[str, Any]:
        """The audit's own counters (merged into the ``shutdown`` event as ``audit``, and the
        ``audit_closed`` event's fields).

        Exact, not estimates: per stream ``lost_rows`` = committed rows not in the file
        (``dropped_rows`` overwritten in the ring before the writer could write them, plus
        ``unwritten_rows`` still waiting); ``frames_lost`` = frames logged and not in
        frames.bin (``frames_dropped`` shed by a full queue or backlog, ``frames_unwritten``
        still waiting). ``complete`` is True when nothing handed to the trail is missing.
        """
        streams = {s.name: s.loss() for s in self._streams}
        logged = self._frames_in if self.raw_bus_log else 0
        written = self._frames_out
        unwritten = min(logged - written, len(self._frame_q) + self._frame_pending_n)
        lost = logged - written
        events_unwritten = self._events.pending
        events_lost = self._events.lost
        dumps_unwritten = self.flight.pending
        complete = (
            not any(s["lost_rows"] for s in streams.values())
            and lost == 0
            and events_lost == 0
            and dumps_unwritten == 0
            and self.flight.dumps_failed == 0
        )
        return {
            "complete": complete,
            "streams": streams,
            "frames_seen": self._frames_in,
            "frames_written": written,
            "frames_dropped": lost - unwritten,
            "frames_unwritten": unwritten,
            "frames_lost": lost,
            "raw_bus_log": self.raw_bus_log,
            "events_written": self._events.written,
            "events_unwritten": events_unwritten,
            "events_lost": events_lost,
            "flight_dumps": self.flight.dumps_written,
            "flight_dumps_unwritten": dumps_unwritten,
            "flight_dumps_failed": self.flight.dumps_failed,
            "writer_errors": self._errors,
            "last_writer_error": self._last_error,
            "degraded_onsets": self._degraded_onsets,
            "degraded_now": sorted(self._failing),
            "segments_closed": len(self._segments),
            "segments_deleted": len(self._deleted),
            "bytes_deleted": self._deleted_bytes,
            **({"writer_sched": dict(self._writer_sched)} if self._writer_sched else {}),
        }

    def close(self, timeout_s: float = 10.0) -> None:
        """Write everything pending, close (and fsync) the files, join the writer. Idempotent."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        atexit.unregister(self.close)
        self._stopping.set()
        self._wake.set()
        self._thread.join(timeout_s)

    def __enter__(self) -> AuditTrail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ writer thread

    def _run(self) -> None:
        self._attempt("index", self._write_index)
        self._attempt("retention", self._retention)
        while not self._stopping.is_set():
            if self._failing:
                # A disk refusing writes: retry at the tick, not at every wake (a stream half
                # a ring behind wakes the writer at every commit).
                self._stopping.wait(self._tick_s)
            else:
                self._wake.wait(self._tick_s)
            self._wake.clear()
            self._tick()
            self._unboost()
        self._tick()  # the shutdown event, if queued, is rendered after its own drain
        self._drain_data()
        self._write_dumps()
        self._events.put("audit_closed", None, self.stats())
        self._write_events()
        while self._blf_jobs:
            self._step_blf(budget_s=None)
        for s in self._streams:
            self._attempt(f"{s.name} close", s.file.close)
        if self._framelog is not None:
            t0 = time.perf_counter()
            self._attempt("frames close", self._framelog.close)  # builds the last BLF
            self._head_blf_s = time.perf_counter() - t0
        self._take_trips()
        self._attempt("index", self._write_index, True)
        self._attempt("events close", self._events.close)
        final = self.stats()
        if not final["complete"] or self._failing:
            _say(f"{self.run_dir}: closed INCOMPLETE: {_loss_text(final)}")

    def _attempt(self, target: str, fn: Callable[..., Any], *args: Any) -> bool:
        """Run one write; on failure count it, and say so once per failure onset of ``target``
        (stderr at once, an ``audit_degraded`` event when events.jsonl takes it). A full disk
        must not kill the writer, nor the loop."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001
            self._errors += 1
            self._last_error = f"{target}: {exc!r}"
            if target not in self._failing:
                self._failing[target] = time.monotonic()
                self._degraded_onsets += 1
                err = errno.errorcode.get(getattr(exc, "errno", None) or -1, "")
                _say(
                    f"{self.run_dir}: DEGRADED: writing {target} failed: {exc!r}; "
                    "counting what is lost until it writes again"
                )
                self._events.put(
                    "audit_degraded",
                    None,
                    {
                        "target": target,
                        "error": repr(exc),
                        "errno": err,
                        "lost_so_far": _loss_brief(self.stats()),
                    },
                )
            return False
        t0 = self._failing.pop(target, None)
        if t0 is not None:
            dt = time.monotonic() - t0
            brief = _loss_brief(self.stats())
            _say(
                f"{self.run_dir}: recovered: {target} written again after {dt:.3f} s; "
                f"lost so far: {brief or 'nothing'}"
            )
            self._events.put(
                "audit_recovered", None, {"target": target, "degraded_s": dt, "lost_so_far": brief}
            )
        return True

    def _write_events(self) -> None:
        self._attempt("events", self._events.drain)

    def _events_between(self) -> None:
        # Between bulk writes: a trip's events never wait behind rows, frames or a dump.
        if self._events.pending and "events" not in self._failing:
            self._write_events()

    def _tick(self) -> None:
        self._write_events()
        for stream in self._streams:
            self._attempt(stream.name, stream._drain)
            self._events_between()
            time.sleep(0)  # let the loop thread have the GIL between pieces of work
        self._write_frames(events_between=True)
        self._write_dumps()
        self._write_events()
        self._take_trips()
        if not self._stopping.is_set():
            self._maybe_roll()
        self._step_blf(budget_s=_BLF_BUDGET_S)
        self._write_events()

    # ------------------------------------------------------------------ segments (writer)

    def _head_bytes(self) -> int:
        n = sum(s.file.size for s in self._streams)
        return n + (self._framelog.file.size if self._framelog is not None else 0)

    def _maybe_roll(self) -> None:
        size = self._head_bytes()
        if not size:
            return
        t_fail = self._failing.get("rollover")
        if t_fail is not None and time.monotonic() - self._roll_tried < 1.0:
            return  # a rollover the disk refused is retried once a second, not every tick
        if (
            size < self.segment_max_bytes
            and time.monotonic() - self._seg_t0_mono < self.segment_max_s
        ):
            return
        self._roll_tried = time.monotonic()
        if self._attempt("rollover", self._roll):
            self._attempt("index", self._write_index)
            self._attempt("retention", self._retention)

    _roll_tried = 0.0
    _head_blf_s = 0.0

    def _roll(self) -> None:
        """Close the current segment: move its files into ``segments/<n>/``, start new ones.

        A file whose move fails stays where it is (its records go to the next segment); the
        others are moved, so a retry never moves a file twice into one directory."""
        number = len(self._segments)
        rel = segment_dir_name(number)
        dest = self.run_dir / rel
        dest.mkdir(parents=True, exist_ok=True)
        rows: dict[str, int] = {}
        cycles: tuple[int | None, int | None] = (None, None)
        for s in self._streams:
            if s.file.size:
                rows[s.name] = s.file.roll(dest)
        frames = 0
        fl = self._framelog
        if fl is not None and fl.file.size:
            frames = fl.file.roll(dest)
        if self.trace is not None and rows.get("trace"):
            dt = self.trace.file.dtype
            first = read_rows(dest / "trace.bin", dt, 0, 1)
            last = read_rows(dest / "trace.bin", dt, rows["trace"] - 1, 1)
            if len(first) and len(last):
                cycles = (int(first["cycle"][0]), int(last["cycle"][0]))
        now = time.time()
        seg = {
            "dir": rel,
            "number": number,
            "t_start_wall": self._seg_t0_wall,
            "t_end_wall": now,
            "cycle_first": cycles[0],
            "cycle_last": cycles[1],
            "rows": rows,
            "frames": frames,
            "blf": False,
            "bytes": sum(p.stat().st_size for p in dest.iterdir() if p.is_file()),
        }
        self._segments.append(seg)
        self._seg_t0_mono = time.monotonic()
        self._seg_t0_wall = now
        self._events.put(
            "audit_segment",
            None,
            {
                "segment": rel,
                "bytes": seg["bytes"],
                "rows": rows,
                "frames": frames,
                "cycle_first": cycles[0],
                "cycle_last": cycles[1],
            },
        )
        if frames and fl is not None:
            records = np.memmap(
                dest / f"{FRAMES_NAME}.bin", dtype=fl.file.dtype, mode="r", shape=(frames,)
            )
            order = np.argsort(records["t_s"], kind="stable")
            self._blf_jobs.append((seg, blf_steps(records, dest / BLF_FILE, order=order)))

    def _step_blf(self, budget_s: float | None) -> None:
        """Build closed segments' BLFs for up to ``budget_s`` (None: all of them)."""
        t_end = None if budget_s is None else time.monotonic() + budget_s
        while self._blf_jobs:
            seg, job = self._blf_jobs[0]
            ok = self._attempt("segment blf", self._blf_step, seg, job)
            if not ok or seg["blf"]:
                self._blf_jobs.popleft()  # a refused BLF is not retried: frames.bin has it
                if seg["blf"]:
                    self._attempt("index", self._write_index)
            self._events_between()
            time.sleep(0)
            if t_end is not None and time.monotonic() >= t_end:
                return

    def _blf_step(self, seg: dict[str, Any], job: Any) -> None:
        t0 = time.perf_counter()
        try:
            next(job)
        except StopIteration:
            seg["blf"] = True
            seg["bytes"] = sum(
                p.stat().st_size for p in (self.run_dir / seg["dir"]).iterdir() if p.is_file()
            )
        finally:
            # the writer's time building this BLF (it is spread over ticks)
            seg["blf_s"] = seg.get("blf_s", 0.0) + time.perf_counter() - t0

    def _take_trips(self) -> None:
        q = self._trip_q
        while q:
            cycle, reason, t_wall = q.popleft()
            self._trips.append({"cycle": int(cycle), "reason": str(reason), "t_wall": t_wall})

    def _trip_segment(self, cycle: int) -> str:
        for seg in self._segments:
            c0, c1 = seg["cycle_first"], seg["cycle_last"]
            if c0 is not None and c1 is not None and c0 <= cycle <= c1:
                return str(seg["dir"])
        return "."

    def _head_entry(self, closed: bool) -> dict[str, Any]:
        rows = {s.name: s.file.file_rows for s in self._streams}
        head: dict[str, Any] = {
            "dir": ".",
            "number": len(self._segments),
            "t_start_wall": self._seg_t0_wall,
            "t_end_wall": time.time() if closed else None,
            "open": not closed,
            "rows": rows,
            "frames": (self._framelog.file.file_rows if self._framelog is not None else 0),
            "bytes": self._head_bytes(),
            "blf": closed and (self.run_dir / BLF_FILE).exists(),
            **({"blf_s": self._head_blf_s} if closed else {}),
        }
        c0 = c1 = None
        if self.trace is not None and rows.get("trace"):
            path = self.run_dir / "trace.bin"
            dt = self.trace.file.dtype
            first, last = read_rows(path, dt, 0, 1), read_rows(path, dt, rows["trace"] - 1, 1)
            if len(first) and len(last):
                c0, c1 = int(first["cycle"][0]), int(last["cycle"][0])
        head["cycle_first"], head["cycle_last"] = c0, c1
        return head

    def _write_index(self, closed: bool = False) -> None:
        trips = [{**t, "segment": self._trip_segment(t["cycle"])} for t in self._trips]
        write_index(
            self.run_dir,
            {
                "format": INDEX_FORMAT,
                "run": self.run_dir.name,
                "closed": closed,
                "segment_max_bytes": self.segment_max_bytes,
                "segment_max_s": self.segment_max_s,
                "segments": [*self._segments, self._head_entry(closed)],
                "trips": trips,
                "deleted": self._deleted,
            },
        )

    def _retention(self) -> None:
        if self.retention is None:
            return
        for d in retention_pass(self.run_dir.parent, self.run_dir, self.retention):
            entry = {"what": d.what, "why": d.why, "bytes": d.bytes}
            self._events.put("audit_retention", None, entry)
            if d.run_dir == self.run_dir:
                self._deleted.append({**entry, "segment": d.segment, "t_wall": time.time()})
                self._deleted_bytes += d.bytes
                for seg in self._segments:
                    if seg["dir"] == d.segment:
                        seg["deleted"] = d.why
        if self._deleted:
            self._write_index()
        total = tree_bytes(self.run_dir.parent)
        over = total > self.retention.max_bytes
        if over and not self._over_budget:
            # what is left is all kept on purpose (trips, their margin, dumps, the open
            # segment): say so once, the operator must make room or raise the budget
            self._events.put(
                "audit_retention_over_budget",
                None,
                {"bytes": total, "max_bytes": self.retention.max_bytes},
            )
            _say(
                f"{self.run_dir.parent}: {total} bytes kept, over "
                f"audit.retention_max_bytes ({self.retention.max_bytes}): only segments "
                "retention must keep are left"
            )
        self._over_budget = over

    _over_budget = False

    def _drain_data(self) -> None:
        """Streams and frames, no events (runs from inside the ``shutdown`` event's render)."""
        for stream in self._streams:
            self._attempt(stream.name, stream._drain)
        self._write_frames(events_between=False)

    def _write_frames(self, events_between: bool) -> None:
        fl = self._framelog
        if fl is None:
            return
        q = self._frame_q
        while q:
            batch = []
            try:
                for _ in range(_FRAMES_PER_BATCH):
                    batch.append(q.popleft())
            except IndexError:
                pass
            self._attempt("frame conversion", self._convert_frames, batch, fl.file.dtype)
            if "frames" not in self._failing:
                self._attempt("frames", self._flush_frames, fl)
            if events_between:
                self._events_between()
            time.sleep(0)
        pend = self._frame_pending
        while self._frame_pending_n > _FRAME_QUEUE_MAX and pend:
            self._frame_pending_n -= len(pend.popleft())  # shed the oldest: counted as lost
        if pend:
            self._attempt("frames", self._flush_frames, fl)

    def _convert_frames(self, batch: list[can.Message], dtype: np.dtype) -> None:
        records = messages_to_records(batch, dtype)
        self._frame_pending.append(records)
        self._frame_pending_n += len(records)

    def _flush_frames(self, fl: FrameLog) -> None:
        pend = self._frame_pending
        while pend:
            records = pend[0]
            fl.write_records(records)  # all or nothing; raises when the disk refuses
            pend.popleft()
            self._frame_pending_n -= len(records)
            self._frames_out += len(records)

    def _write_dumps(self) -> None:
        written: list[dict[str, Any] | None] = []
        while self.flight.pending:
            self._events_between()
            if not self._attempt("flight_dump", lambda: written.append(self.flight.write_next())):
                if "flight_dump" in self._failing and self.flight.pending:
                    break  # the disk refused it: it stays queued for the next tick
                continue  # a bad dump was dropped (counted); the next one may be fine
            info = written.pop() if written else None
            if info is None:
                break
            cycle = info.pop("cycle")
            self._take_trips()
            for trip in self._trips:
                if trip["cycle"] == cycle and "dump" not in trip:
                    trip["dump"] = info["file"]
                    break
            info["t_dump_mono_s"] = info.pop("t_mono_s")  # when dump() was called, not written
            self._events.put("flight_dump", cycle, info)
            self._events_between()


def resolve_writer(cfg: Config, writer: str | None = None) -> str:
    """The audit writer a trail of ``cfg`` gets: ``writer`` if given, else ``audit.writer``,
    where ``auto`` is a process under the realtime clock and a thread in lockstep.

    Why: under the realtime clock a writer thread shares the loop's GIL and, at 1 kHz on a
    loaded 2-core host, cost the loop ~30x the deadline misses of a writer process (README,
    "The writer in its own process"); in lockstep nothing waits on time, and a thread spares
    every simulation and test the start of a second interpreter."""
    kind = writer or cfg.audit.writer
    if kind == "auto":
        return "process" if cfg.cycle.clock == "realtime" else "thread"
    return kind


#: ``audit.writer`` -> the factory of its trail (``create``'s signature); ``process`` is added by
#: :mod:`.proctrail` when the package is imported (a registry: trail.py must not import it,
#: proctrail builds on trail)
WRITERS: dict[str, Callable[..., Any]] = {"thread": AuditTrail.create}


def _loss_brief(stats: Mapping[str, Any]) -> dict[str, int]:
    """The non-zero loss counts of :meth:`AuditTrail.stats`, flat."""
    out = {f"{name}_rows": s["lost_rows"] for name, s in stats["streams"].items() if s["lost_rows"]}
    for key in ("frames_lost", "events_lost", "flight_dumps_unwritten", "flight_dumps_failed"):
        if stats.get(key):
            out[key] = stats[key]
    return out


def _loss_text(stats: Mapping[str, Any]) -> str:
    parts = [
        f"{name}: {s['lost_rows']} of {s['committed']} rows not on disk"
        for name, s in stats["streams"].items()
        if s["lost_rows"]
    ]
    if stats.get("frames_lost"):
        parts.append(f"frames: {stats['frames_lost']} of {stats['frames_seen']} not in frames.bin")
    if stats.get("events_lost") or stats.get("events_unwritten"):
        parts.append(
            f"events: {stats['events_lost'] + stats['events_unwritten']} not in events.jsonl"
        )
    if stats.get("flight_dumps_unwritten") or stats.get("flight_dumps_failed"):
        n = stats["flight_dumps_unwritten"] + stats["flight_dumps_failed"]
        parts.append(f"flight dumps: {n} not written")
    if stats.get("degraded_now"):
        parts.append(f"still failing: {', '.join(stats['degraded_now'])}")
    return "; ".join(parts) or "nothing lost"
