"""What checking one cycle's source frames costs: frame by frame (the reference) or as a batch.

``python benchmarks/cycle_decode.py [--config C] [--joints N] [--classical] [--calls 5000]
[--rounds 3]``

One cycle's frames (every encoder and the torque frame(s), valid, counters advancing) are
encoded once per counter value; a timed call is one cycle through a collector:
``begin_cycle``, every frame in, ``end_cycle``, with plausibility bounds from the config.
``reference``: :class:`rtdaemon.fieldbus.collect.FrameCollector`, ``accept`` per frame;
``batch``: :class:`rtdaemon.fieldbus.batch.BatchCollector`, ``gather`` per frame and the batch
check in ``end_cycle``, its numpy path (``kernels="python"``); ``batch-compiled``: the same with
its compiled kernel (:mod:`rtdaemon.fieldbus._flush_kernel`). They alternate (reference,
batch, batch-compiled, reference, ...) for
``--rounds`` rounds so both see the same load; each call is timed on its own
(``rtdaemon.tools.bench.time_calls``, garbage collector off). ``--joints N`` uses a frame set
generated for N joints like the config's first joint (``drivers.frameset_gen``). The load
average is printed with the figures: read them with it. Not a test: no pass/fail.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from drivers import FrameCodec
from drivers.frameset import compile_dbc_bytes
from drivers.frameset_gen import generate_dbc
from rtdaemon.config import frame_codec, load_config
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.fieldbus.batch import BatchCollector
from rtdaemon.fieldbus.collect import FrameCollector
from rtdaemon.tools.bench import machine_info, time_calls

ROOT = Path(__file__).resolve().parents[1]


def _cycles(codec: FrameCodec, fd: bool) -> list[list[tuple[int, bytearray]]]:
    """One cycle's source frames for each of the 15 alive counter values, the arm still."""
    n = codec.n_joints
    out = []
    for counter in range(15):
        frames = [
            (codec.encoder_ids[j], bytearray(codec.encode_encoder(j, 0.1 * j, 0.0, 0, counter)))
            for j in range(n)
        ]
        frames += [
            (can_id, bytearray(data))
            for can_id, data in codec.encode_torques([1.0] * n, 0, counter, fd=fd)
        ]
        out.append(frames)
    return out


def _cycle_fn(collector: FrameCollector, cycles: list, batch: bool):  # noqa: ANN202
    take = collector.gather if batch else collector.accept  # type: ignore[attr-defined]

    k = [0]  # its own cycle count: time_calls restarts i after the warm-up

    def one(_i: int) -> None:
        collector.begin_cycle()
        for can_id, data in cycles[k[0] % 15]:
            take(can_id, data, 0.0)
        collector.end_cycle()
        k[0] += 1

    return one


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--joints", type=int, default=None, help="a generated frame set of N joints")
    ap.add_argument("--classical", action="store_true", help="classical torque frames, not FD")
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    cfg = load_config(args.config)
    fd = not args.classical
    if args.joints is None:
        codec = frame_codec(cfg)
        n = cfg.n_joints
        bounds = PlausibilityBounds.from_config(cfg, codec.encoder_resolution())
    else:
        n = args.joints
        text = generate_dbc(f"arm{n}", [cfg.joints[0]] * n)
        codec = FrameCodec(compile_dbc_bytes(text.encode("ascii"), Path("<generated>")))
        b = PlausibilityBounds.from_config(cfg, codec.encoder_resolution())
        bounds = PlausibilityBounds(
            *((getattr(b, f)[0],) * n for f in ("torque_nm", "jump_motor_rad")),
            (b.velocity_motor_rad_s[0],) * n,
            (b.gear_ratio[0],) * n,
            (b.stiffness_nm_rad[0],) * n,
            b.period_s,
        )
    cycles = _cycles(codec, fd)
    results: dict[str, list] = {"reference": [], "batch": [], "batch-compiled": []}
    loads = []
    for _ in range(args.rounds):
        for name in results:
            collector: FrameCollector
            if name == "reference":
                collector = FrameCollector(codec, n, fd=fd, plausibility=bounds)
            else:
                kernels = "compiled" if name == "batch-compiled" else "python"
                collector = BatchCollector(codec, n, fd=fd, plausibility=bounds, kernels=kernels)
            loads.append(os.getloadavg()[0])
            results[name].append(
                time_calls(_cycle_fn(collector, cycles, name != "reference"), args.calls)
            )
            assert collector.accepted > 0 and not collector.rejected, collector.rejected
    n_frames = len(cycles[0])
    print(
        f"one cycle's {n_frames} source frames checked and booked, {n} joints, "
        f"{'CAN FD' if fd else 'classical'}, {args.calls} cycles per run, runs alternated; "
        f"load average {min(loads):.1f}-{max(loads):.1f}; machine: {machine_info()}"
    )
    print(f"{'path':14s} {'run':>3s} {'p50 us':>8s} {'p90 us':>8s} {'p99 us':>8s}")
    for name, runs in results.items():
        for k, p in enumerate(runs):
            print(f"{name:14s} {k + 1:3d} {p['median']:8.1f} {p['p90']:8.1f} {p['p99']:8.1f}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"config": args.config, "joints": n, "fd": fd, "results": results}, indent=1)
        )


if __name__ == "__main__":
    main()
