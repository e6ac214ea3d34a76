"""``rtdaemon run`` as a child process, as production starts it: its config, waits, a kill.

Shared by the SIGKILL and the signal tests. The config is the shipped dcra7.yaml on python-can
``virtual`` (per process: no drive answers, so the daemon trips STARTUP_TIMEOUT after 0.5 s unless
stopped first) with the realtime clock.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from rtdaemon.audit import read_events

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "dcra7.yaml"
#: the daemon's start-up (Python, numpy, pinocchio, the URDF) until its start event is on disk
START_TIMEOUT_S = 60.0
#: `rtdaemon report` of a ~2 s run (plots included) and a short second run, each
COMMAND_TIMEOUT_S = 120.0


def rtdaemon_cmd() -> list[str]:
    exe = Path(sys.executable).with_name("rtdaemon")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "rtdaemon.tools.cli"]


def daemon_config(tmp: Path) -> tuple[Path, dict]:
    data = yaml.safe_load(CONFIG.read_text())
    # relative to the config file: make absolute, the copy lives elsewhere
    data["robot"]["urdf"] = str((CONFIG.parent / data["robot"]["urdf"]).resolve())
    data["bus"]["dbc"] = str((CONFIG.parent / data["bus"]["dbc"]).resolve())
    data["bus"]["interface"] = "virtual"
    data["bus"]["channel"] = f"sigkill-{os.getpid()}"
    data["cycle"]["clock"] = "realtime"
    data["audit"]["directory"] = str(tmp / "audit-default")  # unused: --audit-dir is given
    path = tmp / "dcra7.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path, data


def events_of(run_dir: Path) -> list[dict]:
    try:
        return read_events(run_dir)[0]
    except (OSError, ValueError):
        return []


def wait_for(pred, timeout_s: float, what: str, proc: subprocess.Popen | None = None):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        if proc is not None and proc.poll() is not None:
            err = proc.stderr.read() if proc.stderr else ""
            pytest.fail(f"the daemon exited ({proc.returncode}) while waiting for {what}\n{err}")
        time.sleep(0.02)
    pytest.fail(f"timed out after {timeout_s} s waiting for {what}")


def kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
