"""One run's audit directory and the single background thread that writes all of it.

Layout of ``<parent>/<UTC yyyymmddThhmmssZ>-<name>/``::

    events.jsonl                  structured events, one JSON object per line   (.events)
    trace.bin, trace.dtype.json   per-cycle records                              (.records)
    frames.bin, frames.dtype.json every CAN frame, crash-safe                    (.framelog)
    frames.blf                    the same frames for can.player (complete only after close)
    <stream>.bin, .dtype.json     other record streams, e.g. sim_truth           (.records)
    flight_<cycle>_<reason>.npz   flight-recorder dumps                          (.recorder)

Threads: the loop thread calls ``event``, ``frame``, ``dump`` and its streams' ``next_record``
/ ``commit``; each is a deque append or a memcpy. The writer thread owns every file. It ticks
every ``min(trace_flush_s / 2, 50 ms)`` (sooner when a ring is half full) and at each tick
writes everything pending with plain ``write()`` calls, yielding the GIL between batches.

Loss bound on SIGKILL: whatever was committed/queued more than ``trace_flush_s`` before the
kill is in the files (the kernel keeps written data; no fsync is needed for that). Not covered:
power loss or a kernel crash (the page cache); ``close()`` fsyncs.
"""

from __future__ import annotations

import atexit
import collections
import re
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

from .events import EventLog
from .framelog import FrameLog, frame_dtype
from .recorder import FlightRecorder
from .records import RecordFile, RecordStream, ring_capacity, trace_dtype

if TYPE_CHECKING:
    from rtdaemon.config import Config

#: Frames handled between GIL yields in the writer: ~10 µs each, so the loop thread waits at
#: most a few hundred µs for the GIL if the writer holds it when the loop wakes.
_FRAMES_PER_BATCH = 32
#: Frames the writer may fall behind before the oldest are dropped (and counted): ~10 s of a
#: 7-joint arm at 1 kHz. Bounds memory if the disk stalls.
_FRAME_QUEUE_MAX = 100_000


def _run_dir(parent: Path, run_name: str | None) -> Path:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", run_name or "run").strip("._") or "run"
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    parent.mkdir(parents=True, exist_ok=True)
    for k in range(1, 10_000):
        path = parent / (f"{stamp}-{name}" if k == 1 else f"{stamp}-{name}-{k}")
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free run directory name under {parent}")


class AuditTrail:
    """A run directory and its writer thread. Make one with :meth:`create`."""

    def __init__(self, run_dir: Path, *, trace_flush_s: float = 0.2,
                 flight_recorder_cycles: int = 2000, raw_bus_log: bool = True,
                 frame_data_bytes: int = 8, frames_per_cycle: int = 16,
                 lossless: bool = False, clock: Callable[[], float] | None = None) -> None:
        self.run_dir = run_dir
        self.trace_flush_s = float(trace_flush_s)
        self.lossless = lossless
        self.raw_bus_log = raw_bus_log
        self._tick_s = min(self.trace_flush_s / 2.0, 0.05)
        self._events = EventLog(run_dir, clock)
        self._events.shutdown_extra = self.stats
        self._framelog = (FrameLog(run_dir, frame_data_bytes, blf=False, blf_at_close=True)
                          if raw_bus_log else None)
        # maxlen=0 when not logging: the append is still O(1) and keeps frame() branch-free.
        self._frame_q: collections.deque[can.Message] = collections.deque(
            maxlen=_FRAME_QUEUE_MAX if raw_bus_log else 0)
        self._frames_in = 0
        self._frames_out = 0
        self.flight = FlightRecorder(run_dir, flight_recorder_cycles, frames_per_cycle,
                                     frame_dtype(frame_data_bytes))
        self._flight_ring = self.flight.frames
        self._streams: tuple[RecordStream, ...] = ()
        self.trace: RecordStream | None = None
        self._errors = 0
        self._last_error = ""
        self._closed = False
        self._close_lock = threading.Lock()
        self._wake = threading.Event()
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rtdaemon-audit-writer",
                                        daemon=True)
        self._thread.start()
        atexit.register(self.close)

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(cls, parent_dir: str | Path, run_name: str | None = None,
               **options: Any) -> AuditTrail:
        """Make ``parent_dir/<UTC timestamp>-<run_name>/`` (unique) and start its writer.

        ``options``: ``trace_flush_s``, ``flight_recorder_cycles``, ``raw_bus_log``,
        ``frame_data_bytes`` (8, or 64 for CAN FD), ``frames_per_cycle`` (flight recorder frame
        ring = cycles x this), ``lossless`` (streams wait for the writer instead of dropping
        rows; for lockstep runs only), ``clock`` (the daemon's clock, stamped on events as
        ``t_clock_s``).
        """
        return cls(_run_dir(Path(parent_dir), run_name), **options)

    @classmethod
    def from_config(cls, cfg: Config, run_name: str | None = None, *,
                    parent_dir: str | Path | None = None, lossless: bool | None = None,
                    clock: Callable[[], float] | None = None,
                    extra_fields: Iterable[tuple[Any, ...]] = ()) -> AuditTrail:
        """A trail set up from the config, with its trace already open.

        ``extra_fields``: trace columns beyond the common ones (the loop passes its
        ``TRACE_EXTRA_FIELDS``; the audit package does not import the cycle).
        """
        trail = cls.create(
            parent_dir if parent_dir is not None else cfg.audit.directory,
            run_name or cfg.robot.name,
            trace_flush_s=cfg.audit.trace_flush_s,
            flight_recorder_cycles=cfg.audit.flight_recorder_cycles,
            raw_bus_log=cfg.audit.raw_bus_log,
            frame_data_bytes=64 if cfg.bus.fd else 8,
            lossless=(cfg.cycle.clock == "lockstep") if lossless is None else lossless,
            clock=clock,
        )
        trail.open_trace([j.name for j in cfg.joints], cfg.detection.thresholds_nm,
                         cfg.cycle.period_s, extra_fields=extra_fields,
                         meta={"config_sha256": cfg.sha256, "config_path": cfg.source_path,
                               "robot": cfg.robot.name, "clock": cfg.cycle.clock,
                               "observer": cfg.observer.primary,
                               "shadow_observer": cfg.observer.shadow})
        return trail

    def open_stream(self, name: str, dtype: np.dtype, *, period_s: float,
                    meta: Mapping[str, Any] | None = None, keep_rows: int = 0,
                    capacity_rows: int | None = None) -> RecordStream:
        """A new record stream ``<name>.bin`` (setup time: writes its sidecar)."""
        if any(s.name == name for s in self._streams) or not re.fullmatch(r"[A-Za-z0-9_]+",
                                                                           name):
            raise ValueError(f"bad or duplicate stream name {name!r}")
        file = RecordFile(self.run_dir, name, dtype,
                          {"period_s": period_s, "trace_flush_s": self.trace_flush_s,
                           **dict(meta or {})})
        cap = capacity_rows or ring_capacity(period_s, self.trace_flush_s, keep_rows)
        stream = RecordStream(file, cap, lossless=self.lossless)
        stream._wake = self._wake
        stream._writer_alive = lambda: self._thread.is_alive() and not self._stopping.is_set()
        self._streams = (*self._streams, stream)  # replaced whole: the writer reads a snapshot
        return stream

    def open_trace(self, joint_names: Sequence[str], thresholds_nm: Iterable[float],
                   period_s: float, *, extra_fields: Iterable[tuple[Any, ...]] = (),
                   meta: Mapping[str, Any] | None = None) -> RecordStream:
        """The per-cycle trace (``trace.bin``); its ring doubles as the flight recorder's."""
        names = list(joint_names)
        stream = self.open_stream(
            "trace", trace_dtype(len(names), extra_fields), period_s=period_s,
            keep_rows=self.flight.cycles,
            meta={"n_joints": len(names), "joint_names": names,
                  "thresholds_nm": [float(x) for x in thresholds_nm], **dict(meta or {})})
        self.trace = stream
        self.flight.trace = stream
        return stream

    # ------------------------------------------------------------------ hot path (loop thread)

    def event(self, kind: str, cycle: int | None = None, **fields: Any) -> None:
        """Queue a structured event; the writer renders it. Arrays are copied here."""
        self._events.put(kind, cycle, fields)

    def frame(self, msg: can.Message) -> None:
        """Log a frame sent or received. ``msg`` must not be mutated afterwards."""
        self._frame_q.append(msg)
        self._flight_ring.append(msg)
        self._frames_in += 1

    def dump(self, reason: str, cycle: int) -> None:
        """Flight-recorder dump of the last N cycles; the writer writes the file."""
        self.flight.dump(reason, cycle)
        self._wake.set()

    # ------------------------------------------------------------------ status and shutdown

    def stats(self) -> dict[str, Any]:
        """The audit's own counters (also merged into the ``shutdown`` event as ``audit``)."""
        streams = {s.name: {"committed": s.committed_rows, "written": s.file.rows_written,
                            "dropped_rows": s.dropped_rows} for s in self._streams}
        logged = self._frames_in if self.raw_bus_log else 0
        return {
            "streams": streams,
            "frames_seen": self._frames_in,
            "frames_written": self._frames_out,
            "frames_dropped": max(0, logged - self._frames_out - len(self._frame_q)),
            "raw_bus_log": self.raw_bus_log,
            "events_written": self._events.written,
            "flight_dumps": self.flight.dumps_written,
            "writer_errors": self._errors,
            "last_writer_error": self._last_error,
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
        while not self._stopping.is_set():
            self._wake.wait(self._tick_s)
            self._wake.clear()
            self._tick()
        self._tick()
        self._guard(lambda: self._events.put("audit_closed", None, self.stats()))
        self._guard(self._events.drain)
        for s in self._streams:
            self._guard(s.file.close)
        if self._framelog is not None:
            self._guard(self._framelog.close)
        self._guard(self._events.close)

    def _guard(self, fn: Callable[[], Any]) -> None:
        # A full disk must not kill the writer (nor the loop): count it, keep going.
        try:
            fn()
        except Exception as exc:  # noqa: BLE001
            self._errors += 1
            self._last_error = repr(exc)

    def _tick(self) -> None:
        for stream in self._streams:
            self._guard(stream._drain)
            time.sleep(0)  # let the loop thread have the GIL between pieces of work
        self._guard(self._write_frames)
        self._guard(self._write_dumps)
        self._guard(self._events.drain)

    def _write_frames(self) -> None:
        q = self._frame_q
        while q:
            batch = []
            try:
                for _ in range(_FRAMES_PER_BATCH):
                    batch.append(q.popleft())
            except IndexError:
                pass
            if self._framelog is not None:
                self._framelog.write(batch)
            self._frames_out += len(batch)
            time.sleep(0)

    def _write_dumps(self) -> None:
        for info in self.flight.write_pending():
            cycle = info.pop("cycle")
            info["t_dump_mono_s"] = info.pop("t_mono_s")  # when dump() was called, not written
            self._events.put("flight_dump", cycle, info)
