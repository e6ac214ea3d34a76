"""SIGKILL the real daemon: the audit directory stays readable, the next start comes up latched.

``rtdaemon run`` as production starts it (realtime clock, the config's bus), on python-can
``virtual``: virtual buses are per process, so no drive answers; the daemon trips
STARTUP_TIMEOUT after ``faults.startup_frame_timeout_s`` (0.5 s) and keeps cycling latched,
sending STOP every cycle, which is the state a kill is most likely to find it in on a robot
whose drives went away. After about 1.5 s of cycles it is killed with SIGKILL (no handler, no
atexit, no flush). Then:

* ``rtdaemon report DIR`` exits 0 and says the ``shutdown`` event is missing;
* the trace reaches to within ``audit.trace_flush_s`` + slack of the kill, unbroken, and the
  ``start``, ``fault`` and ``stop_sent`` events are there;
* the two persisted safety facts (``$STATE_DIRECTORY/<robot>.running`` and ``.latched``, from
  the STARTUP_TIMEOUT trip) survive the kill, so the next ``rtdaemon run`` with the same config
  comes up latched (``latched_at_start``) and sends STOP every cycle with the latched trip's
  reason; ending cleanly, it clears *running* but keeps *latched*: only a re-arm clears that.

Every wait is bounded; the daemon is killed in a ``finally`` whatever happens.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import numpy as np
from daemonproc import (
    COMMAND_TIMEOUT_S,
    START_TIMEOUT_S,
    daemon_config,
    events_of,
    kill,
    rtdaemon_cmd,
    wait_for,
)

from rtdaemon.audit import read_frames, read_trace
from rtdaemon.tools.output import EXIT_LATCHED

#: cycles to let run after the start event before the kill
RUN_BEFORE_KILL_S = 1.5
#: scheduling slack on a loaded box over trace_flush_s: the writer's tick, its write, the kill's
#: delivery (as tests/audit/test_audit_sigkill.py), plus a host pause
SLACK_S = 0.25


def test_sigkill_daemon_leaves_a_readable_audit_and_a_latched_restart(tmp_path):
    cfg_path, cfg = daemon_config(tmp_path)
    audit = tmp_path / "audit"
    state = tmp_path / "state"
    audit.mkdir()
    marker = state / f"{cfg['robot']['name']}.running"
    latched = state / f"{cfg['robot']['name']}.latched"
    env = dict(os.environ, STATE_DIRECTORY=str(state), PYTHONUNBUFFERED="1")
    flush_s = float(cfg.get("audit", {}).get("trace_flush_s", 0.2))

    proc = subprocess.Popen(
        [*rtdaemon_cmd(), "run", "--config", str(cfg_path), "--audit-dir", str(audit)],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        run_dir = wait_for(
            lambda: next((p for p in audit.iterdir() if p.is_dir()), None),
            START_TIMEOUT_S,
            "the run directory",
            proc,
        )
        start = wait_for(
            lambda: next((e for e in events_of(run_dir) if e["event"] == "start"), None),
            START_TIMEOUT_S,
            "the start event",
            proc,
        )
        assert start["start_latched"] is False
        assert f'"pid": {proc.pid}' in marker.read_text()
        # the start event's t_clock_s is the daemon's monotonic clock (the same as ours)
        t_start = float(start.get("t_clock_s", time.monotonic()))
        time.sleep(max(0.0, t_start + RUN_BEFORE_KILL_S - time.monotonic()))
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        kill(proc)
    assert proc.returncode == -signal.SIGKILL

    # --- what the killed run left
    trace, meta = read_trace(run_dir)
    assert meta["clock"] == "realtime"
    assert len(trace) > 500, len(trace)  # ~1.5 s at 1 kHz, less what a host pause skipped
    cycles = trace["cycle"].astype(np.int64)
    assert np.all(np.diff(cycles) >= 1)  # nothing torn or reordered (skipped cycles may gap)
    lost_s = t_kill - float(trace["t_cycle_s"][-1])
    print(
        f"\n[sigkill] {len(trace)} trace rows; last row {lost_s * 1e3:.0f} ms before the "
        f"kill (bound trace_flush_s {flush_s:g} s + slack {SLACK_S:g} s)"
    )
    # A row may be stamped after t_kill: the signal takes effect when it is delivered, and the
    # writer process (audit.writer auto under the realtime clock) drains every row the loop
    # committed up to then. It cannot be later than the delivery, which the slack bounds.
    assert -SLACK_S <= lost_s <= flush_s + SLACK_S, lost_s
    assert len(read_frames(run_dir)["t_s"]) > 500  # the SYNCs and STOPs it sent

    events = events_of(run_dir)
    kinds = [e["event"] for e in events]
    assert kinds[0] == "start"
    assert "shutdown" not in kinds  # the loop's process never got to say it
    if "writer_pid" in (start.get("audit_writer") or {}):
        # the writer process outlived the kill: it saw the socket close, drained the rings
        # and closed the run, saying the loop was lost (rtdaemon.audit.procwriter)
        assert kinds[-2:] == ["audit_parent_lost", "audit_closed"], kinds
    else:
        assert "audit_closed" not in kinds  # a writer thread dies with its process
    fault = next(e for e in events if e["event"] == "fault")
    assert fault["code"] == "STARTUP_TIMEOUT", fault
    stop = next(e for e in events if e["event"] == "stop_sent")
    assert stop["reason"] == "FRAME_TIMEOUT", stop
    assert (trace["state"][cycles >= fault["cycle"]] == 2).all()  # STOPPED, latched to the end

    rep = subprocess.run(
        [*rtdaemon_cmd(), "report", str(run_dir)],
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
        env=env,
    )
    assert rep.returncode == 0, rep.stderr
    assert "no `shutdown` event" in rep.stdout, rep.stdout
    assert "STARTUP_TIMEOUT" in rep.stdout, rep.stdout
    assert (run_dir / "report.md").exists()

    # --- the facts survived the kill: the next start comes up latched
    assert marker.exists() and latched.exists()
    again = subprocess.run(
        [
            *rtdaemon_cmd(),
            "run",
            "--config",
            str(cfg_path),
            "--audit-dir",
            str(audit),
            "--duration-s",
            "0.3",
        ],
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
        env=env,
        cwd=tmp_path,
    )
    assert again.returncode == EXIT_LATCHED, again.stderr  # it ended latched, as it began
    assert "(started latched)" in again.stdout, again.stdout
    runs = sorted(p for p in audit.iterdir() if p.is_dir() and p != run_dir)
    assert len(runs) == 1, runs
    ev2 = events_of(runs[0])
    kinds2 = [e["event"] for e in ev2]
    assert kinds2[:2] == ["start", "latched_at_start"], kinds2
    assert ev2[0]["start_latched"] is True
    assert ev2[1]["code"] == "LATCHED_AT_START" and "did not end cleanly" in ev2[1]["reason"]
    assert "arm" not in kinds2  # nothing re-arms by itself
    assert "shutdown" in kinds2
    # STOPPED does what STOPPED does: a STOP every cycle, with the latched trip's reason
    frames = read_frames(runs[0])
    trace2, _ = read_trace(runs[0])
    stops = frames[frames["arbitration_id"] == 0x010]
    assert len(stops) >= len(trace2) - 1 > 100, (len(stops), len(trace2))
    assert {int(b) for b in stops["data"][:, 0]} == {3}  # FRAME_TIMEOUT
    assert not marker.exists()  # a clean end clears *running* ...
    assert latched.exists()  # ... but only a re-arm clears the latch
