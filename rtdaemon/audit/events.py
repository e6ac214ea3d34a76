"""Structured events (``events.jsonl``): one JSON object per line, rendered by structlog.

The loop's side is :meth:`EventLog.put`: it captures the two clocks and appends a tuple to a
deque (no lock, no formatting, no I/O). The writer thread renders and writes: a structlog
processor chain ending in ``JSONRenderer``, the lines appended with one unbuffered ``write()``
per drain, so a rare event reaches the kernel at the writer's next tick (at most
``trace_flush_s / 2`` later; at once for the trip's events, which wake the writer) and
survives a SIGKILL from then on.

A refused write (full disk, EIO) leaves no torn line: the file is cut back to its last whole
line and the rendered lines stay in memory (up to ``MAX_UNWRITTEN_LINES``) until the disk takes
writes again; only lines shed past that cap are lost, and counted (``lost``).

Every line holds ``event`` (the kind), ``ts_wall`` (ISO 8601 UTC at the call), ``t_mono_s``
(``time.monotonic()`` at the call), ``cycle`` when the caller knows it, ``t_clock_s`` when the
trail was given the daemon's clock (lockstep: simulated time), then the caller's fields.
Kinds are not a closed list: ``start``, ``arm``, ``contact``, ``collision``, ``stop_sent``,
``fault``, ``rearm``, ``shutdown`` are what the daemon emits today.
"""

from __future__ import annotations

import collections
import json
import os
import time
from collections.abc import Callable, Mapping, MutableMapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from rtdaemon.jsonsafe import json_default

from .records import TornWrite, truncate_back, write_whole

EVENTS_FILE = "events.jsonl"
#: Rendered lines kept while events.jsonl refuses writes; beyond, the oldest are shed (counted).
MAX_UNWRITTEN_LINES = 10_000


def _order_and_stamp(
    _logger: Any, _method: str, event_dict: MutableMapping[str, Any]
) -> dict[str, Any]:
    """Put ``event`` and the times first and turn the captured wall time into ISO UTC."""
    out: dict[str, Any] = {"event": event_dict.pop("event")}
    ts = event_dict.pop("ts_wall")
    out["ts_wall"] = datetime.fromtimestamp(ts, UTC).isoformat(timespec="microseconds")
    out["ts_wall"] = out["ts_wall"].replace("+00:00", "Z")
    out["t_mono_s"] = event_dict.pop("t_mono_s")
    for key in ("cycle", "t_clock_s"):
        if key in event_dict:
            value = event_dict.pop(key)
            if value is not None:
                out[key] = value
    out.update(event_dict)
    return out


class EventLog:
    """Queue (loop side) and structlog renderer (writer side) of one ``events.jsonl``."""

    def __init__(self, run_dir: Path, clock: Callable[[], float] | None = None) -> None:
        self.path = run_dir / EVENTS_FILE
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._clock = clock
        # Unbuffered, O_APPEND: a line is in the kernel when write() returns (SIGKILL-safe).
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._size = os.fstat(self._fd).st_size
        self._torn = False
        self._log = structlog.wrap_logger(
            structlog.ReturnLogger(),  # msg() returns the rendered line; we write it
            processors=[
                _order_and_stamp,
                structlog.processors.JSONRenderer(default=json_default),
            ],
        )
        #: rendered lines not yet in the file (the disk refused them)
        self._unwritten: collections.deque[bytes] = collections.deque()
        self.written = 0  # lines in the file
        self.lost = 0  # lines shed from memory because the file refused writes too long
        #: Called by the writer just before it renders a ``shutdown`` event: the audit's own
        #: counters (dropped rows, frames) go into it as ``audit``.
        self.shutdown_extra: Callable[[], Mapping[str, Any]] | None = None
        #: Called by the writer before ``shutdown_extra``: writes what the loop committed before
        #: the ``shutdown`` event, so its counts are the final ones.
        self.before_shutdown: Callable[[], Any] | None = None

    def put(self, kind: str, cycle: int | None, fields: dict[str, Any]) -> None:
        """Loop side: capture times, snapshot arrays the loop will overwrite, enqueue."""
        for key, value in fields.items():
            if type(value) is np.ndarray:
                # The loop reuses its arrays every cycle; the writer formats them later.
                fields[key] = value.copy()
        t_clock = self._clock() if self._clock is not None else None
        self._queue.append((kind, time.time(), time.monotonic(), cycle, t_clock, fields))

    @property
    def pending(self) -> int:
        """Events queued or rendered but not yet in the file."""
        return len(self._queue) + len(self._unwritten)

    def render(self) -> int:
        """Writer side: render every queued event into the unwritten lines; returns how many."""
        n = 0
        while True:
            try:
                kind, ts_wall, t_mono, cycle, t_clock, fields = self._queue.popleft()
            except IndexError:
                return n
            if kind == "shutdown":
                try:
                    self.flush()  # the lines before it count as written in its counters
                except OSError:
                    pass  # raised again by the flush after this render
                if self.before_shutdown is not None:
                    self.before_shutdown()
                if self.shutdown_extra is not None:
                    fields = {**fields, "audit": dict(self.shutdown_extra())}
            # The reserved keys win over a caller's field of the same name.
            event_dict = {
                **fields,
                "ts_wall": ts_wall,
                "t_mono_s": t_mono,
                "cycle": cycle,
                "t_clock_s": t_clock,
            }
            self._unwritten.append((self._log.msg(kind, **event_dict) + "\n").encode())
            n += 1
            while len(self._unwritten) > MAX_UNWRITTEN_LINES:
                self._unwritten.popleft()
                self.lost += 1

    def flush(self) -> int:
        """Writer side: append the rendered lines in one write, or none (raises ``OSError``)."""
        if not self._unwritten:
            return 0
        if self._torn:
            truncate_back(self._fd, self._size)
            self._torn = False
        lines = list(self._unwritten)
        try:
            self._size = write_whole(self._fd, b"".join(lines), self._size)
        except TornWrite:
            self._torn = True
            raise
        for _ in lines:
            self._unwritten.popleft()
        self.written += len(lines)
        return len(lines)

    def drain(self) -> int:
        """Writer side: render every queued event and write every rendered line."""
        self.render()
        return self.flush()

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                if self._torn:
                    truncate_back(fd, self._size)
                os.fsync(fd)
            finally:
                os.close(fd)


def read_events(run_dir: str | Path) -> tuple[list[dict[str, Any]], int]:
    """All whole lines of ``events.jsonl`` as dicts, and how many lines were unreadable.

    A SIGKILL can leave at most the last line torn; it is counted, not fatal.
    """
    path = Path(run_dir) / EVENTS_FILE
    if not path.exists():
        return [], 0
    events: list[dict[str, Any]] = []
    bad = 0
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        if not line.strip():
            continue
        try:
            events.append(json.loads(line))
        except json.JSONDecodeError:
            bad += 1
    return events, bad
