"""The cycle and realtime benchmarks side by side for each bus profile, in one run.

``rtdaemon bench cycle --profiles native,cia402,ethercat`` and ``bench realtime --profiles ...``
(:func:`side_by_side`): each profile on its shipped config (:data:`PROFILE_CONFIGS`), the
profiles alternated round by round (A B C A B C, so a change in the machine's load falls on
every profile alike), the medians of the rounds reported, and every profile asked for is in
the result: one that cannot run here has its reason (:func:`unavailable_reason`) instead of
figures, one that failed in a round has that round's error.

* ``cycle``: :func:`rtdaemon.tools.bench.cycle_us` (lockstep, drives holding the arm still,
  the full audit: trace and raw frame log) and, right after it in the same round,
  :func:`rtdaemon.tools.bench.observer_step_us` (the primary observer's update with its
  dynamics terms, alone), and their ratio;
* ``realtime``: :func:`rtdaemon.tools.bench.realtime_run` at ``period_s``.

The ethercat profile needs the veth pair of its config (``bus.channel`` for the master,
``ethercat.sim_channel`` for the simulated line). Its rounds run in a child process inside a
fresh network namespace (``unshare -n``, root) holding only ``lo`` and that pair
(:data:`VETH_SCRIPT`; no real interface is touched); the child is ``python -m
rtdaemon.tools.bench_profiles`` (:func:`main`), which prints one round's figures as JSON. Run
from inside such a namespace already, the rounds run in this process.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from typing import Any, Literal, cast

import numpy as np

from rtdaemon.config import SHIPPED_CONFIG_DIR, Config, KernelChoice, load_config
from rtdaemon.kernels import KERNEL_CHOICES

__all__ = [
    "PROFILES",
    "PROFILE_CONFIGS",
    "parse_profiles",
    "unavailable_reason",
    "side_by_side",
    "format_cycle_table",
    "format_realtime_table",
    "main",
]

PROFILES = ("native", "cia402", "ethercat")
#: the shipped config each profile is measured on (the same robot, dcra7, on each bus)
PROFILE_CONFIGS = {
    "native": SHIPPED_CONFIG_DIR / "dcra7.yaml",
    "cia402": SHIPPED_CONFIG_DIR / "dcra7-cia402.yaml",
    "ethercat": SHIPPED_CONFIG_DIR / "dcra7-ethercat.yaml",
}

#: bash, run as ``unshare -n bash -c VETH_SCRIPT veth MASTER SIM CMD...``: refuses unless this is
#: a namespace other than $PARENT_NETNS holding only lo, makes the veth pair MASTER/SIM, brings
#: it up with IPv6 off (no neighbour discovery on the pair), checks nothing else is there, then
#: execs CMD. Exit 90-93: the namespace was not what it must be, nothing was started.
VETH_SCRIPT = r"""
set -u
master=$1 sim=$2; shift 2
_fail() { echo "bench_profiles netns: $2" >&2; exit "$1"; }
_links() { ip -o link show | awk -F': ' '{print $2}' | sed 's/@.*//' | sort | tr '\n' ' '; }
[ "$(readlink /proc/self/ns/net)" != "$PARENT_NETNS" ] || _fail 90 "still in the parent namespace"
[ "$(_links)" = "lo " ] || _fail 91 "interfaces other than lo: $(_links)"
sysctl -qw net.ipv6.conf.all.disable_ipv6=1 net.ipv6.conf.default.disable_ipv6=1 || true
ip link add "$master" type veth peer name "$sim" || _fail 92 "cannot create the veth pair"
ip link set "$master" up && ip link set "$sim" up || _fail 92 "cannot bring the pair up"
want=$(printf '%s\n' lo "$master" "$sim" | sort | tr '\n' ' ')
[ "$(_links)" = "$want" ] || _fail 93 "unexpected interfaces: $(_links)"
exec "$@"
"""

#: how long one round of one profile may take in its namespace (start-up, the run, shut-down)
CHILD_TIMEOUT_S = 1800.0

What = Literal["cycle", "realtime"]


class ProfileRunError(RuntimeError):
    """One round of one profile did not give figures (the message says why)."""


def parse_profiles(text: str) -> tuple[str, ...]:
    """``native,cia402,ethercat`` (any order, each once) → the names; ValueError otherwise."""
    names = tuple(p.strip() for p in text.split(",") if p.strip())
    if not names:
        raise ValueError(f"no profile in {text!r} (one or more of {', '.join(PROFILES)})")
    unknown = [p for p in names if p not in PROFILES]
    if unknown:
        raise ValueError(f"unknown profile {unknown[0]!r} (one of {', '.join(PROFILES)})")
    if len(set(names)) != len(names):
        raise ValueError(f"a profile named twice in {text!r}")
    return names


def _links() -> set[str]:
    try:
        return set(os.listdir("/sys/class/net"))
    except OSError:
        return set()


def _in_own_netns(cfg: Config) -> bool:
    """This process is in a namespace holding only lo and the config's veth pair."""
    return _links() == {"lo", cfg.bus.channel, cfg.ethercat.sim_channel}


def unavailable_reason(profile: str) -> str | None:
    """Why ``profile`` cannot be measured here (None: it can), said as a person needs it."""
    if profile not in PROFILES:
        return f"unknown profile {profile!r}"
    if profile == "cia402":
        try:
            import canopen  # noqa: F401  (the simulated drives are canopen LocalNodes)
        except ImportError as exc:
            return f"the simulated CiA 402 drives need the canopen package: {exc}"
    if profile != "ethercat":
        return None
    try:
        import pysoem  # noqa: F401
    except ImportError as exc:
        return f"the EtherCAT master needs pysoem: {exc}"
    if _in_own_netns(load_config(PROFILE_CONFIGS["ethercat"])):
        return None
    if os.geteuid() != 0:
        return "needs root for unshare -n and the veth pair (never a real interface)"
    return veth_namespace_reason()


def veth_namespace_reason() -> str | None:
    """Why a fresh ``unshare -n`` with a veth pair in it cannot be made here (None: it can);
    the probe's namespace and pair vanish with the probe. The EtherCAT tests ask it too."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (iproute2) not installed: no namespace for the veth pair"
    try:
        p = subprocess.run(
            ["unshare", "-n", "ip", "link", "add", "t0", "type", "veth", "peer", "name", "t1"],
            capture_output=True,
            text=True,
            timeout=20,
        )
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f"unshare -n failed: {exc}"
    if p.returncode != 0:
        return f"unshare -n with a veth pair not permitted here: {p.stderr.strip()}"
    return None


def _child_argv(what: What, profile: str, options: dict[str, Any]) -> list[str]:
    argv = [sys.executable, "-m", "rtdaemon.tools.bench_profiles", what, "--profile", profile]
    for key, value in options.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return argv


def run_in_netns(what: What, profile: str, options: dict[str, Any]) -> dict:
    """One round of ``profile`` in a child inside a fresh namespace with its veth pair."""
    cfg = load_config(PROFILE_CONFIGS[profile])
    env = dict(os.environ, PARENT_NETNS=os.readlink("/proc/self/ns/net"))
    cmd = ["unshare", "-n", "bash", "-c", VETH_SCRIPT, "veth", cfg.bus.channel]
    cmd += [cfg.ethercat.sim_channel, *_child_argv(what, profile, options)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=CHILD_TIMEOUT_S, env=env)
    except subprocess.TimeoutExpired as exc:
        raise ProfileRunError(f"no answer within {CHILD_TIMEOUT_S:g} s: {exc}") from exc
    if p.returncode != 0:
        tail = (p.stderr.strip().splitlines() or [""])[-1]
        raise ProfileRunError(f"the run in its namespace exited {p.returncode}: {tail}"[:400])
    try:
        return json.loads(p.stdout.strip().splitlines()[-1])
    except (IndexError, ValueError) as exc:
        raise ProfileRunError(f"no JSON from the run in its namespace: {exc}") from exc


#: EtherCAT's EtherType (the frames on the veth pair)
ETHERTYPE_ECAT = 0x88A4
#: the probe's frame: Ethernet header, EtherCAT header, one LRW datagram (10-byte header, the
#: dcra7 line's 135 bytes of process data as `rtdaemon check-config` gives them, 2-byte WKC)
PROBE_FRAME_BYTES = 14 + 2 + 10 + 135 + 2
#: a packet socket's pkttype for a frame this host sent (linux/if_packet.h PACKET_OUTGOING)
_PACKET_OUTGOING = 4


def veth_round_trip_us(master: str, sim: str, n: int = 2000, warmup: int = 200) -> dict:
    """The kernel's part of one exchange over the veth pair, without SOEM or the line: one
    thread sends a frame of :data:`PROBE_FRAME_BYTES` on ``master``, receives it on ``sim``,
    sends it back and receives it on ``master`` (packet sockets, as SOEM uses), timed per
    round trip in µs (four system calls, the veth's two passes; no other process scheduled)."""
    import socket
    import time

    from rtdaemon.tools.bench import percentiles_us

    socks = []
    try:
        for name in (master, sim):
            s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETHERTYPE_ECAT))
            s.bind((name, 0))
            s.settimeout(1.0)
            socks.append(s)
        a, b = socks
        head = b"\xff" * 6 + b"\x02" + b"\x00" * 5 + ETHERTYPE_ECAT.to_bytes(2, "big")
        frame = head + bytes(PROBE_FRAME_BYTES - len(head))

        def take(s: socket.socket) -> None:
            # a packet socket also sees the frames its own interface sent: skip those
            while s.recvfrom(2048)[1][2] == _PACKET_OUTGOING:
                pass

        samples = np.empty(n)
        clock = time.perf_counter_ns
        for i in range(warmup + n):
            t0 = clock()
            a.send(frame)
            take(b)
            b.send(frame)
            take(a)
            if i >= warmup:
                samples[i - warmup] = clock() - t0
        return percentiles_us(samples)
    finally:
        for s in socks:
            s.close()


def profile_config(profile: str, kernels: str = "auto") -> Config:
    """``profile``'s shipped config, its ``cycle.kernels`` set to ``kernels``."""
    import dataclasses

    from rtdaemon.config import replace

    cfg = load_config(PROFILE_CONFIGS[profile])
    choice = cast(KernelChoice, kernels)  # the CLI's choices are KERNEL_CHOICES
    return replace(cfg, cycle=dataclasses.replace(cfg.cycle, kernels=choice))


def _one_round(what: What, profile: str, options: dict[str, Any]) -> dict:
    """One round of ``profile`` in this process."""
    from rtdaemon.tools import bench

    cfg = profile_config(profile, str(options["kernels"]))
    writer = options.get("audit_writer")
    if what == "cycle":
        out = bench.cycle_us(
            cfg, int(options["calls"]), transport=str(options["transport"]), audit_writer=writer
        )
        if profile == "ethercat":
            # after the run: the line's child is gone, the pair is quiet
            out["veth_round_trip"] = veth_round_trip_us(cfg.bus.channel, cfg.ethercat.sim_channel)
        return out
    return bench.realtime_run(
        cfg,
        float(options["period_s"]),
        float(options["duration_s"]),
        raw_bus_log=not options["no_frame_log"],
        audit_writer=writer,
    )


def _round(what: What, profile: str, options: dict[str, Any]) -> dict:
    if profile == "ethercat" and not _in_own_netns(load_config(PROFILE_CONFIGS[profile])):
        out = run_in_netns(what, profile, options)
    else:
        out = _one_round(what, profile, options)
    if what == "cycle":
        # the observer update alone, on the same robot, in the same round, in this process
        from rtdaemon.tools.bench import observer_step_us

        cfg = load_config(PROFILE_CONFIGS[profile])
        obs = observer_step_us(cfg, cfg.observer.primary, int(options["observer_calls"]))
        out = {
            "cycle": out,
            "observer": obs | {"kind": cfg.observer.primary},
            "ratio_p50": out["cpu"]["median"] / obs["median"],
        }
    return out


def _median(values: list[float | None]) -> float | None:
    got = [v for v in values if v is not None]
    return float(np.median(got)) if got else None


def _cycle_medians(rounds: list[dict]) -> dict:
    def pick(path: str) -> float | None:
        a, b = path.split(".")
        return _median([None if r["cycle"].get(a) is None else r["cycle"][a][b] for r in rounds])

    return {
        "cpu_p50_us": pick("cpu.median"),
        "cpu_p99_us": pick("cpu.p99"),
        "wall_p50_us": pick("wall.median"),
        "wall_p99_us": pick("wall.p99"),
        "wait_p50_us": pick("wait.median"),
        "wait_p99_us": pick("wait.p99"),
        "exchange_cpu_p50_us": pick("exchange_cpu.median"),
        "exchange_cpu_p99_us": pick("exchange_cpu.p99"),
        "mailbox_wall_p50_us": pick("mailbox_wall.median"),
        "mailbox_wall_p99_us": pick("mailbox_wall.p99"),
        "mailbox_cpu_p50_us": pick("mailbox_cpu.median"),
        "veth_round_trip_p50_us": pick("veth_round_trip.median"),
        "veth_round_trip_p99_us": pick("veth_round_trip.p99"),
        "observer_p50_us": _median([r["observer"]["median"] for r in rounds]),
        "observer_p99_us": _median([r["observer"]["p99"] for r in rounds]),
        "ratio_p50": _median([r["ratio_p50"] for r in rounds]),
    }


def _realtime_medians(rounds: list[dict]) -> dict:
    def med(fn: Callable[[dict], float]) -> float | None:
        return _median([fn(r) for r in rounds])

    return {
        "cycles_run": med(lambda r: r["cycles_run"]),
        "cycles_due": med(lambda r: round(r["duration_s"] / r["period_s"])),
        "cycles_skipped": med(lambda r: r["cycles_skipped"]),
        "deadline_misses": med(lambda r: r["deadline_misses"]),
        # of the periods due (run + skipped): a skipped period is a miss too
        "deadline_miss_pct": med(
            lambda r: 100.0 * r["deadline_misses"] / max(1, r["cycles_run"] + r["cycles_skipped"])
        ),
        # the cycles that ran but woke late or overran, of the cycles run: the misses that
        # are not a skipped period (a host pause skips periods; the goal is outside them)
        "run_cycle_miss_pct": med(
            lambda r: 100.0 * (r["deadline_misses"] - r["cycles_skipped"]) / max(1, r["cycles_run"])
        ),
        "overruns": med(lambda r: r["overruns"]),
        "lateness_p50_us": med(lambda r: r["lateness_us"]["p50"]),
        "lateness_p99_us": med(lambda r: r["lateness_us"]["p99"]),
        "lateness_max_us": med(lambda r: r["lateness_us"]["max"]),
        "cpu_p50_us": med(lambda r: r["cpu_us"]["p50"]),
        "cpu_p99_us": med(lambda r: r["cpu_us"]["p99"]),
        "work_p50_us": med(lambda r: r["work_us"]["p50"]),
        "work_p99_us": med(lambda r: r["work_us"]["p99"]),
        "trace_rows": med(lambda r: r["trace_rows"]),
        "trace_rows_pct": med(lambda r: 100.0 * r["trace_rows"] / max(1, r["cycles_run"])),
        "trace_rows_lost": med(lambda r: r["trace_rows_lost"]),
        "frames_lost": med(lambda r: r["frames_lost"]),
    }


def side_by_side(
    what: What,
    profiles: tuple[str, ...],
    rounds: int = 3,
    *,
    calls: int = 3000,
    observer_calls: int = 5000,
    transport: str = "inprocess",
    period_s: float = 0.00025,
    duration_s: float = 5.0,
    no_frame_log: bool = False,
    kernels: str = "auto",
    audit_writer: str | None = None,
    progress: Callable[[int, str], None] | None = None,
    reasons: dict[str, str | None] | None = None,
) -> dict:
    """``what`` for each of ``profiles``, alternated over ``rounds`` rounds; medians of the
    rounds per profile. ``reasons`` (default :func:`unavailable_reason`) says which cannot run.
    ``kernels``: every profile's ``cycle.kernels`` (the compiled kernels or the reference);
    ``audit_writer``: ``thread`` or ``process`` for every profile (None: each config's).

    Returns ``{"what", "rounds", "order", "options", "load_before", "load_after", "profiles":
    {name: {"config", "available", "reason", "rounds": [...], "errors": [...], "median"}}}``;
    ``median`` is None (and ``reason`` says why) for a profile without a round's figures.
    """
    from rtdaemon.tools.bench import machine_info

    if rounds < 1:
        raise ValueError(f"rounds must be >= 1, got {rounds}")
    if reasons is None:
        reasons = {p: unavailable_reason(p) for p in profiles}
    options: dict[str, Any] = (
        {"calls": calls, "observer_calls": observer_calls, "transport": transport}
        if what == "cycle"
        else {"period_s": period_s, "duration_s": duration_s, "no_frame_log": no_frame_log}
    )
    options["kernels"] = kernels
    if audit_writer is not None:
        options["audit_writer"] = audit_writer
    runnable = [p for p in profiles if reasons.get(p) is None]
    table: dict[str, dict] = {
        p: {
            "config": str(PROFILE_CONFIGS[p]),
            "available": p in runnable,
            "reason": reasons.get(p),
            "rounds": [],
            "errors": [],
            "median": None,
        }
        for p in profiles
    }
    order: list[str] = []
    load_before = os.getloadavg()
    for k in range(rounds):
        for p in runnable:
            if progress is not None:
                progress(k, p)
            order.append(p)
            try:
                table[p]["rounds"].append(_round(what, p, options))
            except Exception as exc:  # noqa: BLE001 - a failed round is reported, not dropped
                table[p]["errors"].append({"round": k, "error": f"{type(exc).__name__}: {exc}"})
    for p in runnable:
        row = table[p]
        if row["rounds"]:
            medians = _cycle_medians if what == "cycle" else _realtime_medians
            row["median"] = medians(row["rounds"])
        else:
            row["reason"] = "no round gave figures: " + "; ".join(e["error"] for e in row["errors"])
    return {
        "what": what,
        "rounds": rounds,
        "order": order,
        "options": options,
        "machine": machine_info(),
        "load_before": list(load_before),
        "load_after": list(os.getloadavg()),
        "profiles": table,
    }


def _f(v: float | None, width: int = 7, digits: int = 1) -> str:
    return f"{'—':>{width}}" if v is None else f"{v:{width}.{digits}f}"


def _load_line(result: dict) -> str:
    b, a = result["load_before"], result["load_after"]
    return (
        f"load average (1, 5, 15 min) before {b[0]:.2f} {b[1]:.2f} {b[2]:.2f}, "
        f"after {a[0]:.2f} {a[1]:.2f} {a[2]:.2f}"
    )


def _state(cycle: dict) -> str:
    """ARMED, or the state and the first trip's reason (a tripped daemon's cycle is not the
    armed one's: its figures are not the cycle's)."""
    trips = cycle.get("trips") or []
    return cycle["state_at_end"] + (f"({trips[0]['reason']})" if trips else "")


def format_cycle_table(result: dict) -> str:
    """The cycle figures per profile, one line each (medians of the rounds), in µs."""
    o = result["options"]
    lines = [
        f"one full cycle per profile, lockstep, trace + frame log, {o['calls']} cycles x "
        f"{result['rounds']} rounds alternated ({' '.join(result['order'])}); medians of the "
        f"rounds, µs; observer: the primary's update with its dynamics terms, alone; "
        f"cycle.kernels {o.get('kernels', 'auto')}, audit writer "
        f"{o.get('audit_writer') or 'as configured'}",
        _load_line(result),
        f"{'profile':9} {'cpu p50':>8} {'cpu p99':>8} {'wall p50':>8} {'wall p99':>8} "
        f"{'obs p50':>8} {'ratio':>6} {'wait p50':>8} {'wait p99':>8} {'xchg cpu':>8} "
        f"{'mbox wall':>9} {'mbox cpu':>8} {'veth rt':>8}  state at end",
    ]
    for name, row in result["profiles"].items():
        m = row["median"]
        if m is None:
            lines.append(f"{name:9} not measured: {row['reason']}")
            continue
        lines.append(
            f"{name:9} {_f(m['cpu_p50_us'], 8)} {_f(m['cpu_p99_us'], 8)} "
            f"{_f(m['wall_p50_us'], 8)} {_f(m['wall_p99_us'], 8)} "
            f"{_f(m['observer_p50_us'], 8, 2)} {_f(m['ratio_p50'], 6)} "
            f"{_f(m['wait_p50_us'], 8)} {_f(m['wait_p99_us'], 8)} "
            f"{_f(m['exchange_cpu_p50_us'], 8)} {_f(m['mailbox_wall_p50_us'], 9)} "
            f"{_f(m['mailbox_cpu_p50_us'], 8)} {_f(m['veth_round_trip_p50_us'], 8)}  "
            + " ".join(_state(r["cycle"]) for r in row["rounds"])
        )
        ran = row["rounds"][0]["cycle"].get("kernels") if row["rounds"] else None
        if ran:
            lines.append(f"{'':9} kernels: " + ", ".join(f"{k} {v}" for k, v in ran.items()))
        for e in row["errors"]:
            lines.append(f"{'':9} round {e['round']} failed: {e['error']}")
    lines.append(
        "cpu: loop thread CPU per cycle (drives' answer excluded); wall: the cycle's wall time "
        "(drives' answer excluded, waits included); wait: wall time waiting for the cycle's "
        "frames (ethercat: the process-data exchange over the veth pair, kernel and simulated "
        "line's answer); xchg cpu: loop thread CPU inside that exchange (part of cpu); mbox "
        "wall, mbox cpu: ethercat's mailbox poll in the same cycle, a second frame to the line "
        "and back (part of wall and cpu, not of wait); veth "
        "rt: the kernel's round trip alone, one thread sending and receiving on both ends of "
        "the pair; state at end: per round"
    )
    return "\n".join(lines)


def format_realtime_table(result: dict) -> str:
    """The realtime figures per profile, one line each (medians of the rounds)."""
    o = result["options"]
    lines = [
        f"realtime runs per profile at {1 / o['period_s']:g} Hz for {o['duration_s']:g} s x "
        f"{result['rounds']} rounds alternated ({' '.join(result['order'])}), frame log "
        f"{'off' if o['no_frame_log'] else 'on'}; medians of the rounds; cycle.kernels "
        f"{o.get('kernels', 'auto')}, audit writer {o.get('audit_writer') or 'as configured'}",
        _load_line(result),
        f"{'profile':9} {'run':>7} {'due':>7} {'skipped':>7} {'misses':>7} {'miss %':>6} "
        f"{'run miss %':>10} "
        f"{'late p50':>8} {'late p99':>8} {'late max':>9} {'work p50':>8} {'rows %':>6} "
        f"{'rows lost':>9}",
    ]
    for name, row in result["profiles"].items():
        m = row["median"]
        if m is None:
            lines.append(f"{name:9} not measured: {row['reason']}")
            continue
        lines.append(
            f"{name:9} {_f(m['cycles_run'], 7, 0)} {_f(m['cycles_due'], 7, 0)} "
            f"{_f(m['cycles_skipped'], 7, 0)} {_f(m['deadline_misses'], 7, 0)} "
            f"{_f(m['deadline_miss_pct'], 6)} {_f(m['run_cycle_miss_pct'], 10)} "
            f"{_f(m['lateness_p50_us'], 8)} "
            f"{_f(m['lateness_p99_us'], 8)} {_f(m['lateness_max_us'], 9)} "
            f"{_f(m['work_p50_us'], 8)} {_f(m['trace_rows_pct'], 6)} "
            f"{_f(m['trace_rows_lost'], 9, 0)}"
        )
        trips = [t["reason"] for r in row["rounds"] for t in r["trips"][:1]]
        if trips:
            lines.append(f"{'':9} first trip per round: {', '.join(trips)}")
        ran = row["rounds"][0].get("kernels") if row["rounds"] else None
        if ran:
            lines.append(f"{'':9} kernels: " + ", ".join(f"{k} {v}" for k, v in ran.items()))
        for e in row["errors"]:
            lines.append(f"{'':9} round {e['round']} failed: {e['error']}")
    lines.append(
        "run: cycles run; due: periods in the duration; misses: late wake-ups, overruns and "
        "skipped periods (the daemon's own count), miss % of the periods due; run miss %: the "
        "cycles run that woke late or overran, of the cycles run (misses outside skipped "
        "periods); late: wake-up lateness, µs; work: the "
        "cycle's own work, wall, its waits for frames left out, µs (the trace's work_us); "
        "rows %: trace rows written of the cycles run"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """One round of one profile, as JSON on stdout (the child of :func:`run_in_netns`)."""
    import argparse

    from rtdaemon.jsonsafe import json_default

    ap = argparse.ArgumentParser(prog="python -m rtdaemon.tools.bench_profiles")
    ap.add_argument("what", choices=("cycle", "realtime"))
    ap.add_argument("--profile", choices=PROFILES, required=True)
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--observer-calls", type=int, default=5000)
    ap.add_argument("--transport", choices=("inprocess", "virtual"), default="inprocess")
    ap.add_argument("--period-s", type=float, default=0.00025)
    ap.add_argument("--duration-s", type=float, default=5.0)
    ap.add_argument("--no-frame-log", type=lambda s: s == "True", default=False)
    ap.add_argument("--kernels", choices=KERNEL_CHOICES, default="auto")
    ap.add_argument("--audit-writer", choices=("thread", "process"), default=None)
    a = ap.parse_args(argv)
    options = {k: v for k, v in vars(a).items() if k not in ("what", "profile")}
    out = _one_round(a.what, a.profile, options)
    print(json.dumps(out, default=json_default))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
