"""A third node on the two-process bus: the attacker and the witness.

Run INSIDE the isolated network namespace only (``netns_lo.sh``: lo only, multicast routed to
lo); it sends to the udp_multicast group and port python-can uses and nowhere else.

It knows the frame set through :func:`drivers.default_codec` and follows a plan, a JSON list of
timed actions (``t`` seconds after start), while it listens to everything on the bus::

    python third_node.py --group 239.74.163.2 --duration-s 4 --out third.json --plan '[
      {"t": 0.5, "do": "garbage", "n": 60},
      {"t": 1.0, "do": "flood", "duration_s": 0.3, "rate_hz": 20000, "can_id": 1365},
      {"t": 1.5, "do": "heartbeat", "node": "daemon", "state": "OPERATIONAL", "count": 10,
       "period_s": 0.01},
      {"t": 2.0, "do": "heartbeat", "node": 3, "state": "BOOT_UP", "count": 1},
      {"t": 2.5, "do": "probe", "syncs": 20}]'

Actions:

* ``garbage``: ``n`` raw UDP datagrams python-can cannot unpack (its ``recv`` raises
  ``can.CanOperationError`` for each): bytes that are not msgpack, an empty datagram, truncated
  msgpack, a standard id >= 0x800, a 12-byte classical frame, an unknown key, a datagram longer
  than python-can's 4096-byte buffer; cycled through.
* ``flood``: frames of ``can_id`` (default 0x555, not in the frame set; 8 data bytes) at
  ``rate_hz`` for ``duration_s`` (bounded: at most ``rate_hz * duration_s`` frames).
* ``heartbeat``: ``count`` heartbeats of ``node`` (a node id, or "daemon" for the daemon's own
  0x77F) in NMT ``state`` every ``period_s``, valid E2E.
* ``probe``: play a minimal master: send ``syncs`` SYNC frames (ids the simulator answers), each
  waiting up to ``timeout_s`` for the simulator's 7 encoder frames and its torque frame; counts
  the SYNCs answered.

The JSON written to ``--out``: ``frames_by_id`` (what it heard, hex ids), ``stops`` (every valid
STOP: reason name, joint mask, cycle, receive time), ``syncs_heard``, ``recv_errors`` (its own
garbage comes back to it too), ``actions`` (what was done, with counts), ``probes``.
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack

from drivers import (
    FrameKind,
    FrameStatus,
    NmtState,
    StopReason,
    default_codec,
    make_message,
    next_counter,
    open_bus,
)

#: python-can's udp_multicast default port (``UdpMulticastBus(port=43113)``); drivers.open_bus
#: passes none, so both processes use it.
PORT = 43113
CODEC = default_codec()


def _packed(**over: Any) -> bytes:
    d = {
        "timestamp": 0.0,
        "arbitration_id": 0x123,
        "is_extended_id": False,
        "is_remote_frame": False,
        "is_error_frame": False,
        "channel": None,
        "dlc": 8,
        "data": bytes(8),
        "is_fd": False,
        "bitrate_switch": False,
        "error_state_indicator": False,
    }
    d.update(over)
    return msgpack.packb(d, use_bin_type=True)


#: Datagrams python-can's udp_multicast cannot turn into a ``can.Message`` (each makes its
#: ``recv`` raise ``can.CanOperationError``).
GARBAGE: tuple[tuple[str, bytes], ...] = (
    ("not_msgpack", b"\xc1\xc1\xc1 this is not msgpack"),
    ("empty", b""),
    ("truncated_msgpack", _packed()[:20]),
    ("standard_id_0x800", _packed(arbitration_id=0x800)),
    ("standard_id_0x7ff_plus", _packed(arbitration_id=0xFFF)),
    ("classical_12_bytes", _packed(dlc=12, data=bytes(12))),
    ("unknown_key", _packed(no_such_field=1)),
    ("msgpack_not_a_map", msgpack.packb([1, 2, 3])),
    ("oversize", b"\x00" * 5000),
)


def garbage_socket(group: str) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, struct.pack("@I", 1))
    s.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_LOOP, 1)
    return s


class ThirdNode:
    def __init__(self, group: str, fd: bool) -> None:
        self.group, self.fd = group, fd
        self.bus = open_bus("udp_multicast", group, fd=fd)
        self.raw = garbage_socket(group)
        self.t0 = time.monotonic()
        self.t0_wall = time.time()  #: wall clock of t0 (the plan's time 0)
        self.frames_by_id: Counter[str] = Counter()
        self.stops: list[dict] = []
        self.syncs_heard = 0
        self.sync_log: list[tuple[float, int]] = []  # (t_s, cycle), bounded
        self.recv_errors = 0
        self.encoders_heard = 0
        self.torques_heard = 0
        self.actions: list[dict] = []
        self.probes: list[dict] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._alive: Counter[int] = Counter()

    # ------------------------------------------------------------------ listening

    def listen(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except Exception:  # noqa: BLE001  (our own garbage comes back too)
                self.recv_errors += 1
                continue
            if msg is None:
                continue
            now = time.monotonic() - self.t0
            with self._lock:
                self.frames_by_id[f"0x{msg.arbitration_id:03X}"] += 1
                dec = CODEC.decode(msg.arbitration_id, msg.data)
                if dec.status is not FrameStatus.OK:
                    continue
                if dec.kind is FrameKind.STOP:
                    # reason, mask, cycle field (and, on a frame set with it, the reaction)
                    reason, mask, cycle = (int(v) for v in dec.values[:3])
                    try:
                        name = StopReason(reason).name
                    except ValueError:
                        name = str(reason)
                    if len(self.stops) < 50_000:
                        self.stops.append(
                            {
                                "t_s": round(now, 6),
                                "reason": name,
                                "joint_mask": mask,
                                "cycle": cycle,
                            }
                        )
                elif dec.kind is FrameKind.SYNC:
                    self.syncs_heard += 1
                    if len(self.sync_log) < 50_000:
                        self.sync_log.append((round(now, 6), int(dec.values[0])))
                elif dec.kind is FrameKind.ENCODER:
                    self.encoders_heard += 1
                elif dec.kind in (FrameKind.TORQUE, FrameKind.TORQUE_FD):
                    self.torques_heard += 1

    # ------------------------------------------------------------------ actions

    def _send(self, can_id: int, data: bytes) -> bool:
        try:
            self.bus.send(make_message(can_id, data, fd=self.fd))
        except Exception:  # noqa: BLE001
            return False
        return True

    def garbage(self, n: int = 60, period_s: float = 0.0) -> dict:
        sent: Counter[str] = Counter()
        for i in range(n):
            name, data = GARBAGE[i % len(GARBAGE)]
            self.raw.sendto(data, (self.group, PORT))
            sent[name] += 1
            if period_s:
                time.sleep(period_s)
        return {"sent": n, "kinds": dict(sent)}

    def flood(self, duration_s: float = 0.3, rate_hz: float = 20000.0, can_id: int = 0x555) -> dict:
        end = time.monotonic() + min(float(duration_s), 5.0)  # bounded whatever the plan says
        budget = int(rate_hz * duration_s)
        interval = 1.0 / rate_hz
        sent = 0
        nxt = time.monotonic()
        while sent < budget and time.monotonic() < end:
            if self._send(can_id, bytes([sent & 0xFF]) + bytes(7)):
                sent += 1
            nxt += interval
            delay = nxt - time.monotonic()
            if delay > 0.0005:
                time.sleep(delay)
        return {"sent": sent, "can_id": f"0x{can_id:03X}"}

    def heartbeat(
        self,
        node: int | str = "daemon",
        state: str = "OPERATIONAL",
        count: int = 1,
        period_s: float = 0.01,
    ) -> dict:
        node_id = CODEC.daemon_node_id if node == "daemon" else int(node)
        can_id = CODEC.heartbeat_ids[node_id]
        nmt = int(NmtState[state])
        sent = 0
        for _ in range(int(count)):
            alive = self._alive[node_id]
            sent += self._send(can_id, CODEC.encode_heartbeat(node_id, nmt, alive))
            self._alive[node_id] = next_counter(alive)
            time.sleep(period_s)
        return {"sent": sent, "can_id": f"0x{can_id:03X}", "state": state}

    def probe(
        self, syncs: int = 10, timeout_s: float = 1.0, first_cycle: int = 0, give_up_after: int = 3
    ) -> dict:
        answered = 0
        alive = 0
        unanswered = 0
        for k in range(int(syncs)):
            if unanswered >= give_up_after:
                break  # nobody answers: bounded, do not wait out every SYNC
            with self._lock:
                enc0, tq0 = self.encoders_heard, self.torques_heard
            self._send(CODEC.sync_id, CODEC.encode_sync((first_cycle + k) % 65536, alive))
            alive = next_counter(alive)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                with self._lock:
                    if self.encoders_heard - enc0 >= CODEC.n_joints and self.torques_heard > tq0:
                        answered += 1
                        unanswered = 0
                        break
                time.sleep(0.001)
            else:
                unanswered += 1
        out = {"syncs": int(syncs), "answered": answered}
        self.probes.append(out)
        return out

    # ------------------------------------------------------------------ the plan

    def run(self, plan: list[dict], duration_s: float, wait_first_sync_s: float = 0.0) -> dict:
        listener = threading.Thread(target=self.listen, daemon=True)
        listener.start()
        if wait_first_sync_s > 0:
            # the plan's times count from the daemon's first SYNC (bounded wait)
            end = time.monotonic() + wait_first_sync_s
            while self.syncs_heard == 0 and time.monotonic() < end:
                time.sleep(0.002)
            with self._lock:
                shift = time.monotonic() - self.t0
                self.t0 += shift
                for s in self.stops:
                    s["t_s"] = round(s["t_s"] - shift, 6)
                self.sync_log = [(round(t - shift, 6), c) for t, c in self.sync_log]
        self.t0_wall = time.time() - (time.monotonic() - self.t0)
        for step in sorted(plan, key=lambda s: s.get("t", 0.0)):
            step = dict(step)
            t = float(step.pop("t", 0.0))
            delay = t - (time.monotonic() - self.t0)
            if delay > 0:
                time.sleep(delay)
            what = step.pop("do")
            t_start = time.monotonic() - self.t0
            result = getattr(self, what)(**step)
            self.actions.append(
                {
                    "do": what,
                    "t_s": round(t_start, 4),
                    "t_end_s": round(time.monotonic() - self.t0, 4),
                    **result,
                }
            )
            print(f"third_node: {what} at {t_start:.3f} s: {result}", flush=True)
        rest = duration_s - (time.monotonic() - self.t0)
        if rest > 0:
            time.sleep(rest)
        self._stop.set()
        listener.join(timeout=2)
        with self._lock:
            return {
                "t0_wall": self.t0_wall,
                "frames_by_id": dict(self.frames_by_id),
                "stops": list(self.stops),
                "syncs_heard": self.syncs_heard,
                "sync_log": self.sync_log,
                "recv_errors": self.recv_errors,
                "actions": self.actions,
                "probes": self.probes,
            }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--group", required=True)
    p.add_argument("--plan", default="[]", help="JSON list of actions")
    p.add_argument("--duration-s", type=float, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--classical", action="store_true", help="CAN FD off")
    p.add_argument(
        "--wait-first-sync",
        type=float,
        default=0.0,
        metavar="S",
        help="count the plan's times from the first SYNC heard (wait at most S s)",
    )
    args = p.parse_args(argv)
    node = ThirdNode(args.group, fd=not args.classical)
    try:
        result = node.run(
            json.loads(args.plan),
            min(args.duration_s, 120.0),
            wait_first_sync_s=min(args.wait_first_sync, 60.0),
        )
    finally:
        node.bus.shutdown()
        node.raw.close()
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
