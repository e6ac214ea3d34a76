"""Signals to the real daemon (``rtdaemon run``, realtime clock, a child process).

* SIGHUP is logged (``signal_ignored``) and otherwise ignored: the daemon keeps cycling.
* SIGTERM sends STOP with reason SHUTDOWN for a bounded few cycles, writes the ``shutdown``
  event and exits 0; a clean stop before any trip leaves neither safety fact, so the next start
  is not latched.
* SIGTERM after a trip keeps the latch: the next start comes up latched, and a SIGTERM to that
  one (clean) still keeps it; only a granted re-arm clears it. A run that ends latched exits 3
  (EXIT_LATCHED), a clean stop with nothing latched 0.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

from daemonproc import (
    COMMAND_TIMEOUT_S,
    START_TIMEOUT_S,
    daemon_config,
    events_of,
    kill,
    rtdaemon_cmd,
    wait_for,
)

from drivers import StopReason
from rtdaemon.audit import read_frames
from rtdaemon.tools.output import EXIT_LATCHED


def _setup(tmp_path):
    """The daemon's config, its audit parent, its state directory and environment."""
    cfg_path, _ = daemon_config(tmp_path)
    audit = tmp_path / "audit"
    audit.mkdir()
    state = tmp_path / "state"
    return (
        cfg_path,
        audit,
        state,
        dict(os.environ, STATE_DIRECTORY=str(state), PYTHONUNBUFFERED="1"),
    )


def _start(cfg_path, audit, env, cwd):
    return subprocess.Popen(
        [*rtdaemon_cmd(), "run", "--config", str(cfg_path), "--audit-dir", str(audit)],
        env=env,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _run_dir(audit, proc, known=()):
    return wait_for(
        lambda: next((p for p in sorted(audit.iterdir()) if p.is_dir() and p not in known), None),
        START_TIMEOUT_S,
        "the run directory",
        proc,
    )


def _stop_reasons(run_dir):
    frames = read_frames(run_dir)
    return [int(b) for b in frames["data"][frames["arbitration_id"] == 0x010][:, 0]]


def test_sighup_is_ignored_and_sigterm_sends_stop_shutdown_and_exits_0(tmp_path):
    cfg_path, audit, state, env = _setup(tmp_path)
    proc = _start(cfg_path, audit, env, tmp_path)
    try:
        run_dir = _run_dir(audit, proc)
        wait_for(
            lambda: any(e["event"] == "start" for e in events_of(run_dir)),
            START_TIMEOUT_S,
            "the start event",
            proc,
        )
        proc.send_signal(signal.SIGHUP)
        wait_for(
            lambda: any(e["event"] == "signal_ignored" for e in events_of(run_dir)),
            10,
            "the signal_ignored event",
            proc,
        )
        time.sleep(0.05)
        assert proc.poll() is None  # SIGHUP's default action would have killed it
        # before the start-up timeout (0.5 s) trips: a clean stop from STARTING
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=COMMAND_TIMEOUT_S)
    finally:
        kill(proc)
    assert proc.returncode == 0, err
    events = events_of(run_dir)
    kinds = [e["event"] for e in events]
    assert "shutdown_stop" in kinds and "shutdown_stop_done" in kinds and "shutdown" in kinds
    # A host pause on a loaded machine may log DEADLINE_MISS while STARTING (timing delays the
    # arming there, it trips nothing); any other fault is one the signals caused. The STOP
    # reasons below say that nothing but the shutdown stopped the arm.
    faults = [e for e in events if e["event"] == "fault"]
    assert all(e.get("code") == "DEADLINE_MISS" for e in faults), faults
    reasons = _stop_reasons(run_dir)
    assert reasons and set(reasons) == {int(StopReason.SHUTDOWN)}
    assert 3 <= len(reasons) <= 60  # a bounded few cycles (<= 50 ms at 1 kHz)
    # a clean stop with nothing latched leaves neither fact
    assert not (state / "dcra7.running").exists() and not (state / "dcra7.latched").exists()


def test_the_latch_survives_sigterm_and_a_clean_restart(tmp_path):
    cfg_path, audit, state, env = _setup(tmp_path)
    runs = []
    for k in range(3):
        proc = _start(cfg_path, audit, env, tmp_path)
        try:
            run_dir = _run_dir(audit, proc, runs)
            runs.append(run_dir)
            kind = "stop_sent" if k == 0 else "latched_at_start"
            # run 0: let it trip STARTUP_TIMEOUT (no drive on a per-process virtual bus)
            wait_for(
                lambda d=run_dir, kind=kind: any(e["event"] == kind for e in events_of(d)),
                START_TIMEOUT_S,
                kind,
                proc,
            )
            if k:
                time.sleep(0.3)
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=COMMAND_TIMEOUT_S)
        finally:
            kill(proc)
        assert proc.returncode == EXIT_LATCHED, err
        assert (state / "dcra7.latched").exists() and not (state / "dcra7.running").exists()
        events = events_of(run_dir)
        kinds = [e["event"] for e in events]
        assert "arm" not in kinds
        if k:
            hit = next(e for e in events if e["event"] == "latched_at_start")
            assert "latched by a trip (FRAME_TIMEOUT, STARTUP_TIMEOUT)" in hit["reason"]
            # STOPPED sends STOP every cycle, with the latched trip's reason, to the end
            assert set(_stop_reasons(run_dir)) == {int(StopReason.FRAME_TIMEOUT)}
            shutdown = next(e for e in events if e["event"] == "shutdown")
            assert shutdown["state"] == "STOPPED" and shutdown["trips"] == 1
            assert shutdown["latched"] is True
