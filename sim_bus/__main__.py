"""``python -m sim_bus --config C --scenario S [--out DIR]``: the simulated robot as a process.

Opens the bus the config's ``bus`` section names (through :func:`drivers.open_bus`, never
python-can's config files), answers SYNCs in real time until the scenario's duration of plant
time has passed or SIGTERM/SIGINT arrives, then writes ``DIR/sim_truth.npz`` (the per-cycle
ground truth) and ``DIR/sim_summary.json`` (:meth:`SimNode.truth_summary`).

Bus errors while running (an undecodable datagram, an interface going down) never end the
process: the node counts them, reports each onset on stderr and keeps answering SYNCs
(:mod:`sim_bus.node`); the totals are in ``sim_summary.json`` (``bus_errors``) and in one
closing stderr line.

``python -m sim_bus --config C --hold [--torque-step JOINT:T_S:NM] [--out DIR]``: drives that
hold a pose and answer every SYNC, no plant (:mod:`sim_bus.hold`), for machines too slow for the
simulated robot in real time; writes ``DIR/hold.json`` (the STOPs it received).

Exit codes: 0 done; 2 bad config, scenario, option or bus (one line on stderr naming file and
key, or argparse's usage error).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drivers import BusConfigError
from drivers.bus import open_configured_bus
from rtdaemon.config import Config, ConfigError, load_config
from rtdaemon.core.dynamics import DynamicsError
from sim_bus.contact import ContactError
from sim_bus.node import SimNode
from sim_bus.scenario import load_scenario

EXIT_OK = 0
EXIT_USAGE = 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_bus", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="robot config YAML (its bus section)")
    parser.add_argument("--scenario", default=None, help="scenario YAML (required without --hold)")
    parser.add_argument(
        "--hold",
        action="store_true",
        help="no plant: drives holding --hold-q-rad that answer every SYNC (sim_bus.hold)",
    )
    parser.add_argument(
        "--hold-q-rad",
        default=None,
        help="--hold only: the pose held, one comma-separated angle per joint (default: zeros)",
    )
    parser.add_argument(
        "--torque-step",
        default=None,
        metavar="JOINT:T_S:NM",
        help="--hold only: the DAQ reports NM more on JOINT (1-based) from T_S seconds of the "
        "daemon's cycles after the first SYNC on (the contact)",
    )
    parser.add_argument(
        "--out",
        default=None,
        help="directory for sim_truth.npz and sim_summary.json (default: none written)",
    )
    parser.add_argument(
        "--duration-s",
        type=float,
        default=None,
        help="plant time to run (default: the scenario's duration_s)",
    )
    parser.add_argument(
        "--heartbeat-consumer-s",
        type=float,
        default=None,
        help="the drives brake when the daemon's heartbeat (or SYNC) is silent "
        "this long (default: the node's 30 ms)",
    )
    parser.add_argument(
        "--fault",
        action="append",
        default=[],
        help="ethercat profile only: inject KIND@CYCLE[:SUBDEVICE] (sim_bus.ecat.network)",
    )
    args = parser.parse_args(argv)
    if args.hold and args.scenario is not None:
        parser.error("--hold takes no --scenario (the drives hold a pose, no plant runs)")
    if not args.hold and args.scenario is None:
        parser.error("--scenario is required (or --hold)")
    if not args.hold and (args.torque_step is not None or args.hold_q_rad is not None):
        parser.error("--torque-step and --hold-q-rad need --hold")
    if args.hold and (args.fault or args.heartbeat_consumer_s is not None):
        parser.error("--hold takes no --fault or --heartbeat-consumer-s (no simulated drives)")
    if args.duration_s is not None and not (np.isfinite(args.duration_s) and args.duration_s > 0):
        parser.error(f"--duration-s {args.duration_s}: must be a finite time > 0")
    try:
        cfg = load_config(args.config)
        if args.hold:
            return _hold(parser, cfg, args)
        scenario = load_scenario(args.scenario, cfg)
        if cfg.bus.profile == "ethercat":
            # a simulated EtherCAT line on the simulator's end of the veth pair, not a CAN bus
            from sim_bus.ecat.network import main as ethercat_main

            return ethercat_main(cfg, scenario, args)
        bus = open_configured_bus(cfg.bus)
    except ConfigError as exc:
        print(f"sim_bus: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (BusConfigError, DynamicsError) as exc:
        print(
            f"sim_bus: {args.config}: bus: {exc}"
            if isinstance(exc, BusConfigError)
            else f"sim_bus: {args.config}: robot.urdf: {exc}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    try:
        try:
            extra = (
                {}
                if args.heartbeat_consumer_s is None
                else {"heartbeat_consumer_s": args.heartbeat_consumer_s}
            )
            if cfg.bus.profile == "cia402":
                from sim_bus.cia402 import Cia402SimNode

                # its own process: run_standalone serves SDO and NMT from the start, no pump
                node = Cia402SimNode(cfg, scenario, bus, pump=False, **extra)
            else:
                node = SimNode(cfg, scenario, bus, **extra)
        except ContactError as exc:
            print(f"sim_bus: {args.scenario}: {exc}", file=sys.stderr)
            return EXIT_USAGE
        node.run_standalone(args.duration_s)
    finally:
        try:
            bus.shutdown()
        except Exception as exc:  # noqa: BLE001  (the run is over; its results still count)
            print(f"sim_bus: bus shutdown failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    if node.bus_errors:
        print(
            f"sim_bus: {sum(node.bus_errors.values())} bus error(s) survived "
            f"({dict(node.bus_errors)}, {node.bus_error_onsets} onset(s)); last: "
            f"{node.bus_error_last}",
            file=sys.stderr,
        )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(out / "sim_truth.npz", **node.truth_arrays())
        (out / "sim_summary.json").write_text(json.dumps(node.truth_summary(), indent=2) + "\n")
    return EXIT_OK


def _hold(parser: argparse.ArgumentParser, cfg: Config, args: argparse.Namespace) -> int:
    """``--hold``: the options checked against the config (argparse's usage error, exit 2),
    then :func:`sim_bus.hold.run_hold` on the config's bus."""
    from sim_bus.hold import parse_torque_step, run_hold

    if cfg.bus.profile != "native":
        parser.error(
            f"--hold: {args.config}: bus.profile {cfg.bus.profile!r}: the holding drives "
            "speak the native profile only"
        )
    step = None
    if args.torque_step is not None:
        try:
            step = parse_torque_step(args.torque_step, cfg.n_joints)
        except ValueError as exc:
            parser.error(f"--torque-step {exc}")
    q0 = None
    if args.hold_q_rad is not None:
        try:
            q0 = np.array([float(v) for v in args.hold_q_rad.split(",")])
        except ValueError:
            parser.error(f"--hold-q-rad {args.hold_q_rad!r}: not comma-separated numbers")
        if q0.shape != (cfg.n_joints,) or not np.isfinite(q0).all():
            parser.error(f"--hold-q-rad {args.hold_q_rad!r}: {cfg.n_joints} finite angles expected")
    try:
        bus = open_configured_bus(cfg.bus)
    except BusConfigError as exc:
        print(f"sim_bus: {args.config}: bus: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        run_hold(
            cfg,
            bus,
            step=step,
            q0_rad=q0,
            duration_s=args.duration_s,
            out=None if args.out is None else Path(args.out),
        )
    finally:
        try:
            bus.shutdown()
        except Exception as exc:  # noqa: BLE001  (the run is over; its record is written)
            print(f"sim_bus: bus shutdown failed: {type(exc).__name__}: {exc}", file=sys.stderr)
    return EXIT_OK


if __name__ == "__main__":
    sys.exit(main())
