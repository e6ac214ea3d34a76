"""The systemd units pass `systemd-analyze verify` and keep the properties the README promises."""

import configparser
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNITS = Path(__file__).resolve().parents[2] / "systemd"


def _unit(name):
    parser = configparser.ConfigParser(strict=False, interpolation=None)
    parser.optionxform = str
    parser.read(UNITS / name)
    return parser


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze here")
def test_systemd_analyze_verify(tmp_path):
    # verify checks that ExecStart is executable: point it at this venv's rtdaemon
    exe = Path(sys.executable).parent / "rtdaemon"
    assert exe.exists(), exe
    for name in ("rtdaemon.service", "rtdaemon-can-link.service"):
        text = (UNITS / name).read_text().replace("/opt/rtdaemon/.venv/bin/rtdaemon", str(exe))
        (tmp_path / name).write_text(text)
    proc = subprocess.run(
        [
            "systemd-analyze",
            "verify",
            str(tmp_path / "rtdaemon.service"),
            str(tmp_path / "rtdaemon-can-link.service"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    ours = [line for line in (proc.stdout + proc.stderr).splitlines() if "rtdaemon" in line]
    assert proc.returncode == 0 and not ours, proc.stdout + proc.stderr


def test_service_watchdog_and_realtime_without_root():
    s = _unit("rtdaemon.service")["Service"]
    assert s["Type"] == "notify" and s["WatchdogSec"]
    assert s["User"] != "root" and s["LimitRTPRIO"] and s["LimitMEMLOCK"] == "infinity"
    # nothing that forbids SCHED_FIFO or mlockall
    assert "RestrictRealtime" not in s
    assert "SystemCallFilter" not in s
    assert "AF_CAN" in s["RestrictAddressFamilies"]


def test_link_unit_is_oneshot_before_the_daemon():
    link = _unit("rtdaemon-can-link.service")
    assert link["Service"]["Type"] == "oneshot"
    assert link["Unit"]["Before"] == "rtdaemon.service"
    assert "rtdaemon-can-link.service" in _unit("rtdaemon.service")["Unit"]["Requires"]


def test_the_latch_lives_on_disk_not_on_tmpfs():
    """The safety facts go to $STATE_DIRECTORY (/var/lib/rtdaemon): a power loss keeps them;
    RuntimeDirectory (a tmpfs under /run) would not, so the unit has none."""
    s = _unit("rtdaemon.service")["Service"]
    assert s["StateDirectory"] == "rtdaemon"
    assert "RuntimeDirectory" not in s
    assert s["KillSignal"] == "SIGTERM"
