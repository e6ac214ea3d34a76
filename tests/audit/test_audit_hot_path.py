"""The loop's side allocates nothing per record and never waits on the writer."""

import gc
import time
import tracemalloc

import can
import numpy as np

from rtdaemon.audit import AuditTrail, read_flight, read_stream, read_trace, trace_dtype
from rtdaemon.audit.records import RecordFile, RecordStream


def test_commit_allocates_nothing_after_warmup(tmp_path, synth):
    # The stream alone, no writer thread: tracemalloc is process-wide and would count the
    # writer's transient copies too.
    tr = RecordStream(RecordFile(tmp_path, "trace", trace_dtype(7)), capacity_rows=4096)
    r = np.arange(7.0)

    def cycle(k):
        rec = tr.next_record()
        rec.cycle[0] = k
        rec.t_sync_s[0] = 1.0
        rec.frames_ok[0] = 8
        rec.residual_nm[:] = r
        rec.q_rad[:] = r
        tr.commit()

    for k in range(2000):
        cycle(k)
    gc.collect()
    tracemalloc.start()
    try:
        for k in range(100):
            cycle(k)
        before = tracemalloc.get_traced_memory()[0]
        for k in range(20_000):
            cycle(k)
        after = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    # A per-record allocation would show as >= 20 000 x tens of bytes.
    assert after - before < 2_000, after - before


def test_flight_dump_holds_last_cycles_and_frames(tmp_path, synth):
    trail = AuditTrail.create(
        tmp_path, "fl", trace_flush_s=0.05, flight_recorder_cycles=100, frames_per_cycle=2
    )
    tr = trail.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(1000):
        synth.fill(tr.next_record(), k)
        tr.commit()
        trail.frame(can.Message(timestamp=1.7e9 + k, arbitration_id=0x80, data=[k % 256]))
        trail.frame(
            can.Message(timestamp=1.7e9 + k + 0.5, arbitration_id=0x81, is_error_frame=k == 999)
        )
    t0 = time.perf_counter()
    trail.dump("residual over threshold", 999)
    assert time.perf_counter() - t0 < 0.01  # a copy, no disk
    trail.close()
    (path,) = trail.run_dir.glob("flight_*.npz")
    assert path.name == "flight_999_residual_over_threshold.npz"
    d = read_flight(path)
    assert np.array_equal(d["records"]["cycle"], np.arange(900, 1000))
    assert len(d["frame_id"]) == 200 and d["frame_flags"][-1] & 0x04
    assert d["meta"]["reason"] == "residual over threshold"
    assert len(read_trace(trail.run_dir)[0]) == 1000


def test_lossless_stream_waits_instead_of_dropping(tmp_path, synth):
    trail = AuditTrail.create(tmp_path, "ll", trace_flush_s=0.5, lossless=True)
    s = trail.open_stream("sim_truth", np.dtype([("cycle", "<u4")]), period_s=1.0, capacity_rows=64)
    for k in range(5000):  # 80 rings' worth, far faster than the 250 ms writer tick
        s.next_record().cycle[0] = k
        s.commit()
    trail.close()
    assert trail.stats()["streams"]["sim_truth"]["dropped_rows"] == 0
    rec, _ = read_stream(trail.run_dir, "sim_truth")
    assert np.array_equal(rec["cycle"], np.arange(5000))
