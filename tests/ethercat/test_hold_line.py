"""The simulated EtherCAT line in hold mode (no plant integration per frame, what the rig and a
benchmark of the master's own timing use) against the daemon: it must arm and stay ARMED.

It latched the arm once, during the master's start-up exchanges, before the DAQ's inputs were
mapped, and never refreshed the DAQ's image: the gauges read 0 N m against the gravity load,
and the daemon tripped COLLISION at arming (found by `rtdaemon bench --profiles`, which had
to run the line with its plant instead)."""

from __future__ import annotations

import json

from netns import run_in_netns

SCRIPT = r"""
"$PY" - <<'PY'
import json, os
from pathlib import Path
import numpy as np
from rtdaemon.config import load_config
from rtdaemon.tools.rig import Rig
cfg = load_config(Path("config/dcra7-ethercat.yaml"))
q = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])
with Rig(cfg, hold_q=q, audit=False) as r:
    r.start()
    r.run(300)
    out = {"state": r.loop.state.name, "trips": [t.reason.name for t in r.loop.trips],
           "cycles": r.loop.cycles_run,
           # what a trip said (a failure's message names it)
           "trip_fields": [{"cycle": t.cycle, **t.fields} for t in r.loop.trips]}
Path(os.environ["OUT"], "hold.json").write_text(json.dumps(out, default=str))
PY
"""


def test_the_held_line_arms_and_stays_armed(tmp_path):
    p = run_in_netns(SCRIPT, tmp_path)
    assert p.returncode == 0, p.stdout + p.stderr
    out = json.loads((tmp_path / "hold.json").read_text())
    assert out["trips"] == [] and out["state"] == "ARMED", out
    assert out["cycles"] == 300
