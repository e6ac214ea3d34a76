"""A disk that refuses writes: said once, nothing torn, every lost row and frame counted."""

import errno
import os
import time

import can
import numpy as np
import pytest

import rtdaemon.audit.trail as trail_mod
from rtdaemon.audit import AuditTrail, read_events, read_frames, read_stream, read_trace
from rtdaemon.audit.records import RecordFile
from rtdaemon.tools.report import build_report, write_report

DT = np.dtype([("cycle", "<u4"), ("x", "<f8")])


class Disk:
    """os.write for files under ``root``: works, or refuses with ENOSPC after writing a part."""

    def __init__(self, monkeypatch, root):
        self.root = str(root)
        self.full = False
        self.partial_once = False  # the first refused write lands half its bytes first
        self.refused = 0
        self._real = os.write
        monkeypatch.setattr(os, "write", self.write)

    def _ours(self, fd):
        try:
            return os.readlink(f"/proc/self/fd/{fd}").startswith(self.root)
        except OSError:
            return False

    def write(self, fd, data):
        if self.full and self._ours(fd):
            if self.partial_once:
                self.partial_once = False
                n = len(memoryview(data)) // 2 + 3  # mid-record
                return self._real(fd, memoryview(data)[:n])  # a short write: the caller goes on
            self.refused += 1
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return self._real(fd, data)


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.005)
    return pred()


def _msg(k):
    return can.Message(
        timestamp=1.7e9 + k * 1e-3,
        arbitration_id=0x100 + k % 50,
        is_extended_id=False,
        data=int(k).to_bytes(4, "little") + b"\xaa" * 4,
        is_rx=True,
        channel=0,
    )


def test_partial_write_leaves_no_torn_record(tmp_path, monkeypatch):
    disk = Disk(monkeypatch, tmp_path)
    f = RecordFile(tmp_path, "s", DT)
    rows = np.zeros(10, DT)
    rows["cycle"] = np.arange(10)
    f.append(rows.tobytes())
    disk.full, disk.partial_once = True, True
    with pytest.raises(OSError) as err:
        f.append(rows.tobytes())  # half of it lands, then ENOSPC: cut back to 10 whole rows
    assert err.value.errno == errno.ENOSPC
    assert f.rows_written == 10 and (tmp_path / "s.bin").stat().st_size == 10 * DT.itemsize
    disk.full = False
    rows["cycle"] += 10
    f.append(rows.tobytes())
    f.close()
    rec, meta = read_stream(tmp_path, "s")
    assert meta["torn_bytes"] == 0 and np.array_equal(rec["cycle"], np.arange(20))


def test_short_writes_are_continued(tmp_path, monkeypatch):
    real = os.write
    monkeypatch.setattr(os, "write", lambda fd, data: real(fd, memoryview(data)[:7]))
    f = RecordFile(tmp_path, "s", DT)
    rows = np.zeros(5, DT)
    rows["cycle"] = np.arange(5)
    f.append(rows.tobytes())
    monkeypatch.setattr(os, "write", real)
    f.close()
    rec, _ = read_stream(tmp_path, "s")
    assert np.array_equal(rec["cycle"], np.arange(5)) and f.rows_written == 5


def test_full_disk_is_said_once_and_losses_are_exact(tmp_path, monkeypatch, capfd, synth):
    monkeypatch.setattr(trail_mod, "_FRAME_QUEUE_MAX", 400)  # frames backlog bound, small
    trail = AuditTrail.create(tmp_path, "full", trace_flush_s=0.02)
    tr = trail.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    s = trail.open_stream("s", DT, period_s=1e-3, capacity_rows=128)
    disk = Disk(monkeypatch, trail.run_dir)
    k_s = k_tr = k_fr = 0

    def produce(n_s, n_tr, n_fr):
        nonlocal k_s, k_tr, k_fr
        for i in range(n_s):
            r = s.next_record()
            r.cycle[0] = k_s
            r.x[0] = 2.0 * k_s
            s.commit()
            k_s += 1
            if i % 32 == 31 and not disk.full:
                time.sleep(0.003)  # the ring is 128 rows: a healthy writer keeps up
        for _ in range(n_tr):
            synth.fill(tr.next_record(), k_tr)
            tr.commit()
            k_tr += 1
        for _ in range(n_fr):
            trail.frame(_msg(k_fr))
            k_fr += 1

    trail.event("start")
    produce(300, 300, 300)
    assert _wait(
        lambda: (
            trail.stats()["frames_written"] == 300
            and trail.stats()["streams"]["s"]["written"] == 300
        )
    )
    capfd.readouterr()

    disk.full, disk.partial_once = True, True
    trail.event("fault", reason="test")  # events.jsonl refuses it too: kept in memory
    for _ in range(10):  # a full disk for ~10 writer ticks, the loop carrying on
        produce(100, 100, 150)
        time.sleep(0.02)
    assert _wait(lambda: {"s", "trace", "frames", "events"} <= set(trail._failing))
    refused = disk.refused
    time.sleep(0.1)
    assert disk.refused > refused  # retried at every tick...
    err = capfd.readouterr().err
    for target in ("s", "trace", "frames", "events"):  # ...but said once per onset
        assert err.count(f"DEGRADED: writing {target} failed") == 1, err

    disk.full = False
    assert _wait(lambda: not trail._failing)
    produce(50, 50, 50)
    assert _wait(lambda: trail.stats()["streams"]["s"]["unwritten_rows"] == 0)
    trail.event("shutdown", cycles=k_tr)
    trail.close()
    assert "recovered: events written again" in capfd.readouterr().err

    events, bad = read_events(trail.run_dir)
    assert bad == 0
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start" and "fault" in kinds and kinds[-2:] == ["shutdown", "audit_closed"]
    degraded = [e for e in events if e["event"] == "audit_degraded"]
    assert sorted(e["target"] for e in degraded) == ["events", "frames", "s", "trace"]
    assert {e["errno"] for e in degraded} == {"ENOSPC"}
    assert {e["target"] for e in events if e["event"] == "audit_recovered"} == {
        "events",
        "frames",
        "s",
        "trace",
    }

    # what is on disk, whole records only, each one intact
    rec_s, meta_s = read_stream(trail.run_dir, "s")
    assert meta_s["torn_bytes"] == 0
    assert np.all(np.diff(rec_s["cycle"].astype(np.int64)) > 0)
    assert np.array_equal(rec_s["x"], 2.0 * rec_s["cycle"])
    trace, meta_t = read_trace(trail.run_dir)
    assert meta_t["torn_bytes"] == 0 and np.all(np.diff(trace["cycle"].astype(np.int64)) > 0)
    frames = read_frames(trail.run_dir)
    fk = frames["data"][:, :4].copy().view("<u4").ravel()
    assert np.all(np.diff(fk.astype(np.int64)) > 0)
    assert np.array_equal(frames["arbitration_id"], 0x100 + fk % 50)
    assert len(rec_s) < k_s and len(frames) < k_fr  # the test did lose something

    for ev in (events[-2]["audit"], events[-1]):  # shutdown's counts, audit_closed's
        st = ev["streams"]
        assert st["s"]["committed"] == k_s and st["s"]["written"] == len(rec_s)
        assert st["s"]["lost_rows"] == k_s - len(rec_s) == st["s"]["dropped_rows"]
        assert st["trace"]["lost_rows"] == k_tr - len(trace)
        assert ev["frames_seen"] == k_fr and ev["frames_written"] == len(frames)
        assert ev["frames_lost"] == k_fr - len(frames) == ev["frames_dropped"]
        assert ev["complete"] is False and ev["degraded_onsets"] == 4

    rep = build_report(trail.run_dir)
    joined = "\n".join(rep.notes)
    assert f"s.bin: {k_s - len(rec_s)} of {k_s} committed rows are not on disk" in joined
    assert f"frames.bin: {k_fr - len(frames)} of {k_fr} frames logged are not in it" in joined
    assert "writing frames failed" in joined
    assert "complete to the crash bound" not in joined
    text = write_report(trail.run_dir)
    assert "audit completeness: INCOMPLETE" in text


def test_clean_run_reports_complete(tmp_path, synth):
    trail = AuditTrail.create(tmp_path, "ok", trace_flush_s=0.05)
    tr = trail.open_trace(synth.JOINTS, synth.THRESHOLDS_NM, 1e-3)
    for k in range(100):
        synth.fill(tr.next_record(), k)
        tr.commit()
        trail.frame(_msg(k))
    trail.event("shutdown", cycles=100)
    trail.close()
    rep = build_report(trail.run_dir)
    assert not rep.notes, rep.notes
    assert rep.audit["complete"] and rep.audit_source == "audit_closed"
    assert "audit completeness: complete" in rep.markdown()
    # frames.blf gone (as after a crash that kept events): the note says what frames.bin holds
    (trail.run_dir / "frames.blf").unlink()
    assert any(
        "frames.bin holds all 100 frames logged" in n for n in build_report(trail.run_dir).notes
    )
