import json

import numpy as np

from rtdaemon.audit import read_meta, read_stream, read_trace, trace_dtype
from rtdaemon.audit.records import RecordFile, RecordStream


def test_trace_dtype_fields_and_extension():
    dt = trace_dtype(7, extra_fields=[("observer_us", "<f4")])
    assert dt["residual_nm"].shape == (7,)
    assert dt["cycle"] == np.dtype("<u4") and dt["state"] == np.dtype("u1")
    assert dt.names[-1] == "observer_us"


def test_round_trip_and_sidecar(trail, synth):
    tr = trail.trace
    for k in range(1000):
        synth.fill(tr.next_record(), k)
        tr.commit()
    trail.close()
    rec, meta = read_trace(trail.run_dir)
    assert np.array_equal(rec["cycle"], np.arange(1000))
    assert meta["joint_names"] == synth.JOINTS and meta["n_joints"] == 7
    assert meta["period_s"] == 1e-3
    assert np.allclose(rec["residual_nm"][10], np.sin(10 / 50.0 + np.arange(7)), atol=1e-6)
    # Unset times are NaN, never a stale value of a previous cycle.
    assert np.isnan(rec["t_stop_sent_s"]).all()
    assert (
        json.loads((trail.run_dir / "trace.dtype.json").read_text())["itemsize"]
        == rec.dtype.itemsize
    )


def test_torn_last_record_is_dropped(trail, synth):
    tr = trail.trace
    for k in range(10):
        synth.fill(tr.next_record(), k)
        tr.commit()
    trail.close()
    with open(trail.run_dir / "trace.bin", "ab") as f:
        f.write(b"\x01" * 17)
    rec, meta = read_trace(trail.run_dir)
    assert len(rec) == 10 and meta["torn_bytes"] == 17


def _stream(tmp_path, cap=64):
    dt = np.dtype([("cycle", "<u4"), ("x", "<f8")])
    return RecordStream(RecordFile(tmp_path, "s", dt, {"period_s": 1.0}), cap)


def test_writer_lapped_counts_dropped_rows_and_writes_no_garbage(tmp_path):
    s = _stream(tmp_path, cap=64)
    for k in range(200):  # no drain: the writer "stalled"
        r = s.next_record()
        r.cycle[0] = k
        s.commit()
    assert s._drain() == 64
    assert s.dropped_rows == 136
    s.file.close()
    rec, _ = read_stream(tmp_path, "s")
    assert np.array_equal(rec["cycle"], np.arange(136, 200))


def test_last_rows_wraps(tmp_path):
    s = _stream(tmp_path, cap=32)
    for k in range(45):
        s.next_record().cycle[0] = k
        s.commit()
    assert np.array_equal(s.last_rows(20)["cycle"], np.arange(25, 45))
    assert np.array_equal(s.last_rows(100)["cycle"], np.arange(13, 45))
    assert read_meta(tmp_path, "s")["period_s"] == 1.0
