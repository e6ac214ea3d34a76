import numpy as np

from rtdaemon.audit import AuditTrail, read_events


def test_events_round_trip(tmp_path):
    trail = AuditTrail.create(tmp_path, "ev", trace_flush_s=0.05, clock=lambda: 12.5)
    r = np.array([1.0, 20.0, 3.0])
    trail.event("start", config_hash="abc", config_path="x.yaml", rt={"sched_fifo": False})
    trail.event(
        "collision",
        cycle=42,
        residual_nm=r,
        thresholds_nm=(15, 15, 8),
        link=2,
        joints=[2],
        peak=np.float32(20.0),
    )
    r[:] = 0.0  # the loop reuses its arrays: the event must hold the values at the call
    trail.event("shutdown", cycles=43)
    trail.close()
    trail.close()  # idempotent
    events, bad = read_events(trail.run_dir)
    assert bad == 0
    kinds = [e["event"] for e in events]
    assert kinds == ["start", "collision", "shutdown", "audit_closed"]
    coll = events[1]
    assert list(coll)[:5] == ["event", "ts_wall", "t_mono_s", "cycle", "t_clock_s"]
    assert coll["ts_wall"].endswith("Z") and coll["t_clock_s"] == 12.5
    assert coll["residual_nm"] == [1.0, 20.0, 3.0] and coll["peak"] == 20.0
    assert "cycle" not in events[0]
    assert events[2]["audit"]["events_written"] == 2
    assert events[0]["t_mono_s"] <= coll["t_mono_s"] <= events[2]["t_mono_s"]


def test_event_reaches_disk_before_close(tmp_path):
    import time

    trail = AuditTrail.create(tmp_path, "ev", trace_flush_s=0.05)
    trail.event("fault", reason="missing_frames", detail="j3 silent 3 cycles", code=7)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not read_events(trail.run_dir)[0]:
        time.sleep(0.005)
    assert read_events(trail.run_dir)[0][0]["reason"] == "missing_frames"
    trail.close()
