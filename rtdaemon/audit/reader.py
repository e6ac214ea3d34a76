"""Read a run directory, segmented or single-file, a cycle range at a time.

:func:`open_run` lists the run's segments from the directory itself (``segments/<n>/`` in
order, then the top level, which holds the newest), not from ``index.json``: a run killed
before its index caught up, or an old run of the single-file layout (the top level only),
reads the same way. Retention may have deleted old segments: they are simply absent
(:attr:`RunReader.deleted` says which, from the index).

What is read is only what is asked: a segment's cycle range comes from its first and last
trace records (two small reads), so ``trace(cycles=(a, b))`` opens only the segments that
overlap ``a .. b`` and keeps only those rows. Streams with a ``cycle`` field are cut the same
way. Frames have no cycle of their own (and their bus time is not the trace's clock): they
come whole from the segments overlapping the range and from one segment on either side, since
every record file rolls over at the same writer tick but a cycle's frames may be written one
tick before or after its trace row. :meth:`RunReader.count`
gives a stream's row count from file sizes, reading no record.

The arrays have the layout :func:`rtdaemon.audit.records.read_stream` gives, and ``meta`` the
sidecar of the newest segment holding the stream, plus ``torn_bytes`` (summed over segments;
non-zero only after a crash) and ``segments`` (how many were read).
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from .framelog import BLF_FILE, FRAMES_NAME
from .records import read_meta, read_rows
from .segments import SEGMENTS_DIR, read_index

Cycles = tuple[int, int] | None


@dataclass(frozen=True)
class Segment:
    """One segment's directory; ``closed`` False for the top level while the run writes it."""

    path: Path
    name: str  # "segments/000003", or "." for the top level
    closed: bool
    _meta: dict[str, dict[str, Any]] = field(default_factory=dict, compare=False, repr=False)

    def has(self, stream: str) -> bool:
        return (self.path / f"{stream}.dtype.json").is_file()

    def meta(self, stream: str) -> dict[str, Any]:
        """The stream's sidecar here (read once per reader)."""
        if stream not in self._meta:
            self._meta[stream] = read_meta(self.path, stream)
        return dict(self._meta[stream])

    def rows(self, stream: str) -> int:
        """Whole records of ``<stream>.bin`` here (from its size; 0 if absent)."""
        if not self.has(stream):
            return 0
        p = self.path / f"{stream}.bin"
        size = p.stat().st_size if p.exists() else 0
        return size // self.meta(stream)["dtype"].itemsize

    @property
    def blf(self) -> Path | None:
        p = self.path / BLF_FILE
        return p if p.is_file() else None


class RunReader:
    """A run directory's segments and streams; make one with :func:`open_run`."""

    def __init__(self, run_dir: str | Path) -> None:
        self.run_dir = Path(run_dir)
        self.index = read_index(self.run_dir)
        closed_run = bool(self.index and self.index.get("closed"))
        segs = []
        root = self.run_dir / SEGMENTS_DIR
        if root.is_dir():
            for p in sorted(root.iterdir()):
                if p.is_dir() and p.name.isdigit():
                    segs.append(Segment(p, f"{SEGMENTS_DIR}/{p.name}", True))
        segs.append(Segment(self.run_dir, ".", closed_run or self.index is None))
        self.segments: list[Segment] = segs

    # ------------------------------------------------------------------ what is there

    @property
    def segmented(self) -> bool:
        return len(self.segments) > 1

    @property
    def deleted(self) -> list[dict[str, Any]]:
        """What retention deleted from this run (from the index; empty without one)."""
        return list((self.index or {}).get("deleted") or [])

    @property
    def trips(self) -> list[dict[str, Any]]:
        """The index's trips (cycle, reason, segment, dump); empty without an index."""
        return list((self.index or {}).get("trips") or [])

    def has(self, stream: str) -> bool:
        return any(s.has(stream) for s in self.segments)

    def meta(self, stream: str) -> dict[str, Any]:
        """The sidecar of the newest segment holding ``stream`` (``FileNotFoundError`` if
        none does)."""
        for s in reversed(self.segments):
            if s.has(stream):
                return s.meta(stream)
        raise FileNotFoundError(f"{self.run_dir}: no {stream}.dtype.json in any segment")

    def count(self, stream: str) -> int:
        """Rows of ``stream`` in the run, from file sizes (no record read)."""
        return sum(s.rows(stream) for s in self.segments)

    def size_bytes(self, stream: str) -> int:
        return sum(
            (s.path / f"{stream}.bin").stat().st_size
            for s in self.segments
            if (s.path / f"{stream}.bin").exists()
        )

    @cached_property
    def _cycle_ranges(self) -> list[tuple[int, int] | None]:
        out: list[tuple[int, int] | None] = []
        for s in self.segments:
            n = s.rows("trace")
            if not n:
                out.append(None)
                continue
            dt = s.meta("trace")["dtype"]
            p = s.path / "trace.bin"
            a, b = read_rows(p, dt, 0, 1), read_rows(p, dt, n - 1, 1)
            out.append((int(a["cycle"][0]), int(b["cycle"][0])))
        return out

    def cycle_range(self, segment: Segment) -> tuple[int, int] | None:
        """First and last trace cycle of ``segment`` (None: no trace rows in it)."""
        return self._cycle_ranges[self.segments.index(segment)]

    def segments_for(self, cycles: Cycles, neighbours: int = 0) -> list[Segment]:
        """The segments whose trace overlaps ``cycles`` (inclusive; None: all), and
        ``neighbours`` more on either side."""
        if cycles is None:
            return list(self.segments)
        a, b = cycles
        hit = [
            i for i, r in enumerate(self._cycle_ranges) if r is not None and r[0] <= b and a <= r[1]
        ]
        if not hit:
            return []
        lo, hi = max(0, hit[0] - neighbours), min(len(self.segments), hit[-1] + 1 + neighbours)
        return self.segments[lo:hi]

    # ------------------------------------------------------------------ reading

    def stream(self, name: str, cycles: Cycles = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Rows of ``name`` (in ``cycles``, inclusive, when given) and its sidecar."""
        meta = self.meta(name)
        dtype = meta["dtype"]
        parts: list[np.ndarray] = []
        torn = 0
        used = 0
        for s in self.segments_for(cycles, neighbours=1 if name == FRAMES_NAME else 0):
            if not s.has(name):
                continue
            p = s.path / f"{name}.bin"
            size = p.stat().st_size if p.exists() else 0
            sdt = s.meta(name)["dtype"]
            torn += size % sdt.itemsize
            rows = read_rows(p, sdt, 0, size // sdt.itemsize)
            if sdt != dtype:
                raise ValueError(f"{p}: its records are not those of the newest segment")
            if cycles is not None and dtype.names and "cycle" in dtype.names:
                keep = (rows["cycle"] >= cycles[0]) & (rows["cycle"] <= cycles[1])
                rows = rows[keep]
            parts.append(rows)
            used += 1
        meta["torn_bytes"] = torn
        meta["segments"] = used
        if not parts:
            return np.zeros(0, dtype), meta
        return (parts[0] if len(parts) == 1 else np.concatenate(parts)), meta

    def trace(self, cycles: Cycles = None) -> tuple[np.ndarray, dict[str, Any]]:
        """The per-cycle trace (all of it, or the rows of ``cycles``) and its sidecar."""
        return self.stream("trace", cycles)

    def frames(self, cycles: Cycles = None) -> np.ndarray:
        """Frame records of the segments overlapping ``cycles`` and their neighbours (all:
        None), in log order."""
        if not self.has(FRAMES_NAME):
            return np.zeros(0, _frame_dtype_default())
        return self.stream(FRAMES_NAME, cycles)[0]

    def iter_stream(self, name: str, fields: Sequence[str] | None = None) -> Iterator[np.ndarray]:
        """Each segment's rows of ``name`` in turn, only ``fields`` if given (a copy of those
        columns): a run of hours in one pass with one segment in memory at a time."""
        for s in self.segments:
            if not s.has(name):
                continue
            dt = s.meta(name)["dtype"]
            n = s.rows(name)
            if not n:
                continue
            rows = np.memmap(s.path / f"{name}.bin", dtype=dt, mode="r", shape=(n,))
            yield np.array(rows[list(fields)] if fields else rows)

    def iter_frames(self) -> Iterator[np.ndarray]:
        """Each segment's frame records in turn (a long run without holding it in memory)."""
        return self.iter_stream(FRAMES_NAME)

    def blfs(self) -> list[Path]:
        """The BLF of every segment that has one, oldest first."""
        return [b for s in self.segments if (b := s.blf) is not None]

    def sha256(self, stream: str) -> str:
        """sha256 of the stream's bytes, segments in order (a single-file run: of the file)."""
        h = hashlib.sha256()
        for s in self.segments:
            p = s.path / f"{stream}.bin"
            if s.has(stream) and p.exists():
                with open(p, "rb") as f:
                    while chunk := f.read(1 << 20):
                        h.update(chunk)
        return h.hexdigest()


def _frame_dtype_default() -> np.dtype:
    from .framelog import frame_dtype

    return frame_dtype()


def open_run(run_dir: str | Path) -> RunReader:
    """A reader of ``run_dir`` (segmented or the old single-file layout)."""
    return RunReader(run_dir)


def read_run_trace(run_dir: str | Path, cycles: Cycles = None) -> tuple[np.ndarray, dict[str, Any]]:
    """The run's trace across its segments: ``open_run(run_dir).trace(cycles)``."""
    return open_run(run_dir).trace(cycles)


def read_run_stream(
    run_dir: str | Path, name: str, cycles: Cycles = None
) -> tuple[np.ndarray, dict[str, Any]]:
    """A stream across the run's segments: ``open_run(run_dir).stream(name, cycles)``."""
    return open_run(run_dir).stream(name, cycles)


def read_run_frames(run_dir: str | Path, cycles: Cycles = None) -> np.ndarray:
    """The run's frame records across its segments: ``open_run(run_dir).frames(cycles)``."""
    return open_run(run_dir).frames(cycles)
