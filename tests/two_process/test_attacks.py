"""Cross-process attacks on the running daemon (issue 7), on udp_multicast inside
``unshare -n`` (lo only): ``python -m sim_bus`` and ``rtdaemon run`` as in test_two_process, and a
third node (third_node.py) that attacks and listens.

What the daemon must do (the loop rewrite): any bus exception is a BUS_ERROR trip and the loop
keeps running and sending STOP; a flood is bounded per cycle (the loop keeps its cycle); a
second producer of the daemon's own heartbeat id 0x77F is a FOREIGN_MASTER; a drive's BOOT_UP
heartbeat while ARMED (the drive rebooted under the daemon) is a DRIVE_FAULT; SIGTERM sends STOP
frames with reason SHUTDOWN, then exits 0; SIGHUP is logged and ignored; after a SIGKILL the
next start comes up latched and SENDS STOP every cycle.

Each test: free_motion (no contact, so nothing but the attack can stop the arm), the noisy_host
timing profile and the shipped integrity bounds, every wait bounded. The assertions read the
daemon's events.jsonl, its exit code, and what the third node heard on the bus.
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path

import pytest
from twoproc import (
    EXIT_LATCHED,
    ROOT,
    expected_daemon_rc,
    logs_text,
    netns_reason,
    pair_run,
    rtdaemon_cmd,
)

from rtdaemon.audit import read_events, read_trace

pytestmark = pytest.mark.netns

FREE_MOTION = ROOT / "config" / "scenarios" / "free_motion.yaml"
#: the daemon's run; attacks start ATTACK_AT_S after its first SYNC, after arming (~0.1 s)
DAEMON_S = 3.0
ATTACK_AT_S = 1.5
#: whole pair.sh run bound (Python start-ups, the run, shutdowns)
RUN_TIMEOUT_S = 40.0


@pytest.fixture(autouse=True)
def _needs_netns():
    why = netns_reason()
    if why:
        pytest.skip(why)
    if rtdaemon_cmd() is None:
        pytest.skip("no rtdaemon console script next to the interpreter")


def attack(
    tmp: Path,
    plan: list[dict],
    *,
    third_s: float = DAEMON_S + 1.0,
    signals: str = "",
    restart_s: float | None = None,
    daemon_s: float = DAEMON_S,
) -> dict:
    env = {
        "THIRD_PLAN": json.dumps(plan),
        "THIRD_DURATION_S": str(third_s),
        "THIRD_RT_PRIORITY": "60",
        "SIM_DURATION_S": "30",
        "SIM_END_GRACE_S": "0.5",
    }
    if signals:
        env["DAEMON_SIGNALS"] = signals
    if restart_s is not None:
        env["DAEMON_RESTART_DURATION_S"] = str(restart_s)
    r = pair_run(
        tmp, duration_s=daemon_s, timeout_s=RUN_TIMEOUT_S, scenario=FREE_MOTION, env_extra=env
    )
    r["detail"] = f"pair.sh rc {r['rc']} timed out {r['timed_out']}\n{r['out']}\n" + logs_text(
        r["logs"]
    )
    assert r["rc"] == 0 and not r["timed_out"], r["detail"]
    third = r["logs"] / "third.json"
    r["third"] = json.loads(third.read_text()) if third.exists() else {}
    r["events"] = []
    for run_dir in r["run_dirs"]:
        events, _ = read_events(run_dir)
        r["events"].append(events)
    assert r["events"], "no audit run directory\n" + r["detail"]
    return r


def faults(events: list[dict], code: str | None = None) -> list[dict]:
    return [e for e in events if e["event"] == "fault" and (code is None or e.get("code") == code)]


def assert_tripped(r: dict, code: str, *, after_s: float = ATTACK_AT_S) -> None:
    """A ``fault`` event with ``code``; the daemon STOPPED (a ``stop_sent``: for this fault, or
    for an earlier trip if the host's timing already stopped it, then the fault is logged
    ``while_stopped``); STOP frames on the bus after the attack, seen by the third node; the
    daemon alive to the end of its run (a shutdown event; exit 3, latched)."""
    events = r["events"][0]
    hit = faults(events, code)
    kinds = [e["event"] for e in events]
    assert hit, (
        f"no fault {code}; faults {sorted({e.get('code') for e in faults(events)})}; "
        f"events {sorted(set(kinds))}\n{r['detail']}"
    )
    i = events.index(hit[0])
    if hit[0].get("while_stopped"):
        assert "stop_sent" in kinds[:i], r["detail"]
    else:
        assert "stop_sent" in kinds[i:], r["detail"]
    assert r["daemon_rc"] == EXIT_LATCHED, r["detail"]  # survived the attack, ended latched
    assert "shutdown" in kinds, r["detail"]
    stops = [s for s in r["third"].get("stops", []) if s["t_s"] >= after_s + 0.2]
    assert stops, "the third node saw no STOP frame after the attack\n" + r["detail"]


def test_garbage_datagrams_are_a_bus_error_and_the_loop_goes_on(tmp_path):
    r = attack(tmp_path, [{"t": ATTACK_AT_S, "do": "garbage", "n": 50, "period_s": 0.001}])
    assert_tripped(r, "BUS_ERROR")
    # the loop kept cycling after the garbage: the trace runs to the end of the run
    trace, meta = read_trace(r["run_dirs"][0])
    period = meta["period_s"]
    assert len(trace) * period > 0.7 * DAEMON_S, (len(trace), r["detail"])


def test_flood_is_bounded_per_cycle(tmp_path):
    """20 kHz of frames for 0.5 s (10000 frames, ~20 per cycle): the loop keeps its cycle."""
    flood_s = 0.5
    r = attack(
        tmp_path,
        [
            {
                "t": ATTACK_AT_S,
                "do": "flood",
                "duration_s": flood_s,
                "rate_hz": 20000,
                "can_id": 0x555,
            }
        ],
    )
    events = r["events"][0]
    # 0, or 3 when the flood tripped it (its shutdown event says latched)
    assert r["daemon_rc"] == expected_daemon_rc(events), r["detail"]
    assert "shutdown" in [e["event"] for e in events], r["detail"]
    flood = next(a for a in r["third"]["actions"] if a["do"] == "flood")
    assert flood["sent"] > 1000, flood  # >= 2 foreign frames per cycle on average
    trace, meta = read_trace(r["run_dirs"][0])
    t = trace["t_sync_s"]
    # cycles traced during the flood window, in the daemon's clock (its first SYNC ~ t 0 of
    # the third node, both started together; generous margins either side)
    t0 = t[0]
    during = ((t - t0) > ATTACK_AT_S) & ((t - t0) < ATTACK_AT_S + flood_s)
    period = meta["period_s"]
    assert during.sum() > 0.5 * flood_s / period, (int(during.sum()), r["detail"])
    gaps = t[1:] - t[:-1]
    assert gaps.max() < 0.25, (float(gaps.max()), r["detail"])
    # whatever the flood tripped, the STOP went out
    if faults(events):
        assert any(e["event"] == "stop_sent" for e in events), r["detail"]


def test_foreign_daemon_heartbeat_is_a_foreign_master(tmp_path):
    r = attack(
        tmp_path,
        [
            {
                "t": ATTACK_AT_S,
                "do": "heartbeat",
                "node": "daemon",
                "state": "OPERATIONAL",
                "count": 20,
                "period_s": 0.01,
            }
        ],
    )
    assert_tripped(r, "FOREIGN_MASTER")


def _tripped_before(events: list[dict], t_attack_wall: float) -> list[str]:
    """What stopped the daemon before the attack (the host's timing on a loaded VM: a fault,
    or a false COLLISION on frames a pause made late): then "while ARMED" does not hold and
    the attack cannot be judged."""
    return [
        str(e.get("reason"))
        for e in events
        if e["event"] == "stop_sent"
        and e.get("reason") != "SHUTDOWN"
        and _epoch(e["ts_wall"]) < t_attack_wall
    ]


def test_drive_boot_up_while_armed_is_a_drive_fault(tmp_path):
    plan = [{"t": ATTACK_AT_S, "do": "heartbeat", "node": 3, "state": "BOOT_UP", "count": 1}]
    for attempt in range(2):  # bounded: a host pause may trip the daemon before the attack
        r = attack(tmp_path / f"a{attempt}", plan)
        events = r["events"][0]
        assert any(e["event"] == "arm" for e in events), "never armed\n" + r["detail"]
        boot = next(a for a in r["third"]["actions"] if a["do"] == "heartbeat")
        before = _tripped_before(events, r["third"]["t0_wall"] + boot["t_s"])
        if not before:
            break
    else:
        pytest.skip(
            f"the daemon tripped on {before} before the attack twice: host too noisy "
            "to judge 'while ARMED'"
        )
    assert_tripped(r, "DRIVE_FAULT")


def _epoch(ts_wall: str) -> float:
    from datetime import datetime

    return datetime.fromisoformat(ts_wall.replace("Z", "+00:00")).timestamp()


def test_sighup_ignored_sigterm_stops_with_shutdown_and_exits_0(tmp_path):
    hup_at, term_at = 0.8, 1.8
    for attempt in range(2):  # bounded: a host pause may trip the daemon before the SIGTERM
        r = attack(
            tmp_path / f"a{attempt}",
            [],
            third_s=DAEMON_S + 0.5,
            signals=f"{hup_at}:HUP {term_at}:TERM",
            daemon_s=DAEMON_S + 2.0,
        )
        sent = dict(
            reversed(line.split()[:2])
            for line in (r["logs"] / "signals.txt").read_text().splitlines()
        )
        assert set(sent) == {"HUP", "TERM"}, r["detail"]
        t_hup, t_term = float(sent["HUP"]), float(sent["TERM"])
        events = r["events"][0]
        # an ARMED daemon at the SIGTERM is what is judged: STOP(SHUTDOWN) from ARMED
        before = _tripped_before(events, t_term)
        if not before:
            break
    else:
        pytest.skip(f"the daemon tripped on {before} before the SIGTERM twice: host too noisy")
    kinds = [e["event"] for e in events]
    assert r["daemon_rc"] == expected_daemon_rc(events) == 0, r["detail"]
    # SIGHUP: logged ...
    assert any("HUP" in json.dumps(e) for e in events), ("SIGHUP not logged", kinds, r["detail"])
    # ... and ignored: the run went on until the SIGTERM (t_hup < t_term by the plan)
    assert t_hup < t_term
    last = max(_epoch(e["ts_wall"]) for e in events)
    assert last >= t_term, ("the run ended before the SIGTERM", kinds, r["detail"])
    trace, meta = read_trace(r["run_dirs"][0])
    # ended by the TERM, well before its --duration-s
    assert len(trace) * meta["period_s"] < DAEMON_S + 1.5, len(trace)
    # SIGTERM: STOP frames with reason SHUTDOWN on the bus, a shutdown event, exit 0
    assert "shutdown" in kinds, r["detail"]
    reasons = [s["reason"] for s in r["third"]["stops"]]
    assert "SHUTDOWN" in reasons, (
        f"STOP reasons on the bus: {sorted(set(reasons))}",
        [e for e in events if "shutdown" in e["event"]],
        r["detail"],
    )
    assert any(e["event"] == "stop_sent" and e.get("reason") == "SHUTDOWN" for e in events), (
        kinds,
        r["detail"],
    )


def test_after_sigkill_the_next_start_is_latched_and_sends_stop_every_cycle(tmp_path):
    kill_at, second_s = 1.5, 2.0
    r = attack(
        tmp_path,
        [],
        third_s=kill_at + 3.0 + second_s,
        signals=f"{kill_at}:KILL",
        restart_s=second_s,
    )
    assert r["daemon2_rc"] == EXIT_LATCHED, r["detail"]  # came up latched, ended latched
    assert len(r["events"]) == 2, r["detail"]
    second = r["events"][1]
    start = next(e for e in second if e["event"] == "start")
    latched = bool(start.get("start_latched")) or any(
        e["event"] == "latched_at_start" for e in second
    )
    assert latched, (start, r["detail"])
    # on the bus: the second daemon's SYNCs (after the restart gap), a STOP after each (the
    # STOP's cycle field names the trip's cycle, so count frames, per SYNC interval)
    syncs = r["third"]["sync_log"]
    times = [t for t, _ in syncs]
    gaps = [b - a for a, b in zip(times, times[1:], strict=False)]
    assert gaps and max(gaps) > 0.3, "no restart gap in the SYNCs heard\n" + r["detail"]
    cut = times[gaps.index(max(gaps)) + 1]
    second_syncs = [t for t in times if t >= cut]
    stop_times = sorted(s["t_s"] for s in r["third"]["stops"] if s["t_s"] >= cut)
    assert len(second_syncs) > 200, (len(second_syncs), r["detail"])
    with_stop = sum(
        1
        for a, b in zip(second_syncs, second_syncs[1:] + [float("inf")], strict=True)
        if bisect.bisect_left(stop_times, a) < bisect.bisect_left(stop_times, b)
    )
    covered = with_stop / len(second_syncs)
    assert covered > 0.9, (f"STOP in {covered:.0%} of the latched start's cycles", r["detail"])
    print(
        f"\n[latched restart] {len(second_syncs)} SYNCs, STOP after {covered:.1%} of them; "
        f"reasons {sorted({s['reason'] for s in r['third']['stops'] if s['t_s'] >= cut})}"
    )
