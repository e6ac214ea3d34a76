"""A trip's events reach the disk first: before the flight dump, at once, and across SIGKILL."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import can

from rtdaemon.audit import AuditTrail, read_events

CHILD = r"""
import sys, time
import can
from rtdaemon.audit import AuditTrail
# A long flight recorder: the dump (thousands of rows and frames to convert) is the slowest
# thing the writer does; the trip's events must not wait for it.
trail = AuditTrail.create(sys.argv[1], "trip", trace_flush_s=0.2, flight_recorder_cycles=20000,
                          frames_per_cycle=16)
tr = trail.open_trace([f"j{i}" for i in range(7)], [15.0] * 7, 1e-3)
trail.event("start")
for k in range(20000):
    tr.next_record().cycle[0] = k
    tr.commit()
    for j in range(16):
        trail.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x180 + j,
                                data=[k % 256] * 8))
    if k % 64 == 0:
        time.sleep(0)
# the loop's trip, in its order: fault, stop_sent, dump
trail.event("fault", cycle=19999, code="MISSING_FRAMES")
trail.event("stop_sent", cycle=19999, reason="FAULT")
trail.dump("fault", 19999)
print(trail.run_dir, flush=True)
while True:
    time.sleep(0.001)  # the loop goes on cycling
"""


def test_trip_events_survive_sigkill_right_after_the_trip(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        run_dir = Path(proc.stdout.readline().strip())
        time.sleep(0.1)  # well under the writer's work for the dump and the frame backlog
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    kinds = [e["event"] for e in read_events(run_dir)[0]]
    assert "fault" in kinds and "stop_sent" in kinds, kinds
    assert kinds.index("fault") < kinds.index("stop_sent")


def test_events_are_written_before_the_dump(tmp_path, monkeypatch):
    trail = AuditTrail.create(tmp_path, "order", trace_flush_s=0.05, flight_recorder_cycles=50)
    trail.open_trace(["a", "b"], [1.0, 1.0], 1e-3)
    seen = []
    write_one = trail.flight._write_one

    def spy(*args):
        seen.append([e["event"] for e in read_events(trail.run_dir)[0]])
        return write_one(*args)

    monkeypatch.setattr(trail.flight, "_write_one", spy)
    # the order in the other direction too: a dump queued first must still not go first
    trail.dump("collision", 7)
    trail.event("collision", cycle=7, link=2)
    trail.event("stop_sent", cycle=7)
    trail.close()
    assert seen and "collision" in seen[0] and "stop_sent" in seen[0], seen
    kinds = [e["event"] for e in read_events(trail.run_dir)[0]]
    assert kinds.index("stop_sent") < kinds.index("flight_dump")


def test_trip_event_wakes_the_writer(tmp_path):
    # trace_flush_s 2 s: the writer's tick is 50 ms; a trip's event must not wait for it
    trail = AuditTrail.create(tmp_path, "wake", trace_flush_s=2.0)
    try:
        waits = []
        for k in range(5):
            time.sleep(0.013 * (k + 1))  # land anywhere in the tick
            t0 = time.monotonic()
            trail.event("collision", cycle=k)
            while sum(e["event"] == "collision" for e in read_events(trail.run_dir)[0]) <= k:
                time.sleep(0.0005)
            waits.append(time.monotonic() - t0)
        assert sorted(waits)[2] < 0.02, waits  # the median: at once, not at the next tick
    finally:
        trail.close()


def test_urgent_wakes_the_writer(tmp_path):
    trail = AuditTrail.create(tmp_path, "urgent", trace_flush_s=2.0)
    try:
        time.sleep(0.02)
        trail.event("note", text="not a trip event")
        trail.urgent()
        deadline = time.monotonic() + 0.04
        while time.monotonic() < deadline and not read_events(trail.run_dir)[0]:
            time.sleep(0.0005)
        assert read_events(trail.run_dir)[0]
    finally:
        trail.close()


def test_set_writer_priority(tmp_path, monkeypatch):
    trail = AuditTrail.create(tmp_path, "prio")
    try:
        calls = []
        monkeypatch.setattr(
            os,
            "sched_setscheduler",
            lambda tid, policy, param: calls.append((tid, policy, param.sched_priority)),
        )
        got = trail.set_writer_priority(80)
        tid = trail._thread.native_id
        # tried once (so the start event says whether it is granted), then back to normal
        assert calls == [(tid, os.SCHED_FIFO, 70), (tid, os.SCHED_OTHER, 0)]
        assert got == {
            "writer_tid": tid,
            "writer_sched_fifo": 70,
            "writer_boost": "while a trip's events are written",
        }
        assert trail.set_writer_priority(5)["writer_sched_fifo"] == 1  # >= 1, still below
        calls.clear()
        assert "not requested" in trail.set_writer_priority(0)["writer_sched_error"]
        assert "no SCHED_FIFO priority below" in trail.set_writer_priority(1)["writer_sched_error"]
        assert calls == []

        def refuse(*a):
            raise PermissionError(1, "Operation not permitted")

        monkeypatch.setattr(os, "sched_setscheduler", refuse)
        got = trail.set_writer_priority(80)  # not fatal: recorded
        assert got["writer_sched_fifo"] is False
        assert "Operation not permitted" in got["writer_sched_error"]
        assert trail.stats()["writer_sched"] == got
    finally:
        trail.close()


def test_set_writer_priority_for_real(tmp_path):
    """The writer runs at normal priority, is raised to SCHED_FIFO below the loop the moment
    a trip's event is queued (in the caller's cycle, one syscall), and drops back once that
    event is on disk: it never competes with the loop for the CPU the rest of the time."""
    trail = AuditTrail.create(tmp_path, "prio")
    try:
        got = trail.set_writer_priority(30)
        tid = trail._thread.native_id
        if got["writer_sched_fifo"]:
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER
            trail.event("fault", 7, code="TEST")
            boosted = os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority
            # raised at once (unless the writer already wrote it and dropped back)
            assert trail.boosts == 1
            assert boosted == (os.SCHED_FIFO, 20) or not trail._boosted
            assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the caller's thread untouched
            deadline = time.monotonic() + 5
            while (
                trail._boosted or os.sched_getscheduler(tid) != os.SCHED_OTHER
            ) and time.monotonic() < deadline:
                time.sleep(0.005)
            assert os.sched_getscheduler(tid) == os.SCHED_OTHER and trail.boosts == 1
        else:
            assert got["writer_sched_error"]
        trail.frame(can.Message(timestamp=1.7e9, arbitration_id=1))
        trail.event("start", writer=got)
    finally:
        trail.close()
    events = read_events(trail.run_dir)[0]
    assert [e for e in events if e["event"] == "start"][0]["writer"] == got
