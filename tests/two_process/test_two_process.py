"""The simulator and the daemon as two processes on a cross-process bus (README, "Two processes").

``python -m sim_bus`` is started first (it answers SYNCs as they come; its plant time starts at
the first SYNC), then ``rtdaemon run`` on the realtime clock; the daemon must see the
``impact_fast`` contact and its STOP must reach the simulated drives.

* ``vcan0`` (python-can ``socketcan``) where the kernel has SocketCAN;
* otherwise python-can ``udp_multicast`` inside a fresh network namespace (``unshare -n``)
  whose only interface is ``lo``, with a multicast route on ``lo``: nothing can leave the
  machine. ``pair.sh`` checks that before it starts anything.

Both runs go through ``pair.sh`` (the processes, bounded waits, exit codes); this module
writes the configs, checks what came out, and kills the process group in a ``finally``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from twoproc import (
    EXIT_LATCHED,
    GROUP,
    RIG_PERIOD_CIA402_S,
    RIG_PERIOD_S,
    SCENARIO,
    exit_codes,
    group_hex,
    launch_pair,
    logs_text,
    netns_reason,
    sim_cost_per_sync_s,
    write_config,
)

from rtdaemon.audit import read_events, read_trace
from rtdaemon.config import FAULT_PROFILES
from rtdaemon.tools.report import build_report

#: `rtdaemon run --duration-s`: longer than the scenario's 1.5 s of plant time plus the
#: simulator's start-up (SYNCs sent before it listens are lost; building the as-built arm takes
#: over a second on a slow day), so the simulator ends by itself after its last SYNC
#: (1.5 s / RIG_PERIOD_S)
DAEMON_DURATION_S = 4.0
#: the whole pair.sh run (two Python start-ups, 4 s of run, shutdowns)
PAIR_TIMEOUT_S = 45.0
#: SCHED_FIFO priority of the simulator (the daemon asks for cycle.rt_priority, 80); see pair.sh
SIM_RT_PRIORITY = 70
# Test config only, like `faults.profile: noisy_host`: the drives' heartbeat consumer time.
# Shipped 30 ms; host pauses of 50-100 ms happen on this VM and would brake the arm before the
# contact (the drives doing their job), so the test gives the daemon 0.5 s.
SIM_HEARTBEAT_CONSUMER_S = 0.5
SCENARIO_ONSET_S = 0.87  # impact_fast: contact at ~0.87 s of plant time


# --------------------------------------------------------------------------- helpers


def _rtdaemon_cmd() -> str:
    exe = Path(sys.executable).with_name("rtdaemon")
    if not exe.exists():
        pytest.skip(f"no rtdaemon console script next to {sys.executable}")
    return str(exe)


def run_pair(
    tmp: Path, *, interface: str, channel: str, netns: bool, base: Path | None = None
) -> dict:
    audit = tmp / "audit"
    sim_out = tmp / "sim"
    logs = tmp / "logs"
    for d in (audit, sim_out, logs):
        d.mkdir(parents=True)
    extra = (
        {}
        if base is None
        else {
            "base": base,
            "drive_consumer_s": SIM_HEARTBEAT_CONSUMER_S,
            "period_s": RIG_PERIOD_CIA402_S if "cia402" in base.name else RIG_PERIOD_S,
        }
    )
    cfg = write_config(
        tmp / "dcra7.yaml", interface=interface, channel=channel, audit_dir=audit, **extra
    )
    env = dict(os.environ)
    env.update(
        PY=sys.executable,
        RTDAEMON=_rtdaemon_cmd(),
        SIM_CFG=str(cfg),
        DAEMON_CFG=str(cfg),
        SCENARIO=str(SCENARIO),
        SIM_OUT=str(sim_out),
        AUDIT_DIR=str(audit),
        DURATION_S=str(DAEMON_DURATION_S),
        LOG_DIR=str(logs),
        NETNS="1" if netns else "0",
        PYTHONUNBUFFERED="1",
        SIM_RT_PRIORITY=str(SIM_RT_PRIORITY),
        SIM_HEARTBEAT_CONSUMER_S=str(SIM_HEARTBEAT_CONSUMER_S),
    )
    if netns:
        env.update(
            GROUP=channel,
            PARENT_NETNS=os.readlink("/proc/self/ns/net"),
            GROUP_HEX=group_hex(channel),
        )
    r = launch_pair(env, tmp, netns=netns, timeout_s=PAIR_TIMEOUT_S)
    if r["timed_out"]:
        pytest.fail(f"the two-process run did not end within {PAIR_TIMEOUT_S} s\n" + _logs(logs))
    return {
        **r,
        **exit_codes(logs),
        "logs": logs,
        "audit": audit,
        "sim_out": sim_out,
        "cfg": cfg,
    }


_logs = logs_text


def check_run(r: dict) -> None:
    """What both variants assert: COLLISION STOP naming link 1, reached the drives, brake."""
    detail = f"pair.sh rc {r['rc']}\n{r['out']}\n{_logs(r['logs'])}"
    assert r["rc"] == 0, detail
    assert r["sim_rc"] == 0, detail
    # STOPPED by the COLLISION to the end of its run: it exits latched
    assert r["daemon_rc"] == EXIT_LATCHED, detail

    runs = sorted(p for p in r["audit"].iterdir() if p.is_dir())
    assert len(runs) == 1, f"expected one run directory in {r['audit']}: {runs}\n{detail}"
    run_dir = runs[0]
    events, bad = read_events(run_dir)
    assert bad == 0
    kinds = [e["event"] for e in events]
    # Faults the daemon logs while already STOPPED after the COLLISION (the simulator ends its
    # scenario at its last SYNC, the daemon's run goes on: FRAME_MISSING) are not trips.
    faults = [e for e in events if e["event"] == "fault" and not e.get("while_stopped")]
    own_sync = any(f.get("code") == "FOREIGN_MASTER" for f in faults)
    assert not faults, (
        "the daemon took its own SYNC, looped back by udp_multicast (IP_MULTICAST_LOOP), for "
        "another master's: the bus must drop its own echoes"
        if own_sync
        else "",
        faults,
    )
    coll = [e for e in events if e["event"] == "collision"]
    stops = [e for e in events if e["event"] == "stop_sent"]
    assert coll and stops, f"no collision / stop_sent event: {kinds}\n{detail}"
    assert kinds.index("collision") < kinds.index("stop_sent")
    c, s = coll[0], stops[0]
    assert c["link"] == 1, c
    assert s["reason"] == "COLLISION", s
    assert s["cycle"] == c["cycle"]
    assert s["joint_mask"] & 1, s  # J1 crossed its threshold
    assert kinds[-1] in ("shutdown", "audit_closed")

    summary = json.loads((r["sim_out"] / "sim_summary.json").read_text())
    onset = summary["contact_onset_s"]
    assert onset is not None and abs(onset - SCENARIO_ONSET_S) < 0.05, summary
    assert summary["truth_link"] == 1, summary
    assert summary["stops_received"] >= 1, summary
    assert summary["stop_received_s"] is not None and summary["stop_received_s"] > onset
    assert summary["brake_applied_s"] is not None and summary["brake_applied_s"] > onset
    assert summary["brake_applied_s"] >= summary["stop_received_s"]
    invalid = dict(summary["invalid_frames"])
    # A stop SRDO pair split by a host pause once the arm already braked on the STOP (the
    # daemon keeps sending STOP every cycle) is the drives' safety check doing its work on a
    # noisy VM, not a bad frame from the daemon: it is allowed only after the brake.
    if invalid.pop("srdo_invalid", 0):
        first = summary["cia402"]["srdo_invalid_first_s"]
        assert first is not None and first >= summary["brake_applied_s"], summary
    assert not invalid, summary
    # the drives braked on the daemon's STOP, not on their own (heartbeat or SYNC loss)
    assert summary.get("brake_reason", "stop") == "stop", summary

    # The simulator ran its whole scenario: one SYNC answered per plant period.
    trace, meta = read_trace(run_dir)
    period = meta["period_s"]
    assert summary["cycles"] == round(1.5 / period), summary

    # Detection delay in plant time (host pauses stretch wall time, not plant time). The
    # daemon sent its first STOP in the collision cycle k right after deciding; the simulator
    # reads it after SYNC k, i.e. at the plant time that SYNC advanced to
    # (``stop_received_s``); the frames the daemon decided on were sampled at SYNC k, one
    # period earlier. The onset is the end state of the step the contact began in.
    cycles = trace["cycle"].astype(int)
    stop_at_drive_ms = (summary["stop_received_s"] - onset) * 1e3
    delay_ms = stop_at_drive_ms - period * 1e3
    # The tight bound (the scenario's 60 ms) is asserted in lockstep (tests/test_demo.py). Here
    # two realtime processes share 2 cores with host pauses: SYNCs the simulator answers too
    # late leave cycles without fresh frames, during which the observers hold. 250 ms still
    # proves the detection, not a later fault, stopped the arm.
    assert 0 < delay_ms < 250.0, delay_ms
    # SYNC accounting: every traced cycle sent one SYNC; the simulator counts the ones it
    # answered up to the first STOP (plant time / period). More sent than answered means lost
    # or late SYNCs (the simulator falling behind the realtime cycle).
    idx = int(cycles.searchsorted(c["cycle"]))
    answered = int(round(summary["stop_received_s"] / period))
    lost_before_stop = idx + 1 - answered

    # `rtdaemon report DIR` as the operator runs it
    rep_proc = subprocess.run(
        [_rtdaemon_cmd(), "report", str(run_dir)], capture_output=True, text=True, timeout=60
    )
    assert rep_proc.returncode == 0, rep_proc.stderr
    text = rep_proc.stdout
    assert "## Latency per stage" in text
    assert "Lockstep run" not in text  # a realtime run: these are bus latencies
    assert (run_dir / "report.md").exists()
    rep = build_report(run_dir)
    assert rep.trace_meta.get("clock") == "realtime"
    lat = {s.key: s for s in rep.latencies}
    # most of the scenario's cycles had all their frames (the first 1000 of 1500 at 1 ms)
    assert lat["sync_to_last_frame"].n > 0.66 * round(1.5 / period)
    assert lat["compute_to_stop"].n >= 1

    shutdown = next((e for e in events if e["event"] == "shutdown"), {})
    skipped = int(len(cycles) and (cycles[-1] - cycles[0] + 1 - len(cycles)))
    print(
        f"\n[two-process {r['cfg'].name}] wall {r['wall_s']:.1f} s; onset {onset:.3f} s "
        f"(plant), collision at daemon cycle {c['cycle']} ({idx + 1} SYNCs sent, "
        f"{answered} answered by the STOP); "
        f"detection delay {delay_ms:.0f} ms; STOP at drive {stop_at_drive_ms:.0f} ms after "
        f"onset; brake at {summary['brake_applied_s']:.3f} s; {len(cycles)} cycles traced, "
        f"{skipped} skipped by the clock; {lost_before_stop} SYNC(s) unanswered before the "
        f"STOP; daemon rejected {shutdown.get('frames_rejected')}, "
        f"deadline misses {shutdown.get('deadline_misses')}"
    )
    print(f"{'stage':55} {'n':>6} {'p50':>8} {'p99':>8} {'p99.9':>8} {'max':>8}  (µs)")
    for s in rep.latencies:
        print(
            f"{s.label:55} {s.n:6d} {s.p50_us:8.1f} {s.p99_us:8.1f} {s.p999_us:8.1f} "
            f"{s.max_us:8.1f}"
        )
    notes = "; ".join(rep.notes)
    if notes:
        print(f"report notes: {notes}")


#: faults a host pause causes (the noisy_host profile's timing bounds), as opposed to
#: integrity faults, which a retry never excuses
HOST_TIMING_FAULTS = ("DEADLINE_MISS", "FRAME_MISSING", "STALE_DATA")


#: how many cycles before a COLLISION the trace is searched for cycles that received no frame
GAP_LOOKBACK_CYCLES = 20
#: the drives' own safety reactions (sim_bus brake reasons): a timer of theirs expired
DRIVE_TIMER_BRAKES = ("srdo_sct_expired", "srdo_invalid", "daemon_heartbeat_lost")
#: runs of the pair a test makes at most: the first, and two more only for host trips
PAIR_ATTEMPTS = 3


def host_trip_before_contact(r: dict) -> str | None:
    """Why the run stopped before the contact for a reason the host, not the daemon or the
    simulator's logic, explains; None when it did not (it then must pass ``check_run``).

    * a timing fault of the noisy_host profile (a host pause);
    * the drives braking on one of their own timers (SRDO SCT or SRVT, heartbeat consumer)
      before the contact: the daemon says DRIVE_FAULT, the safety function did its job;
    * a flood (more frames in one cycle than a period carries) before the contact, after
      cycles that received no frame: the simulator, paused, answering its queued SYNCs;
    * a COLLISION before the simulator's contact onset after cycles that received no frame:
      the simulator fell behind real time and its late answers folded several periods of
      motion into one observer step. The daemon's TPDO samples carry no SYNC index, so it
      cannot tell a late sample from a fresh one (said in the README's Two processes); a
      false COLLISION without such a gap is not excused.

    Integrity faults (CRC, counters, lengths, a second sender) are never excused."""
    runs = sorted(p for p in r["audit"].iterdir() if p.is_dir()) if r["audit"].exists() else []
    if len(runs) != 1:
        return None
    events, _ = read_events(runs[0])
    summary_path = r["sim_out"] / "sim_summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    onset = summary.get("contact_onset_s")
    brake = summary.get("brake_applied_s")
    before_contact = brake is not None and (onset is None or brake < onset)

    def after_empty_cycles(cycle: int) -> int:
        """How many of the GAP_LOOKBACK_CYCLES cycles before ``cycle`` received no frame."""
        trace, _ = read_trace(runs[0])
        idx = int(trace["cycle"].astype(int).searchsorted(cycle))
        window = trace["frames_ok"][max(0, idx - GAP_LOOKBACK_CYCLES) : idx]
        return int((window == 0).sum())

    for e in events:
        if e["event"] == "collision":
            if not before_contact or summary.get("brake_reason") != "stop":
                return None
            empty = after_empty_cycles(e["cycle"])
            if empty:
                return (
                    f"COLLISION at cycle {e['cycle']} before the contact, after {empty} of "
                    f"the {GAP_LOOKBACK_CYCLES} cycles before it received no frame"
                )
            return None
        if e["event"] == "fault" and not e.get("while_stopped"):
            code = e.get("code")
            if code in HOST_TIMING_FAULTS:
                return code
            if code == "BAD_FRAMES" and e.get("reason") == "flood" and before_contact:
                # the simulator, paused, answered its queued SYNCs back to back: more frames
                # in one cycle than a period carries, after cycles that got none
                empty = after_empty_cycles(e["cycle"])
                if empty:
                    return (
                        f"a flood of {e.get('frames_over_budget')} frames at cycle "
                        f"{e['cycle']}, after {empty} empty cycles: the simulator caught up"
                    )
                return None
            if (
                code == "DRIVE_FAULT"
                and before_contact
                and summary.get("brake_reason") in DRIVE_TIMER_BRAKES
            ):
                return f"DRIVE_FAULT: the drives braked on their own ({summary['brake_reason']})"
            return None
    return None


def run_pair_until_clean(run, tmp_path: Path) -> dict:
    """``run(dir)`` up to PAIR_ATTEMPTS times while each stops on a host trip before the
    contact (:func:`host_trip_before_contact`); the last run is returned for ``check_run``."""
    for attempt in range(PAIR_ATTEMPTS):
        r = run(tmp_path / f"a{attempt}")
        why = host_trip_before_contact(r)
        if why is None or attempt == PAIR_ATTEMPTS - 1:
            return r
        print(f"\n[two-process] run {attempt + 1} stopped on {why}: run again")
    raise AssertionError("unreachable")


# --------------------------------------------------------------------------- the variants


def _socketcan_reason() -> str | None:
    """None when SocketCAN raw sockets work here, else why not."""
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no socket.AF_CAN"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"kernel has no SocketCAN: socket(AF_CAN, SOCK_RAW, CAN_RAW): {exc}"
    s.close()
    return None


_sim_cost: list[float] = []


def _sim_cost_s(tmp_path: Path) -> float:
    """sim_cost_per_sync_s of the rig's config, measured once per session (~15 s in a guest)."""
    if not _sim_cost:
        cfg = write_config(
            tmp_path / "probe.yaml", interface="virtual", channel="probe", audit_dir=tmp_path
        )
        _sim_cost.append(sim_cost_per_sync_s(cfg))
    return _sim_cost[0]


def _vcan0_pair(tmp_path: Path, base: Path | None = None) -> dict:
    """One pair on socketcan vcan0 (no namespace needed: vcan is local); skips where the
    kernel has no SocketCAN or the simulator cannot keep real time."""
    why = _socketcan_reason()
    if why:
        pytest.skip(why)
    # The pair runs in real time: a simulator slower than real time answers ever later, by
    # (cost / period - 1) per second of plant time. Past the noisy_host stale-data bound
    # before the contact, the daemon rightly trips STALE_DATA first, which says nothing about
    # the bus. Under qemu's emulated CPU the drives cost ~20x real time
    # (README, "SocketCAN on a real kernel"). Measured here, not assumed.
    cost_s = _sim_cost_s(tmp_path)
    stale_s = FAULT_PROFILES["noisy_host"]["stale_s"][0]
    lag_at_contact_s = SCENARIO_ONSET_S * max(0.0, cost_s / RIG_PERIOD_S - 1.0)
    if lag_at_contact_s > stale_s:
        pytest.skip(
            f"the simulated drives take {cost_s * 1e3:.1f} ms of CPU per "
            f"{RIG_PERIOD_S * 1e3:.0f} ms SYNC here (median of 30): {lag_at_contact_s:.1f} s "
            f"behind real time at the contact, past the {stale_s} s stale-data bound, so the "
            "realtime pair cannot run on this machine (an emulated CPU?)"
        )
    created = False
    if not Path("/sys/class/net/vcan0").exists():
        p = subprocess.run(
            ["ip", "link", "add", "dev", "vcan0", "type", "vcan"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        if p.returncode != 0:
            pytest.skip(
                f"no vcan0 and `ip link add dev vcan0 type vcan` failed: {p.stderr.strip()}"
            )
        created = True
    try:
        subprocess.run(
            ["ip", "link", "set", "vcan0", "mtu", "72", "up"],
            check=False,
            capture_output=True,
            timeout=10,
        )  # mtu 72: CAN FD frames
        return run_pair(tmp_path, interface="socketcan", channel="vcan0", netns=False, base=base)
    finally:
        if created:
            subprocess.run(["ip", "link", "del", "dev", "vcan0"], capture_output=True, timeout=10)


@pytest.mark.vcan
def test_two_process_vcan0(tmp_path):
    """The native profile on socketcan vcan0, where the kernel has it."""
    check_run(_vcan0_pair(tmp_path))


@pytest.mark.vcan
def test_two_process_cia402_vcan0(tmp_path):
    """The cia402 profile on socketcan vcan0: SDO configuration, then the impact's quick stop
    reaching the drives, as test_two_process_cia402_udp_multicast_netns on udp_multicast."""
    base = Path(__file__).resolve().parents[2] / "config" / "dcra7-cia402.yaml"
    r = _vcan0_pair(tmp_path, base=base)
    check_run(r)
    runs = sorted(p for p in r["audit"].iterdir() if p.is_dir())
    events, _ = read_events(runs[0])
    start = next(e for e in events if e["event"] == "start")
    assert "OPERATION_ENABLED" in json.dumps(start.get("fieldbus", start)), start
    summary = json.loads((r["sim_out"] / "sim_summary.json").read_text())
    assert summary["cia402"]["quick_stops"] >= 7, summary["cia402"]


_netns_reason = netns_reason


@pytest.mark.netns
def test_two_process_udp_multicast_netns(tmp_path):
    """udp_multicast inside `unshare -n`: loopback only, a multicast route on lo."""
    why = _netns_reason()
    if why:
        pytest.skip(why)
    # Bounded, and only for a host trip before the contact: on this shared VM a host pause
    # can stop the daemon first, which is its correct reaction, not a missed detection.
    # Integrity faults and a missed or late collision fail at once.
    r = run_pair_until_clean(
        lambda d: run_pair(d, interface="udp_multicast", channel=GROUP, netns=True), tmp_path
    )
    netns_txt = r["logs"] / "netns.txt"
    assert netns_txt.exists(), r["out"] + _logs(r["logs"])
    assert "links: lo " in netns_txt.read_text()
    check_run(r)


@pytest.mark.netns
def test_two_process_cia402_udp_multicast_netns(tmp_path):
    """The cia402 profile across two processes: the daemon configures the simulator's canopen
    nodes by SDO over the socket (NMT, identity, PDO mapping, the state machine), then the
    same impact, the quick stop reaching the drives (udp_multicast inside `unshare -n`)."""
    why = _netns_reason()
    if why:
        pytest.skip(why)
    base = Path(__file__).resolve().parents[2] / "config" / "dcra7-cia402.yaml"
    r = run_pair_until_clean(
        lambda d: run_pair(d, interface="udp_multicast", channel=GROUP, netns=True, base=base),
        tmp_path,
    )
    check_run(r)
    runs = sorted(p for p in r["audit"].iterdir() if p.is_dir())
    events, _ = read_events(runs[0])
    start = next(e for e in events if e["event"] == "start")
    fb = start.get("fieldbus", start)
    assert "OPERATION_ENABLED" in json.dumps(fb), start
    summary = json.loads((r["sim_out"] / "sim_summary.json").read_text())
    assert summary["cia402"]["quick_stops"] >= 7, summary["cia402"]
