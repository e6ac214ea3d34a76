"""``python -m sim_bus`` survives any input, cross-process: inside ``unshare -n`` (lo only, a
multicast route on lo) a third process sends raw UDP datagrams python-can cannot unpack to the
group and port the simulator listens on; the simulator counts them, says so on stderr, and
still answers SYNCs (a third node plays a minimal master before and after the garbage).

On today's code before issue 7, the first undecodable datagram ended the simulator with a
``can.CanOperationError`` traceback.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from twoproc import GROUP, HERE, SCENARIO, group_hex, kill_group, netns_reason, write_config

#: garbage datagrams sent (every one makes python-can's recv raise in the simulator)
N_GARBAGE = 300
#: paced: a burst of 300 back-to-back overflows the simulator's socket buffer (about half
#: are dropped by the kernel, as on a real congested host); the point is what reaches it
GARBAGE_PERIOD_S = 0.001
#: bound on the whole namespace run
RUN_TIMEOUT_S = 60.0

SCRIPT = r"""
set -u
"$PY" -m sim_bus --config "$CFG" --scenario "$SCENARIO" --out "$OUT" --duration-s 60 \
    --heartbeat-consumer-s 5 > "$LOG_DIR/sim.out" 2> "$LOG_DIR/sim.err" &
sim=$!
trap 'kill -KILL $sim 2>/dev/null || true' EXIT
# ready: the simulator joined the group (the third node's first SYNCs would queue anyway)
for _ in $(seq 1 400); do grep -qi "$GROUP_HEX" /proc/net/igmp && break; sleep 0.05; done
sleep 0.5
timeout --kill-after=3 30 "$PY" "$HERE/third_node.py" --group "$GROUP" --duration-s 4 \
    --out "$LOG_DIR/third.json" --plan "$PLAN" > "$LOG_DIR/third.out" 2> "$LOG_DIR/third.err"
echo $? > "$LOG_DIR/third.rc"
if kill -0 $sim 2>/dev/null; then echo alive > "$LOG_DIR/sim_alive.txt"; fi
kill -TERM $sim 2>/dev/null
for _ in $(seq 1 200); do kill -0 $sim 2>/dev/null || break; sleep 0.05; done
wait $sim; echo $? > "$LOG_DIR/sim.rc"
"""


@pytest.mark.netns
def test_sim_bus_survives_garbage_datagrams(tmp_path):
    why = netns_reason()
    if why:
        pytest.skip(why)
    logs, out = tmp_path / "logs", tmp_path / "sim"
    logs.mkdir()
    cfg = write_config(
        tmp_path / "dcra7.yaml",
        interface="udp_multicast",
        channel=GROUP,
        audit_dir=tmp_path / "audit",
    )
    plan = [
        {"t": 0.0, "do": "probe", "syncs": 5, "timeout_s": 2.0},
        {"t": 1.0, "do": "garbage", "n": N_GARBAGE, "period_s": GARBAGE_PERIOD_S},
        {"t": 1.5, "do": "probe", "syncs": 30, "first_cycle": 5, "timeout_s": 1.0},
    ]
    env = dict(
        os.environ,
        PY=sys.executable,
        CFG=str(cfg),
        SCENARIO=str(SCENARIO),
        OUT=str(out),
        LOG_DIR=str(logs),
        GROUP=GROUP,
        GROUP_HEX=group_hex(GROUP),
        PARENT_NETNS=os.readlink("/proc/self/ns/net"),
        HERE=str(HERE),
        PLAN=json.dumps(plan),
        PYTHONUNBUFFERED="1",
    )
    proc = subprocess.Popen(
        ["unshare", "-n", "bash", str(HERE / "netns_lo.sh"), "bash", "-c", SCRIPT],
        env=env,
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    try:
        text, _ = proc.communicate(timeout=RUN_TIMEOUT_S)
    finally:
        kill_group(proc)
    detail = text + "".join(
        f"\n--- {p.name}\n{p.read_text(errors='replace')[-3000:]}" for p in sorted(logs.glob("*"))
    )
    assert proc.returncode == 0, detail
    assert "links: lo " in (logs / "netns.txt").read_text()
    third = json.loads((logs / "third.json").read_text())
    before, after = third["probes"]
    assert before == {"syncs": 5, "answered": 5}, detail
    assert third["actions"][1]["sent"] == N_GARBAGE
    # the simulator was alive after the garbage and answered the SYNCs that followed it
    assert (logs / "sim_alive.txt").exists(), "python -m sim_bus died of the garbage\n" + detail
    assert after["answered"] == after["syncs"], detail
    assert (logs / "sim.rc").read_text().strip() == "0", detail
    err = (logs / "sim.err").read_text()
    assert "Traceback" not in err, err
    # one onset, one line, however many datagrams (they came within a second)
    assert err.count("sim_bus: bus recv error") == 1, err
    assert "CanOperationError" in err
    summary = json.loads((out / "sim_summary.json").read_text())
    # every datagram that reached it was counted (the kernel may drop a few under load)
    assert 0.95 * N_GARBAGE <= summary["bus_errors"]["recv"] <= N_GARBAGE, summary
    assert summary["bus_error_onsets"] == 1
    assert summary["cycles"] == 35
    print(
        f"\n[sim survives garbage] {N_GARBAGE} datagrams -> {summary['bus_errors']}; "
        f"SYNCs answered before {before['answered']}/5, after "
        f"{after['answered']}/{after['syncs']}"
    )
