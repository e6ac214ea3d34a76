"""``python -m sim_bus --config C --scenario S [--out DIR]``: the simulated robot as a process.

Opens the bus the config's ``bus`` section names (through :func:`drivers.open_bus`, never
python-can's config files), answers SYNCs in real time until the scenario's duration of plant
time has passed or SIGTERM/SIGINT arrives, then writes ``DIR/sim_truth.npz`` (the per-cycle
ground truth) and ``DIR/sim_summary.json`` (:meth:`SimNode.truth_summary`).

Bus errors while running (an undecodable datagram, an interface going down) never end the
process: the node counts them, reports each onset on stderr and keeps answering SYNCs
(:mod:`sim_bus.node`); the totals are in ``sim_summary.json`` (``bus_errors``) and in one
closing stderr line.

Exit codes: 0 done; 2 bad config, scenario or bus (one line on stderr naming file and key).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from drivers import BusConfigError, open_bus
from rtdaemon.config import ConfigError, load_config
from rtdaemon.core.dynamics import DynamicsError
from sim_bus.contact import ContactError
from sim_bus.node import SimNode
from sim_bus.scenario import load_scenario

EXIT_OK = 0
EXIT_USAGE = 2


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sim_bus", description=__doc__.splitlines()[0])
    parser.add_argument("--config", required=True, help="robot config YAML (its bus section)")
    parser.add_argument("--scenario", required=True, help="scenario YAML")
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
    try:
        cfg = load_config(args.config)
        scenario = load_scenario(args.scenario, cfg)
        if cfg.bus.profile == "ethercat":
            # a simulated EtherCAT line on the simulator's end of the veth pair, not a CAN bus
            from sim_bus.ecat.network import main as ethercat_main

            return ethercat_main(cfg, scenario, args)
        b = cfg.bus
        bus = open_bus(
            b.interface,
            b.channel,
            fd=b.fd,
            bitrate=b.bitrate,
            data_bitrate=b.data_bitrate,
            receive_own_messages=b.receive_own_messages,
        )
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


if __name__ == "__main__":
    sys.exit(main())
