"""BLF files from frame records, vectorised: the same bytes python-can's ``BLFWriter`` writes.

python-can's ``BLFWriter`` packs one frame at a time in Python (~25 µs a frame with the Message
objects made for it): a 25 s run at 1 kHz took 6.9 s to convert, and a 10-minute segment would
take minutes, all of it under the GIL the loop needs. Here the ``CAN_MESSAGE`` objects of a
chunk of records are built as one numpy structured array (one pass per field), the object
stream is cut into containers of exactly ``BLFWriter.max_container_size`` bytes as python-can
cuts it, and each container is deflated by zlib (which releases the GIL). Same object layout,
same container cut, same header: the file is byte-for-byte what ``BLFWriter`` would write for
the same frames (a test compares them), so ``can.BLFReader``, ``can.player`` and
``can.logconvert`` read it.

Classical frames become ``CAN_MESSAGE`` objects and CAN FD frames ``CAN_FD_MESSAGE`` ones,
as python-can writes them; a set of records holding an error frame goes through python-can's
``BLFWriter`` (slower; error frames are rare).

:func:`records_to_messages` (frame records back to ``can.Message`` objects, for that path and
for replay) lives here too, so that this module needs nothing from :mod:`.framelog`, which
imports it.

The file is written to ``<name>.tmp`` and renamed, so a BLF under its final name is always
finished (header counts set): a crash mid-conversion leaves no half BLF behind.
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import BinaryIO

import can
import numpy as np
from can.io.blf import (
    BRS,
    CAN_FD_MESSAGE,
    CAN_MESSAGE,
    CAN_MSG_EXT,
    DIR,
    EDL,
    ESI,
    FILE_HEADER_SIZE,
    FILE_HEADER_STRUCT,
    LOG_CONTAINER,
    LOG_CONTAINER_STRUCT,
    OBJ_HEADER_BASE_STRUCT,
    REMOTE_FLAG,
    TIME_ONE_NANS,
    ZLIB_DEFLATE,
    timestamp_to_systemtime,
)

#: records converted per step: 8192 x 48 bytes of objects, ~10 ms of work (numpy passes of
#: ~30 µs each, then zlib, which releases the GIL)
_CHUNK = 8192
_CONTAINER = can.BLFWriter.max_container_size

#: what CAN_MESSAGE and CAN_FD_MESSAGE objects share: the base header, header v1, and the
#: message's channel, flags, dlc and id
_OBJ_COMMON = [
    ("sig", "S4"),
    ("header_size", "<u2"),
    ("header_version", "<u2"),
    ("obj_size", "<u4"),
    ("obj_type", "<u4"),
    ("flags", "<u4"),
    ("client_index", "<u2"),
    ("object_version", "<u2"),
    ("ts_ns", "<u8"),
    ("channel", "<u2"),
    ("msg_flags", "u1"),
    ("dlc", "u1"),
    ("arb_id", "<u4"),
]

#: one CAN_MESSAGE object: the common part, CAN_MSG_STRUCT ("<HBBL8s"); 48 bytes, no pad
_OBJ = np.dtype([*_OBJ_COMMON, ("data", "u1", (8,))])

#: one CAN_FD_MESSAGE object: the headers, CAN_FD_MSG_STRUCT ("<HBBLLBBB5x64s"); 116 bytes
_OBJ_FD = np.dtype(
    [
        *_OBJ_COMMON,
        ("frame_length", "<u4"),
        ("bit_count", "u1"),
        ("fd_flags", "u1"),
        ("valid_bytes", "u1"),
        ("pad", "u1", (5,)),
        ("data", "u1", (64,)),
    ]
)

# frame record flag bits (rtdaemon.audit.framelog; not imported: framelog imports this module)
_EXTENDED, _REMOTE, _ERROR, _FD, _BRS, _ESI, _RX = 0x01, 0x02, 0x04, 0x08, 0x10, 0x20, 0x40
_NO_CHANNEL = 0xFF
#: can.util.len2dlc as a table: data length 0..64 -> the CAN FD DLC code
_LEN2DLC = np.array(
    [
        n
        if n <= 8
        else next(
            i
            for i, b in enumerate((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
            if b >= n
        )
        for n in range(65)
    ],
    np.uint8,
)


def vectorisable(records: np.ndarray) -> bool:
    """True when no record is an error frame (classical and CAN FD frames are vectorised)."""
    return not bool(np.any(records["flags"] & _ERROR))


def write_blf_records(
    records: np.ndarray,
    path: str | Path,
    *,
    order: np.ndarray | None = None,
    compression_level: int = 1,
) -> int:
    """Write ``records`` (frame records; in ``order`` if given, an index array) as a finished
    BLF; returns the object count. Raises ``OSError`` from the disk (no file left behind)."""
    done = 0
    for step in blf_steps(records, path, order=order, compression_level=compression_level):
        done = step
    return done


def blf_steps(
    records: np.ndarray,
    path: str | Path,
    *,
    order: np.ndarray | None = None,
    compression_level: int = 1,
) -> Iterator[int]:
    """:func:`write_blf_records` one chunk at a time: yields the records written so far after
    each chunk (a few ms of work), so the audit writer can drain its rings in between. The
    file appears under ``path`` after the last step; closing the generator early removes the
    temporary file. ``records`` may be a read-only memmap: only a chunk at a time is read."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    n = len(records)

    def chunk(i: int) -> np.ndarray:
        if order is None:
            return np.asarray(records[i : i + _CHUNK])
        return np.asarray(records[order[i : i + _CHUNK]])

    try:
        if not vectorisable(records):
            yield from _python_can_steps(n, chunk, tmp, compression_level)
        else:
            yield from _vector_steps(n, chunk, tmp, compression_level)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    yield n


def _vector_steps(
    n: int, chunk: Callable[[int], np.ndarray], tmp: Path, level: int
) -> Iterator[int]:
    start = stop = None
    if n:
        start = int(float(chunk(0)["t_s"][0]) * 1000) / 1000  # BLFWriter: to the millisecond
        stop = float(chunk(((n - 1) // _CHUNK) * _CHUNK)["t_s"][-1])
    uncompressed = FILE_HEADER_SIZE
    with open(tmp, "wb") as f:
        f.write(b"\0" * FILE_HEADER_SIZE)  # placeholder until the counts are known
        pending = bytearray()
        for i in range(0, n, _CHUNK):
            pending += _encode(chunk(i), start or 0.0)
            while len(pending) >= _CONTAINER:
                uncompressed += _container(f, pending[:_CONTAINER], level)
                del pending[:_CONTAINER]
            yield min(n, i + _CHUNK)
        if pending:
            uncompressed += _container(f, pending, level)
        size = f.tell()
        f.seek(0)
        header = [
            b"LOGG",
            FILE_HEADER_SIZE,
            can.BLFWriter.application_id,
            0,
            0,
            0,
            2,
            6,
            8,
            1,
            size,
            uncompressed,
            n,
            0,
        ]
        header += timestamp_to_systemtime(start)
        header += timestamp_to_systemtime(stop)
        f.write(FILE_HEADER_STRUCT.pack(*header))


def _python_can_steps(
    n: int, chunk: Callable[[int], np.ndarray], tmp: Path, level: int
) -> Iterator[int]:
    with can.BLFWriter(tmp, compression_level=level) as writer:
        for i in range(0, n, _CHUNK):
            for m in records_to_messages(chunk(i)):
                writer.on_message_received(m)
            yield min(n, i + _CHUNK)


def _encode(rec: np.ndarray, start: float) -> bytes:
    """The BLF objects of ``rec`` in order: CAN_MESSAGE (48 bytes) or CAN_FD_MESSAGE (116)."""
    fd = (rec["flags"] & _FD) != 0
    if not fd.any():
        return _objects(rec, start).tobytes()
    if fd.all():
        return _objects_fd(rec, start).tobytes()
    sizes = np.where(fd, _OBJ_FD.itemsize, _OBJ.itemsize)
    offsets = np.concatenate(([0], np.cumsum(sizes)[:-1]))
    buf = np.zeros(int(sizes.sum()), np.uint8)
    for mask, objs, width in (
        (~fd, _objects(rec[~fd], start), _OBJ.itemsize),
        (fd, _objects_fd(rec[fd], start), _OBJ_FD.itemsize),
    ):
        idx = offsets[mask][:, None] + np.arange(width)[None, :]
        buf[idx] = objs.view(np.uint8).reshape(-1, width)
    return buf.tobytes()


def _common(out: np.ndarray, rec: np.ndarray, start: float, obj_type: int) -> None:
    """Header, time, channel, direction and id fields shared by both object kinds."""
    out["sig"] = b"LOBJ"
    out["header_size"] = 32
    out["header_version"] = 1
    out["obj_size"] = out.dtype.itemsize
    out["obj_type"] = obj_type
    out["flags"] = TIME_ONE_NANS
    ts = ((rec["t_s"] - start) * 1e9).astype(np.int64)  # int() truncates, as astype does
    out["ts_ns"] = np.maximum(ts, 0).astype(np.uint64)
    ch = rec["channel"].astype(np.uint16)
    out["channel"] = np.where(ch == _NO_CHANNEL, 1, ch + 1)  # BLF channels count from 1
    flags = rec["flags"]
    out["msg_flags"] = (
        np.where(flags & _REMOTE, REMOTE_FLAG, 0) | np.where(flags & _RX, 0, DIR)
    ).astype(np.uint8)
    arb = rec["arbitration_id"].astype(np.uint32)
    out["arb_id"] = np.where(flags & _EXTENDED, arb | np.uint32(CAN_MSG_EXT), arb)


def _payload(rec: np.ndarray, width: int) -> np.ndarray:
    """The first ``dlc`` data bytes, zero after (python-can writes ``bytes(msg.data)``: the
    frame's dlc bytes, none for a remote frame)."""
    data = rec["data"][:, :width]
    keep = np.arange(data.shape[1])[None, :] < rec["dlc"][:, None].astype(np.int64)
    keep &= (rec["flags"] & _REMOTE == 0)[:, None]
    out = np.zeros((len(rec), width), np.uint8)
    out[:, : data.shape[1]] = np.where(keep, data, 0)
    return out


def _objects_fd(rec: np.ndarray, start: float) -> np.ndarray:
    out = np.zeros(len(rec), _OBJ_FD)
    _common(out, rec, start, CAN_FD_MESSAGE)
    dlc = np.minimum(rec["dlc"], 64)
    out["dlc"] = _LEN2DLC[dlc]
    flags = rec["flags"]
    out["fd_flags"] = (
        EDL | np.where(flags & _BRS, BRS, 0) | np.where(flags & _ESI, ESI, 0)
    ).astype(np.uint8)
    out["valid_bytes"] = np.where(flags & _REMOTE, 0, dlc)
    out["data"] = _payload(rec, 64)
    return out


def _objects(rec: np.ndarray, start: float) -> np.ndarray:
    out = np.zeros(len(rec), _OBJ)
    _common(out, rec, start, CAN_MESSAGE)
    out["dlc"] = rec["dlc"]
    out["data"] = _payload(rec, 8)
    return out


def _container(f: BinaryIO, raw: bytes | bytearray, level: int) -> int:
    data = zlib.compress(bytes(raw), level)
    obj_size = OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(data)
    write = f.write
    write(
        OBJ_HEADER_BASE_STRUCT.pack(
            b"LOBJ", OBJ_HEADER_BASE_STRUCT.size, 1, obj_size, LOG_CONTAINER
        )
    )
    write(LOG_CONTAINER_STRUCT.pack(ZLIB_DEFLATE, len(raw)))
    write(data)
    write(b"\0" * (obj_size % 4))
    return OBJ_HEADER_BASE_STRUCT.size + LOG_CONTAINER_STRUCT.size + len(raw)


def records_to_messages(records: np.ndarray) -> Iterator[can.Message]:
    """``can.Message`` objects back from frame records."""
    for r in records:
        f = int(r["flags"])
        dlc = int(r["dlc"])
        ch = int(r["channel"])
        yield can.Message(
            timestamp=float(r["t_s"]),
            arbitration_id=int(r["arbitration_id"]),
            is_extended_id=bool(f & _EXTENDED),
            is_remote_frame=bool(f & _REMOTE),
            is_error_frame=bool(f & _ERROR),
            is_fd=bool(f & _FD),
            bitrate_switch=bool(f & _BRS),
            error_state_indicator=bool(f & _ESI),
            is_rx=bool(f & _RX),
            channel=None if ch == _NO_CHANNEL else ch,
            dlc=dlc,
            data=bytes(r["data"][:dlc]) if not f & _REMOTE else None,
            check=False,
        )
