"""Run a bash script inside ``unshare -n`` with the veth pair ecat0/ecat1 and nothing else up
(netns_veth.sh): the EtherCAT tests never touch a real interface."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
VETH_SH = HERE / "netns_veth.sh"
PY = sys.executable
CONFIG = ROOT / "config" / "dcra7-ethercat.yaml"
SCENARIOS = ROOT / "config" / "scenarios"


def netns_reason() -> str | None:
    """Why the namespace cannot be made here (None: it can): the bench's own probe."""
    from rtdaemon.tools.bench_profiles import veth_namespace_reason

    return veth_namespace_reason()


def require_netns() -> None:
    reason = netns_reason()
    if reason is not None:
        pytest.skip(reason)


def run_in_netns(
    script: str, tmp_path: Path, timeout_s: float = 240.0
) -> subprocess.CompletedProcess:
    """``script`` (bash) inside a fresh network namespace with ecat0/ecat1 up; $PY is this
    interpreter, $ROOT the checkout, $OUT ``tmp_path``; run from $ROOT."""
    require_netns()
    body = tmp_path / "netns_body.sh"
    body.write_text('set -u\ncd "$ROOT"\n' + script)
    env = dict(os.environ)
    env.update(
        PARENT_NETNS=os.readlink("/proc/self/ns/net"),
        PY=PY,
        ROOT=str(ROOT),
        OUT=str(tmp_path),
        PYTHONPATH=str(ROOT),
    )
    return subprocess.run(
        ["unshare", "-n", "bash", str(VETH_SH), "bash", str(body)],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env=env,
        cwd=ROOT,
    )
