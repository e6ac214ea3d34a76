"""A cycle's source frames in one preallocated buffer, CRC-checked and decoded in one call each.

:class:`SourceBatch` is the batch counterpart of :meth:`drivers.codec.FrameCodec.decode` for the
frames that answer every SYNC (the encoders and the torque frame(s), "sources"): each source
has one row of a preallocated ``bytearray``, the frame's payload copied in right-aligned
(:meth:`SourceBatch.put`, the only per-frame work), and then

* :meth:`SourceBatch.crc_bad` checks every row's E2E CRC at once. CRC-8 is linear over GF(2):
  the register after a frame is ``TABLE^L(seed)`` xor, for each byte ``b`` at column ``c``
  of a row ``W`` wide, ``TABLE^(W-c)(b)`` (``TABLE^m`` is the byte table applied m times; a
  zero pad byte contributes 0). So one lookup in a ``(W, 256)`` table, one xor-reduce per row
  and one comparison with the per-row expected value check all frames of every length;
* :attr:`SourceBatch.trailer` is a view of every row's trailer byte (alive counter, status
  nibble): the trailer is at ``L - 2`` of each frame, one column of the right-aligned buffer;
* :meth:`SourceBatch.decode` scales each group's raw integers into its float array: a *group*
  is a run of rows with the same layout (the encoders; the classical torque frames of three
  joints; the FD torque frame), read through a numpy structured view of the buffer made once.

The values are exactly the reference decoder's: ``raw * scale (+ offset)`` in float64, the
same IEEE operations as ``FrameCodec.decode``'s ``map(mul, ...)``. A layout this cannot view
(a torque frame whose values are not one integer type) raises :class:`FrameSetError`, and the
caller keeps the per-frame decoder.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from drivers.codec import FrameCodec
from drivers.crc8 import RESIDUE_REGISTER, TABLE
from drivers.errors import FrameSetError
from drivers.frameset import FrameKind, MessageLayout

__all__ = ["SourceBatch", "SourceGroup"]

#: struct code -> (numpy dtype, bytes)
_NUMPY_CODE = {
    "b": ("i1", 1),
    "B": ("u1", 1),
    "h": ("<i2", 2),
    "H": ("<u2", 2),
    "i": ("<i4", 4),
    "I": ("<u4", 4),
    "q": ("<i8", 8),
    "Q": ("<u8", 8),
}


def _slot_offsets(layout: MessageLayout) -> list[tuple[str, int]]:
    """(numpy dtype, byte offset) of each struct slot of ``layout``."""
    out = []
    offset = 0
    for code in layout.struct.format.lstrip("<"):
        if code == "x":
            offset += 1
            continue
        dtype, size = _NUMPY_CODE[code]
        out.append((dtype, offset))
        offset += size
    return out


def _signature(layout: MessageLayout) -> tuple:
    return (
        layout.kind is FrameKind.ENCODER,
        layout.length,
        layout.struct.format,
        tuple((v.slot, v.scale, v.offset) for v in layout.values),
    )


class SourceGroup:
    """Rows ``rows`` (a range) of one layout: their values, decoded by :meth:`decode`.

    :ivar values: float64 ``(len(rows), n_values)``, the physical values in DBC order.
    :ivar first: per row, the layout's ``index`` (joint; first joint of a torque frame).
    """

    def __init__(
        self,
        buf: bytearray,
        width: int,
        rows: range,
        layouts: Sequence[MessageLayout],
        out: np.ndarray | None = None,
    ) -> None:
        layout = layouts[0]
        self.rows = rows
        self.kind = layout.kind
        self.encoder = layout.kind is FrameKind.ENCODER
        self.first = [m.index for m in layouts]
        self.can_ids = [m.frame_id for m in layouts]
        self.n_values = len(layout.values)
        slots = _slot_offsets(layout)
        fields = [slots[v.slot] for v in layout.values]
        #: per value: (numpy dtype, byte offset in the frame), its scale and offset, and
        #: whether the group adds offsets (a compiled decoder's plan: the same operations)
        self.fields: list[tuple[str, int]] = fields
        self.scales = tuple(float(v.scale) for v in layout.values)
        self.offsets = tuple(float(v.offset) for v in layout.values)
        self.values = np.zeros((len(rows), self.n_values)) if out is None else out
        if self.values.shape != (len(rows), self.n_values):
            raise ValueError(f"out has shape {self.values.shape}, not {(len(rows), self.n_values)}")
        scales = np.array([v.scale for v in layout.values])
        offsets = np.array([v.offset for v in layout.values])
        self._offsets = None if not offsets.any() else offsets
        self.has_offsets = self._offsets is not None
        view_offset = rows.start * width + width - layout.length
        uniform = all(dt == fields[0][0] for dt, _ in fields) and all(
            off == fields[0][1] + k * np.dtype(fields[0][0]).itemsize
            for k, (_, off) in enumerate(fields)
        )
        # (raw view, scale(s), out view): one multiply per uniform run, else one per value
        self._parts: list[tuple[np.ndarray, np.ndarray | float, np.ndarray]] = []
        if uniform and self.n_values > 1:
            dtype = np.dtype(
                {
                    "names": ["v"],
                    "formats": [(fields[0][0], (self.n_values,))],
                    "offsets": [fields[0][1]],
                    "itemsize": layout.length,
                }
            )
            view = np.ndarray(
                (len(rows),), dtype=dtype, buffer=buf, offset=view_offset, strides=(width,)
            )
            self._parts.append((view["v"], scales, self.values))
        else:
            if self.kind is not FrameKind.ENCODER and not uniform:
                raise FrameSetError(
                    f"{layout.name}: torque values of mixed integer types; no batch view"
                )
            dtype = np.dtype(
                {
                    "names": [f"v{k}" for k in range(self.n_values)],
                    "formats": [dt for dt, _ in fields],
                    "offsets": [off for _, off in fields],
                    "itemsize": layout.length,
                }
            )
            view = np.ndarray(
                (len(rows),), dtype=dtype, buffer=buf, offset=view_offset, strides=(width,)
            )
            for k in range(self.n_values):
                self._parts.append((view[f"v{k}"], float(scales[k]), self.values[:, k]))

    def decode(self) -> np.ndarray:
        """Every row's raw integers scaled into :attr:`values` (stale rows too: cheaper than
        selecting, and only rows the caller accepts are used)."""
        for raw, scale, out in self._parts:
            # cast by assignment, then a float multiply: a ufunc that casts int to float on
            # a strided view takes numpy's buffered path, several times slower here
            out[...] = raw
            np.multiply(out, scale, out=out)
        if self._offsets is not None:
            np.add(self.values, self._offsets, out=self.values)
        return self.values


class SourceBatch:
    """The sources of ``codec``'s frame set with ids ``source_ids``: one row each."""

    def __init__(
        self,
        codec: FrameCodec,
        source_ids: Sequence[int],
        values_out: Sequence[np.ndarray | None] | None = None,
    ) -> None:
        """``values_out``: per group (see :attr:`groups`), where its values are decoded to
        (``(rows, n_values)``, may be a view: the caller's arrays), None for its own."""
        layouts = []
        for can_id in source_ids:
            layout = codec.layout_of(can_id)
            if layout is None:
                raise FrameSetError(f"0x{can_id:03X} is not in the frame set")
            layouts.append(layout)
        n = len(layouts)
        self.n_rows = n
        self.width = width = max(m.length for m in layouts)
        self.buf = bytearray(n * width)
        self.rows = np.frombuffer(self.buf, dtype=np.uint8).reshape(n, width)
        #: per row: the frame's length and where its first byte goes in :attr:`buf`
        self.length = [m.length for m in layouts]
        self.start = [r * width + width - m.length for r, m in enumerate(layouts)]
        self.row_of_id = {m.frame_id: r for r, m in enumerate(layouts)}
        #: per row: the E2E CRC's seed (its data id's)
        self.crc_seed = [m.crc_seed for m in layouts]
        #: every row's trailer byte (status nibble << 4 | alive counter), a view
        self.trailer = self.rows[:, width - 2]
        # CRC: column c's byte goes through TABLE (width - c) times before the end
        table = np.array(TABLE, dtype=np.uint8)
        power = np.empty((width, 256), dtype=np.uint8)
        cur = table.copy()
        for c in range(width - 1, -1, -1):
            power[c] = cur
            cur = table[cur]
        self._power = power
        self._columns = np.arange(width)
        expected = []
        for m in layouts:
            reg = m.crc_seed
            for _ in range(m.length):
                reg = TABLE[reg]
            expected.append(reg ^ RESIDUE_REGISTER)
        self._expected = np.array(expected, dtype=np.uint8)
        self._crc_bad = np.zeros(n, dtype=bool)
        self._reg = np.zeros(n, dtype=np.uint8)
        # groups: runs of consecutive rows with one layout
        self.groups: list[SourceGroup] = []
        for k, rows in enumerate(self.group_rows(codec, source_ids)):
            out = values_out[k] if values_out is not None else None
            self.groups.append(
                SourceGroup(self.buf, width, rows, layouts[rows.start : rows.stop], out)
            )

    @staticmethod
    def group_rows(codec: FrameCodec, source_ids: Sequence[int]) -> list[range]:
        """The rows of each group: runs of consecutive sources with one layout."""
        sig = [_signature(codec.layout_of(i)) for i in source_ids]  # type: ignore[arg-type]
        out = []
        start = 0
        for r in range(1, len(sig) + 1):
            if r == len(sig) or sig[r] != sig[start]:
                out.append(range(start, r))
                start = r
        return out

    def put(self, row: int, data: bytes | bytearray) -> None:
        """Copy one frame's payload into its row (the caller checked its length)."""
        start = self.start[row]
        self.buf[start : start + self.length[row]] = data

    def crc_bad(self) -> np.ndarray:
        """Per row: the E2E CRC fails (a reused array; stale rows are checked too)."""
        np.bitwise_xor.reduce(self._power[self._columns, self.rows], axis=1, out=self._reg)
        return np.not_equal(self._reg, self._expected, out=self._crc_bad)

    def decode(self) -> list[np.ndarray]:
        """Every group's values (see :meth:`SourceGroup.decode`)."""
        return [g.decode() for g in self.groups]
