"""The audit writer in its own process (audit.writer: process): shared rings, parent death,
writer death, a refusing disk, exact loss counts."""

import dataclasses
import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest

from rtdaemon.audit import read_events, read_flight, read_frames, read_stream, read_trace
from rtdaemon.audit.framelog import frame_dtype, messages_to_records
from rtdaemon.audit.proctrail import ProcessAuditTrail
from rtdaemon.audit.records import trace_dtype
from rtdaemon.audit.shmring import FrameRing, SharedRing
from rtdaemon.audit.trail import resolve_writer

JOINTS = [f"j{i + 1}" for i in range(7)]
DT = trace_dtype(len(JOINTS))
FLUSH_S = 0.2
SLACK_S = 0.15


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def _msg(k, **kw):
    return can.Message(
        timestamp=1.7e9 + k * 1e-3,
        arbitration_id=0x100 + k % 50,
        data=int(k).to_bytes(4, "little") + b"\xaa" * 4,
        is_rx=True,
        channel=0,
        **kw,
    )


def _kinds(run_dir):
    return [e["event"] for e in read_events(run_dir)[0]]


@pytest.mark.parametrize("data_bytes", [8, 64])
def test_frame_ring_packs_what_messages_to_records_makes(data_bytes):
    rng = np.random.default_rng(data_bytes)
    msgs = []
    for k in range(400):
        fd = data_bytes == 64 and bool(rng.integers(2))
        n = int(rng.integers(0, 65 if fd else 9))
        msgs.append(
            can.Message(
                timestamp=float(rng.random() * 1e9),
                arbitration_id=int(rng.integers(0, 1 << 29)),
                is_extended_id=bool(rng.integers(2)),
                is_remote_frame=not fd and bool(rng.integers(2)) and n == 0,
                is_error_frame=bool(rng.integers(2)),
                is_fd=fd,
                bitrate_switch=fd and bool(rng.integers(2)),
                error_state_indicator=fd and bool(rng.integers(2)),
                is_rx=bool(rng.integers(2)),
                channel=[None, 0, 3, "vcan1", "can0", 300][k % 6],
                data=rng.integers(0, 256, n).astype(np.uint8).tobytes(),
                check=False,
            )
        )
    dt = frame_dtype(data_bytes)
    ring = SharedRing(dt, 1024)
    fr = FrameRing(ring)
    for m in msgs:
        fr.append(m)
    want = messages_to_records(msgs, dt)
    got = ring.array[: len(msgs)]
    assert got.tobytes() == want.tobytes()
    assert ring.counters[0] == len(msgs)


def test_commit_and_frame_allocate_nothing_after_warmup():
    import gc
    import tracemalloc

    from rtdaemon.audit.shmring import ProducerStream

    tr = ProducerStream("trace", SharedRing(DT, 4096))
    frames = FrameRing(SharedRing(frame_dtype(8), 4096))
    msg = _msg(5)
    r = np.arange(7.0)

    def cycle(k):
        rec = tr.next_record()
        rec.cycle[0] = k
        rec.residual_nm[:] = r
        tr.commit()
        for _ in range(8):
            frames.append(msg)

    for k in range(3000):  # no writer: the rings lap, as they may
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
    assert after - before < 2_000, after - before


def test_everything_reaches_the_files_with_exact_counts(tmp_path):
    trail = ProcessAuditTrail.create(
        tmp_path, "proc", trace_flush_s=0.05, flight_recorder_cycles=100, lossless=True
    )
    tr = trail.open_trace(JOINTS, [1.0] * 7, 1e-3)
    trail.event("start", config_hash="x", arr=np.arange(3.0))
    n = 20_000  # far more than the ring's 4196 rows: lossless waits for the writer
    for k in range(n):
        rec = tr.next_record()
        rec.cycle[0] = k
        rec.residual_nm[:] = k
        tr.commit()
        trail.frame(_msg(k))
        if k == 15_000:
            trail.event("collision", cycle=k, link=3)
            trail.dump("collision", k)
    trail.event("shutdown", cycles=n)
    trail.close()
    run = trail.run_dir
    trace, _ = read_trace(run)
    assert np.array_equal(trace["cycle"], np.arange(n))
    assert np.array_equal(trace["residual_nm"][:, 3], np.arange(n, dtype=np.float32))
    frames = read_frames(run)
    assert len(frames) == n and frames["data"][-1, 0] == (n - 1) % 256
    events, bad = read_events(run)
    assert not bad
    assert [e["event"] for e in events] == [
        "start",
        "collision",
        "flight_dump",
        "shutdown",
        "audit_closed",
    ]
    assert events[0]["arr"] == [0.0, 1.0, 2.0]
    audit = events[3]["audit"]
    assert audit["complete"] and audit["writer"] == "process"
    assert audit["streams"]["trace"] == {
        "committed": n,
        "written": n,
        "dropped_rows": 0,
        "unwritten_rows": 0,
        "lost_rows": 0,
    }
    assert audit["frames_seen"] == audit["frames_written"] == n
    dump = read_flight(run / "flight_15000_collision.npz")
    assert np.array_equal(dump["records"]["cycle"], np.arange(14_901, 15_001))
    assert len(dump["frame_t_s"]) == 1600 and dump["frame_data"][-1, 0] == 15_000 % 256
    assert trail.stats()["complete"]
    assert (run / "frames.blf").exists() and (run / "index.json").exists()


def test_a_lapped_ring_is_counted_exactly(tmp_path):
    trail = ProcessAuditTrail.create(tmp_path, "lap", trace_flush_s=0.2)
    tr = trail.open_stream("s", DT, period_s=1e-3, capacity_rows=64)
    os.kill(trail.writer_pid, signal.SIGSTOP)  # a writer that cannot keep up at all
    try:
        for k in range(10_000):
            tr.next_record().cycle[0] = k
            tr.commit()
    finally:
        os.kill(trail.writer_pid, signal.SIGCONT)
    trail.event("shutdown")
    trail.close()
    trace, _ = read_stream(trail.run_dir, "s")
    st = [e for e in read_events(trail.run_dir)[0] if e["event"] == "shutdown"][0]["audit"]
    s = st["streams"]["s"]
    assert s["committed"] == 10_000 and s["written"] == len(trace) < 10_000
    assert s["lost_rows"] == s["dropped_rows"] == 10_000 - len(trace)
    # what is on disk is whole and in order: the newest rows the ring still held
    assert np.all(np.diff(trace["cycle"].astype(np.int64)) == 1)


def test_a_full_socket_loses_events_counted_never_blocks(tmp_path):
    trail = ProcessAuditTrail.create(tmp_path, "evfull", trace_flush_s=0.05)
    os.kill(trail.writer_pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        for k in range(20_000):
            trail.event("contact", cycle=k, pad="x" * 200)
        dt = time.monotonic() - t0
        t0 = time.monotonic()
        live = trail.stats()  # the loop may ask: it must not wait for a stopped writer
        dt_stats = time.monotonic() - t0
    finally:
        os.kill(trail.writer_pid, signal.SIGCONT)
    assert dt_stats < 0.5 and not live["complete"]
    assert live["events_lost"] + live["events_unwritten"] + live["events_written"] >= 20_000
    trail.close()
    assert dt < 5.0  # 20 000 sends into a stopped reader: none waited
    events = [e for e in read_events(trail.run_dir)[0] if e["event"] == "contact"]
    final = trail.stats()
    assert 0 < len(events) < 20_000
    assert final["events_lost"] == 20_000 - len(events)
    # the ones that made it are in order, none torn
    cycles = [e["cycle"] for e in events]
    assert cycles == sorted(cycles)


CHILD = r"""
import sys, time
import can, numpy as np
from rtdaemon.audit.proctrail import ProcessAuditTrail
from rtdaemon.audit.records import trace_dtype
trail = ProcessAuditTrail.create(sys.argv[1], "killed", trace_flush_s=float(sys.argv[2]))
tr = trail.open_trace([f"j{i}" for i in range(7)], [15.0] * 7, 1e-3)
trail.event("start", config_hash="x")
period = 1e-3
t_next = time.monotonic()
k = 0
print(trail.run_dir, trail.writer_pid, flush=True)
while True:
    now = time.monotonic()
    rec = tr.next_record()
    rec.cycle[0] = k
    rec.t_sync_s[0] = now
    tr.commit()
    trail.frame(can.Message(timestamp=now, arbitration_id=0x80, data=[k % 256] * 8))
    if k == 500:
        trail.event("collision", cycle=k, link=3)
    k += 1
    t_next += period
    d = t_next - time.monotonic()
    if d > 0:
        time.sleep(d)
"""


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie is dead too (its parent, the killed daemon, is gone: init reaps it)
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def test_sigkill_of_the_daemon_the_writer_drains_everything_and_exits(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(FLUSH_S)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        line = proc.stdout.readline().split()
        run_dir, writer_pid = Path(line[0]), int(line[1])
        time.sleep(1.5)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert _wait(lambda: not _alive(writer_pid), 30.0), "the writer outlived its daemon"
    trace, _ = read_trace(run_dir)
    assert len(trace) > 800
    assert np.array_equal(trace["cycle"], np.arange(len(trace)))
    # the thread writer's bound is trace_flush_s; the writer process drains to the kill
    lost_s = t_kill - trace["t_sync_s"][-1]
    assert 0 <= lost_s <= FLUSH_S + SLACK_S, lost_s
    frames = read_frames(run_dir)
    assert len(frames) == len(trace)  # one frame per cycle, every one drained
    kinds = _kinds(run_dir)
    assert kinds == ["start", "collision", "audit_parent_lost", "audit_closed"], kinds
    closed = read_events(run_dir)[0][-1]
    assert closed["streams"]["trace"]["lost_rows"] == 0 and closed["frames_lost"] == 0
    assert (run_dir / "frames.blf").exists()


def test_sigkill_of_the_writer_the_loop_goes_on_and_counts_the_loss(tmp_path):
    trail = ProcessAuditTrail.create(tmp_path, "wkill", trace_flush_s=0.05, lossless=True)
    tr = trail.open_stream("s", DT, period_s=1e-3, capacity_rows=512)
    for k in range(1000):
        tr.next_record().cycle[0] = k
        tr.commit()
        trail.frame(_msg(k))
    assert _wait(lambda: trail.stats()["streams"]["s"]["written"] == 1000)
    os.kill(trail.writer_pid, signal.SIGKILL)
    t0 = time.monotonic()
    for k in range(1000, 6000):  # lossless, a ring of 512: a live writer would be waited for
        tr.next_record().cycle[0] = k
        tr.commit()
        trail.frame(_msg(k))
    assert time.monotonic() - t0 < 5.0
    trail.event("shutdown", cycles=6000)
    trail.close()
    run = trail.run_dir
    trace, _ = read_stream(run, "s")
    frames = read_frames(run)
    assert np.array_equal(trace["cycle"], np.arange(len(trace))) and len(trace) >= 1000
    events = read_events(run)[0]
    kinds = [e["event"] for e in events]
    assert kinds == ["audit_degraded", "shutdown", "audit_closed"], kinds
    assert events[0]["target"] == "writer" and events[0]["restarted"] is False
    audit = events[1]["audit"]
    s = audit["streams"]["s"]
    assert s["committed"] == 6000 and s["written"] == len(trace)
    assert s["lost_rows"] == 6000 - len(trace)
    assert audit["frames_seen"] == 6000 and audit["frames_written"] == len(frames)
    assert audit["frames_lost"] == 6000 - len(frames)
    assert audit["degraded_now"] == ["writer"] and not audit["complete"]
    assert events[2]["streams"]["s"]["lost_rows"] == 6000 - len(trace)


def test_a_refusing_disk_in_the_writer_process_is_said_and_counted(tmp_path):
    trail = ProcessAuditTrail.create(tmp_path, "efbig", trace_flush_s=0.05)
    tr = trail.open_stream("s", DT, period_s=1e-3, capacity_rows=300)
    isz = tr.dtype.itemsize
    limit = 1000 * isz + isz // 2  # s.bin stops mid-record after 1000 rows
    resource.prlimit(trail.writer_pid, resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    k = 0
    while k < 2000:  # ~1 kHz: the limit is hit at 1000, then the 300-row ring is lapped
        tr.next_record().cycle[0] = k
        tr.commit()
        k += 1
        time.sleep(0.0005)
    assert _wait(lambda: "audit_degraded" in _kinds(trail.run_dir))
    resource.prlimit(trail.writer_pid, resource.RLIMIT_FSIZE, (-1, -1))
    for _ in range(200):
        tr.next_record().cycle[0] = k
        tr.commit()
        k += 1
        time.sleep(0.001)
    assert _wait(lambda: "audit_recovered" in _kinds(trail.run_dir))
    trail.event("shutdown", cycles=k)
    trail.close()
    trace, meta = read_stream(trail.run_dir, "s")
    assert meta["torn_bytes"] == 0  # the short write was cut back
    cyc = trace["cycle"].astype(np.int64)
    gaps = np.flatnonzero(np.diff(cyc) != 1)
    # whole batches up to the limit, one gap while the disk refused, then every row to the end
    assert cyc[0] == 0 and len(gaps) == 1 and cyc[gaps[0]] < 1000 and cyc[-1] == k - 1
    events = read_events(trail.run_dir)[0]
    deg = [e for e in events if e["event"] == "audit_degraded"]
    assert len(deg) == 1 and deg[0]["target"] == "s" and deg[0]["errno"] == "EFBIG"
    audit = [e for e in events if e["event"] == "shutdown"][0]["audit"]
    s = audit["streams"]["s"]
    assert s["committed"] == k and s["written"] == len(trace) < k
    assert s["lost_rows"] == k - len(trace) == s["dropped_rows"]


CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def _config(tmp_path, audit):
    import yaml

    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    data["robot"]["urdf"] = str(CONFIG_DIR / data["robot"]["urdf"])
    data["bus"]["dbc"] = str(CONFIG_DIR / data["bus"]["dbc"])
    data["audit"] = {**data.get("audit", {}), **audit}
    path = tmp_path / "c.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def test_audit_writer_is_chosen_in_the_config(tmp_path):
    from rtdaemon.audit import AuditTrail
    from rtdaemon.config import ConfigError, load_config, replace

    with pytest.raises(ConfigError) as info:
        load_config(_config(tmp_path, {"writer": "fork"}))
    assert info.value.key == "audit.writer"
    default = load_config(_config(tmp_path, {}))
    assert default.audit.writer == "auto"
    # auto: a process under the realtime clock (no second thread at the loop's GIL), a thread
    # in lockstep; an explicit choice wins over the clock
    assert resolve_writer(default) == ("process" if default.cycle.clock == "realtime" else "thread")
    for clock, kind in (("realtime", "process"), ("lockstep", "thread")):
        c = replace(default, cycle=dataclasses.replace(default.cycle, clock=clock))
        assert resolve_writer(c) == kind
        assert resolve_writer(c, "thread") == "thread"
        explicit = replace(c, audit=dataclasses.replace(c.audit, writer="thread"))
        assert resolve_writer(explicit) == "thread"
    cfg = load_config(_config(tmp_path, {"writer": "process"}))
    trail = AuditTrail.from_config(cfg, parent_dir=tmp_path / "runs")
    try:
        assert isinstance(trail, ProcessAuditTrail) and trail.trace is not None
        assert read_trace(trail.run_dir)[1]["robot"] == cfg.robot.name
    finally:
        trail.close()
    thread = AuditTrail.from_config(cfg, parent_dir=tmp_path / "runs", writer="thread")
    thread.close()
    assert type(thread) is AuditTrail


def test_the_writer_process_is_raised_for_a_trip_and_drops_back(tmp_path):
    trail = ProcessAuditTrail.create(tmp_path, "prio")
    try:
        got = trail.set_writer_priority(30)
        assert got["writer_pid"] == trail.writer_pid
        tids = [trail._writer_tid, trail._reader_tid]
        assert got["writer_sched_fifo"] == 20, got  # root on this box: granted
        assert all(os.sched_getscheduler(t) == os.SCHED_OTHER for t in tids)
        trail.event("fault", 7, code="TEST")
        assert trail.boosts == 1
        assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the caller's thread untouched
        # back to normal once the event is on disk
        assert _wait(
            lambda: (
                "fault" in _kinds(trail.run_dir)
                and all(os.sched_getscheduler(t) == os.SCHED_OTHER for t in tids)
            ),
            5.0,
        )
        trail.event("collision", 8)
        assert trail.boosts == 2
    finally:
        trail.close()
    assert trail.stats()["writer_sched"]["writer_sched_fifo"] == 20


def test_segments_roll_over_in_the_writer_process(tmp_path):
    from rtdaemon.audit import open_run

    trail = ProcessAuditTrail.create(
        tmp_path, "seg", trace_flush_s=0.05, segment_max_bytes=1 << 16, lossless=True
    )
    tr = trail.open_trace(JOINTS, [1.0] * 7, 1e-3)
    n = 6000
    for k in range(n):
        tr.next_record().cycle[0] = k
        tr.commit()
        trail.frame(_msg(k))
        if k % 500 == 499:
            time.sleep(0.06)  # let the writer tick and roll over mid-run
    trail.event("shutdown", cycles=n)
    trail.close()
    run = trail.run_dir
    segs = sorted((run / "segments").iterdir())
    assert len(segs) >= 2 and all((s / "frames.blf").exists() for s in segs)
    kinds = _kinds(run)
    assert kinds.count("audit_segment") == len(segs)
    reader = open_run(run)
    assert np.array_equal(reader.trace()[0]["cycle"], np.arange(n))
    assert len(reader.frames()) == n
    audit = [e for e in read_events(run)[0] if e["event"] == "shutdown"][0]["audit"]
    assert audit["complete"] and audit["segments_closed"] == len(segs)


def test_a_writer_that_cannot_start_is_an_audit_error(tmp_path, monkeypatch):
    from rtdaemon.audit import AuditError

    monkeypatch.setattr(sys, "executable", "/bin/false")
    with pytest.raises(AuditError) as info:
        ProcessAuditTrail.create(tmp_path, "nostart", start_timeout_s=10.0)
    assert "the writer process did not start" in str(info.value)


def test_the_writer_process_does_not_inherit_the_loops_sched_fifo(tmp_path):
    before = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
    except PermissionError:
        pytest.skip("SCHED_FIFO not permitted here")
    try:
        trail = ProcessAuditTrail.create(tmp_path, "fifo")
    finally:
        os.sched_setscheduler(0, before[0], before[1])
    try:
        assert os.sched_getscheduler(trail.writer_pid) == os.SCHED_OTHER
        assert os.sched_getscheduler(trail._writer_tid) == os.SCHED_OTHER
    finally:
        trail.close()
