"""``rtdaemon`` command line: thin; every subcommand calls one function elsewhere.

Exit codes: see :mod:`rtdaemon.tools.output`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from pathlib import Path
from typing import Any, cast

from drivers import DriversError
from rtdaemon.audit import AuditError
from rtdaemon.config import SHIPPED_CONFIG_DIR, ConfigError
from rtdaemon.core.dynamics import DynamicsError
from rtdaemon.identity import software_version
from rtdaemon.kernels import KernelError
from rtdaemon.kernels import built as kernels_built
from rtdaemon.tools.output import (
    EXIT_BAD_INPUT,
    EXIT_CHECK_FAILED,
    EXIT_LATCHED,
    EXIT_OK,
    json_on_stdout,
    write_json,
)

#: exit code when stdout's reader went away (`| head`): 128 + SIGPIPE, as a shell reports it
EXIT_BROKEN_PIPE = 141

#: the shipped configs (package data of rtdaemon_config), the default of every --config
CONFIG_DIR = SHIPPED_CONFIG_DIR


# --------------------------------------------------------------------------- subcommands


def cmd_paper_table1(args: argparse.Namespace) -> int:
    from rtdaemon.tools.paper import format_table1, plot_table1, run_table1

    result = run_table1(n_bench_calls=args.bench_calls)
    print(format_table1(result))
    if args.json:
        write_json(args.json, result)
        print(f"\nJSON: {args.json}")
    if args.plot:
        plot_table1(result, args.plot)
        print(f"plot: {args.plot}")
    return EXIT_OK


def cmd_bench(args: argparse.Namespace) -> int:
    if args.what == "detection":
        return _bench_detection(args)
    from rtdaemon.tools.bench import cycle_us, machine_info, observer_table, realtime_run

    m = machine_info()
    print(
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy "
        f"{m['numpy']}, pinocchio {m['pinocchio']}, load average (1, 5, 15 min) "
        + " ".join(f"{v:.2f}" for v in m["load_avg_1_5_15"])  # type: ignore[union-attr]
    )
    if args.profiles is not None:
        return _bench_profiles(args, m)
    if args.what == "cycle":
        cfg = _load(args.config or str(CONFIG_DIR / "dcra7.yaml"), kernels=args.kernels)
        r = cycle_us(
            cfg,
            args.calls,
            shadow=not args.no_shadow,
            raw_bus_log=not args.no_frame_log,
            audit=not args.no_audit,
            transport=args.transport,
            audit_writer=args.audit_writer,
            pause_s=args.pause_s,
        )
        print(
            f"one full cycle, {cfg.n_joints} joints, {'CAN FD' if cfg.bus.fd else 'classical'}"
            f" on {args.transport}, lockstep, {cfg.observer.primary}"
            f"{'' if args.no_shadow else ' + ' + str(cfg.observer.shadow) + ' shadow'}, "
            + (
                "no audit trail"
                if args.no_audit
                else "trace"
                + ("" if args.no_frame_log else " + frame log")
                + f", audit writer {r['audit_writer']}"
            )
            + f"; {args.calls} cycles"
            + (f", {args.pause_s * 1e6:g} µs asleep between them" if args.pause_s else "")
        )
        print("  kernels: " + ", ".join(f"{k} {v}" for k, v in r["kernels"].items()))
        for key, label in (("cpu", "loop thread CPU"), ("wall", "wall (incl. writer's GIL)")):
            p = r[key]
            print(
                f"  {label:27} median {p['median']:7.1f}  p90 {p['p90']:7.1f}  p99 "
                f"{p['p99']:7.1f}  p99.9 {p['p99.9']:7.1f}  max {p['max']:8.1f} µs"
            )
        if args.json:
            write_json(args.json, {"machine": m, "cycle_us": r})
        return EXIT_OK
    if args.what == "realtime":
        cfg = _load(args.config or str(CONFIG_DIR / "dcra7.yaml"), kernels=args.kernels)
        from rtdaemon.tools.progress import Progress

        bar = Progress("realtime run", unit="cycles")

        def tick(done: int, total: int) -> None:
            bar.total = total
            bar.update(done)

        r = realtime_run(
            cfg,
            args.period_s,
            args.duration_s,
            args.audit_dir,
            raw_bus_log=not args.no_frame_log,
            progress=tick,
            audit_writer=args.audit_writer,
        )
        bar.done()
        print(
            f"realtime run: {r['cycles_run']} cycles at {1 / r['period_s']:g} Hz over "
            f"{r['wall_s']:.1f} s ({r['trace_rows']} trace rows kept, audit writer "
            f"{r['audit_writer']}); skipped "
            f"{r['cycles_skipped']}, deadline misses {r['deadline_misses']} (late wake-ups, "
            f"overruns {r['overruns']}, skipped periods), decided after the next cycle's "
            f"start {r['decided_after_next_start']}; state {r['state_at_end']}; granted "
            f"{r['granted_rt']}"
        )
        if r.get("kernels"):
            print("  kernels: " + ", ".join(f"{k} {v}" for k, v in r["kernels"].items()))
        for key, label in (
            ("lateness_us", "wake-up lateness"),
            ("work_us", "own work, wall"),
            ("cpu_us", "own work, CPU"),
        ):
            p = r[key]
            print(
                f"  {label:17} p50 {p['p50']:7.1f}  p99 {p['p99']:7.1f}  p99.9 "
                f"{p['p99.9']:8.1f}  max {p['max']:8.1f} µs"
            )
        if r["trips"]:
            print(f"  trips: {r['trips']}")
        if args.json:
            write_json(args.json, {"machine": m, "realtime": r})
        return EXIT_OK

    # --config: that robot alone (a missing or bad file is a config error, exit 2); without it
    # both shipped robots, the paper's planar arm and the DCRA
    if args.config:
        configs = {_load(args.config).robot.name: Path(args.config)}
    else:
        configs = {"planar2": CONFIG_DIR / "planar2.yaml", "dcra7": CONFIG_DIR / "dcra7.yaml"}
    table = observer_table(configs, n_calls=args.calls)
    print(f"one observer update incl. its dynamics terms, {args.calls} calls, µs")
    print(f"{'observer':11} {'robot':8} {'median':>8} {'p90':>8} {'p99':>8} {'p99.9':>8}")
    for kind, robots in table.items():
        for robot, p in robots.items():
            print(
                f"{kind:11} {robot:8} {p['median']:8.2f} {p['p90']:8.2f} {p['p99']:8.2f} "
                f"{p['p99.9']:8.2f}"
            )
    if args.json:
        write_json(args.json, {"machine": m, "observer_step_us": table})
    return EXIT_OK


def _bench_profiles(args: argparse.Namespace, machine: dict[str, Any]) -> int:
    """bench cycle / realtime --profiles: every profile side by side (bench_profiles.py)."""
    from rtdaemon.tools import bench_profiles as bp

    try:
        profiles = bp.parse_profiles(args.profiles)
    except ValueError as exc:
        print(f"rtdaemon: bench --profiles: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    # each profile runs on its shipped config with the full audit: these would say otherwise
    refused = [
        flag
        for flag, on in (
            ("--config", args.config is not None),
            ("--no-audit", args.no_audit),
            ("--no-shadow", args.no_shadow),
            ("--audit-dir", args.audit_dir is not None),
            ("--no-frame-log", args.no_frame_log and args.what == "cycle"),
        )
        if on
    ]
    if args.what not in ("cycle", "realtime") or refused:
        why = ", ".join(refused) if refused else f"bench {args.what}"
        print(
            f"rtdaemon: bench --profiles: not with {why} (cycle and realtime only, each profile "
            "on its shipped config, the full audit; realtime takes --no-frame-log)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    if args.rounds < 1 or args.calls < 1:
        print("rtdaemon: bench --profiles: --rounds and --calls must be >= 1", file=sys.stderr)
        return EXIT_BAD_INPUT

    def tick(k: int, profile: str) -> None:
        print(f"round {k + 1}/{args.rounds}: {profile}", file=sys.stderr, flush=True)

    result = bp.side_by_side(
        args.what,
        profiles,
        args.rounds,
        calls=args.calls,
        transport=args.transport,
        period_s=args.period_s,
        duration_s=args.duration_s,
        no_frame_log=args.no_frame_log,
        kernels=args.kernels or "auto",
        audit_writer=args.audit_writer,
        progress=tick,
    )
    fmt = bp.format_cycle_table if args.what == "cycle" else bp.format_realtime_table
    print(fmt(result))
    if args.json:
        write_json(args.json, {"machine": machine, "profiles": result})
    return EXIT_OK


def _bench_detection(args: argparse.Namespace) -> int:
    """benchmarks/detection_tradeoff.py of this checkout (not part of an installed wheel)."""
    import importlib

    script = Path(__file__).resolve().parents[2] / "benchmarks" / "detection_tradeoff.py"
    if not script.is_file():
        print(
            f"rtdaemon: bench detection: {script} not found (a source checkout has it; an "
            "installed wheel does not)",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    argv = ["--config", args.config or str(CONFIG_DIR / "dcra7.yaml")] + (
        ["--quick"] if args.quick else []
    )
    argv += ["--json", args.json] if args.json else []
    # imported by name (not run as a path): its worker processes must find its functions
    sys.path.insert(0, str(script.parent))
    return int(importlib.import_module("detection_tradeoff").main(argv))


def _load(path: str, period_s: float | None = None, kernels: str | None = None) -> Any:
    import dataclasses

    from rtdaemon.config import KernelChoice, load_config, replace

    cfg = load_config(path)
    if period_s is not None:
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, period_s=period_s))
    if kernels is not None:
        choice = cast(KernelChoice, kernels)  # argparse's choices are KERNEL_CHOICES
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, kernels=choice))
    return cfg


def cmd_check_config(args: argparse.Namespace) -> int:
    from rtdaemon.core.dynamics import RigidBodyModel
    from rtdaemon.fieldbus.budget import bus_budget

    cfg = _load(args.config)
    RigidBodyModel.from_config(cfg)  # the URDF matches the joints
    budget = bus_budget(cfg)
    print(
        f"{cfg.source_path}: valid ({cfg.robot.name}, {cfg.n_joints} joints, "
        f"{cfg.cycle.period_s * 1e3:g} ms cycle, sha256 {cfg.sha256[:16]})"
    )
    print(budget.describe())
    built = kernels_built()
    missing = [step for step, ok in built.items() if not ok]
    choice = cfg.cycle.kernels
    if choice == "python":
        print("kernels: cycle.kernels python: the Python reference runs every step")
    elif not missing:
        print(f"kernels: cycle.kernels {choice}: compiled, built: {', '.join(built)}")
    else:
        runs = "refuses to start" if choice == "compiled" else "runs their Python reference"
        print(
            f"kernels: cycle.kernels {choice}: NOT built: {', '.join(missing)}; the daemon "
            f"{runs} (pip install builds them with a C compiler)"
        )
        if choice == "compiled":
            return EXIT_CHECK_FAILED
    return EXIT_OK if (budget.fits or not budget.applies) else EXIT_CHECK_FAILED


def cmd_config_from_urdf(args: argparse.Namespace) -> int:
    from rtdaemon.tools.config_from_urdf import FromUrdfError, write_config

    try:
        gen = write_config(args.urdf, args.lock, out=args.out, force=args.force)
    except FromUrdfError as err:
        print(f"rtdaemon: config from-urdf: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    assumed = gen.yaml_text.count("# assumed:")
    if args.out is None:
        sys.stdout.write(gen.yaml_text)
        where = "stdout (bus.dbc unset: write the frame set with `rtdaemon frameset`)"
    else:
        where = f"{args.out} and {Path(args.out).with_suffix('.dbc')}"
    print(
        f"rtdaemon: config from-urdf: {len(gen.joint_names)} joints "
        f"({', '.join(gen.joint_names)}) to {where}; {assumed} lines marked `# assumed:`: "
        "review them",
        file=sys.stderr,
    )
    return EXIT_OK


def cmd_frameset(args: argparse.Namespace) -> int:
    from rtdaemon.tools.frameset import frameset_text

    text = frameset_text(args.config)
    if args.out:
        Path(args.out).write_text(text, encoding="ascii")
        print(
            f"{args.out}: frame set of {args.config} written; name it in the config's bus.dbc",
            file=sys.stderr,
        )
    else:
        sys.stdout.write(text)
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from rtdaemon.cycle.service import run_daemon
    from rtdaemon.fieldbus.budget import bus_budget

    cfg = _load(args.config, args.period_s)
    budget = bus_budget(cfg)
    if budget.applies and not budget.fits:
        print(
            f"rtdaemon: refusing to run: the cycle does not fit the bus\n{budget.describe()}",
            file=sys.stderr,
        )
        return EXIT_CHECK_FAILED
    out = run_daemon(cfg, duration_s=args.duration_s, audit_dir=args.audit_dir)
    print(
        f"rtdaemon: {out.cycles} cycles, state {out.state}, {out.trips} trip(s)"
        f"{' (started latched)' if out.start_latched else ''}"
        f"{'; ended latched' if out.latched else ''}; audit: {out.run_dir}"
    )
    return EXIT_LATCHED if out.latched else EXIT_OK


def _control_request(args: argparse.Namespace, cmd: str, **fields: Any) -> dict | None:
    from rtdaemon.cycle.control import control_socket_path, request
    from rtdaemon.cycle.latch import state_directory

    path = args.socket
    # a --config given is read (a missing or bad file is exit 2) even beside --socket: an
    # option is honoured or absent, never silently dropped
    cfg = _load(args.config) if args.config is not None else None
    if path is None:
        cfg = cfg if cfg is not None else _load(str(CONFIG_DIR / "dcra7.yaml"))
        path = control_socket_path(cfg.robot.name, state_directory(cfg.audit.state_directory))
    try:
        return request(path, cmd, timeout_s=args.timeout_s, **fields)
    except (OSError, ValueError) as err:
        print(f"rtdaemon: {cmd}: no answer on {path}: {err}", file=sys.stderr)
        return None


def cmd_status(args: argparse.Namespace) -> int:
    r = _control_request(args, "status")
    if r is None:
        return EXIT_BAD_INPUT
    if args.json:
        write_json("-", r)
    if not r.get("ok"):
        print(f"rtdaemon: status: {r.get('error')}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.json:
        return EXIT_OK
    print(
        f"{r['robot']}: {r['state']}{' (latched)' if r['latched'] else ''}, cycle "
        f"{r['cycle']}, {r['trips']} trip(s){', shutting down' if r['shutting_down'] else ''}"
    )
    t = r.get("last_trip")
    if t:
        print(f"  last trip: cycle {t['cycle']}, {t['reason']} ({t['fault']})")
    c = r["counters"]
    print("  counters: " + ", ".join(f"{k} {v}" for k, v in c.items() if not isinstance(v, dict)))
    a = r["audit"]
    # a live run always has rows and frames on their way to disk: judge what is lost for good
    lost = a.get("lost_so_far")
    health = (
        "writing, nothing lost"
        if not lost and not a["degraded_now"]
        else f"LOSING: {lost} lost so far"
        if lost
        else "DEGRADED"
    )
    print(
        f"  audit: {health}"
        f"{', degraded: ' + ', '.join(a['degraded_now']) if a['degraded_now'] else ''}; "
        f"{r['run_dir']}"
    )
    return EXIT_OK


def _say_payload(r: dict) -> None:
    p = r.get("payload")
    if p is not None:
        print(
            f"payload: {p['mass_kg']:.3f} kg, CoM {_vec(p['com_m'])} m (flange frame), "
            f"inertia {_vec(p['inertia_kgm2'])} kg m^2"
        )
    e = r.get("payload_estimate")
    if e is None:
        print("resting estimate: none yet (the arm has not rested long enough)")
        return
    mass_se = "unknown" if e["mass_se_kg"] is None else f"{e['mass_se_kg']:.3f}"
    print(
        f"resting estimate: {e['mass_kg']:.3f} +- {mass_se} kg, CoM "
        f"{_vec(e['com_m'])} +- {_vec(e['com_se_m'])} m, {e['postures']} posture(s), "
        f"{e['samples']} sample(s), rank {e['rank']} of 4"
        + ("" if e["complete"] else " (incomplete: rest in more postures)")
    )


def _vec(v: list) -> str:
    return "[" + ", ".join("unknown" if x is None else f"{x:.4f}" for x in v) + "]"


def cmd_payload(args: argparse.Namespace) -> int:
    if args.show:
        r = _control_request(args, "payload", show=True)
    elif args.confirm_estimate:
        r = _control_request(args, "payload", confirm_estimate=True)
    elif args.mass_kg is not None:
        fields: dict[str, Any] = {"mass_kg": args.mass_kg, "com_m": args.com_m or [0.0] * 3}
        if args.inertia_kgm2 is not None:
            fields["inertia_kgm2"] = args.inertia_kgm2
        r = _control_request(args, "payload", **fields)
    else:
        print(
            "rtdaemon: payload: give --mass-kg (and --com-m), --show or --confirm-estimate",
            file=sys.stderr,
        )
        return EXIT_BAD_INPUT
    if r is None:
        return EXIT_BAD_INPUT
    if not r.get("ok"):
        print(f"rtdaemon: payload: {r.get('error')}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if args.show:
        _say_payload(r)
        return EXIT_OK
    if r["granted"]:
        q = r["requested"]
        print(f"payload accepted: {q['mass_kg']:.3f} kg, CoM {_vec(q['com_m'])} m; {r['why']}")
        return EXIT_OK
    print(f"payload refused: {r['why']}")
    return EXIT_CHECK_FAILED


def cmd_rearm(args: argparse.Namespace) -> int:
    r = _control_request(args, "rearm")
    if r is None:
        return EXIT_BAD_INPUT
    if not r.get("ok"):
        print(f"rtdaemon: rearm: {r.get('error')}", file=sys.stderr)
        return EXIT_BAD_INPUT
    if r["granted"]:
        print(f"re-armed at cycle {r['cycle']}: {r['state']}")
        return EXIT_OK
    print(f"re-arm refused: {r['why']}")
    return EXIT_CHECK_FAILED


def cmd_report(args: argparse.Namespace) -> int:
    from rtdaemon.tools.report import run_dir_problem, runs_under, write_report

    run_dir = Path(args.dir)
    problem = run_dir_problem(run_dir)
    if problem is not None and args.latest and runs_under(run_dir):
        # the parent of runs, asked for its newest: said on stderr, so nobody signs the wrong one
        run_dir = runs_under(run_dir)[-1]
        print(f"rtdaemon: report: the latest run under {args.dir}: {run_dir}", file=sys.stderr)
        problem = None
    if problem is not None:
        print(f"rtdaemon: report: {problem}", file=sys.stderr)
        return EXIT_BAD_INPUT
    text = write_report(run_dir)
    if not args.quiet:
        print(text)
    print(
        f"rtdaemon: report: {run_dir / 'report.md'} and {run_dir / 'report.html'} (PNGs "
        "embedded) written",
        file=sys.stderr,
    )
    return EXIT_OK


_DEMO_COLUMNS = (
    "scenario",
    "onset s",
    "detected s",
    "delay ms",
    "joints",
    "link",
    "STOP",
    "lag",
    "F@det N",
    "peak N",
    "force ms",
    "expect",
)


def _demo_row(e: dict) -> list[str]:
    def f(v: Any, fmt: str) -> str:
        return "—" if v is None else format(v, fmt)

    stop = "yes" if e["stop_sent_s"] is not None else "no"
    ok = (
        "ok"
        if e["expect"]["ok"]
        else "FAILED: " + ", ".join(k for k, v in e["expect"]["checks"].items() if not v)
    )
    return [
        e["name"],
        f(e["contact_onset_s"], ".3f"),
        f(e["detected_s"], ".3f"),
        f(e["detection_delay_ms"], ".0f"),
        ",".join(map(str, e["joints"])) or "—",
        f(e["link"], "d"),
        stop,
        f(e["stop_cycle_lag"], "d"),
        f(e.get("force_at_detection_n"), ".0f"),
        f(e["peak_force_n"], ".0f"),
        f(e["force_duration_ms"], ".0f"),
        ok,
    ]


def _print_table(rows: list[list[str]]) -> None:
    widths = [max(len(c), *(len(r[i]) for r in rows)) for i, c in enumerate(_DEMO_COLUMNS)]
    print("  ".join(c.ljust(w) for c, w in zip(_DEMO_COLUMNS, widths, strict=True)))
    print("  ".join("-" * w for w in widths))
    for r in rows:
        print("  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)))


def _run_scenarios(cfg: Any, scenarios: list[Any], out: str, json_path: str | None) -> int:
    """Run each scenario (a name, a path or a Scenario) and print the verdict table."""
    from rtdaemon.tools.progress import Progress
    from rtdaemon.tools.simulate import simulate

    entries = []
    for i, sc in enumerate(scenarios):
        name = getattr(sc, "name", str(sc))
        bar = Progress(f"  scenario {i + 1}/{len(scenarios)} {name}", unit="cycles")

        def tick(done: int, total: int, bar: Progress = bar) -> None:
            bar.total = total  # the scenario's cycles, known once simulate has loaded it
            bar.update(done)

        entry = simulate(cfg, sc, audit_parent=out, progress=tick)
        bar.done()
        entries.append(entry)
        print(f"  {entry['name']}: report in {entry['run_dir']}/report.md", flush=True)
    print()
    _print_table([_demo_row(e) for e in entries])
    for e in entries:
        if "cushion" in e:
            for ep in e["cushion"]["episodes"]:
                print(
                    f"cushion impact at {ep['onset_s']:.3f} s: RMS error vs true tau_ext "
                    + ", ".join(
                        f"{k.split('_')[-1]} {v:.2f} Nm"
                        for k, v in ep.items()
                        if k.startswith("rms_vs_true")
                    )
                )
    if json_path:
        write_json(json_path, {"scenarios": entries, "config_sha256": cfg.sha256})
        print(f"\nJSON: {json_path}")
    return EXIT_OK if all(e["expect"]["ok"] for e in entries) else EXIT_CHECK_FAILED


def cmd_demo(args: argparse.Namespace) -> int:
    from rtdaemon.tools.simulate import DEMO_SCENARIOS, SHIPPED_SCENARIOS_ROBOT
    from sim_bus.generated import GenerationError, generate_scenarios, write_scenarios

    cfg = _load(args.config)
    # the shipped scenarios are written for dcra7's geometry; any other robot gets its own
    generated = args.generated or cfg.robot.name != SHIPPED_SCENARIOS_ROBOT
    scenarios: list[Any] = list(DEMO_SCENARIOS)
    try:
        if args.write_scenarios:
            paths = write_scenarios(cfg, args.write_scenarios, seed=args.seed)
            print(
                f"rtdaemon demo: {len(paths)} generated scenarios written to {args.write_scenarios}"
            )
            return EXIT_OK
        if generated:
            scenarios = list(generate_scenarios(cfg, seed=args.seed))
    except GenerationError as err:
        print(f"rtdaemon: demo: {cfg.source_path}: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    _say_setup(
        "demo",
        cfg,
        f"{len(scenarios)} scenarios generated for it (seed {args.seed})"
        if generated
        else "the shipped scenarios",
    )
    return _run_scenarios(cfg, scenarios, args.out, args.json)


def _say_setup(command: str, cfg: Any, what: str) -> None:
    """The header of `demo` and `simulate`: what ran against what (config, bus, clock,
    observers, thresholds), so a table is never read without its settings."""
    wire = f"'virtual' ({'CAN FD' if cfg.bus.fd else 'classical CAN'})"
    if cfg.bus.profile != "native":
        wire = f"bus.profile {cfg.bus.profile}, channel {cfg.bus.channel}"
    print(
        f"rtdaemon {command}: simulated {cfg.robot.name} and the daemon on {wire}, lockstep, "
        f"{cfg.cycle.period_s * 1e3:g} ms cycle, "
        f"{cfg.observer.primary} (shadow {cfg.observer.shadow}), thresholds "
        f"{', '.join(f'{t:g}' for t in cfg.detection.thresholds_nm)} Nm; config "
        f"{cfg.source_path} (sha256 {cfg.sha256[:12]}); {what}",
        flush=True,
    )


def cmd_simulate(args: argparse.Namespace) -> int:
    from rtdaemon.tools.simulate import scenario_path

    cfg = _load(args.config)
    _say_setup("simulate", cfg, f"scenario {scenario_path(args.scenario)}")
    return _run_scenarios(cfg, [args.scenario], args.out, args.json)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from rtdaemon.tools.calibrate import command

    return command(args.runs, args.config, args.margin, args.out, args.accept_false_alarms)


def _control_socket_args(parser: argparse.ArgumentParser) -> None:
    """The arguments every command that talks to a running daemon takes."""
    parser.add_argument(
        "--socket",
        default=None,
        help="the daemon's control socket (default: "
        "<robot>.sock in $RUNTIME_DIRECTORY, else the state directory)",
    )
    parser.add_argument(
        "--config",
        default=None,
        help="the daemon's config, for the default socket path (default: the "
        "shipped dcra7; read and checked whenever given)",
    )
    parser.add_argument(
        "--timeout-s", type=float, default=5.0, help="wait this long for the answer"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rtdaemon",
        description="Real-time collision detection for collaborative robot "
        "arms: MESO observer on CAN, with a simulated arm to run against.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {software_version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    paper = sub.add_parser("paper", help="reproduce the paper's simulation results")
    paper_sub = paper.add_subparsers(dest="experiment", required=True)
    t1 = paper_sub.add_parser("table1", help="Sec. 4 / Table 1 / Fig. 3 on the planar 2-DOF arm")
    t1.add_argument("--json", metavar="FILE", help="write the figures as JSON ('-' for stdout)")
    t1.add_argument("--plot", metavar="FILE.png", help="write the Fig. 3 style plot")
    t1.add_argument(
        "--bench-calls",
        type=int,
        default=20_000,
        help="observer updates timed per observer and robot (default 20000)",
    )
    t1.set_defaults(func=cmd_paper_table1)

    bench = sub.add_parser(
        "bench",
        help="benchmarks: observer updates, one full cycle, a realtime run (µs percentiles)",
    )
    bench.add_argument(
        "what",
        nargs="?",
        choices=("observers", "cycle", "realtime", "detection"),
        default="observers",
        help="observers (default): one observer update "
        "per kind and robot; cycle: one full daemon cycle; realtime: the daemon "
        "on the realtime clock; detection: the detection trade-off benchmark",
    )
    bench.add_argument(
        "--quick",
        action="store_true",
        help="detection: the ~1-minute smoke version of the trade-off benchmark",
    )
    bench.add_argument("--calls", type=int, default=20_000, help="updates / cycles timed")
    bench.add_argument(
        "--config",
        default=None,
        help="the robot's config (default: "
        "observers both shipped robots, planar2 and dcra7; the others dcra7)",
    )
    bench.add_argument("--period-s", type=float, default=0.00025, help="realtime: the period")
    bench.add_argument("--duration-s", type=float, default=10.0, help="realtime: how long")
    bench.add_argument("--audit-dir", default=None, help="realtime: keep the run's audit here")
    bench.add_argument(
        "--no-frame-log",
        action="store_true",
        help="cycle, realtime: without the raw frame log (shows what it costs)",
    )
    bench.add_argument(
        "--no-shadow", action="store_true", help="cycle: without the shadow observer"
    )
    bench.add_argument(
        "--transport",
        choices=("inprocess", "virtual"),
        default="inprocess",
        help="cycle: the in-process bus (default: no copy per frame; measures the daemon) or "
        "python-can's virtual (deep-copies every frame)",
    )
    bench.add_argument(
        "--audit-writer",
        choices=("thread", "process"),
        default=None,
        help="cycle, realtime: the audit writer a thread of the daemon or a process of its "
        "own (default: the config's audit.writer)",
    )
    bench.add_argument(
        "--no-audit",
        action="store_true",
        help="cycle: without the audit trail at all (shows what it costs)",
    )
    bench.add_argument(
        "--pause-s",
        type=float,
        default=0.0,
        help="cycle: sleep this long between cycles, outside the timing (a realtime period's "
        "idle part: the caches the next cycle finds; default 0, back to back)",
    )
    bench.add_argument(
        "--kernels",
        choices=("auto", "compiled", "python"),
        default=None,
        help="cycle, realtime: the hot path's compiled kernels or the Python reference "
        "(cycle.kernels; default: the config's, auto)",
    )
    bench.add_argument(
        "--profiles",
        nargs="?",
        const=",".join(("native", "cia402", "ethercat")),
        default=None,
        metavar="P,P,...",
        help="cycle, realtime: native, cia402, ethercat side by side in one run, each on its "
        "shipped config, alternated over --rounds (alone: all three; one that cannot run "
        "here says why; ethercat in unshare -n with a veth pair, as root)",
    )
    bench.add_argument(
        "--rounds", type=int, default=3, help="with --profiles: rounds, alternated (default 3)"
    )
    bench.add_argument(
        "--json",
        metavar="FILE",
        help="write the figures as JSON ('-' for stdout, the text then on stderr)",
    )
    bench.set_defaults(func=cmd_bench)

    demo = sub.add_parser(
        "demo",
        help="the simulated arm and the daemon through the paper's "
        "impacts, clamp and free motion (dcra7), or through scenarios "
        "generated for the robot (any other); prints the detection table",
    )
    demo.add_argument(
        "--config",
        default=str(CONFIG_DIR / "dcra7.yaml"),
        help="the robot's config (default: the shipped dcra7)",
    )
    demo.add_argument("--out", default="runs", help="parent of the audit directories")
    demo.add_argument(
        "--json",
        metavar="FILE",
        help="write the detection table as JSON ('-' for stdout, the text then on stderr)",
    )
    demo.add_argument(
        "--generated",
        action="store_true",
        help="the scenarios generated from "
        "the config (sim_bus/generated.py) even for dcra7 (any other robot gets "
        "them anyway)",
    )
    demo.add_argument(
        "--seed", type=int, default=0, help="seed of the generator's posture search (default 0)"
    )
    demo.add_argument(
        "--write-scenarios",
        metavar="DIR",
        default=None,
        help="write the "
        "generated scenarios as YAML into DIR (to read, edit, `simulate "
        "--scenario FILE`) and exit",
    )
    demo.set_defaults(func=cmd_demo)

    sim = sub.add_parser("simulate", help="one scenario against the simulated arm")
    sim.add_argument(
        "--config",
        default=str(CONFIG_DIR / "dcra7.yaml"),
        help="the robot's config (default: the shipped dcra7)",
    )
    sim.add_argument("--scenario", required=True, help="a name under config/scenarios or a path")
    sim.add_argument("--out", default="runs", help="parent of the audit directory")
    sim.add_argument(
        "--json",
        metavar="FILE",
        help="write the result as JSON ('-' for stdout, the text then on stderr)",
    )
    sim.set_defaults(func=cmd_simulate)

    check = sub.add_parser("check-config", help="validate a config; print the bus budget")
    check.add_argument("config", help="the config file")
    check.set_defaults(func=cmd_check_config)

    fs = sub.add_parser("frameset", help="write the robot's DBC (frame set) from its config")
    fs.add_argument("config", help="the robot's config (its joints and cycle period)")
    fs.add_argument("--out", metavar="FILE", help="write here instead of to stdout")
    fs.set_defaults(func=cmd_frameset)

    run = sub.add_parser("run", help="the daemon on the configured bus, realtime clock")
    run.add_argument("--config", required=True, help="the daemon's config")
    run.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="stop after this long (default: until SIGTERM)",
    )
    run.add_argument("--period-s", type=float, default=None, help="override cycle.period_s")
    run.add_argument(
        "--audit-dir",
        default=None,
        help="parent of the run directory (default: the config's audit.directory)",
    )
    run.set_defaults(func=cmd_run)

    for name, fn, text in (
        (
            "status",
            cmd_status,
            "ask a running daemon for its state, latch, "
            "cycle, last trip, counters and audit health",
        ),
        (
            "rearm",
            cmd_rearm,
            "ask a running daemon to re-arm (the same "
            "checks as SIGUSR1); exit 1 with the reason when refused",
        ),
    ):
        c = sub.add_parser(name, help=text)
        _control_socket_args(c)
        if name == "status":
            c.add_argument("--json", action="store_true", help="the reply as JSON on stdout")
        c.set_defaults(func=fn)

    pay = sub.add_parser(
        "payload",
        help="set the running daemon's payload, show it and the "
        "resting estimate, or apply the estimate; exit 1 with the reason when "
        "refused",
    )
    what = pay.add_mutually_exclusive_group(required=True)
    what.add_argument("--mass-kg", type=float, default=None, help="payload mass")
    what.add_argument(
        "--show", action="store_true", help="print the current payload and the resting estimate"
    )
    what.add_argument(
        "--confirm-estimate",
        action="store_true",
        help="apply the current resting estimate (refused when there is none or it is incomplete)",
    )
    pay.add_argument(
        "--com-m",
        type=float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="centre of mass in the flange frame (default 0 0 0)",
    )
    pay.add_argument(
        "--inertia-kgm2",
        type=float,
        nargs=3,
        default=None,
        metavar=("IXX", "IYY", "IZZ"),
        help="principal moments about the CoM (default 0 0 0: a point mass)",
    )
    _control_socket_args(pay)
    pay.set_defaults(func=cmd_payload)

    from rtdaemon.tools.replay import add_replay_parser

    add_replay_parser(sub)

    cal = sub.add_parser(
        "calibrate",
        help="identify link friction and payload from "
        "free-motion runs; propose thresholds as a config fragment",
    )
    cal.add_argument(
        "runs", nargs="+", metavar="RUN_DIR", help="run directories (trace.bin + trace.dtype.json)"
    )
    cal.add_argument(
        "--config",
        default=str(CONFIG_DIR / "dcra7.yaml"),
        help="the config the runs were recorded with (default: the shipped dcra7)",
    )
    cal.add_argument(
        "--margin",
        type=float,
        default=1.5,
        help="threshold = margin x the residual envelope (default 1.5)",
    )
    cal.add_argument(
        "--out",
        metavar="FRAGMENT.yaml",
        default=None,
        help="write the fragment here (default: print it)",
    )
    cal.add_argument(
        "--accept-false-alarms",
        action="store_true",
        help="use simulated runs in which the daemon alarmed while the ground "
        "truth (sim_truth.bin) shows no contact",
    )
    cal.set_defaults(func=cmd_calibrate)

    conf = sub.add_parser("config", help="make configs")
    conf_sub = conf.add_subparsers(dest="config_command", required=True)
    fu = conf_sub.add_parser(
        "from-urdf",
        help="a complete config from a URDF: its joints, "
        "limits, velocities and efforts; every other value a stated "
        "default marked `# assumed:`",
    )
    fu.add_argument("urdf", metavar="URDF", help="the robot's URDF file")
    fu.add_argument(
        "--lock",
        action="append",
        default=[],
        metavar="JOINT[=POS]",
        help="fix this joint (a finger) at POS (rad or m; default 0, clamped into "
        "its range) through Pinocchio's reduced model; repeatable",
    )
    fu.add_argument(
        "--out",
        metavar="FILE.yaml",
        default=None,
        help="write the config here and its frame set to FILE.dbc, naming the "
        "URDF relative to FILE (default: the config on stdout)",
    )
    fu.add_argument("--force", action="store_true", help="overwrite --out and its .dbc")
    fu.set_defaults(func=cmd_config_from_urdf)

    report = sub.add_parser(
        "report",
        help="the run's report: summary, every trip zoomed and "
        "in full, latencies, timeline, plots (report.md, report.html)",
    )
    report.add_argument(
        "dir",
        help="a run directory (exit 2 for anything else: an empty "
        "directory, or the parent of runs, whose runs are listed)",
    )
    report.add_argument(
        "--latest",
        action="store_true",
        help="DIR is the parent of runs (audit.directory): report its newest",
    )
    report.add_argument(
        "--quiet", action="store_true", help="write the files only; print nothing to stdout"
    )
    report.set_defaults(func=cmd_report)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        # `--json -`: the JSON alone on stdout, every text line on stderr
        with json_on_stdout(getattr(args, "json", None)):
            code = int(args.func(args))
            sys.stdout.flush()  # a closed pipe shows here, not at the interpreter's exit
        return code
    except BrokenPipeError:
        # the reader went away (`| head -1`): end quietly, as shell tools do (128 + SIGPIPE);
        # stdout goes to /dev/null so the interpreter's own flush at exit cannot raise again
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return EXIT_BROKEN_PIPE
    except ConfigError as err:
        print(f"rtdaemon: config error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (DriversError, DynamicsError, KernelError) as err:
        print(f"rtdaemon: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except AuditError as err:  # the audit directory cannot be created or written
        print(f"rtdaemon: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
