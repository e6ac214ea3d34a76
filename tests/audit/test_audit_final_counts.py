"""The counts the shutdown and closing records carry are the final ones, equal to the disk."""

import threading

import numpy as np

from rtdaemon.audit import AuditTrail, read_events, read_stream, read_trace
from rtdaemon.tools.report import build_report

DT = np.dtype([("cycle", "<u4")])


def test_ring_overwrite_counted_in_shutdown_and_closing_records(tmp_path):
    trail = AuditTrail.create(tmp_path, "flood", trace_flush_s=0.05)
    s = trail.open_stream("s", DT, period_s=1e-3, capacity_rows=64)
    entered, release = threading.Event(), threading.Event()
    append = s.file.append

    def stalled(data):  # the writer stalls on its first write (a slow disk)
        if not release.is_set():
            entered.set()
            release.wait(5)
        append(data)

    s.file.append = stalled
    for k in range(10):
        s.next_record().cycle[0] = k
        s.commit()
    assert entered.wait(5)
    for k in range(10, 510):  # a flood: the ring (64 rows) is lapped many times
        s.next_record().cycle[0] = k
        s.commit()
    trail.event("shutdown", cycles=510)
    # the loop's view right now already says what is gone
    assert trail.stats()["streams"]["s"]["dropped_rows"] == 510 - 10 - 64
    release.set()
    trail.close()

    rec, _ = read_stream(trail.run_dir, "s")
    on_disk = len(rec)
    assert np.array_equal(rec["cycle"], np.r_[np.arange(10), np.arange(510 - 64, 510)])
    events, _ = read_events(trail.run_dir)
    shutdown = next(e for e in events if e["event"] == "shutdown")["audit"]["streams"]["s"]
    closed = next(e for e in events if e["event"] == "audit_closed")["streams"]["s"]
    for counts in (shutdown, closed):
        assert counts["committed"] == 510 and counts["written"] == on_disk
        assert counts["dropped_rows"] == 510 - on_disk == counts["lost_rows"]
        assert counts["unwritten_rows"] == 0
    notes = " ".join(build_report(trail.run_dir).notes)
    assert f"s.bin: {510 - on_disk} of 510 committed rows are not on disk" in notes


def test_frame_counters_take_more_than_65535(tmp_path, synth):
    trail = AuditTrail.create(tmp_path, "wide", trace_flush_s=0.05)
    tr = trail.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(20):
        rec = tr.next_record()
        synth.fill(rec, k)
        rec.frames_bad[0] = 70_000 + k  # a flood of rejected frames in one cycle
        rec.frames_ok[0] = 2**32 - 1 - k
        tr.commit()
    trail.event("shutdown", cycles=20)
    trail.close()
    trace, meta = read_trace(trail.run_dir)
    assert trace.dtype["frames_bad"] == np.dtype("<u4") == trace.dtype["frames_ok"]
    assert np.array_equal(trace["frames_bad"], 70_000 + np.arange(20))
    assert trace["frames_ok"][0] == 2**32 - 1
    rep = build_report(trail.run_dir)
    assert rep.n_cycles == 20 and not rep.notes, rep.notes
