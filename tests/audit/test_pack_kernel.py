"""The audit's compiled packing (``rtdaemon.audit._pack_kernel``) writes the reference's bytes.

* :meth:`FrameRing.append_many`: random batches of frames (any id, flags, length, channel,
  a start anywhere in the ring, across its wrap and the writer-progress checks every 64
  frames) packed by the kernel and by :meth:`FrameRing.append` frame by frame: the same ring
  bytes, the same commit count, the same channel codes, the same progress checks;
* :class:`RowPacker`: random scalars and arrays (NaN, infinities, values beyond float32,
  subnormals) into the trace's staging row by the kernel and by the record's field views:
  the same bytes, also with a field left at its default.
"""

from __future__ import annotations

import math
import tempfile
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rtdaemon.audit.framelog import frame_dtype
from rtdaemon.audit.records import RecordFile, RecordStream, trace_dtype
from rtdaemon.audit.rowpack import RowPacker
from rtdaemon.audit.shmring import COMMITTED, FrameRing, SharedRing
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, TRACE_ROW_SCALARS

CAPACITY = 256

channels = st.sampled_from([None, "vcan0", "rtdaemon0", "can1", 0, 3, "x" * 40])


@st.composite
def messages(draw, width: int) -> can.Message:
    ext = draw(st.booleans())
    data = draw(st.binary(min_size=0, max_size=width + 4))  # longer than a record: cut
    msg = can.Message(
        timestamp=draw(st.floats(allow_nan=True, allow_infinity=True)),
        arbitration_id=draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF)),
        is_extended_id=ext,
        is_remote_frame=draw(st.booleans()),
        is_error_frame=draw(st.booleans()),
        channel=draw(channels),
        data=data,
        is_fd=draw(st.booleans()),
        is_rx=draw(st.booleans()),
        bitrate_switch=draw(st.booleans()),
        error_state_indicator=draw(st.booleans()),
        check=False,
    )
    msg.dlc = draw(st.sampled_from([len(data), 0, 15, 64, 255, 300]))
    return msg


def _ring(width: int, kernels: str) -> tuple[FrameRing, list[int]]:
    ring = FrameRing(SharedRing(frame_dtype(width), CAPACITY), kernels=kernels)
    checks: list[int] = []
    backlog = ring._backlog

    def record(n: int) -> None:
        checks.append(n)
        backlog(n)

    ring._backlog = record  # type: ignore[method-assign]
    return ring, checks


@settings(max_examples=80, deadline=None)
@given(
    width=st.sampled_from([8, 64]),
    start=st.integers(0, 3 * CAPACITY),
    data=st.data(),
)
def test_append_many_writes_what_append_writes(width, start, data):
    batches = data.draw(st.lists(st.lists(messages(width), max_size=90), max_size=4))
    ours, our_checks = _ring(width, "compiled")
    one, one_checks = _ring(width, "compiled")  # the kernel frame by frame (own frames)
    ref, ref_checks = _ring(width, "python")
    assert ours.kernel_path == "compiled" and ref.kernel_path == "python"
    for ring in (ours, one, ref):
        ring._n = start  # anywhere in the ring's life: its wrap, its 64-frame checks
    for batch in batches:
        ours.append_many(batch)
        for msg in batch:
            ref.append(msg)
            one.append(msg)
    assert ours._n == one._n == ref._n == start + sum(map(len, batches))
    if any(batches):
        assert ours._c[COMMITTED] == one._c[COMMITTED] == ref._c[COMMITTED] == ref._n
    assert bytes(ours.shared.buffer) == bytes(ref.shared.buffer)
    assert bytes(one.shared.buffer) == bytes(ref.shared.buffer)
    assert ours._chans == one._chans == ref._chans
    assert our_checks == one_checks == ref_checks


def test_append_many_of_the_python_path_is_append_frame_by_frame():
    ref, _ = _ring(8, "python")
    one, _ = _ring(8, "python")
    msgs = [can.Message(arbitration_id=i, data=bytes([i])) for i in range(70)]
    ref.append_many(msgs)
    for m in msgs:
        one.append(m)
    assert bytes(ref.shared.buffer) == bytes(one.shared.buffer)


def test_a_frame_the_reference_refuses_is_refused_by_the_kernel_too():
    ours, _ = _ring(8, "compiled")
    bad = can.Message(arbitration_id=0x1FFFFFFF, data=b"", check=False)
    bad.arbitration_id = 1 << 32
    with pytest.raises(OverflowError):
        ours.append_many([bad])
    ref, _ = _ring(8, "python")
    with pytest.raises(Exception):  # noqa: B017 - struct.error: the reference's own
        ref.append_many([bad])


# ---------------------------------------------------------------- the trace's row

N = 7
floats = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-3.5e38, 3.5e38),  # float32's range, where its rounding shows
    st.floats(-1e-36, 1e-36),  # float32's subnormals
    st.sampled_from([1e39, -1e39, 3.4028235e38, 3.4028236e38, 1e-45, 1e-310, -0.0]),
)


def _stream(tmp: Path) -> RecordStream:
    dt = trace_dtype(N, TRACE_EXTRA_FIELDS)
    return RecordStream(RecordFile(tmp, "trace", dt), capacity_rows=16)


@st.composite
def row_values(draw) -> tuple:
    dt = trace_dtype(N, TRACE_EXTRA_FIELDS)
    out = []
    for name in TRACE_ROW_SCALARS:
        t = dt[name]
        if np.issubdtype(t, np.floating):
            out.append(draw(floats))
        else:
            out.append(draw(st.integers(0, int(np.iinfo(t).max))))
    return tuple(out)


@settings(max_examples=150, deadline=None)
@given(
    values=row_values(),
    arrays=st.lists(st.lists(floats, min_size=N, max_size=N), min_size=6, max_size=6),
    shadow=st.booleans(),
)
def test_the_row_packer_writes_what_the_field_views_write(values, arrays, shadow):
    names = ["residual_nm", "collision_threshold_nm", "torque_nm", "q_rad", "qd_rad_s"]
    if shadow:
        names.append("shadow_residual_nm")
    sources = [np.array(a, dtype=float) for a in arrays[: len(names)]]
    with tempfile.TemporaryDirectory() as tmp_a, tempfile.TemporaryDirectory() as tmp_b:
        ours_s, ref_s = _stream(Path(tmp_a)), _stream(Path(tmp_b))
        fields = list(zip(names, sources, strict=True))
        ours = RowPacker(ours_s, TRACE_ROW_SCALARS, fields, kernels="compiled")
        ref = RowPacker(ref_s, TRACE_ROW_SCALARS, fields, kernels="python")
        assert ours.kernel_path == "compiled" and ref.kernel_path == "python"
        with np.errstate(over="ignore"):  # numpy says float64 -> float32 overflowed; C does not
            for _ in range(2):  # a second row over the first: the defaults come back
                ours.pack(*values)
                ref.pack(*values)
                a, b = ours_s.staging()[0].tobytes(), ref_s.staging()[0].tobytes()
                assert a == b
                for s in sources:
                    s *= -1.5
        if not shadow:
            row = np.frombuffer(a, ours_s.dtype)
            assert all(math.isnan(x) for x in row["shadow_residual_nm"][0])


def test_the_row_packer_refuses_what_the_record_cannot_hold(tmp_path):
    stream = _stream(tmp_path)
    with pytest.raises(ValueError, match="no field 'nope'"):
        RowPacker(stream, ["nope"], [])
    with pytest.raises(ValueError, match="is not a float array"):
        RowPacker(stream, [], [("cycle", np.zeros(N))])
    with pytest.raises(ValueError, match="not 7 contiguous float64"):
        RowPacker(stream, [], [("q_rad", np.zeros(N, dtype=np.float32))])
    with pytest.raises(ValueError, match="not 7 contiguous float64"):
        RowPacker(stream, [], [("q_rad", np.zeros(2 * N)[::2])])
    for kernels in ("compiled", "python"):
        packer = RowPacker(stream, ["state"], [], kernels=kernels)
        with pytest.raises(OverflowError):
            packer.pack(256)  # a u1 field: numpy refuses it, and so does the kernel
        with pytest.raises(TypeError):
            packer.pack()
