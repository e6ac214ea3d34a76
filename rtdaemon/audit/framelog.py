"""The raw bus log: every CAN frame sent or received, as BLF and as a crash-safe record file.

Two files from one queue of ``can.Message`` objects, both written by the writer thread:

* ``frames.blf``: a finished BLF for ``python -m can.player``, ``can.logconvert`` and Vector
  tools, made from ``frames.bin`` when its segment closes (:mod:`.blf`: the bytes python-can's
  BLFWriter would write, without a Message per frame), so every closed segment has one
  (:mod:`.segments`) and the last segment's is made at close. Written live instead
  (``FrameLog(blf=True)``), python-can's BLFWriter keeps up to 128 KiB of objects in memory
  before it compresses them into a container, and only ``stop()`` writes the file header's
  size, object count and start time: after a SIGKILL such a file ends at the last full
  container and its header is the placeholder (zero objects, zero start time).
  :func:`blf_status` detects this.
* ``frames.bin`` (+ ``frames.dtype.json``): fixed-size records, appended at every writer tick
  like the trace, so it obeys the same SIGKILL bound (``trace_flush_s``). It is the
  authoritative log: :func:`read_frames` reads it, and :func:`recover_blf` rebuilds a complete,
  replayable ``frames.recovered.blf`` from it after a crash.

Why not write only BLF, rotated every few seconds: the loss bound would be the rotation
period (seconds, not 0.2 s) unless the files were tiny, and every rotation still relies on
BLFWriter's stop() having run. Flushing BLFWriter's containers early would need its private
``_flush``. A second, dumb file with the trace's guarantee is simpler and testable.

The loop passes the Message objects it already has (no copy); it must not mutate a Message
after handing it over (the writer reads it up to ``trace_flush_s`` later). A loop that reuses
one Message object for every SYNC must hand over a fresh one or a copy.

The daemon's own frames (SYNC, STOP, heartbeat) go in the same log with ``is_rx=False`` (the
``RX`` flag clear; BLF's direction bit set), ``timestamp = time.time()`` taken right after the
send and the same ``channel`` as the frames received on that bus. ``frames.bin`` keeps the order
the loop handed frames over, which is not quite time order (a frame received before a SYNC may
be read after it); every BLF made from it (:func:`blf_from_records`, at close and by
:func:`recover_blf`) is sorted by timestamp, stably, so its time line is monotonic and
``python -m can.player`` plays it as recorded.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.io.blf import FILE_HEADER_STRUCT
from can.util import channel2int

from .blf import records_to_messages as records_to_messages  # its home before blf.py
from .blf import write_blf_records
from .records import RecordFile, read_stream

FRAMES_NAME = "frames"
BLF_FILE = "frames.blf"
RECOVERED_BLF_FILE = "frames.recovered.blf"

# flags bits of a frame record
EXTENDED = 0x01
REMOTE = 0x02
ERROR = 0x04
FD = 0x08
BRS = 0x10
ESI = 0x20
RX = 0x40
NO_CHANNEL = 0xFF


def frame_dtype(data_bytes: int = 8) -> np.dtype:
    """One frame record; ``data_bytes`` 8 for classical CAN, 64 for CAN FD."""
    return np.dtype(
        [
            ("t_s", "<f8"),  # Message.timestamp as the bus gave it
            ("arbitration_id", "<u4"),
            ("flags", "u1"),  # EXTENDED | REMOTE | ERROR | FD | BRS | ESI | RX
            ("dlc", "u1"),  # python-can's dlc: the data length in bytes
            ("channel", "u1"),  # channel2int(msg.channel), 0xFF if none
            ("data", "u1", (data_bytes,)),
        ]
    )


def messages_to_records(msgs: list[can.Message], dtype: np.dtype) -> np.ndarray:
    """Frame records of ``msgs`` (writer thread and flight dumps, never the loop).

    One pass per field with the flags assembled by numpy: this runs for every frame the daemon
    sees (36 000 a second at 4 kHz), in the writer thread but under the GIL the loop needs.
    """
    width = dtype["data"].shape[0]
    n = len(msgs)
    out = np.zeros(n, dtype)
    if not msgs:
        return out
    out["t_s"] = [m.timestamp for m in msgs]
    out["arbitration_id"] = [m.arbitration_id for m in msgs]
    out["dlc"] = [min(m.dlc, 255) for m in msgs]
    flags = np.zeros(n, np.uint8)
    for bit, attr in (
        (EXTENDED, "is_extended_id"),
        (REMOTE, "is_remote_frame"),
        (ERROR, "is_error_frame"),
        (FD, "is_fd"),
        (BRS, "bitrate_switch"),
        (ESI, "error_state_indicator"),
        (RX, "is_rx"),
    ):
        mask = np.fromiter((getattr(m, attr) for m in msgs), bool, n)
        flags[mask] |= bit
    out["flags"] = flags
    chans = {}
    for i, m in enumerate(msgs):
        ch = m.channel
        if ch is not None:
            chans[i] = ch
    out["channel"] = NO_CHANNEL
    for i, ch in chans.items():
        c = channel2int(ch)
        out["channel"][i] = NO_CHANNEL if c is None or not 0 <= c < NO_CHANNEL else c
    blob = b"".join([bytes(m.data[:width]).ljust(width, b"\0") for m in msgs])
    out["data"] = np.frombuffer(blob, np.uint8).reshape(n, width)
    return out


class FrameLog:
    """Writer-thread side of ``frames.blf`` and ``frames.bin``."""

    def __init__(
        self, run_dir: Path, data_bytes: int = 8, blf: bool = True, blf_at_close: bool = False
    ) -> None:
        """``blf``: write the BLF live. ``blf_at_close``: write only ``frames.bin`` live and
        build the BLF from it at close — the default of the trail, because python-can's
        BLFWriter costs ~5-10 µs of Python per frame, all of it under the GIL the loop needs."""
        self.blf_at_close = blf_at_close
        self.file = RecordFile(
            run_dir,
            FRAMES_NAME,
            frame_dtype(data_bytes),
            {
                "flags": {
                    "extended": EXTENDED,
                    "remote": REMOTE,
                    "error": ERROR,
                    "fd": FD,
                    "brs": BRS,
                    "esi": ESI,
                    "rx": RX,
                }
            },
        )
        # Level 1: the writer shares the GIL with the loop; the fastest zlib level keeps its
        # bursts short (zlib itself releases the GIL while compressing).
        self.blf = can.BLFWriter(run_dir / BLF_FILE, compression_level=1) if blf else None
        self.written = 0

    def write(self, msgs: list[can.Message]) -> None:
        if not msgs:
            return
        self.write_records(messages_to_records(msgs, self.file.dtype))
        if self.blf is not None:
            for m in msgs:
                self.blf.on_message_received(m)

    def write_records(self, records: np.ndarray) -> None:
        """Append frame records to ``frames.bin``: all of them or none (raises ``OSError``)."""
        self.file.append(records.tobytes())
        self.written += len(records)

    def close(self) -> None:
        try:
            self.file.close()
        finally:
            self._close_blf()

    def _close_blf(self) -> None:
        if self.blf is not None:
            self.blf.stop()  # writes the header: size, object count, start and stop times
            self.blf = None
        elif self.blf_at_close:
            # The live run wrote only frames.bin; the BLF of its last segment is made from it
            # now, off the loop (at most one segment: ~1 s per million frames).
            blf_from_records(read_frames(self.file.path.parent), self.file.path.parent / BLF_FILE)


def read_frames(run_dir: str | Path) -> np.ndarray:
    """Every whole frame record of ``frames.bin`` (crash-safe; see the module docstring)."""
    records, _ = read_stream(run_dir, FRAMES_NAME)
    return records


def blf_status(path: str | Path) -> dict[str, Any]:
    """What ``frames.blf``'s header says: ``finished`` is False after a crash."""
    path = Path(path)
    if not path.exists():
        return {"exists": False, "finished": False}
    size = path.stat().st_size
    with open(path, "rb") as f:
        raw = f.read(FILE_HEADER_STRUCT.size)
    if len(raw) < FILE_HEADER_STRUCT.size or raw[:4] != b"LOGG":
        return {"exists": True, "finished": False, "size_bytes": size, "object_count": 0}
    header = FILE_HEADER_STRUCT.unpack(raw)
    file_size, object_count = header[10], header[12]
    # stop() writes the real size and count; the placeholder says "144 bytes, 0 objects". An
    # empty finished file looks the same as an unfinished one that flushed no container:
    # callers compare with frames.bin.
    return {
        "exists": True,
        "size_bytes": size,
        "object_count": object_count,
        "finished": file_size == size and object_count > 0,
    }


def write_blf(msgs: Iterable[can.Message], path: str | Path, *, sort: bool = False) -> int:
    """Write ``msgs`` to a complete BLF file, in the order given; returns the count.

    ``sort``: in timestamp order instead (stable: frames of equal time keep their order). BLF
    stores offsets from the first object, and python-can clamps a negative one to zero, so an
    unsorted log has a time line that jumps back and forth. The trail's BLFs are made from
    ``frames.bin`` with :func:`blf_from_records`, which sorts.
    """
    if sort:
        msgs = sorted(msgs, key=_timestamp)
    n = 0
    with can.BLFWriter(path) as writer:
        for m in msgs:
            writer.on_message_received(m)
            n += 1
    return n


def _timestamp(msg: can.Message) -> float:
    return msg.timestamp


def blf_from_records(records: np.ndarray, path: str | Path) -> int:
    """A complete BLF of frame records, sorted by timestamp (stable); returns the count."""
    order = np.argsort(records["t_s"], kind="stable")
    return write_blf_records(records, path, order=order)


def recover_blf(run_dir: str | Path) -> Path:
    """Rebuild a replayable ``frames.recovered.blf`` from the top level's ``frames.bin`` (after
    a crash), and the ``frames.blf`` of any closed segment killed before its BLF was built."""
    run_dir = Path(run_dir)
    out = run_dir / RECOVERED_BLF_FILE
    blf_from_records(read_frames(run_dir), out)
    segments = run_dir / "segments"
    if segments.is_dir():
        for seg in sorted(segments.iterdir()):
            if (seg / f"{FRAMES_NAME}.bin").is_file() and not (seg / BLF_FILE).exists():
                blf_from_records(read_frames(seg), seg / BLF_FILE)
    return out
