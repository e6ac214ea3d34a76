"""Is a recorded log whole? What a replay checks before it trusts a log to stand for a run.

A log cut short replays as a run that ended early: a truncated BLF (half the file) reads
without an error, as the first half of the run, and its replay finds "no trip" where the live
run tripped in the half that is gone. So before replaying, every count the log carries about
itself is compared with what was read, and each shortfall is said in one line:

* **BLF**: the file header's size and object count (written by ``BLFWriter.stop()``) against
  the file's size and the objects counted in its containers (every object, not only CAN
  frames, so a Vector log with text or marker objects is not called short). A header with the
  placeholder count (0 objects) is a BLF whose writer never stopped: it ends at its last full
  container, and nothing in it says how much is gone.
* **frames.bin** (every segment's): whole records only; a partial record at the end (a torn
  tail) is reported, and the records against ``frames_written`` of the run's ``audit_closed``
  / ``shutdown`` event (a file cut after the run ended).
* **cycles**: the log's daemon SYNCs against the trace's rows (``trace.bin`` of every segment,
  one per cycle run) and the ``cycles`` of the shutdown event, when the log sits in a run
  directory.
* **the run's own losses**: frames the live trail dropped or could not write (the audit's
  ``frames_lost``) are missing from the log too, and said so.

A run killed before its shutdown event has no totals to compare with; that is said as a note
(the trace and the frames then end within ``audit.trace_flush_s`` of each other).
"""

from __future__ import annotations

import dataclasses
import struct
import zlib
from pathlib import Path
from typing import Any

from can.io.blf import (
    FILE_HEADER_STRUCT,
    LOG_CONTAINER,
    LOG_CONTAINER_STRUCT,
    NO_COMPRESSION,
    OBJ_HEADER_BASE_STRUCT,
    ZLIB_DEFLATE,
)

__all__ = ["Completeness", "blf_objects", "check_log"]

_OBJ = OBJ_HEADER_BASE_STRUCT


@dataclasses.dataclass
class Completeness:
    """The verdict on one log: ``missing`` says, one line each, what is not there."""

    log: str
    missing: list[str] = dataclasses.field(default_factory=list)
    notes: list[str] = dataclasses.field(default_factory=list)
    #: the counts compared, by source ("blf", "frames_bin", "cycles", "audit")
    facts: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def complete(self) -> bool:
        return not self.missing

    def as_dict(self) -> dict[str, Any]:
        return {
            "complete": self.complete,
            "missing": list(self.missing),
            "notes": list(self.notes),
            "facts": self.facts,
        }


def blf_objects(path: str | Path) -> dict[str, Any]:
    """A BLF's header counts and what its containers hold: objects counted, torn bytes.

    Keys: ``header_objects``, ``header_size_bytes`` (0 and 144 when the writer never stopped),
    ``size_bytes``, ``objects`` (objects found in whole containers), ``torn_container_bytes``
    (bytes of a container cut off by the end of the file), ``finished`` (the header was written
    by ``stop()``).
    """
    path = Path(path)
    raw = path.read_bytes()
    if len(raw) < FILE_HEADER_STRUCT.size or raw[:4] != b"LOGG":
        raise ValueError("not a BLF file (no LOGG header)")
    header = FILE_HEADER_STRUCT.unpack_from(raw)
    header_len, header_size, header_objects = header[1], header[10], header[12]
    out: dict[str, Any] = {
        "header_objects": int(header_objects),
        "header_size_bytes": int(header_size),
        "size_bytes": len(raw),
        "objects": 0,
        "torn_container_bytes": 0,
        "finished": header_objects > 0 and header_size == len(raw),
    }
    pos, tail, objects = header_len, b"", 0
    while pos + _OBJ.size <= len(raw):
        signature, _, _, obj_size, obj_type = _OBJ.unpack_from(raw, pos)
        if signature != b"LOBJ":
            raise ValueError(f"no object at byte {pos} (corrupt BLF)")
        end = pos + obj_size
        torn = end > len(raw)
        if torn:
            out["torn_container_bytes"] = len(raw) - pos
        if obj_type == LOG_CONTAINER:
            method, _ = LOG_CONTAINER_STRUCT.unpack_from(raw, pos + _OBJ.size)
            body = raw[pos + _OBJ.size + LOG_CONTAINER_STRUCT.size : end]
            if method == ZLIB_DEFLATE:
                # a torn container's first part still inflates: count what a reader gets
                body = zlib.decompressobj().decompress(body)
            elif method != NO_COMPRESSION:
                raise ValueError(f"unknown BLF compression method {method}")
            n, tail = _count_objects(tail + body)
            objects += n
        elif not torn:
            objects += 1  # an object outside containers (BLF allows it)
        if torn:
            break
        pos = end + obj_size % 4
    if pos < len(raw) and not out["torn_container_bytes"]:
        out["torn_container_bytes"] = len(raw) - pos
    out["objects"] = objects
    return out


def _count_objects(data: bytes) -> tuple[int, bytes]:
    """Objects wholly inside ``data``; the rest (an object continued in the next container)."""
    pos, n = 0, 0
    while True:
        at = data.find(b"LOBJ", pos, pos + 8)  # objects are padded to 4 bytes
        if at < 0 or at + _OBJ.size > len(data):
            return n, data[pos:]
        try:
            _, _, _, obj_size, _ = _OBJ.unpack_from(data, at)
        except struct.error:  # pragma: no cover - guarded by the length test above
            return n, data[pos:]
        if obj_size < _OBJ.size:
            raise ValueError("a BLF object shorter than its header (corrupt BLF)")
        if at + obj_size > len(data):
            return n, data[at:]
        n += 1
        pos = at + obj_size


def _run_dir_of(path: Path) -> Path | None:
    run_dir = path if path.is_dir() else path.parent
    return run_dir if (run_dir / "events.jsonl").exists() else None


def _audit_totals(run_dir: Path) -> dict[str, Any]:
    """The live run's own totals: ``audit_closed`` (else ``shutdown``'s audit) and cycles."""
    from rtdaemon.audit import read_events

    events, _ = read_events(run_dir)
    out: dict[str, Any] = {}
    for e in events:
        kind = e.get("event")
        if kind == "shutdown":
            out["cycles"] = e.get("cycles")
            out.setdefault("audit", e.get("audit") or {})
            out["audit_from"] = out.get("audit_from", "shutdown")
        elif kind == "audit_closed":
            out["audit"] = e
            out["audit_from"] = "audit_closed"
    return out


def check_log(
    path: str | Path, *, log_cycles: int, read_from: str | Path | None = None
) -> Completeness:
    """Compare every count ``path``'s log and run directory hold with what was read.

    :param log_cycles: the daemon SYNCs found in the log (recorded cycles).
    :param read_from: the file the frames were read from (``frames.bin`` or a BLF), when
        ``path`` is a run directory.
    """
    path = Path(path)
    source = Path(read_from) if read_from is not None else path
    c = Completeness(str(path))
    run_dir = _run_dir_of(path)
    totals = _audit_totals(run_dir) if run_dir is not None else {}
    audit = totals.get("audit") or {}
    if source.is_dir() or source.name == "frames.bin":
        _check_frames_bin(
            c, source if source.is_dir() else source.parent, audit, totals.get("audit_from")
        )
    elif source.suffix.lower() == ".blf":
        _check_blf(c, source)
    if run_dir is not None:
        _check_cycles(c, run_dir, log_cycles, totals)
        lost = int(audit.get("frames_lost", 0) or 0)
        if lost:
            c.missing.append(
                f"the live audit trail lost {lost} frames (frames_lost in "
                f"{totals.get('audit_from')}): the log lacks them"
            )
        if not totals.get("audit_from"):
            c.notes.append(
                "the run has no shutdown event (killed?): no totals to compare the "
                "log with; the trace and the frames end within "
                "audit.trace_flush_s of each other"
            )
    return c


def _check_blf(c: Completeness, path: Path) -> None:
    b = blf_objects(path)
    c.facts["blf"] = b
    if not b["finished"] and b["header_objects"] == 0:
        c.missing.append(
            f"{path.name}: never closed (its header still has the placeholder "
            f"count): it ends at its last whole container, after {b['objects']} "
            "objects; how many followed is unknown"
        )
    else:
        if b["size_bytes"] < b["header_size_bytes"]:
            c.missing.append(
                f"{path.name}: truncated: {b['size_bytes']} of the "
                f"{b['header_size_bytes']} bytes its header states"
            )
        if b["objects"] < b["header_objects"]:
            c.missing.append(
                f"{path.name}: {b['header_objects'] - b['objects']} of the "
                f"{b['header_objects']} objects its header counts are missing "
                f"({b['objects']} read)"
            )
    if b["torn_container_bytes"]:
        c.missing.append(
            f"{path.name}: a torn container at the end "
            f"({b['torn_container_bytes']} bytes, its frames unreadable)"
        )


def _check_frames_bin(
    c: Completeness, run_dir: Path, audit: dict[str, Any], audit_from: str | None
) -> None:
    """Every segment's ``frames.bin`` (a segmented run: ``segments/<n>/`` and the top level,
    :mod:`rtdaemon.audit.reader`), each in whole records, their sum against the run's total."""
    from rtdaemon.audit.reader import open_run

    run = open_run(run_dir)
    itemsize = int(run.meta("frames")["dtype"].itemsize)
    records = 0
    torn_in: list[str] = []
    for seg in run.segments:
        path = seg.path / "frames.bin"
        if not path.exists():
            continue
        whole, torn = divmod(path.stat().st_size, itemsize)
        records += whole
        if torn:
            where = "frames.bin" if seg.name == "." else f"{seg.name}/frames.bin"
            torn_in.append(where)
            c.missing.append(
                f"{where}: a torn last record ({torn} of {itemsize} bytes): the "
                "file was cut mid-write"
            )
    c.facts["frames_bin"] = {
        "records": records,
        "record_bytes": itemsize,
        "segments": len(run.segments),
        "torn_in": torn_in,
        "frames_written": audit.get("frames_written"),
    }
    written = audit.get("frames_written")
    if written is not None and records < int(written):
        c.missing.append(
            f"frames.bin: {int(written) - records} of the {int(written)} frames "
            f"the live run wrote ({audit_from}) are missing ({records} whole "
            f"records in {len(run.segments)} segment(s))"
        )


def _check_cycles(c: Completeness, run_dir: Path, log_cycles: int, totals: dict[str, Any]) -> None:
    from rtdaemon.audit.reader import open_run

    facts: dict[str, Any] = {"log_cycles": log_cycles, "run_cycles": totals.get("cycles")}
    run = open_run(run_dir)
    if run.has("trace"):
        facts["trace_rows"] = run.count("trace")  # every segment's, from the file sizes
    c.facts["cycles"] = facts
    for what, n in (
        ("trace rows (trace.bin)", facts.get("trace_rows")),
        ("cycles of the shutdown event", facts["run_cycles"]),
    ):
        if n is not None and log_cycles < int(n):
            c.missing.append(
                f"the log holds {log_cycles} cycles (daemon SYNCs), the run "
                f"{int(n)} {what}: the frames of "
                f"{int(n) - log_cycles} cycles are missing"
            )
            return
