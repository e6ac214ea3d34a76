"""The audit trail with its writer in a process of its own (``audit.writer: process``).

Same loop-side API as :class:`~rtdaemon.audit.trail.AuditTrail` (``event``, ``frame``, ``dump``,
``urgent``, streams' ``next_record`` / ``commit``, ``open_stream`` / ``open_trace``, ``stats``,
``close``, ``set_writer_priority``); the files are written by
``python -m rtdaemon.audit.procwriter`` (:mod:`.procwriter`), which runs the thread writer's code,
so the loop's process holds no second Python thread competing for its GIL.

Loop side, per call:

* ``commit``: one memcpy of the staging row into a shared ring and one counter store;
* ``frame``: one ``struct.pack_into`` of the Message into the shared frame ring (:mod:`.shmring`);
* ``event`` / ``dump``: one pickled datagram on a non-blocking ``SOCK_SEQPACKET`` socket. Never
  blocks: a full socket loses the event, counted exactly (``events_lost``, from
  :data:`~rtdaemon.audit.procwriter.CTL_EVENTS_LOST` in the shared control block).

SIGKILL of the loop's process: the writer sees its socket's EOF, drains every ring to the end
(so every row and frame committed before the kill is on disk: a tighter bound than the thread
writer's ``trace_flush_s``), writes ``audit_parent_lost`` and closes the files as at a normal
close (BLF, index, ``audit_closed``).

SIGKILL of the writer: noticed at the next send to it (the socket says ``EPIPE``): at the latest
when a ring is half full (a wake-up is sent), i.e. within two flush periods, or at the next
event. It is **not restarted**: a second writer would have to rebuild the first one's segment
list and trip index from disk, and a mid-write kill leaves a file whose last rows the new writer
cannot tell apart from unwritten ones; one clear, counted loss is the honest record. From then
on this process says so once (an ``audit_degraded`` event with ``target: writer`` written
straight to events.jsonl, and a stderr line), writes its later events itself (rare; one
``write()`` each) and counts every row and frame committed after the writer's last write as
lost (the writer published how far it got in the rings' headers). ``shutdown`` and
``audit_closed`` carry those exact counts. The loop never waits for a dead writer, not even
when lossless.
"""

from __future__ import annotations

import atexit
import errno
import json
import os
import pickle
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can
import numpy as np

import rtdaemon
from rtdaemon.jsonsafe import json_default

from .events import EventLog
from .framelog import frame_dtype
from .records import RecordStream, _descr_to_json, ring_capacity, trace_dtype
from .segments import RetentionPolicy
from .shmring import (
    COMMITTED,
    COPIED,
    CTL_BOOSTED,
    CTL_BYTES,
    CTL_DUMPS_FAILED,
    CTL_DUMPS_SENT,
    CTL_DUMPS_WRITTEN,
    CTL_EVENTS_LOST,
    CTL_EVENTS_SENT,
    CTL_EVENTS_SHED,
    CTL_EVENTS_WRITTEN,
    DROPPED,
    FILE_ROWS,
    MAX_MESSAGE_BYTES,
    WRITTEN,
    FrameRing,
    Mailbox,
    ProducerStream,
    SharedRing,
)
from .trail import (
    URGENT_EVENTS,
    WRITER_PRIORITY_MARGIN,
    WRITERS,
    AuditError,
    AuditTrail,
    _loss_brief,
    _loss_text,
    _run_dir,
    _say,
)

if TYPE_CHECKING:
    from rtdaemon.config import Config

#: Frame ring slots beyond the flight recorder's: 4 s of a 16-frame cycle at 4 kHz.
FRAME_HEADROOM = 1 << 18
#: The socket's send buffer (the kernel caps it at net.core.wmem_max).
_SNDBUF_BYTES = 4 << 20


def ring_loss(c: memoryview, capacity: int) -> dict[str, int]:
    """:meth:`RecordStream.loss` from a ring header alone (what the loop's process knows)."""
    n = int(c[COMMITTED])
    done = max(int(c[WRITTEN]), int(c[COPIED]))
    unseen = max(0, n - done - capacity)
    written = int(c[FILE_ROWS])
    dropped = int(c[DROPPED]) + unseen
    return {
        "committed": n,
        "written": written,
        "dropped_rows": dropped,
        "unwritten_rows": max(0, n - written - dropped),
        "lost_rows": n - written,
    }


class ProcessAuditTrail:
    """A run directory whose writer is a child process. Make one with :meth:`create`."""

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
        start_timeout_s: float = 60.0,
        kernels: str = "auto",
    ) -> None:
        """``kernels``: how the frame ring packs a batch of frames (``cycle.kernels``)."""
        self.run_dir = run_dir
        self.trace_flush_s = float(trace_flush_s)
        self.lossless = lossless
        self.raw_bus_log = raw_bus_log
        self._tick_s = min(self.trace_flush_s / 2.0, 0.05)
        self._clock = clock
        self._flight_cycles = int(flight_recorder_cycles)
        self._lock = threading.Lock()  # requests (stats, open_stream, close) from any thread
        self._closed = False  # close asked for: later events are not sent
        self._closing = False
        self._dead = ""  # why the writer is gone, once it is
        self._final: dict[str, Any] | None = None
        self._fallback: EventLog | None = None
        self._req = 0
        self._last_kick = 0.0
        self._wake_msg = pickle.dumps(("w",), protocol=pickle.HIGHEST_PROTOCOL)
        self._streams: tuple[ProducerStream, ...] = ()
        self.trace: RecordStream | None = None
        self._writer_sched: dict[str, Any] = {}
        self._boost_prio = 0
        #: times the writer was raised for a trip's events
        self.boosts = 0
        self._ctl_ring = SharedRing(np.dtype("u1"), CTL_BYTES)
        self._ctl = self._ctl_ring.counters
        self._facts = Mailbox(self._ctl_ring)
        fr = SharedRing(
            frame_dtype(frame_data_bytes),
            self._flight_cycles * int(frames_per_cycle) + FRAME_HEADROOM,
        )
        self._frame_ring = FrameRing(
            fr, lossless=lossless, wake=self._kick, writer_alive=self._alive, kernels=kernels
        )
        #: the frame ring the loop packs into (its ``kernel_path``: compiled or python)
        self.frame_ring = self._frame_ring
        #: the loop's frame hook: straight into the shared ring
        self.frame: Callable[[can.Message], None] = self._frame_ring.append
        self.frames: Callable[[list[can.Message]], None] = self._frame_ring.append_many
        ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SNDBUF_BYTES)
        except OSError:
            pass
        self._sock = ours
        env = dict(os.environ)
        pkg_root = str(Path(rtdaemon.__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (pkg_root, env.get("PYTHONPATH")) if p)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "rtdaemon.audit.procwriter", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),),
                stdin=subprocess.DEVNULL,
                env=env,
            )
        finally:
            theirs.close()
        ours.setblocking(False)
        options = {
            "trace_flush_s": trace_flush_s,
            "flight_recorder_cycles": flight_recorder_cycles,
            "raw_bus_log": raw_bus_log,
            "frame_data_bytes": frame_data_bytes,
            "frames_per_cycle": frames_per_cycle,
            "segment_max_bytes": segment_max_bytes,
            "segment_max_s": segment_max_s,
            "retention": retention,
        }
        init = {
            "run_dir": str(run_dir),
            "options": options,
            "ctl": self._ctl_ring.spec(),
            "frames": fr.spec(),
        }
        try:
            ok, value = self._request(
                "init", init, fds=(self._ctl_ring.fd, fr.fd), timeout_s=start_timeout_s
            )
        except (OSError, TimeoutError, EOFError) as exc:
            self._kill()
            raise AuditError(
                f"audit directory {run_dir}: the writer process did not start "
                f"(exit {self._proc.returncode}): {exc}"
            ) from exc
        except BaseException:
            self._kill()
            raise
        if not ok:
            self._kill()
            raise AuditError(str(value))
        self._ctl_ring.close_fd()
        fr.close_fd()
        self.writer_pid = self._proc.pid
        self._writer_tid: int | None = value["writer_tid"]
        self._reader_tid: int | None = value["reader_tid"]
        atexit.register(self.close)

    # ------------------------------------------------------------------ construction

    @classmethod
    def create(
        cls, parent_dir: str | Path, run_name: str | None = None, **options: Any
    ) -> ProcessAuditTrail:
        """As :meth:`AuditTrail.create <rtdaemon.audit.trail.AuditTrail.create>`, the writer a
        process; raises :class:`~rtdaemon.audit.trail.AuditError` likewise."""
        run_dir = _run_dir(Path(parent_dir), run_name)
        try:
            return cls(run_dir, **options)
        except OSError as exc:
            raise AuditError(f"audit directory {run_dir}: {exc}") from exc

    @classmethod
    def from_config(cls, cfg: Config, run_name: str | None = None, **kw: Any) -> Any:
        """:meth:`AuditTrail.from_config <rtdaemon.audit.trail.AuditTrail.from_config>` with
        the writer a process, whatever ``audit.writer`` says."""
        return AuditTrail.from_config(cfg, run_name, writer="process", **kw)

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
        """A new record stream ``<name>.bin`` (setup time: the writer writes its sidecar)."""
        import re

        if any(s.name == name for s in self._streams) or not re.fullmatch(r"[A-Za-z0-9_]+", name):
            raise ValueError(f"bad or duplicate stream name {name!r}")
        cap = capacity_rows or ring_capacity(period_s, self.trace_flush_s, keep_rows)
        if cap < 16:
            raise ValueError("capacity_rows must be >= 16")
        dtype = np.dtype(dtype)
        ring = SharedRing(dtype, cap)
        full = {"period_s": period_s, "trace_flush_s": self.trace_flush_s, **dict(meta or {})}
        ok, value = self._request(
            "stream", name, _descr_to_json(dtype), full, ring.spec(), fds=(ring.fd,)
        )
        ring.close_fd()
        if not ok:
            raise AuditError(str(value))
        stream = ProducerStream(
            name, ring, lossless=self.lossless, wake=self._kick, writer_alive=self._alive
        )
        self._streams = (*self._streams, stream)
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
            keep_rows=self._flight_cycles,
            meta={
                "n_joints": len(names),
                "joint_names": names,
                "thresholds_nm": [float(x) for x in thresholds_nm],
                **dict(meta or {}),
            },
        )
        self.trace = stream
        return stream

    # ------------------------------------------------------------------ hot path (loop thread)

    def event(self, kind: str, cycle: int | None = None, **fields: Any) -> None:
        """Send a structured event to the writer (one datagram; never blocks: a full socket
        loses it, counted). A trip's events also raise the writer (see set_writer_priority)."""
        t_clock = self._clock() if self._clock is not None else None
        item = (kind, time.time(), time.monotonic(), cycle, t_clock, fields)
        if self._dead or self._closed:
            self._local_event(item)
            return
        if kind in URGENT_EVENTS:
            self._boost()
        if self._send(("e", *item)):
            self._ctl[CTL_EVENTS_SENT] += 1
        elif not self._dead:
            self._ctl[CTL_EVENTS_LOST] += 1
        else:
            self._local_event(item)

    def dump(self, reason: str, cycle: int) -> None:
        """Flight-recorder dump of the last N cycles: the writer snapshots the shared rings at
        once and writes the file after the events sent so far."""
        trace_n = self.trace.committed_rows if self.trace is not None else 0
        msg = (
            "dump",
            reason,
            cycle,
            time.monotonic(),
            time.time(),
            trace_n,
            self._frame_ring.committed,
        )
        self._ctl[CTL_DUMPS_SENT] += 1
        self._send(msg)  # a lost dump stays counted: sent - written - failed = unwritten

    def urgent(self) -> None:
        """Wake the writer now."""
        self._send(("w",))

    def _kick(self) -> None:
        # A ring half full: wake the writer, at most a few times a tick (the commit path calls
        # this at every commit while behind; the socket must keep room for events).
        now = time.monotonic()
        if now - self._last_kick >= self._tick_s / 4.0:
            self._last_kick = now
            self._send_bytes(self._wake_msg)

    def _send(self, msg: tuple[Any, ...]) -> bool:
        try:
            data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:  # noqa: BLE001 - an unpicklable field: send its JSON form
            data = pickle.dumps(
                json.loads(json.dumps(msg, default=json_default)),
                protocol=pickle.HIGHEST_PROTOCOL,
            )
        return self._send_bytes(data)

    def _send_bytes(self, data: bytes) -> bool:
        if self._dead:
            return False
        try:
            self._sock.send(data)
            return True
        except BlockingIOError:
            return False
        except OSError as exc:
            if exc.errno == errno.EMSGSIZE:
                return False
            self._writer_lost(f"writing to the writer process: {exc!r}")
            return False

    def _alive(self) -> bool:
        if self._dead:
            return False
        if self._proc.poll() is not None:
            self._writer_lost(f"writer process exited ({self._proc.returncode})")
            return False
        return True

    # ------------------------------------------------------------------ writer priority

    def set_writer_priority(
        self, rt_priority: int, margin: int = WRITER_PRIORITY_MARGIN
    ) -> dict[str, Any]:
        """As the thread writer's (SCHED_FIFO ``rt_priority - margin`` on demand, for a trip's
        events), applied to the writer process's writer thread and its socket reader."""
        tid = self._writer_tid
        out: dict[str, Any] = {
            "writer_tid": tid,
            "writer_pid": self._proc.pid,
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
        elif tid is None or not self._alive():
            out["writer_sched_error"] = "writer process not running"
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
        if self._boost_prio and not self._ctl[CTL_BOOSTED]:
            try:
                for tid in (self._reader_tid, self._writer_tid):
                    if tid is not None:
                        os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(self._boost_prio))
                self._ctl[CTL_BOOSTED] = 1
                self.boosts += 1
            except (OSError, ValueError, TypeError):
                pass

    # ------------------------------------------------------------------ requests

    def _request(
        self, kind: str, *args: Any, fds: Sequence[int] = (), timeout_s: float = 10.0
    ) -> tuple[bool, Any]:
        """One request and its reply (setup, stats, close: never the loop's per-cycle path)."""
        with self._lock:
            if self._dead:
                raise AuditError(f"audit writer of {self.run_dir}: {self._dead}")
            self._req += 1
            rid = self._req
            data = pickle.dumps((kind, rid, *args), protocol=pickle.HIGHEST_PROTOCOL)
            deadline = time.monotonic() + timeout_s
            while True:
                try:
                    if fds:
                        socket.send_fds(self._sock, [data], list(fds))
                    else:
                        self._sock.send(data)
                    break
                except BlockingIOError:
                    self._wait(deadline, write=True)
            while True:
                self._wait(deadline, write=False)
                try:
                    raw = self._sock.recv(MAX_MESSAGE_BYTES)
                except BlockingIOError:
                    continue
                if not raw:
                    raise ConnectionError("writer process closed its socket")
                tag, got, ok, value = pickle.loads(raw)
                if tag == "reply" and got == rid:
                    return ok, value

    def _wait(self, deadline: float, write: bool) -> None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"audit writer of {self.run_dir}: no reply")
        if write:
            select.select([], [self._sock], [], left)
        else:
            select.select([self._sock], [], [], left)

    # ------------------------------------------------------------------ writer gone

    def _writer_lost(self, why: str) -> None:
        """Once: the writer process is gone. Say so, in events.jsonl and on stderr."""
        if self._dead:
            return
        self._dead = why
        try:
            self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            pass
        stats = self._local_stats()
        _say(
            f"{self.run_dir}: DEGRADED: the audit writer process is gone ({why}); not "
            f"restarted: counting what is lost until close; lost so far: "
            f"{_loss_brief(stats) or 'nothing'}"
        )
        try:
            self._fallback = EventLog(self.run_dir, self._clock)
            self._fallback.shutdown_extra = self._local_stats
        except OSError:
            return
        self._local_event(
            (
                "audit_degraded",
                time.time(),
                time.monotonic(),
                None,
                self._clock() if self._clock is not None else None,
                {
                    "target": "writer",
                    "error": why,
                    "restarted": False,
                    "writer_pid": self._proc.pid,
                    "lost_so_far": _loss_brief(stats),
                },
            )
        )

    def _local_event(self, item: tuple[Any, ...]) -> None:
        log = self._fallback
        if log is None:
            return
        log._queue.append(item)
        try:
            log.drain()
        except OSError:
            pass  # kept (bounded) and counted by the EventLog itself

    # ------------------------------------------------------------------ status and shutdown

    def stats(self) -> dict[str, Any]:
        """The audit's counters, as :meth:`AuditTrail.stats`, without waiting for the writer
        (the loop calls this): rows and frames from the rings' headers, events and dumps from
        the shared counters, the writer's errors, degraded targets and segments from the facts
        it publishes after every tick. After close the final ones (the writer's own, rendered
        after its last write). If the writer died: everything past its last write is lost."""
        if self._final is not None:
            return dict(self._final)
        return self._local_stats()

    def _local_stats(self) -> dict[str, Any]:
        streams = {s.name: ring_loss(s.shared.counters, s.capacity_rows) for s in self._streams}
        fr = ring_loss(self._frame_ring.shared.counters, self._frame_ring.capacity)
        c = self._ctl
        fb = self._fallback
        written_remote = int(c[CTL_EVENTS_WRITTEN])
        events_lost = int(c[CTL_EVENTS_LOST]) + int(c[CTL_EVENTS_SENT]) - written_remote
        dumps_w, dumps_f = int(c[CTL_DUMPS_WRITTEN]), int(c[CTL_DUMPS_FAILED])
        dumps_unwritten = max(0, int(c[CTL_DUMPS_SENT]) - dumps_w - dumps_f)
        if self.raw_bus_log:
            frames = {
                "frames_written": fr["written"],
                "frames_dropped": fr["dropped_rows"],
                "frames_unwritten": fr["unwritten_rows"],
                "frames_lost": fr["lost_rows"],
            }
        else:
            frames = dict.fromkeys(
                ("frames_written", "frames_dropped", "frames_unwritten", "frames_lost"), 0
            )
        out: dict[str, Any] = {
            "complete": False,
            "streams": streams,
            "frames_seen": fr["committed"],
            **frames,
            "raw_bus_log": self.raw_bus_log,
            "events_written": written_remote + (fb.written if fb is not None else 0),
            "events_unwritten": fb.pending if fb is not None else 0,
            "events_lost": events_lost + (fb.lost if fb is not None else 0),
            "flight_dumps": dumps_w,
            "flight_dumps_unwritten": dumps_unwritten,
            "flight_dumps_failed": dumps_f,
            "writer": "process",
            "writer_pid": self._proc.pid,
            "writer_lost": self._dead or None,
            "writer_errors": 0,
            "last_writer_error": self._dead,
            "degraded_onsets": 1 if self._dead else 0,
            "degraded_now": ["writer"] if self._dead else [],
            "segments_closed": 0,
            "segments_deleted": 0,
            "bytes_deleted": 0,
        }
        facts = self._facts.get() if not self._dead else None
        if facts is not None:
            # alive: what is not yet on disk is in flight, not lost
            out["events_written"] = facts["events_written"] + out["events_written"] - written_remote
            out["events_lost"] = int(c[CTL_EVENTS_LOST]) + facts["events_shed"]
            out["events_unwritten"] = max(
                0, int(c[CTL_EVENTS_SENT]) - written_remote - int(c[CTL_EVENTS_SHED])
            )
            out.update({k: v for k, v in facts.items() if not k.startswith("events_")})
        if self._writer_sched:
            out["writer_sched"] = dict(self._writer_sched)
        lost_any = any(s["lost_rows"] for s in streams.values()) or out["frames_lost"]
        out["complete"] = not (
            self._dead
            or lost_any
            or out["events_lost"]
            or out["events_unwritten"]
            or out["flight_dumps_unwritten"]
            or out["flight_dumps_failed"]
        )
        return out

    def close(self, timeout_s: float = 10.0) -> None:
        """Let the writer write everything, close its files and exit. Idempotent."""
        with self._lock:
            if self._closing:
                return
            self._closing = True
        atexit.unregister(self.close)
        if not self._dead:
            try:
                ok, value = self._request("close", timeout_s, timeout_s=timeout_s + 30.0)
                self._closed = True
                if ok:
                    if self._writer_sched:
                        value["writer_sched"] = dict(self._writer_sched)
                    self._final = value
            except (OSError, TimeoutError, AuditError, EOFError) as exc:
                self._writer_lost(f"at close: {exc!r}")
        self._closed = True
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._kill()
            self._writer_lost("did not exit after close")
        if self._fallback is not None and self._final is None:
            final = self._local_stats()
            self._local_event(("audit_closed", time.time(), time.monotonic(), None, None, final))
            try:
                self._fallback.close()
            except OSError:
                pass
            self._final = self._local_stats()
            _say(f"{self.run_dir}: closed INCOMPLETE: {_loss_text(self._final)}")
        try:
            self._sock.close()
        except OSError:
            pass

    def _kill(self) -> None:
        if self._proc.poll() is None:
            self._proc.kill()
            self._proc.wait(5.0)

    def __enter__(self) -> ProcessAuditTrail:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


WRITERS["process"] = ProcessAuditTrail.create
