"""What the simulated drives cost per SYNC, split into plant, controller and the node's own work.

``python benchmarks/sim_node_cycle.py [--cycles 2000] [--rounds 3] [--scenario NAME]
[--substep-s S]``

The node answers SYNC frames on a private python-can ``virtual`` channel (no daemon: a bare
master sends SYNC and drains the answers). Per cycle it times ``SimNode.service`` as a whole
and, inside it, ``plant.advance`` and ``controller.update``; what remains is the node's own
work (sample the sensors, encode and send, record the ground truth, contacts, lost frames).
Three arms, interleaved: the moving-J1 scenario of the simulator tests (exact arm), and a
shipped scenario (``--scenario``, default impact_fast, obeying no STOP: the arm keeps pressing
after the contact) once on the exact arm and once on its ``plant:`` (the as-built arm).
Prints median and p99 per round. Not a test: the realtime
two-process rig needs the whole ``service`` to stay well under one period; this says how far.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import sys
import time
from pathlib import Path

import numpy as np

from drivers import make_message, next_counter, open_bus
from rtdaemon.config import frame_codec, load_config
from rtdaemon.tools.bench import machine_info
from rtdaemon.tools.simulate import scenario_path
from sim_bus.node import SimNode
from sim_bus.scenario import load_scenario, scenario_from_mapping

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "sim_bus"))
from moving import MOVING  # noqa: E402

_channels = itertools.count()


def one_round(cfg, scenario, cycles: int) -> dict[str, np.ndarray]:
    channel = f"bench_sim_node_{next(_channels)}"
    master, robot = (open_bus("virtual", channel, fd=True) for _ in range(2))
    codec = frame_codec(cfg)  # the config's bus.dbc
    try:
        node = SimNode(cfg, scenario, robot)
        spent = {"plant": 0.0, "ctrl": 0.0}

        def timed(fn, key):
            def wrapper(*args):
                t0 = time.perf_counter()
                try:
                    return fn(*args)
                finally:
                    spent[key] += time.perf_counter() - t0

            return wrapper

        node.plant.advance = timed(node.plant.advance, "plant")
        node.controller.update = timed(node.controller.update, "ctrl")
        out = {k: np.zeros(cycles) for k in ("service", "plant", "ctrl", "node")}
        alive = 0
        for k in range(cycles + 50):
            master.send(make_message(codec.sync_id, codec.encode_sync(k % 65536, alive), fd=True))
            alive = next_counter(alive)
            spent.update(plant=0.0, ctrl=0.0)
            t0 = time.perf_counter()
            node.service()
            total = time.perf_counter() - t0
            while master.recv(timeout=0) is not None:
                pass
            if k >= 50:  # the first cycles warm caches and allocate the truth buffers
                i = k - 50
                out["service"][i] = total
                out["plant"][i] = spent["plant"]
                out["ctrl"][i] = spent["ctrl"]
                out["node"][i] = total - spent["plant"] - spent["ctrl"]
        return {k: v * 1e6 for k, v in out.items()}
    finally:
        master.shutdown()
        robot.shutdown()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument(
        "--scenario",
        default="impact_fast",
        help="a shipped scenario, run on the exact arm and on its plant: section",
    )
    ap.add_argument(
        "--substep-s",
        type=float,
        default=None,
        help="the plant's RK4 sub-step (default: the config's; the two-process rig uses 1e-4)",
    )
    args = ap.parse_args(argv)
    cfg = load_config(args.config)
    if args.substep_s is not None:
        cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, substep_s=args.substep_s))
    shipped = load_scenario(scenario_path(args.scenario), cfg)
    arms = {
        "moving J1, exact arm": scenario_from_mapping(MOVING, cfg),
        f"{args.scenario}, exact arm": dataclasses.replace(shipped, plant=None),
        f"{args.scenario}, its plant": shipped,
    }
    print(f"machine: {machine_info()}")
    print(f"µs per SYNC, {args.cycles} cycles per round, rounds interleaved")
    print(
        f"{'arm':32s} {'round':>5s} "
        + " ".join(f"{k + ' p50/p99':>18s}" for k in ("service", "plant", "ctrl", "node"))
    )
    for r in range(args.rounds):
        for name, sc in arms.items():
            t = one_round(cfg, sc, args.cycles)
            cells = " ".join(
                f"{np.median(v):8.0f}/{np.percentile(v, 99):<9.0f}" for v in t.values()
            )
            print(f"{name:32s} {r + 1:5d} {cells}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
