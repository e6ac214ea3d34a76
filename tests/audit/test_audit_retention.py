"""Retention: the oldest segments beyond the size or age limit go, trip segments (and those
within the margin of a trip) and flight dumps stay, each deletion is an event."""

import json
import time

import can
import pytest

from rtdaemon.audit import AuditTrail, read_events
from rtdaemon.audit.segments import RetentionPolicy, retention_pass, tree_bytes

SEG_BYTES = 100_000


def _make_run(parent, synth, name, cycles, trip_at=None):
    """A closed run of several segments; each segment's wall times are 1 s apart (rewritten
    in the index so the test does not wait)."""
    t = AuditTrail.create(
        parent, name, trace_flush_s=0.05, flight_recorder_cycles=100, segment_max_bytes=SEG_BYTES
    )
    tr = t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(cycles):
        synth.fill(tr.next_record(), k)
        tr.commit()
        t.frame(can.Message(timestamp=k * 1e-3, arbitration_id=0x100, data=[1] * 8))
        if k == trip_at:
            t.dump("collision", k)
        if k % 300 == 299:
            time.sleep(0.06)
    t.close()
    return t.run_dir


def _age(run, t_base):
    """Segment i of ``run`` spans [t_base + i, t_base + i + 1); trips get their segment's time."""
    path = run / "index.json"
    index = json.loads(path.read_text())
    for i, s in enumerate(index["segments"]):
        s["t_start_wall"], s["t_end_wall"] = t_base + i, t_base + i + 1
    for trip in index["trips"]:
        i = next(
            i
            for i, s in enumerate(index["segments"])
            if s["cycle_first"] <= trip["cycle"] <= s["cycle_last"]
        )
        trip["t_wall"] = t_base + i + 0.5
    path.write_text(json.dumps(index))
    return index


def test_size_limit_deletes_the_oldest_and_keeps_trips(tmp_path, synth):
    old = _make_run(tmp_path, synth, "old", 3000, trip_at=1500)
    free = _make_run(tmp_path, synth, "free", 1500)
    t_old = _age(old, 1_000.0)
    _age(free, 2_000.0)
    (trip,) = t_old["trips"]
    trip_seg = trip["segment"]
    assert trip_seg != "."
    before = tree_bytes(tmp_path)
    # a budget a little above what the trip run must keep: the free run and the trip run's
    # unprotected segments go, oldest first; margin 0: only the trip's own segment is kept
    policy = RetentionPolicy(max_bytes=before // 3, max_age_s=1e9, trip_margin_s=0.0)
    done = retention_pass(tmp_path, None, policy, now=3_000.0)
    assert done and all(d.why in ("size", "empty") for d in done)
    gone = [d.what for d in done]
    # oldest first: every deleted segment of "old" before any of "free"
    olds = [i for i, w in enumerate(gone) if w.startswith(old.name)]
    frees = [i for i, w in enumerate(gone) if w.startswith(free.name)]
    assert olds and max(olds) < min(frees or [len(gone)])
    assert (old / trip_seg).is_dir() and (old / trip_seg / "frames.blf").is_file()
    assert (old / trip["dump"]).is_file() and (old / "events.jsonl").is_file()
    assert f"{old.name}/{trip_seg}" not in gone
    assert sum(d.bytes for d in done if d.why == "size") >= before - before // 3 - SEG_BYTES * 3
    index = json.loads((old / "index.json").read_text())
    assert {d["segment"] for d in index["deleted"]} == {d.segment for d in done if d.run_dir == old}


def test_margin_keeps_the_segments_around_a_trip(tmp_path, synth):
    run = _make_run(tmp_path, synth, "trip", 3000, trip_at=1500)
    index = _age(run, 1_000.0)
    segs = [s["dir"] for s in index["segments"]]
    i = segs.index(index["trips"][0]["segment"])
    # everything is past the age limit; a 1.2 s margin keeps the trip's segment and one on
    # either side (1 s apart), nothing else
    policy = RetentionPolicy(max_bytes=1 << 40, max_age_s=10.0, trip_margin_s=1.2)
    done = retention_pass(tmp_path, None, policy, now=5_000.0)
    kept = {s for s in segs if (run / s).is_dir() and s != "."}
    want = {s for s in segs[max(0, i - 1) : i + 2] if s != "."}
    assert kept == want
    assert {d.why for d in done} == {"age"}
    assert not any((run / s).exists() for s in segs if s not in want and s != ".")


def test_a_run_without_trip_whose_segments_all_went_is_removed(tmp_path, synth):
    free = _make_run(tmp_path, synth, "free", 1200)
    _age(free, 1_000.0)
    policy = RetentionPolicy(max_bytes=1 << 40, max_age_s=10.0, trip_margin_s=600.0)
    done = retention_pass(tmp_path, None, policy, now=5_000.0)
    assert not free.exists()
    assert done[-1].what == free.name and done[-1].why == "empty"


def test_old_layout_run_with_a_dump_is_kept(tmp_path, synth):
    run = _make_run(tmp_path, synth, "legacy", 200, trip_at=100)
    (run / "index.json").unlink()  # as a run written before segments existed
    done = retention_pass(tmp_path, None, RetentionPolicy(1 << 20, 1.0, 0.0), now=time.time() + 1e6)
    assert done == [] and (run / "trace.bin").is_file()


def test_the_trail_runs_retention_and_says_what_it_deleted(tmp_path, synth):
    old = _make_run(tmp_path, synth, "old", 1500)
    _age(old, 1_000.0)
    t = AuditTrail.create(
        tmp_path,
        "new",
        trace_flush_s=0.05,
        segment_max_bytes=SEG_BYTES,
        retention=RetentionPolicy(1 << 40, 3600.0, 600.0),
    )
    t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    t.close()
    events, _ = read_events(t.run_dir)
    deleted = [e for e in events if e["event"] == "audit_retention"]
    assert deleted and {e["why"] for e in deleted} == {"age", "empty"}
    assert all(e["bytes"] > 0 and e["what"].startswith(old.name) for e in deleted)
    assert not old.exists() and t.run_dir.exists()


@pytest.mark.parametrize("margin", [0.0])
def test_the_run_being_written_keeps_its_open_segment(tmp_path, synth, margin):
    t = AuditTrail.create(tmp_path, "live", trace_flush_s=0.05, segment_max_bytes=SEG_BYTES)
    tr = t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(100):
        synth.fill(tr.next_record(), k)
        tr.commit()
    time.sleep(0.2)
    retention_pass(
        tmp_path, t.run_dir, RetentionPolicy(1 << 20, 1.0, margin), now=time.time() + 1e6
    )
    assert (t.run_dir / "trace.bin").is_file()
    t.close()


def test_over_budget_with_only_kept_segments_is_said_once(tmp_path, synth, capfd):
    old = _make_run(tmp_path, synth, "trip", 3000, trip_at=1500)
    _age(old, time.time() - 10.0)
    t = AuditTrail.create(
        tmp_path,
        "new",
        trace_flush_s=0.05,
        segment_max_bytes=SEG_BYTES,
        retention=RetentionPolicy(100_000, 1e9, 1e6),
    )  # all near the trip
    tr = t.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(1500):  # a few rollovers: the pass runs again, the warning does not
        synth.fill(tr.next_record(), k)
        tr.commit()
        if k % 300 == 299:
            time.sleep(0.06)
    t.close()
    events, _ = read_events(t.run_dir)
    over = [e for e in events if e["event"] == "audit_retention_over_budget"]
    assert len(over) == 1 and over[0]["max_bytes"] == 100_000 and over[0]["bytes"] > 100_000
    assert "over audit.retention_max_bytes" in capfd.readouterr().err
    assert (old / "index.json").is_file() and any(old.glob("flight_*.npz"))
