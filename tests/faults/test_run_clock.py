"""``rtdaemon run`` is realtime whatever ``cycle.clock`` says, and its audit says so.

The shipped dcra7.yaml says ``clock: lockstep`` (for simulate and demo). Before, ``run`` ran on
the monotonic clock while the loop, the supervisor and the audit read the config's word:
the start event and the trace recorded "lockstep" for a realtime run, and the supervisor
armed after one on-time cycle as it does in simulated time.
"""

from __future__ import annotations

import os
import subprocess

import yaml
from daemonproc import COMMAND_TIMEOUT_S, daemon_config, rtdaemon_cmd

from rtdaemon.audit import read_events, read_trace


def test_run_records_the_realtime_clock_it_runs_on(tmp_path):
    cfg_path, data = daemon_config(tmp_path)
    data["cycle"]["clock"] = "lockstep"  # as shipped
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    audit, state = tmp_path / "audit", tmp_path / "state"
    audit.mkdir()
    state.mkdir()
    out = subprocess.run(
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
        cwd=tmp_path,
        env=dict(os.environ, STATE_DIRECTORY=str(state)),
        capture_output=True,
        text=True,
        timeout=COMMAND_TIMEOUT_S,
    )
    assert out.returncode in (0, 3), out.stderr
    (run_dir,) = [p for p in audit.iterdir() if p.is_dir()]
    events, _ = read_events(run_dir)
    start = next(e for e in events if e.get("event") == "start")
    assert start["clock"] == "realtime"
    _, meta = read_trace(run_dir)
    assert meta["clock"] == "realtime"
