"""Fixed-size binary record streams: the per-cycle trace, the simulator's ground truth.

One stream is two files in the run directory: ``<name>.bin``, raw little-endian records of a
numpy structured dtype appended back to back, and ``<name>.dtype.json``, the sidecar that says
how to read them (dtype descr, itemsize, plus whatever the producer adds: joint names,
thresholds, period). Written once at creation, so a reader never depends on the writer having
shut down cleanly.

Hot path (the loop thread)::

    rec = stream.next_record()     # the staging row, reset to defaults (NaN times, zeros)
    rec.cycle[0] = k               # scalar fields are 1-element views
    rec.residual_nm[:] = r         # array fields are (n,) views
    stream.commit()                # one memcpy of the row into the ring

Why a staging row and a ring rather than handing out rows of rotating chunks: the staging
row's field views are created once, so filling costs one numpy setitem per field and nothing is
allocated; its arrays are stable, so the loop may even compute into them (``out=rec.q_rad``).
The ring is also the flight recorder's memory: the last N committed rows are always in it,
with no second per-cycle copy.

The background writer drains the ring (``_drain``); the loop never waits for it unless the
stream was made ``lossless`` (lockstep runs, where waiting costs simulated time nothing). If
the writer falls more than the ring's capacity behind, the oldest unwritten rows are
overwritten and counted in ``dropped_rows``; the writer detects this seqlock-style with the
monotonic commit counter, so a half-overwritten row never reaches the disk.

Crash bound: the writer drains every stream at every tick (at most ``trace_flush_s / 2``
apart), with a plain ``write()`` and no fsync, which the kernel keeps across SIGKILL. So a
SIGKILL loses at most the rows committed in the last ``trace_flush_s`` (in normal operation
about half that), and at most one torn record at the end, which the reader drops.
"""

from __future__ import annotations

import errno
import json
import math
import os
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.jsonsafe import plain

FORMAT = "rtdaemon-records/1"

#: Fields of the per-cycle trace before the per-joint arrays; a loop that records more passes
#: ``extra_fields`` to :func:`trace_dtype` rather than editing this table.
TRACE_SCALAR_FIELDS: tuple[tuple[str, str], ...] = (
    ("cycle", "<u4"),
    ("t_sync_s", "<f8"),  # clock time SYNC was sent
    ("t_last_frame_s", "<f8"),  # clock time the cycle's last expected frame was received
    ("t_compute_done_s", "<f8"),  # observers and decision done
    ("t_stop_sent_s", "<f8"),  # NaN if no STOP this cycle
    ("lateness_s", "<f8"),  # wake-up lateness against the cycle's deadline
    # <u4: a flood of rejected frames in one cycle can exceed 65535 (the loop saturates too)
    ("frames_ok", "<u4"),
    ("frames_bad", "<u4"),
    ("state", "u1"),  # daemon state code
    ("fault_code", "<u2"),
)
TRACE_JOINT_FIELDS: tuple[tuple[str, str], ...] = (
    ("residual_nm", "<f4"),  # primary observer
    ("collision_threshold_nm", "<f4"),  # the collision (STOP) level in force
    ("shadow_residual_nm", "<f4"),
    ("torque_nm", "<f4"),
    ("q_rad", "<f4"),
    ("qd_rad_s", "<f4"),
)


def trace_dtype(n_joints: int, extra_fields: Iterable[tuple[Any, ...]] = ()) -> np.dtype:
    """The per-cycle trace record for ``n_joints`` joints, plus ``extra_fields`` at the end."""
    fields: list[tuple[Any, ...]] = list(TRACE_SCALAR_FIELDS)
    fields += [(name, t, (n_joints,)) for name, t in TRACE_JOINT_FIELDS]
    fields += list(extra_fields)
    return np.dtype(fields)


def sim_truth_dtype(n_joints: int, n_contacts: int) -> np.dtype:
    """Ground truth the simulator records per cycle (``sim_truth.bin``); the report reads it."""
    return np.dtype(
        [
            ("cycle", "<u4"),
            ("t_s", "<f8"),  # simulated time
            ("contact_force_n", "<f4", (n_contacts,)),
            ("contact_active", "u1", (n_contacts,)),
            ("brake_applied", "u1"),
            ("tau_ext_nm", "<f4", (n_joints,)),  # the contacts' only (not friction or payload)
            # Added with the "true robot" (sim_bus.plant_spec), zero on the exact arm: what a
            # residual is judged against besides contacts.
            ("link_friction_nm", "<f4", (n_joints,)),  # true link-side friction (after the gauge)
            ("payload_mass_kg", "<f4"),  # true payload at the flange
            ("frames_lost", "<u2"),  # per-cycle frames lost on the bus that cycle
        ]
    )


def default_record(dtype: np.dtype) -> np.ndarray:
    """One row of ``dtype``: floats NaN (an unset time is visibly unset), integers zero."""
    row = np.zeros(1, dtype)
    for name in dtype.names or ():
        if np.issubdtype(dtype[name].base, np.floating):
            row[name] = np.nan
    return row


def _descr_to_json(dtype: np.dtype) -> list[list[Any]]:
    return [list(d) for d in dtype.descr]


def _dtype_from_json(descr: list[list[Any]]) -> np.dtype:
    return np.dtype([(d[0], d[1], tuple(d[2])) if len(d) == 3 else (d[0], d[1]) for d in descr])


def write_whole(fd: int, data: bytes | memoryview, size: int) -> int:
    """Append all of ``data`` to ``fd`` (opened ``O_APPEND``, ``size`` bytes long) or nothing.

    A short write is continued; if a later piece fails (``ENOSPC`` half-way through a batch,
    ``EIO``), the file is truncated back to ``size`` before the error is re-raised, so a reader
    never finds a torn record in the middle of a file. Returns the new size. If the truncate
    fails too, :class:`TornWrite` is raised: the caller must call :func:`truncate_back` before
    its next append.
    """
    view = memoryview(data).cast("B")
    total = len(view)
    done = 0
    try:
        while done < total:
            n = os.write(fd, view[done:])
            if n <= 0:  # a regular file never does this short of a full disk
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            done += n
    except BaseException as exc:
        if done:
            try:
                os.ftruncate(fd, size)
            except OSError as trunc_exc:
                raise TornWrite(size, exc) from trunc_exc
        raise
    return size + total


class TornWrite(OSError):
    """A failed append left part of a record behind and truncating it back failed too."""

    def __init__(self, size: int, cause: BaseException) -> None:
        super().__init__(
            getattr(cause, "errno", None) or errno.EIO,
            f"partial write not truncated back to {size} bytes ({cause})",
        )
        self.size = size


def truncate_back(fd: int, size: int) -> None:
    """Cut ``fd`` back to ``size`` bytes if a failed append left more (no-op otherwise)."""
    if os.fstat(fd).st_size != size:
        os.ftruncate(fd, size)


class RecordFile:
    """Writer side of ``<name>.bin`` + ``<name>.dtype.json``; used by the writer thread only.

    :meth:`append` is all or nothing (see :func:`write_whole`): ``rows_written`` is always
    exactly the number of records in the file.
    """

    def __init__(
        self, run_dir: Path, name: str, dtype: np.dtype, meta: Mapping[str, Any] | None = None
    ) -> None:
        self.name = name
        self.dtype = np.dtype(dtype)
        if self.dtype.isnative is False and self.dtype.byteorder == ">":
            raise ValueError("records are little-endian")
        self.path = run_dir / f"{name}.bin"
        sidecar = {
            "format": FORMAT,
            "name": name,
            "dtype": _descr_to_json(self.dtype),
            "itemsize": self.dtype.itemsize,
            **plain(dict(meta or {})),
        }
        self._sidecar_text = json.dumps(sidecar, indent=1) + "\n"
        (run_dir / f"{name}.dtype.json").write_text(self._sidecar_text)
        # Unbuffered: every write() reaches the kernel at once, which is what makes the
        # SIGKILL bound hold (Python-side buffers die with the process, the page cache doesn't).
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self.size = os.fstat(self._fd).st_size
        self.rows_written = self.size // self.dtype.itemsize
        self._torn = False

    def append(self, data: bytes | memoryview) -> None:
        """Append whole records, or nothing (raises ``OSError``; retry with the same rows)."""
        nbytes = memoryview(data).nbytes
        if nbytes % self.dtype.itemsize:
            raise ValueError(f"{self.name}: {nbytes} bytes is not a whole number of records")
        if self._torn:
            truncate_back(self._fd, self.size)
            self._torn = False
        try:
            self.size = write_whole(self._fd, data, self.size)
        except TornWrite:
            self._torn = True
            raise
        self.rows_written += nbytes // self.dtype.itemsize

    @property
    def file_rows(self) -> int:
        """Records in the file now open (the current segment's)."""
        return self.size // self.dtype.itemsize

    def roll(self, dest_dir: Path) -> int:
        """Move the file (and a copy of its sidecar) into ``dest_dir`` and start an empty one
        under the same name; returns the records moved. Writer thread, at a segment rollover.

        No fsync: a closed segment obeys the same SIGKILL bound as the open one (the kernel
        keeps what was written). On failure nothing has moved, or the move is undone, and the
        file keeps taking appends (its records then go to the next segment: none is lost).
        """
        (dest_dir / f"{self.name}.dtype.json").write_text(self._sidecar_text)
        if self._torn:
            truncate_back(self._fd, self.size)
            self._torn = False
        dest = dest_dir / self.path.name
        os.rename(self.path, dest)
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
        except BaseException:
            os.rename(dest, self.path)
            raise
        old, self._fd = self._fd, fd
        os.close(old)
        moved = self.file_rows
        self.size = 0
        return moved

    def close(self, fsync: bool = True) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                if self._torn:
                    truncate_back(fd, self.size)
                if fsync:
                    os.fsync(fd)
            finally:
                os.close(fd)


class _Row:
    """Field views into the staging row; attributes are created per dtype (see _row_class)."""

    __slots__ = ()


def _row_class(dtype: np.dtype) -> type:
    # A class per dtype with __slots__ keeps attribute access a C-level slot lookup.
    return type("Row", (_Row,), {"__slots__": tuple(dtype.names or ())})


class RecordStream:
    """A hot-path record stream: staging row, ring of ``capacity_rows``, drained to a file.

    Single producer (the loop thread), single consumer (the audit writer thread). The GIL makes
    each memcpy atomic with respect to the other thread; the commit counter ``_n`` orders them.
    """

    def __init__(self, file: RecordFile, capacity_rows: int, *, lossless: bool = False) -> None:
        self.file = file
        self.dtype = file.dtype
        self.name = file.name
        self.capacity_rows = int(capacity_rows)
        if self.capacity_rows < 16:
            raise ValueError("capacity_rows must be >= 16")
        self.lossless = lossless
        self._isz = self.dtype.itemsize
        self._ring = np.zeros(self.capacity_rows, self.dtype)
        # ndarray.data is the array's buffer as a memoryview (what memoryview(arr) gives)
        self._ring_mv = self._ring.view(np.uint8).reshape(-1).data
        self._stage = default_record(self.dtype)
        self._stage_mv = self._stage.view(np.uint8).reshape(-1).data
        self._template = self._stage.tobytes()
        row = _row_class(self.dtype)()
        for name in self.dtype.names or ():
            field = self._stage[name]
            # Scalars stay 1-element arrays (rec.cycle[0] = k); arrays drop the row axis.
            setattr(row, name, field if self.dtype[name].shape == () else field[0])
        self._row = row
        self._n = 0  # rows committed (monotonic); written only by the loop thread
        self._n_written = 0  # rows consumed by the writer; written only by the writer thread
        self._n_copied = 0  # rows copied out of the ring for the write in progress (writer)
        self._kick_rows = self.capacity_rows // 2
        self._wake: Any = None  # threading.Event of the writer, set by AuditTrail
        self._writer_alive: Any = lambda: False
        self.dropped_rows = 0  # writer side: rows overwritten before they were written

    # ------------------------------------------------------------------ hot path (loop thread)

    def staging(self) -> tuple[memoryview, bytes]:
        """The staging row's memory (writable) and its defaults: what a packer fills in place
        of :meth:`next_record` and the field views (:class:`rtdaemon.audit.rowpack.RowPacker`)."""
        return self._stage_mv, self._template

    def next_record(self) -> Any:
        """The staging row, reset to defaults; fill its field views, then :meth:`commit`."""
        self._stage_mv[:] = self._template
        return self._row

    def commit(self) -> None:
        """Copy the staging row into the ring. Never blocks unless the stream is lossless."""
        n = self._n
        if n - self._n_written >= self._kick_rows:
            self._backlog(n)
        off = (n % self.capacity_rows) * self._isz
        self._ring_mv[off : off + self._isz] = self._stage_mv
        self._n = n + 1

    def _backlog(self, n: int) -> None:
        # Rare path: the writer is half a ring behind. Wake it; in lossless mode wait for it.
        if self._wake is not None and not self._wake.is_set():
            self._wake.set()
        if self.lossless:
            while n - self._n_written >= self.capacity_rows and self._writer_alive():
                time.sleep(0.0002)

    @property
    def committed_rows(self) -> int:
        return self._n

    def last_rows(self, count: int) -> np.ndarray:
        """A copy of the last ``count`` committed rows, oldest first (loop thread; O(count))."""
        count = min(count, self._n, self.capacity_rows)
        end = self._n % self.capacity_rows
        start = end - count
        if start >= 0:
            return self._ring[start:end].copy()
        return np.concatenate((self._ring[start:], self._ring[:end]))

    # ------------------------------------------------------------------ writer thread

    def _drain(self) -> int:
        """Append every committed, not yet written row to the file; returns rows written."""
        cap = self.capacity_rows
        start = self._n_written
        end = self._n
        if end - start > cap:
            # Already lapped: those rows are gone; say so rather than write garbage.
            self.dropped_rows += end - cap - start
            start = end - cap
            self._n_written = start
        if end == start:
            return 0
        i0, i1 = start % cap, end % cap
        if i0 < i1:
            parts = [self._ring[i0:i1].tobytes()]
        else:
            parts = [self._ring[i0:].tobytes(), self._ring[:i1].tobytes()]
        after = self._n
        data = b"".join(parts)
        if after > start + cap:
            # The loop committed over the oldest rows while we copied (between the two slices):
            # those rows in ``data`` may be mixed; drop them.
            lost = min(after - cap - start, end - start)
            self.dropped_rows += lost
            data = data[lost * self._isz :]
            self._n_written = start + lost
        if data:
            # Raises on a refused write (full disk, EIO): nothing of it is in the file and the
            # rows stay pending in the ring for the next tick, until the loop laps them.
            self._n_copied = end  # out of the ring: a lap can no longer take them
            try:
                self.file.append(data)
            except BaseException:
                self._n_copied = self._n_written
                raise
        self._n_written = self._n_copied = end
        return len(data) // self._isz

    def loss(self) -> dict[str, int]:
        """Rows committed, in the file, overwritten unwritten, and still pending (any thread).

        ``dropped_rows`` here includes a lap the writer has not yet seen (rows overwritten since
        its last drain), so the figure is final as soon as the loop stops committing;
        ``committed == written + dropped_rows + unwritten_rows`` always.
        """
        n, cap = self._n, self.capacity_rows
        done = max(self._n_written, self._n_copied)
        unseen = max(0, n - done - cap)
        written = self.file.rows_written
        dropped = self.dropped_rows + unseen
        return {
            "committed": n,
            "written": written,
            "dropped_rows": dropped,
            "unwritten_rows": max(0, n - written - dropped),
            "lost_rows": n - written,
        }


# ---------------------------------------------------------------------- reading


def read_meta(run_dir: str | Path, name: str) -> dict[str, Any]:
    """The sidecar ``<name>.dtype.json`` as a dict, with ``dtype`` turned into a numpy dtype."""
    meta = json.loads((Path(run_dir) / f"{name}.dtype.json").read_text())
    meta["dtype"] = _dtype_from_json(meta["dtype"])
    return meta


def read_stream(run_dir: str | Path, name: str) -> tuple[np.ndarray, dict[str, Any]]:
    """Every whole record of ``<name>.bin`` and its sidecar; a torn last record is dropped.

    ``meta["torn_bytes"]`` says how many trailing bytes were dropped (non-zero after a crash).
    """
    meta = read_meta(run_dir, name)
    dtype = meta["dtype"]
    path = Path(run_dir) / f"{name}.bin"
    size = path.stat().st_size if path.exists() else 0
    count = size // dtype.itemsize
    meta["torn_bytes"] = size - count * dtype.itemsize
    records = np.fromfile(path, dtype=dtype, count=count) if count else np.zeros(0, dtype)
    return records, meta


def read_trace(run_dir: str | Path) -> tuple[np.ndarray, dict[str, Any]]:
    """The per-cycle trace (``trace.bin``) and its sidecar, of one directory (a single-file
    run, or one segment); :mod:`rtdaemon.audit.reader` reads a whole segmented run."""
    return read_stream(run_dir, "trace")


def read_rows(path: str | Path, dtype: np.dtype, start: int, count: int) -> np.ndarray:
    """Records ``start .. start + count`` of a record file (fewer if it is shorter); reads
    only those bytes."""
    path = Path(path)
    size = path.stat().st_size if path.exists() else 0
    total = size // dtype.itemsize
    start = max(0, min(int(start), total))
    count = max(0, min(int(count), total - start))
    if not count:
        return np.zeros(0, dtype)
    return np.fromfile(path, dtype=dtype, count=count, offset=start * dtype.itemsize)


def ring_capacity(period_s: float, trace_flush_s: float, keep_rows: int = 0) -> int:
    """Ring rows for a stream: ``keep_rows`` for the flight recorder plus writer headroom.

    Headroom is four flush periods at the nominal rate (at least 4096 rows), so a writer that
    is late by a whole flush period still never costs a row.
    """
    headroom = max(4096, math.ceil(4.0 * trace_flush_s / period_s))
    return int(keep_rows) + headroom
