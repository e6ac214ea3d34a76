"""The EtherCAT rows of the fault matrix, run inside the namespace (tests/ethercat/netns.py):
``python fault_rows.py OUT_DIR ROW...``. Each row is the daemon's loop (lockstep) against the
simulated line in a child process with one injected fault (sim_bus.ecat.network.Faults);
writes OUT_DIR/ROW.json: the trips, the fault events and the profile's counters."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

from rtdaemon.config import load_config, replace
from rtdaemon.tools.rig import Rig
from sim_bus.ecat.network import Faults, LineProcess
from sim_bus.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "dcra7-ethercat.yaml"

#: row -> (faults, cycles before the action, cycles after it, link down between)
ROWS = {
    "wrong_wkc": (["wkc@400:3"], 500, 0, False),
    "safeop": (["safeop@400:5"], 500, 0, False),
    "lost_one": (["lose@400"], 500, 0, False),
    "lost_many": ([f"lose@{400 + k}" for k in range(5)], 500, 0, False),
    "emcy": (["emcy@400:2"], 500, 0, False),
    "link_down": ([], 400, 8, True),
    "quick_stop_not_confirmed": (["noquickstop", "wkc@400:3"], 450, 0, False),
}


def run_row(name: str, out: Path) -> dict:
    faults, before, after, link_down = ROWS[name]
    cfg = load_config(CONFIG)
    cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="lockstep"))
    scenario = load_scenario(ROOT / "config" / "scenarios" / "free_motion.yaml", cfg)
    f = Faults.parse(faults)
    rig = Rig(
        cfg,
        responder=lambda c, _bus: LineProcess(c, scenario, f),
        audit_parent=out,
        run_name=name,
    )
    with rig:
        rig.start()
        rep = rig.loop.fieldbus.start_report
        rig.run(before)
        if link_down:
            subprocess.run(["ip", "link", "set", "ecat1", "down"], check=True)
            rig.run(after)
            subprocess.run(["ip", "link", "set", "ecat1", "up"], check=True)
        counters = rig.loop.fieldbus.counters()
        trips = [
            {"fault": t.fault.name, "reason": t.reason.name, "cycle": t.cycle, "fields": t.fields}
            for t in rig.loop.trips
        ]
        run_dir = rig.trail.run_dir if rig.trail is not None else None
    events = []
    if run_dir is not None:
        for line in (Path(run_dir) / "events.jsonl").read_text().splitlines():
            e = json.loads(line)
            if e.get("event") in ("fault", "start"):
                events.append(e)
    return {
        "start_ok": rep.ok,
        "start_why": rep.why,
        "trips": trips,
        "events": events,
        "counters": counters,
    }


def main(argv: list[str]) -> int:
    out = Path(argv[0])
    for name in argv[1:]:
        res = run_row(name, out)
        (out / f"{name}.json").write_text(json.dumps(res, default=str, indent=1))
        print(name, [t["fault"] for t in res["trips"]], res["counters"], flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
