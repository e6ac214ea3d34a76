"""What reading one cycle's frames from a SocketCAN socket costs: python-can's ``recv`` against
``drivers.socketcan_batch.BatchedRecv`` (one ``recvmmsg`` for many frames).

``python benchmarks/socketcan_recv.py [--frames 9] [--cycles 2000] [--json FILE]``

Each round sends ``--frames`` CAN FD frames (9: the native dcra7 frame set's SYNC, 7 encoders
and the torque frame) on ``vcan0`` from one socket, then drains them from a second socket
exactly as the daemon's read does (``recv(0)`` until it returns None), alternately with
python-can's ``recv`` and with the batched one, each drain's thread CPU time recorded. Prints the
median and p99 per drain for both and their ratio, with the machine. Needs ``vcan0`` (a kernel
with SocketCAN): on this project's CI host, in the guest (``tests/guest/run.sh -- .venv/bin/python
benchmarks/socketcan_recv.py``), where qemu emulates the CPU, so read the ratio, not the µs.
Not a test: no pass/fail.
"""

from __future__ import annotations

import argparse
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "vcan"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=9, help="frames per cycle")
    ap.add_argument("--cycles", type=int, default=2000, help="drains timed per reader")
    ap.add_argument("--channel", default="vcan0")
    ap.add_argument(
        "--socketpair",
        action="store_true",
        help="no vcan0: the same canfd_frame datagrams over an AF_UNIX socket pair, python-can's "
        "side as its SocketcanBus reads (select, then capture_message); the kernel's CAN path "
        "is left out, the Python and the system calls are not",
    )
    ap.add_argument("--json", default=None, help="write the figures here too")
    args = ap.parse_args(argv)

    from drivers import make_message
    from drivers.socketcan_batch import BatchedRecv
    from rtdaemon.tools.bench import machine_info

    frames = [make_message(0x181 + k, bytes(range(8)), fd=True) for k in range(args.frames)]
    if args.socketpair:
        sender, reader, plain, batched, sends = _socketpair_readers(args.channel)
    else:
        from vcanrig import socketcan_reason

        why = socketcan_reason(args.channel)
        if why is not None:
            print(f"socketcan_recv: cannot run here: {why} (or --socketpair)", file=sys.stderr)
            return 2
        from drivers import open_bus

        sender = open_bus("socketcan", args.channel, fd=True)
        reader = open_bus("socketcan", args.channel, fd=True)
        batched = BatchedRecv(reader)
        plain = reader.recv
        sends = (sender.send, sender.send)  # both read the one reader socket
    spent: dict[str, list[float]] = {"python-can recv": [], "recvmmsg batch": []}
    readers = (("python-can recv", plain, sends[0]), ("recvmmsg batch", batched, sends[1]))
    gc.disable()
    try:
        for cycle in range(args.cycles + 50):
            for name, recv, send in readers if cycle % 2 else readers[::-1]:
                for m in frames:
                    send(m)
                t0 = time.thread_time_ns()
                n = 0
                while recv(0) is not None:
                    n += 1
                dt = time.thread_time_ns() - t0
                if n != len(frames):
                    raise SystemExit(f"{name}: drained {n} of {len(frames)} frames")
                if cycle >= 50:  # warm-up
                    spent[name].append(dt / 1e3)
    finally:
        gc.enable()
        sender.shutdown()
        reader.shutdown()
    out: dict[str, object] = {
        "machine": machine_info(),
        "frames_per_cycle": args.frames,
        "transport": "AF_UNIX socket pair" if args.socketpair else args.channel,
    }
    for name, xs in spent.items():
        a = np.asarray(xs)
        out[name] = {"p50_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99))}
        print(
            f"{name:16} per drain of {args.frames} frames: p50 {np.median(a):8.1f} us, "
            f"p99 {np.percentile(a, 99):8.1f} us  (thread CPU, {len(a)} drains)"
        )
    ratio = out["recvmmsg batch"]["p50_us"] / out["python-can recv"]["p50_us"]  # type: ignore[index]
    out["ratio_p50"] = ratio
    print(f"batch / python-can at the median: {ratio:.2f}; machine: {out['machine']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


def _socketpair_readers(channel: str):
    """(sender, reader, python-can-style recv, BatchedRecv) over two AF_UNIX datagram pairs
    fed the same frames: python-can's SocketcanBus reads with select, then capture_message."""
    import select
    import socket
    import struct

    from can.interfaces.socketcan.socketcan import capture_message

    from drivers.socketcan_batch import BatchedRecv

    pairs = []
    for _ in range(2):
        a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
        b.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS, as python-can sets it
        b.setblocking(False)
        pairs.append((a, b))

    def sender_to(k: int):
        def send(msg) -> None:
            raw = struct.pack("<IBBBB", msg.arbitration_id, msg.dlc, 0, 0, 0)
            pairs[k][0].send(raw + bytes(msg.data).ljust(64, b"\0"))

        return send

    class _Sender:
        def shutdown(self) -> None:
            for a, b in pairs:
                a.close()
                b.close()

    ref_sock = pairs[0][1]

    def plain(timeout: float = 0.0):
        ready, _, _ = select.select([ref_sock], [], [], timeout)
        if not ready:
            return None
        m = capture_message(ref_sock)
        if m is not None:
            m.channel = channel
        return m

    class _Bus:
        socket = pairs[1][1]

    _Bus.channel = channel
    sender = _Sender()

    class _Nothing:
        def shutdown(self) -> None:
            pass

    batched = BatchedRecv(_Bus())  # type: ignore[arg-type]
    return sender, _Nothing(), plain, batched, (sender_to(0), sender_to(1))


if __name__ == "__main__":
    raise SystemExit(main())
