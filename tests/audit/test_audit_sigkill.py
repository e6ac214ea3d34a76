"""SIGKILL mid-run leaves a directory the report reads, short by at most trace_flush_s."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from rtdaemon.audit import read_events, read_frames, read_trace
from rtdaemon.tools.report import build_report, write_report

FLUSH_S = 0.2
# Scheduling slack on a loaded CI box: the writer's tick, its write, and the kill's delivery.
SLACK_S = 0.15

CHILD = r"""
import sys, time
import can, numpy as np
from rtdaemon.audit import AuditTrail
trail = AuditTrail.create(sys.argv[1], "killed", trace_flush_s=float(sys.argv[2]))
tr = trail.open_trace([f"j{i}" for i in range(7)], [15.0] * 7, 1e-3)
trail.event("start", config_hash="x")
period = 1e-3
t_next = time.monotonic()
k = 0
print(trail.run_dir, flush=True)
while True:
    now = time.monotonic()
    rec = tr.next_record()
    rec.cycle[0] = k
    rec.t_sync_s[0] = now  # CLOCK_MONOTONIC: the parent compares with its own
    rec.t_last_frame_s[0] = now + 1e-4
    rec.t_compute_done_s[0] = now + 1.3e-4
    rec.residual_nm[:] = np.sin(k / 100.0)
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


def test_sigkill_loses_at_most_the_flush_period(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(tmp_path), str(FLUSH_S)],
        stdout=subprocess.PIPE,
        text=True,
        env=env,
    )
    try:
        run_dir = Path(proc.stdout.readline().strip())
        time.sleep(1.5)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL

    trace, _ = read_trace(run_dir)
    assert len(trace) > 800
    assert np.array_equal(trace["cycle"], np.arange(len(trace)))  # nothing torn or skipped
    lost_s = t_kill - trace["t_sync_s"][-1]
    assert 0 <= lost_s <= FLUSH_S + SLACK_S, lost_s
    frames = read_frames(run_dir)
    assert 0 <= t_kill - frames["t_s"][-1] <= FLUSH_S + SLACK_S
    assert [e["event"] for e in read_events(run_dir)[0]] == ["start", "collision"]

    rep = build_report(run_dir)
    assert any("no `shutdown` event" in n for n in rep.notes)
    # the BLF is built at close from frames.bin (live BLF writing costs the loop's GIL); a
    # killed run has none, and the report says how to get one
    assert any("frames.blf was not written" in n for n in rep.notes)
    assert rep.n_cycles == len(trace)
    text = write_report(run_dir)
    assert "SYNC sent -> last frame in" in text
    assert (run_dir / "residuals.png").stat().st_size > 1000


NORMAL_EXIT = r"""
import sys
import can
from rtdaemon.audit import AuditTrail
# lossless: this test is about the exit hook, not about a writer outrun by a tight loop
trail = AuditTrail.create(sys.argv[1], "exits", lossless=True)
tr = trail.open_trace(["a", "b"], [1.0, 1.0], 1e-3)
for k in range(10_000):
    tr.next_record().cycle[0] = k
    tr.commit()
    trail.frame(can.Message(timestamp=1.7e9 + k * 1e-3, arbitration_id=0x80, data=[1]))
trail.event("shutdown", cycles=10_000)
print(trail.run_dir, flush=True)
# no close(): the atexit hook must flush everything
"""


def test_normal_exit_without_close_flushes_everything(tmp_path):
    out = subprocess.run(
        [sys.executable, "-c", NORMAL_EXIT, str(tmp_path)],
        check=True,
        capture_output=True,
        text=True,
        timeout=30,
    )
    run_dir = Path(out.stdout.strip())
    trace, _ = read_trace(run_dir)
    assert len(trace) == 10_000
    rep = build_report(run_dir)
    assert not rep.notes, rep.notes
    assert rep.n_frames == 10_000
    kinds = [e["event"] for e in read_events(run_dir)[0]]
    assert kinds == ["shutdown", "audit_closed"]
