"""Shared by the tests of tests/two_process: paths, the test config, the namespace check."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import struct
import subprocess
from pathlib import Path

import yaml

#: `rtdaemon run`'s exit code when the run ended latched (rtdaemon.tools.output.EXIT_LATCHED)
EXIT_LATCHED = 3


def expected_daemon_rc(events: list[dict]) -> int:
    """What the daemon's exit code must be, from its own ``shutdown`` event: 3 when it ended
    latched (STOPPED by a trip), else 0 (-1: no shutdown event, no exit code matches)."""
    shutdown = next((e for e in events if e.get("event") == "shutdown"), None)
    if shutdown is None:
        return -1
    return EXIT_LATCHED if shutdown.get("latched") else 0


HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
CONFIG = ROOT / "config" / "dcra7.yaml"
SCENARIO = ROOT / "config" / "scenarios" / "impact_fast.yaml"
PAIR_SH = HERE / "pair.sh"
#: a group in the organization-local scope (239/8); only ever sent inside the namespace
GROUP = "239.74.163.2"


def group_hex(group: str) -> str:
    """The group as /proc/net/igmp lists it."""
    return f"{struct.unpack('<I', socket.inet_aton(group))[0]:08X}"


#: the rigs' cycle period (see write_config for why it is not the shipped 1 ms)
RIG_PERIOD_S = 0.002
#: the cia402 rig's: its simulator answers every SYNC with 8 nodes' TPDOs and SRDO pairs,
#: encoded one frame at a time (16 TPDOs and 2 SRDO pairs a cycle against the native
#: profile's 8 frames), and at 2 ms it fell behind real time under load: its late answers
#: folded several periods of motion into one observer step and raised a COLLISION before
#: the contact (CI, 2026-12-20).
#: 2.5 ms is the longest period the shipped observer bandwidth allows (omega_o * T <= 0.5).
RIG_PERIOD_CIA402_S = 0.0025
#: the SRVT the rig writes (u8 ms in 0x1301/0x1381 sub 3); see write_config
SRDO_SRVT_RIG_MS = 50


def write_config(
    path: Path,
    *,
    interface: str,
    channel: str,
    audit_dir: Path,
    profile: str | None = "noisy_host",
    base: Path = CONFIG,
    drive_consumer_s: float = 0.5,
    period_s: float = RIG_PERIOD_S,
) -> Path:
    """A copy of config/dcra7.yaml (or ``base``, e.g. dcra7-cia402.yaml) for the two-process
    runs (the loader is strict: only keys it knows)."""
    data = yaml.safe_load(base.read_text())
    # relative to the config file: make absolute, the copy lives elsewhere
    data["robot"]["urdf"] = str((base.parent / data["robot"]["urdf"]).resolve())
    data["bus"]["dbc"] = str((base.parent / data["bus"]["dbc"]).resolve())
    if "cia402" in data:
        c = data["cia402"]
        for key in ("eds_drive", "eds_daq"):
            c[key] = str((base.parent / c[key]).resolve())
        # the drives' consumer time for the daemon's heartbeat is what the daemon writes to
        # 0x1016 at start-up: the test's (SIM_HEARTBEAT_CONSUMER_S's reason), not the shipped
        # 30 ms
        c["drive_consumer_ms"] = int(round(drive_consumer_s * 1e3))
        # The same reason for CANopen Safety's two timers, which the daemon also writes at
        # start-up: the drives' SCT (the stop SRDO's refresh, shipped 30 ms) and the SRVT
        # between a frame and its inverse (shipped 2 ms, judged by the drives for the stop
        # SRDO and by the daemon for the DAQ's torque SRDOs). Under load a host pause split a
        # pair by 3-20 ms, or delayed the refresh past 30 ms, and the drives braked (or the
        # daemon tripped E2E_FAULT) before the contact: the safety function doing its job,
        # not the cross-process behaviour this rig tests. The shipped values are tested in
        # lockstep (tests/cia402).
        if c.get("srdo"):
            c["srdo_stop_sct_ms"] = int(round(drive_consumer_s * 1e3))
            c["srdo_srvt_ms"] = SRDO_SRVT_RIG_MS
    data["bus"]["interface"] = interface
    # udp_multicast: the channel is the multicast group; `fd` only says whether CAN FD frames
    # may be sent and received (no bitrates exist there: drivers.open_bus passes none).
    data["bus"]["channel"] = channel
    data["cycle"]["clock"] = "realtime"
    data["audit"]["directory"] = str(audit_dir)  # also where the run marker goes
    # the persisted latch, beside the audit dir (a restart with this config finds it)
    data["audit"]["state_directory"] = str(audit_dir.parent / "state")
    # This VM pauses for tens of ms at times: the timing bounds are the named noisy_host
    # profile (rtdaemon/config.py FAULT_PROFILES, every value with its reason). The integrity
    # bounds (duplicates, second sender, CRC, counter, length) are the shipped ones: they
    # cannot be set from a file.
    if profile is not None:
        data.setdefault("faults", {})["profile"] = profile
    # The simulator must answer each SYNC within the 1 ms cycle, in real time: at the shipped
    # RK4 sub-step of 50 us one cycle of the plant takes ~1.4 ms of CPU on this VM, so it falls
    # behind, its socket overflows and SYNCs are lost. 100 us: ~0.6 ms (dcra7.yaml's comment:
    # 0.04 Nm torque error, against 15 Nm on J1). The daemon ignores the sim section.
    data["sim"]["substep_s"] = 1e-4
    # Even so, the simulated drives of the as-built arm (link friction, sensor errors, lost
    # frames) cost 1.3-1.4 ms of CPU per 1 ms of plant time on this VM on a slow day, the exact
    # arm ~1.0 ms (`python benchmarks/sim_node_cycle.py --substep-s 1e-4 --scenario
    # free_motion`): at 1 kHz the Python simulator falls behind real time, answers SYNCs a cycle
    # late, and the daemon rightly trips on the duplicates and counter jumps that makes. The
    # rig therefore runs at RIG_PERIOD_S: what it tests is two processes on a real socket, not
    # the rate (the daemon's 1 kHz is measured by `rtdaemon bench realtime`, and asserted in
    # lockstep).
    data["cycle"]["period_s"] = period_s
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def sim_cost_per_sync_s(cfg_path: Path, scenario: Path = SCENARIO, syncs: int = 30) -> float:
    """The median CPU time the simulated drives of ``scenario`` (its as-built plant, the rig's
    sub-step) take to answer one SYNC on this machine, on a private ``virtual`` channel.

    The realtime pair needs it well under the rig's period: an emulated CPU (qemu TCG runs the
    simulator ~20x slower) makes the drives answer ever later, and the daemon rightly trips on
    stale data before the contact."""
    import statistics
    import time

    from drivers import make_message, next_counter, open_bus
    from rtdaemon.config import frame_codec, load_config
    from sim_bus.node import SimNode
    from sim_bus.scenario import load_scenario

    cfg = load_config(cfg_path)
    channel = f"twoproc-probe-{os.getpid()}"
    master, drives = (open_bus("virtual", channel, fd=cfg.bus.fd) for _ in range(2))
    try:
        codec = frame_codec(cfg)
        node = SimNode(cfg, load_scenario(scenario, cfg), drives)
        spent = []
        alive = 0
        for k in range(syncs + 5):  # the first answers allocate the node's buffers
            sync = codec.encode_sync(k, alive)
            master.send(make_message(codec.sync_id, sync, fd=cfg.bus.fd))
            alive = next_counter(alive)
            t0 = time.perf_counter()
            node.service()
            spent.append(time.perf_counter() - t0)
            while master.recv(timeout=0) is not None:
                pass
        return statistics.median(spent[5:])
    finally:
        master.shutdown()
        drives.shutdown()


def kill_group(proc: subprocess.Popen) -> None:
    """SIGKILL the process group this test started (and only it)."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            pass


def netns_reason() -> str | None:
    """None when an isolated namespace with udp_multicast can be had here, else why not."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (iproute2) not installed"
    try:
        p = subprocess.run(
            ["unshare", "-n", "ip", "link", "set", "lo", "up"],
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare -n failed: {exc}"
    if p.returncode != 0:
        return f"unshare -n not permitted here: {p.stderr.strip()}"
    try:
        import msgpack  # noqa: F401  (python-can's udp_multicast packs frames with it)
    except ImportError:
        return "udp_multicast needs msgpack: pip install 'python-can[multicast]'"
    return None


#: SCHED_FIFO priority of the simulator (the daemon asks for cycle.rt_priority, 80); see pair.sh
SIM_RT_PRIORITY = 70


def rtdaemon_cmd() -> str | None:
    import sys

    exe = Path(sys.executable).with_name("rtdaemon")
    return str(exe) if exe.exists() else None


def pair_run(
    tmp: Path,
    *,
    duration_s: float,
    timeout_s: float,
    profile: str = "noisy_host",
    scenario: Path = SCENARIO,
    sim_heartbeat_consumer_s: float = 0.5,
    env_extra: dict[str, str] | None = None,
) -> dict:
    """One ``unshare -n bash pair.sh`` run on udp_multicast (no pytest here: the benchmark
    uses it too). Returns rc, output, paths and the processes' exit codes; never raises on a
    failed run, and kills its process group whatever happens."""
    import sys

    audit, sim_out, logs = tmp / "audit", tmp / "sim", tmp / "logs"
    for d in (audit, sim_out, logs):
        d.mkdir(parents=True, exist_ok=True)
    cfg = write_config(
        tmp / "dcra7.yaml",
        interface="udp_multicast",
        channel=GROUP,
        audit_dir=audit,
        profile=profile,
    )
    env = dict(os.environ)
    env.update(
        PY=sys.executable,
        RTDAEMON=rtdaemon_cmd() or "rtdaemon",
        SIM_CFG=str(cfg),
        DAEMON_CFG=str(cfg),
        SCENARIO=str(scenario),
        SIM_OUT=str(sim_out),
        AUDIT_DIR=str(audit),
        DURATION_S=str(duration_s),
        LOG_DIR=str(logs),
        NETNS="1",
        PYTHONUNBUFFERED="1",
        SIM_RT_PRIORITY=str(SIM_RT_PRIORITY),
        SIM_HEARTBEAT_CONSUMER_S=str(sim_heartbeat_consumer_s),
        GROUP=GROUP,
        PARENT_NETNS=os.readlink("/proc/self/ns/net"),
        GROUP_HEX=group_hex(GROUP),
        HERE=str(HERE),
    )
    env.update(env_extra or {})
    launched = launch_pair(env, tmp, netns=True, timeout_s=timeout_s)
    runs = sorted(p for p in audit.iterdir() if p.is_dir() and p.name != "state")
    return {
        **launched,
        "logs": logs,
        "audit": audit,
        "sim_out": sim_out,
        "cfg": cfg,
        "run_dirs": runs,
        **exit_codes(logs, ("sim", "daemon", "third", "daemon2")),
    }


def launch_pair(env: dict[str, str], tmp: Path, *, netns: bool, timeout_s: float) -> dict:
    """``bash pair.sh`` (inside ``unshare -n`` when ``netns``) with ``env``, from ``tmp``, in a
    process group of its own that is killed whatever happens: rc, output, whether it ran out
    of ``timeout_s``, its wall time."""
    import time

    cmd = (["unshare", "-n"] if netns else []) + ["bash", str(PAIR_SH)]
    t0 = time.monotonic()
    proc = subprocess.Popen(
        cmd,
        env=env,
        cwd=tmp,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    timed_out = False
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        timed_out = True
        out = ""
    finally:
        kill_group(proc)
    return {
        "rc": proc.returncode,
        "timed_out": timed_out,
        "out": out,
        "wall_s": time.monotonic() - t0,
    }


def exit_codes(logs: Path, names: tuple[str, ...] = ("sim", "daemon")) -> dict[str, int | None]:
    """``<name>_rc``: the exit code pair.sh wrote to ``logs/<name>.rc`` (None: none)."""
    out: dict[str, int | None] = {}
    for name in names:
        try:
            out[f"{name}_rc"] = int((logs / f"{name}.rc").read_text())
        except (OSError, ValueError):
            out[f"{name}_rc"] = None
    return out


def logs_text(logs: Path, tail: int = 3000) -> str:
    parts = []
    for p in sorted(logs.glob("*")):
        parts.append(f"--- {p.name}\n{p.read_text(errors='replace')[-tail:]}")
    return "\n".join(parts)
