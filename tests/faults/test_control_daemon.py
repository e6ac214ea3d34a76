"""The service that talks: the real daemon (``rtdaemon run``, a child process) says its state
changes on stderr and as sd_notify STATUS, answers its control socket, exits 3 when latched.

On a per-process ``virtual`` bus no drive answers: the daemon trips STARTUP_TIMEOUT after 0.5 s.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import stat
import subprocess
import tempfile
from pathlib import Path

from daemonproc import (
    COMMAND_TIMEOUT_S,
    START_TIMEOUT_S,
    daemon_config,
    events_of,
    kill,
    rtdaemon_cmd,
    wait_for,
)

from rtdaemon.cycle.control import request
from rtdaemon.cycle.service import describe_event
from rtdaemon.tools.output import EXIT_CHECK_FAILED, EXIT_LATCHED


def test_collision_line_names_residuals_and_thresholds_of_the_joints_over():
    line = describe_event("collision", 812, {"joints": [2], "link": 2, "link_note": "on link 2",
                                             "residual_nm": [1.0, -7.5, 0.2],
                                             "threshold_nm": [5.0, 6.0, 4.0], "t_s": 0.81})
    assert "cycle 812" in line and "COLLISION" in line and "link 2" in line
    assert "joint 2 residual -7.50 Nm vs threshold 6 Nm" in line and "joint 1" not in line
    assert describe_event("fault", 3, {"code": "DEADLINE_MISS", "while_stopped": True}) is None
    assert describe_event("frames_rejected", 3, {}) is None


def _cli(*args, env):
    return subprocess.run([*rtdaemon_cmd(), *args], capture_output=True, text=True, env=env,
                          timeout=COMMAND_TIMEOUT_S)


def test_status_rearm_garbage_notify_and_exit_code(tmp_path):
    cfg_path, _ = daemon_config(tmp_path)
    audit = tmp_path / "audit"
    audit.mkdir()
    short = Path(tempfile.mkdtemp(prefix="rtd", dir="/tmp"))  # AF_UNIX paths are short
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(short / "notify"))
    notify.setblocking(False)
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path / "state"),
               RUNTIME_DIRECTORY=str(short), NOTIFY_SOCKET=str(short / "notify"),
               PYTHONUNBUFFERED="1")
    env.pop("WATCHDOG_USEC", None)
    sock = short / "dcra7.sock"
    proc = subprocess.Popen([*rtdaemon_cmd(), "run", "--config", str(cfg_path), "--audit-dir",
                             str(audit)], env=env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        run_dir = wait_for(lambda: next((p for p in audit.iterdir() if p.is_dir()), None),
                           START_TIMEOUT_S, "the run directory", proc)
        wait_for(lambda: any(e["event"] == "stop_sent" for e in events_of(run_dir)),
                 START_TIMEOUT_S, "the STARTUP_TIMEOUT trip", proc)
        wait_for(sock.exists, 10, "the control socket", proc)
        assert stat.S_IMODE(sock.stat().st_mode) == 0o660

        st = _cli("status", "--socket", str(sock), "--json", env=env)
        assert st.returncode == 0, st.stderr
        r = json.loads(st.stdout)
        assert r["state"] == "STOPPED" and r["latched"] is True, r
        assert r["last_trip"]["fault"] == "STARTUP_TIMEOUT" and r["trips"] == 1, r
        assert r["cycle"] > 400 and "deadline_misses" in r["counters"]
        text = _cli("status", "--socket", str(sock), env=env)
        assert text.returncode == 0 and "STOPPED (latched)" in text.stdout, text

        ra = _cli("rearm", "--socket", str(sock), env=env)
        assert ra.returncode == EXIT_CHECK_FAILED, (ra.stdout, ra.stderr)
        assert "re-arm refused:" in ra.stdout and len(ra.stdout.strip()) > 20, ra.stdout

        # garbage: error replies, the daemon goes on
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(sock))
            s.sendall(b"\xff\xfe{not json\n")
            reply = json.loads(s.recv(65536).decode())
        assert reply["ok"] is False and reply["error"], reply
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(5)
            s.connect(str(sock))
            s.sendall(b"x" * 10000)  # no newline, over the bound
            reply = json.loads(s.recv(65536).decode())
        assert reply["ok"] is False and "longer" in reply["error"], reply
        assert request(sock, "reboot")["ok"] is False
        assert proc.poll() is None
        assert request(sock, "status")["state"] == "STOPPED"

        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=COMMAND_TIMEOUT_S)
        msgs = []
        while True:
            try:
                msgs.append(notify.recv(65536).decode())
            except BlockingIOError:
                break
    finally:
        kill(proc)
        notify.close()
    assert proc.returncode == EXIT_LATCHED, err
    assert "ended latched" in out
    # the journal lines
    assert "TRIPPED at cycle" in err and "STARTUP_TIMEOUT" in err, err
    assert "re-arm refused" in err and "control socket" in err, err
    assert "shutting down" in err, err
    assert not sock.exists()  # removed at exit
    # STATUS= on each change, not per cycle
    statuses = [m for m in msgs if m.startswith("STATUS=")]
    assert any("STOPPED (latched)" in m and "STARTUP_TIMEOUT" in m for m in statuses), msgs
    assert 2 <= len(statuses) < 20, statuses
    assert any(m.startswith("READY=1") for m in msgs)
    shutil.rmtree(short, ignore_errors=True)
