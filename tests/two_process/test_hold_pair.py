"""Two processes on a real socket with cheap drives: ``python -m sim_bus --hold`` and ``rtdaemon
run`` (README, "SocketCAN on a real kernel").

The full two-process run (test_two_process.py) simulates the flexible-joint arm in real time,
which an emulated CPU cannot do (qemu TCG runs it ~25x slower than real time). What the
SocketCAN path across two processes needs does not depend on that plant: two sockets in two
processes, the kernel's loopback rules, SYNC, the drives' frames, a trip and the STOP on the
wire, heard by the drives. Here the drives hold a pose (:mod:`sim_bus.hold`) and a torque step
on one joint stands in for the contact. Behaviour is asserted, never timing: the cycle period
is a long one (HOLD_PERIOD_S), the timing bounds are the noisy_host profile on this host and
the emulated one on vcan0 (the qemu guest's emulated CPU).

* ``vcan0`` (python-can ``socketcan``), marked ``vcan``: runs in the guest
  (tests/guest/run.sh) or on a host with vcan, skips elsewhere with the reason;
* ``udp_multicast`` inside ``unshare -n``, marked ``netns``: the same run on this host.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from test_two_process import _socketcan_reason
from twoproc import (
    EXIT_LATCHED,
    GROUP,
    SCENARIO,
    SIM_RT_PRIORITY,
    exit_codes,
    group_hex,
    launch_pair,
    logs_text,
    netns_reason,
    rtdaemon_cmd,
    write_config,
)

from rtdaemon.audit import read_events, read_trace

#: The cycle period of the held pair. No period is held in the guest (its daemon cycles took
#: 26 ms to 1.2 s at a 20 ms period: README, "SocketCAN on a real kernel"): the clock skips
#: what a cycle overran, and 50 ms keeps the skips few; RTDAEMON_HOLD_PERIOD_S runs another.
HOLD_PERIOD_S = float(os.environ.get("RTDAEMON_HOLD_PERIOD_S", "0.05"))
#: the contact: J4 (1-based) reports this much more torque than the model explains (its
#: threshold is 16.6 Nm), from
#: STEP_T_S of the daemon's cycles after the first SYNC (the daemon arms within a few cycles)
STEP_JOINT = 4
STEP_NM = -30.0
STEP_T_S = 4.0
#: the held pose (tests/vcan/vcanrig.py's Q_HOLD: no joint at a limit or singular)
HOLD_Q_RAD = (0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0)
#: the daemon's run (`--duration-s`: cycles run x period; a slow daemon's clock skips cycles, so
#: it lasts longer in wall time): past the step, then cycles latched after it
DAEMON_DURATION_S = 8.0
#: Python start-up (33 s to import the daemon's modules in the guest), the run, the shutdowns
SIM_READY_TIMEOUT_S = 180
PROC_TIMEOUT_S = 300
PAIR_TIMEOUT_S = 420.0


def hold_pair(tmp: Path, *, interface: str, channel: str, netns: bool, profile: str) -> dict:
    """One pair.sh run with the holding drives; returns what check_hold reads."""
    audit, sim_out, logs = tmp / "audit", tmp / "sim", tmp / "logs"
    for d in (audit, sim_out, logs):
        d.mkdir(parents=True)
    cfg = write_config(
        tmp / "dcra7.yaml", interface=interface, channel=channel, audit_dir=audit, profile=profile
    )
    data = yaml.safe_load(cfg.read_text())
    data["cycle"]["period_s"] = HOLD_PERIOD_S
    # the discrete observers need gain * period <= 0.5 (the loader checks it): at the held
    # pair's longer period the shipped 200 rad/s (1 ms) is out of range, 0.4 / period is in
    obs = data["observer"]
    for key in ("omega_o_rad_s", "gm_gain_1_s"):
        obs[key] = min(float(obs[key]), 0.4 / HOLD_PERIOD_S)
    cfg.write_text(yaml.safe_dump(data, sort_keys=False))
    rtd = rtdaemon_cmd()
    if rtd is None:
        pytest.skip(f"no rtdaemon console script next to {sys.executable}")
    env = dict(os.environ)
    env.update(
        PY=sys.executable,
        RTDAEMON=rtd,
        SIM_CFG=str(cfg),
        DAEMON_CFG=str(cfg),
        SCENARIO=str(SCENARIO),  # pair.sh asks for one; --hold runs none
        SIM_OUT=str(sim_out),
        AUDIT_DIR=str(audit),
        DURATION_S=str(DAEMON_DURATION_S),
        LOG_DIR=str(logs),
        NETNS="1" if netns else "0",
        PYTHONUNBUFFERED="1",
        SIM_RT_PRIORITY=str(SIM_RT_PRIORITY),
        SIM_HOLD_ARGS=(
            f"--torque-step {STEP_JOINT}:{STEP_T_S}:{STEP_NM} "
            f"--hold-q-rad {','.join(str(q) for q in HOLD_Q_RAD)}"
        ),
        # the holding drives run until SIGTERM: pair.sh sends it once the daemon is done
        SIM_END_GRACE_S="1",
        SIM_READY_TIMEOUT_S=str(SIM_READY_TIMEOUT_S),
        PROC_TIMEOUT_S=str(PROC_TIMEOUT_S),
    )
    if netns:
        env.update(
            GROUP=channel,
            PARENT_NETNS=os.readlink("/proc/self/ns/net"),
            GROUP_HEX=group_hex(channel),
        )
    r = launch_pair(env, tmp, netns=netns, timeout_s=PAIR_TIMEOUT_S)
    if r["timed_out"]:
        pytest.fail(f"the held pair did not end within {PAIR_TIMEOUT_S} s\n" + logs_text(logs))
    return {
        **r,
        "logs": logs,
        "audit": audit,
        "sim_out": sim_out,
        **exit_codes(logs),
    }


def check_hold(r: dict, label: str) -> None:
    """The daemon armed, tripped COLLISION on the stepped joint, its STOP from the trip cycle
    reached the drives; no foreign master, nothing rejected before the step, clean exits."""
    detail = f"pair.sh rc {r['rc']}\n{r['out']}\n{logs_text(r['logs'])}"
    assert r["rc"] == 0, detail
    assert r["sim_rc"] == 0, detail
    assert r["daemon_rc"] == EXIT_LATCHED, detail  # STOPPED by the trip to the end of its run

    runs = sorted(p for p in r["audit"].iterdir() if p.is_dir() and p.name != "state")
    assert len(runs) == 1, f"expected one run directory in {r['audit']}: {runs}\n{detail}"
    events, bad = read_events(runs[0])
    assert bad == 0
    kinds = [e["event"] for e in events]
    first_faults = [e for e in events if e["event"] == "fault"][:5]
    assert "arm" in kinds and "collision" in kinds and "stop_sent" in kinds, (
        kinds[:20],
        first_faults,
        detail,
    )
    arm = kinds.index("arm")
    coll_i = kinds.index("collision")
    assert arm < coll_i < kinds.index("stop_sent"), kinds
    # nothing tripped the daemon but the step: no fault before the collision, and none of
    # another master's SYNCs (its own looped back by the kernel or the group) at any time
    faults = [e for e in events if e["event"] == "fault"]
    assert not [e for e in faults if events.index(e) < coll_i], faults
    assert not [e for e in faults if e.get("code") == "FOREIGN_MASTER"], faults
    c = events[coll_i]
    s = next(e for e in events if e["event"] == "stop_sent")
    joint_bit = 1 << (STEP_JOINT - 1)
    assert s["reason"] == "COLLISION", s
    assert s["cycle"] == c["cycle"], (s, c)
    assert s["joint_mask"] & joint_bit, s

    hold = json.loads((r["sim_out"] / "hold.json").read_text())
    step_cycle = hold["torque_step"]["cycle"]
    assert step_cycle is not None, hold  # the step was reached
    assert c["cycle"] >= step_cycle, (c, hold["torque_step"])  # not before the contact
    assert hold["frames_undecodable"] == 0, hold
    assert hold["stops_received"] >= 1, hold
    first = hold["stops"][0]
    # the STOP on the wire is the trip's, sent in the trip cycle, heard after that cycle's SYNC
    assert first["reason"] == "COLLISION", hold["stops"][:3]
    assert first["cycle"] == c["cycle"] % (1 << 16), (first, c)
    assert first["joint_mask"] & joint_bit, first
    assert first["after_sync_cycle"] == c["cycle"] % (1 << 16), (first, c)

    trace, meta = read_trace(runs[0])
    assert meta["period_s"] == pytest.approx(HOLD_PERIOD_S)
    cycles = trace["cycle"].astype(int)
    before = cycles < step_cycle
    assert before.any(), "no cycle traced before the step"
    assert int(np.asarray(trace["frames_bad"])[before].sum()) == 0, (
        "frames rejected before the step"
    )

    shutdown = next((e for e in events if e["event"] == "shutdown"), {})
    skipped = int(len(cycles) and (cycles[-1] - cycles[0] + 1 - len(cycles)))
    print(
        f"\n[held pair {label}] period {HOLD_PERIOD_S * 1e3:.0f} ms, wall {r['wall_s']:.1f} s; "
        f"armed, step at cycle {step_cycle}, COLLISION at cycle {c['cycle']} "
        f"(mask 0x{s['joint_mask']:02X}); drives heard {hold['syncs']} SYNCs and "
        f"{hold['stops_received']} STOPs; {len(cycles)} cycles traced, {skipped} skipped by "
        f"the clock; overruns {shutdown.get('overruns')}, deadline misses "
        f"{shutdown.get('deadline_misses')}, rejected {shutdown.get('frames_rejected')}"
    )


@pytest.mark.vcan
def test_held_pair_vcan0(tmp_path):
    """Native profile on socketcan vcan0: two real sockets in two processes. It fails in the
    qemu guest at this host's load: the daemon's own cycle there (work p50 91-160 ms) never
    gets the 20 on-time cycles arming needs (README, "SocketCAN on a real kernel")."""
    why = _socketcan_reason()
    if why:
        pytest.skip(why)
    if not Path("/sys/class/net/vcan0").exists():
        pytest.skip("no vcan0 (ip link add dev vcan0 type vcan && ip link set vcan0 mtu 72 up)")
    # the emulated profile: in the guest the daemon's cycles took 26 ms to 1.2 s (its reasons,
    # rtdaemon/config.py); the assertions are behaviour only, as on any host with vcan
    r = hold_pair(tmp_path, interface="socketcan", channel="vcan0", netns=False, profile="emulated")
    check_hold(r, "vcan0")


@pytest.mark.netns
def test_held_pair_udp_multicast_netns(tmp_path):
    """The same run on udp_multicast inside `unshare -n` (loopback only), on this host."""
    why = netns_reason()
    if why:
        pytest.skip(why)
    r = hold_pair(
        tmp_path, interface="udp_multicast", channel=GROUP, netns=True, profile="noisy_host"
    )
    check_hold(r, "udp_multicast")
