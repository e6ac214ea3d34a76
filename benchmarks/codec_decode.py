"""What one frame's decode costs, per frame kind, through the config's codec.

``python benchmarks/codec_decode.py [--config C] [--calls 20000]``

Each kind's frame (an encoder, the torque frame(s), a heartbeat, SYNC, STOP) is encoded once
and decoded ``--calls`` times, each call timed on its own (``rtdaemon.tools.bench.time_calls``:
median, p90, p99, p99.9, max in µs, the garbage collector off). Not a test: no pass/fail, a
figure, read with the machine's load (this replaced a timed assertion in the codec tests that
failed under load on a shared machine).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from rtdaemon.config import frame_codec, load_config
from rtdaemon.tools.bench import machine_info, time_calls

ROOT = Path(__file__).resolve().parents[1]


def frames(codec, n_joints: int, fd: bool) -> dict[str, tuple[int, bytes]]:
    out = {
        "encoder": (codec.encoder_ids[0], codec.encode_encoder(0, 1.0, 2.0, 0, 3)),
        "heartbeat": (codec.heartbeat_ids[1], codec.encode_heartbeat(1, 5, 3)),
        "sync": (codec.sync_id, codec.encode_sync(7, 3)),
        "stop": (codec.stop_id, codec.encode_stop(1, 0b1, 7, 3)),
    }
    for can_id, data in codec.encode_torques([0.5] * n_joints, 0, 3, fd=fd):
        out[f"torque 0x{can_id:03X}"] = (can_id, data)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    cfg = load_config(args.config)
    codec = frame_codec(cfg)
    results = {}
    for name, (can_id, data) in frames(codec, cfg.n_joints, cfg.bus.fd).items():
        buf = bytearray(data)
        results[name] = time_calls(lambda _i, c=can_id, b=buf: codec.decode(c, b), args.calls)
    print(
        f"decode per frame, {cfg.robot.name}, {'CAN FD' if cfg.bus.fd else 'classical'}, "
        f"{args.calls} calls each; machine: {machine_info()}"
    )
    print(f"{'frame':16s} {'p50 us':>8s} {'p99 us':>8s} {'max us':>8s}")
    for name, p in results.items():
        print(f"{name:16s} {p['median']:8.2f} {p['p99']:8.2f} {p['max']:8.1f}")
    if args.json:
        Path(args.json).write_text(
            json.dumps({"config": args.config, "results": results}, indent=1)
        )


if __name__ == "__main__":
    main()
