"""Segments of a run, its index, and the retention pass over every run of the parent directory.

A run's record files (the trace, ``frames.bin``, the other streams) roll over together into
*segments* once they hold ``audit.segment_max_bytes`` or are ``audit.segment_max_s`` old::

    <run>/segments/000000/   trace.bin, frames.bin, sim_truth.bin (+ sidecars), frames.blf
    <run>/segments/000001/   ...
    <run>/                   the newest segment (the one being written; the last at close),
                             events.jsonl, flight_*.npz, index.json

A closed segment is complete on its own: its record files with their sidecars, and its
``frames.blf`` (a finished BLF, made from the segment's ``frames.bin`` right after the
rollover: :mod:`rtdaemon.audit.blf`). The top level holds the newest segment under the old
names, so a run that never rolled over is laid out exactly as before segments existed.

``index.json`` (rewritten atomically: temporary file, then rename, at every rollover, retention
deletion and at close) lists the segments (directory, wall-time and cycle ranges, bytes, frame
and row counts, whether its BLF is written), the trips (cycle, reason, wall time, segment,
flight dump) and what retention deleted. It is a summary: :mod:`rtdaemon.audit.reader` reads
the directory itself, so a run killed before its index caught up still reads whole.

Retention (:func:`retention_pass`, run by the writer thread at start and at every rollover)
keeps the parent directory (``audit.directory``, every run in it) under
``audit.retention_max_bytes`` and deletes segments older than ``audit.retention_max_age_s``,
oldest first. Never deleted: a segment holding a trip, a segment whose time range comes within
``audit.retention_trip_margin_s`` of a trip (the minutes before and after it), the segment
being written, flight dumps, ``events.jsonl`` and ``index.json`` of a run that had a trip.
A run without a trip whose segments are all gone is removed whole (its events say only that
it ran). A run directory of the old single-file layout (no index) counts as one segment, kept
if it holds a flight dump. Every deletion is returned for an ``audit_retention`` event (what,
why, bytes).
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rtdaemon.jsonsafe import plain

INDEX_FILE = "index.json"
SEGMENTS_DIR = "segments"
INDEX_FORMAT = "rtdaemon-index/1"
#: top-level files of a run that are a segment's data (the rest is the run's own record)
DATA_SUFFIXES = (".bin", ".blf")


def segment_dir_name(number: int) -> str:
    return f"{SEGMENTS_DIR}/{number:06d}"


def write_index(run_dir: Path, index: dict[str, Any]) -> None:
    """``index.json`` replaced atomically (a reader sees the old one or the new one)."""
    tmp = run_dir / (INDEX_FILE + ".tmp")
    tmp.write_text(json.dumps(plain(index), indent=1) + "\n")
    os.replace(tmp, run_dir / INDEX_FILE)


def read_index(run_dir: str | Path) -> dict[str, Any] | None:
    """``index.json`` of a run, or None (no index: an old run, or killed before its first)."""
    try:
        out = json.loads((Path(run_dir) / INDEX_FILE).read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) and out.get("format") == INDEX_FORMAT else None


def tree_bytes(path: Path) -> int:
    """Bytes of the regular files under ``path`` (a file: its size); vanished files count 0."""
    if path.is_file():
        return path.stat().st_size
    total = 0
    for root, _dirs, files in os.walk(path):
        for name in files:
            try:
                total += os.lstat(os.path.join(root, name)).st_size
            except OSError:
                pass
    return total


def head_data_files(run_dir: Path) -> list[Path]:
    """The top-level segment's data files (record files and BLFs, not events or dumps)."""
    return sorted(p for p in run_dir.iterdir() if p.is_file() and p.suffix in DATA_SUFFIXES)


def is_run_dir(path: Path) -> bool:
    """A directory the trail made (retention never touches anything else)."""
    return path.is_dir() and (
        (path / INDEX_FILE).is_file()
        or (path / "events.jsonl").is_file()
        or (path / "trace.dtype.json").is_file()
    )


@dataclass
class Candidate:
    """One segment retention may delete."""

    run_dir: Path
    segment: str  # "segments/000003", or "." for the top-level segment
    t_end_wall: float
    bytes: int
    protected: bool = False


@dataclass
class RetentionPolicy:
    max_bytes: int
    max_age_s: float
    trip_margin_s: float


@dataclass
class Deletion:
    #: path relative to the parent directory: ``<run>/segments/<n>``, ``<run>/.`` (the
    #: top-level segment's data files), or ``<run>`` (a whole run without trip, left empty)
    what: str
    why: str  # "age" or "size"
    bytes: int
    run_dir: Path = field(repr=False)
    segment: str = ""


def _protected(
    t0: float, t1: float, c0: Any, c1: Any, trips: Iterable[dict[str, Any]], margin_s: float
) -> bool:
    for trip in trips:
        cyc = trip.get("cycle")
        if c0 is not None and c1 is not None and cyc is not None and c0 <= cyc <= c1:
            return True
        tw = trip.get("t_wall")
        if tw is not None and t0 - margin_s <= tw <= t1 + margin_s:
            return True
    return False


def candidates(parent: Path, current: Path | None, policy: RetentionPolicy) -> list[Candidate]:
    """Every segment of every run under ``parent`` with whether retention must keep it."""
    out: list[Candidate] = []
    try:
        runs = sorted(p for p in parent.iterdir() if is_run_dir(p))
    except OSError:
        return out
    for run in runs:
        index = read_index(run)
        if index is None:
            # Old single-file layout (or killed before its first index): one segment, its
            # age the newest file's, kept whole if it holds a flight dump.
            if run == current:
                continue
            files = head_data_files(run)
            if not files:
                continue
            t_end = max(p.stat().st_mtime for p in files)
            out.append(
                Candidate(
                    run,
                    ".",
                    t_end,
                    sum(p.stat().st_size for p in files),
                    protected=any(run.glob("flight_*.npz")),
                )
            )
            continue
        trips = index.get("trips") or []
        for seg in index.get("segments") or []:
            name = seg.get("dir", ".")
            if name == "." and run == current:
                continue  # being written
            path = run / name
            if name != "." and not path.is_dir():
                continue  # deleted already
            size = (
                sum(p.stat().st_size for p in head_data_files(run))
                if name == "."
                else tree_bytes(path)
            )
            if name == "." and not size:
                continue
            t0 = float(seg.get("t_start_wall") or 0.0)
            t1 = float(seg.get("t_end_wall") or t0)
            if name == "." and not index.get("closed"):
                # killed mid-run: the head's end is its newest file
                t1 = max([t1, *(p.stat().st_mtime for p in head_data_files(run))])
            prot = _protected(
                t0, t1, seg.get("cycle_first"), seg.get("cycle_last"), trips, policy.trip_margin_s
            )
            out.append(Candidate(run, name, t1, size, prot))
    return out


def _delete(c: Candidate) -> None:
    if c.segment == ".":
        for p in head_data_files(c.run_dir):
            p.unlink(missing_ok=True)
    else:
        shutil.rmtree(c.run_dir / c.segment, ignore_errors=True)


def _note_deleted(d: Deletion, current: Path | None, now: float) -> None:
    """Record a deletion in the run's own index (another run's: this one owns no writer)."""
    if d.run_dir == current:
        return  # the trail rewrites its own index
    index = read_index(d.run_dir)
    if index is None:
        return
    index.setdefault("deleted", []).append(
        {"segment": d.segment, "why": d.why, "bytes": d.bytes, "t_wall": now}
    )
    write_index(d.run_dir, index)


def _run_empty(run: Path) -> bool:
    """No data left, no trip: the run directory itself can go."""
    if any(run.glob("flight_*.npz")) or head_data_files(run):
        return False
    index = read_index(run)
    if index is not None and index.get("trips"):
        return False
    segs = run / SEGMENTS_DIR
    return not (segs.is_dir() and any(segs.iterdir()))


def retention_pass(
    parent: Path, current: Path | None, policy: RetentionPolicy, now: float | None = None
) -> list[Deletion]:
    """Delete what the policy says must go (see the module docstring); returns each deletion.

    Raises ``OSError`` only from listing ``parent``; a segment that cannot be deleted is
    skipped (the next pass tries again)."""
    now = time.time() if now is None else now
    cands = sorted(candidates(parent, current, policy), key=lambda c: c.t_end_wall)
    total = tree_bytes(parent)
    done: list[Deletion] = []
    for c in cands:
        if c.protected:
            continue
        if now - c.t_end_wall > policy.max_age_s:
            why = "age"
        elif total > policy.max_bytes:
            why = "size"
        else:
            continue
        _delete(c)
        total -= c.bytes
        rel = os.path.relpath(c.run_dir, parent) + "/" + c.segment  # "<run>/." : top level
        d = Deletion(rel, why, c.bytes, c.run_dir, c.segment)
        done.append(d)
        try:
            _note_deleted(d, current, now)
        except OSError:
            pass
    for run in {d.run_dir for d in done}:
        if run != current and _run_empty(run):
            size = tree_bytes(run)
            shutil.rmtree(run, ignore_errors=True)
            done.append(Deletion(os.path.relpath(run, parent), "empty", size, run, "run"))
    return done
