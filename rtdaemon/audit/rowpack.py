"""The trace's staging row filled in one call: the loop's scalars and arrays into a record.

A cycle's trace row is a dozen scalars (times, counts, state, codes) and six per-joint arrays
(residuals, thresholds, torques, q, qd). Filled through the record's field views that is some
twenty numpy item and slice assignments (~10 µs a cycle); :class:`RowPacker` fills the same
bytes in one call of the compiled kernel (``rtdaemon.audit._pack_kernel``), or, where it is not
built or ``cycle.kernels`` is ``python``, by the field views themselves (the reference).
``tests/audit/test_pack_kernel.py`` holds both equal byte for byte.

What each field gets is fixed at construction: the scalars are :meth:`RowPacker.pack`'s
arguments, in order; the arrays are read from their source arrays (float64, never replaced:
the loop's own buffers) at each call; every other field keeps the record's default (NaN for a
float, 0 for an integer), as :meth:`~rtdaemon.audit.records.RecordStream.next_record` leaves it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from rtdaemon.audit.records import RecordStream
from rtdaemon.kernels import describe, load_kernel

__all__ = ["PACK_KERNEL", "RowPacker"]

#: the compiled kernel's module (rtdaemon.kernels)
PACK_KERNEL = "rtdaemon.audit._pack_kernel"

#: the field types the kernel writes (little-endian), by kind name of the kernel
_SCALAR_KINDS = {"|u1": "U8", "<u2": "U16", "<u4": "U32", "<f4": "F32", "<f8": "F64"}
_ARRAY_KINDS = {"<f4": "F32", "<f8": "F64"}


class RowPacker:
    """Fills ``stream``'s staging row: ``pack(*values)`` gives ``scalars`` their values in
    order and each of ``arrays`` (field name, float64 source) its source's current values.

    :raises ValueError: a field the record has not, of a type the packer does not write, or
        a source that does not fit its field.
    """

    def __init__(
        self,
        stream: RecordStream,
        scalars: Sequence[str],
        arrays: Sequence[tuple[str, np.ndarray]],
        *,
        kernels: str = "auto",
    ) -> None:
        dtype = stream.dtype
        fields: dict[str, Any] = dict(dtype.fields or {})
        self._stream = stream
        self.scalars = tuple(scalars)
        self.arrays = tuple((name, src) for name, src in arrays)
        plan_scalars: list[tuple[int, str]] = []
        for name in self.scalars:
            if name not in fields:
                raise ValueError(f"the record has no field {name!r}")
            ftype, offset = fields[name][:2]
            kind = _SCALAR_KINDS.get(ftype.str if ftype.shape == () else "")
            if kind is None:
                raise ValueError(f"field {name!r} ({ftype}) is not a scalar the packer writes")
            plan_scalars.append((int(offset), kind))
        plan_arrays: list[tuple[int, str, int, np.ndarray]] = []
        for name, src in self.arrays:
            if name not in fields:
                raise ValueError(f"the record has no field {name!r}")
            ftype, offset = fields[name][:2]
            kind = _ARRAY_KINDS.get(ftype.base.str)
            if kind is None or len(ftype.shape) != 1:
                raise ValueError(f"field {name!r} ({ftype}) is not a float array")
            count = ftype.shape[0]
            if (
                not isinstance(src, np.ndarray)
                or src.dtype != np.float64
                or src.shape != (count,)
                or not src.flags.c_contiguous
            ):
                raise ValueError(f"field {name!r}: its source is not {count} contiguous float64")
            plan_arrays.append((int(offset), kind, count, src))
        kernel = load_kernel(PACK_KERNEL, kernels)
        self.kernel_path = describe(kernel)
        self.pack: Callable[..., Any]
        if kernel is None:
            self.pack = self._reference_pack
        else:
            stage, template = stream.staging()
            packer = kernel.RowPacker(
                stage,
                template,
                [(off, getattr(kernel, kind)) for off, kind in plan_scalars],
                [(off, getattr(kernel, kind), count, src) for off, kind, count, src in plan_arrays],
            )
            self.pack = packer.pack

    def _reference_pack(self, *values: Any) -> None:
        """The reference: the record's field views, as the loop filled them before."""
        if len(values) != len(self.scalars):
            raise TypeError(f"pack takes {len(self.scalars)} values, got {len(values)}")
        rec = self._stream.next_record()
        for name, value in zip(self.scalars, values, strict=True):
            getattr(rec, name)[0] = value
        for name, src in self.arrays:
            getattr(rec, name)[:] = src
