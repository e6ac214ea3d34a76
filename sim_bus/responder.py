"""Drives that hold the arm still: answer every SYNC with the frames of a resting pose.

No plant integration, so it costs a few microseconds per cycle: the responder of the cycle
benchmark and the realtime runs (where the cost of simulating physics would hide the daemon's
own timing), and the base of the fault-injection tests, which corrupt, drop, delay or forge its
frames through :class:`Tamper` hooks. The torques are the gravity torques of the pose, so a
daemon watching it sees zero external torque.
"""

from __future__ import annotations

from collections.abc import Callable

import can
import numpy as np

from drivers import (
    DaqStatus,
    DriveStatus,
    FrameCodec,
    FrameKind,
    FrameStatus,
    NmtState,
    default_codec,
    make_message,
    next_counter,
)
from rtdaemon.config import Config, frame_codec
from rtdaemon.core.dynamics import RigidBodyModel

__all__ = ["HoldingArm", "Tamper"]

#: ``tamper(cycle, can_id, data) -> list of (can_id, data)``: what to send instead of one frame
Tamper = Callable[[int, int, bytes], list[tuple[int, bytes]]]

#: each drive and the DAQ send a heartbeat (OPERATIONAL) every this many cycles, staggered, as
#: :class:`sim_bus.node.SimNode` does
HEARTBEAT_EVERY_CYCLES = 100


class HoldingArm:
    """The drives and the torque DAQ of an arm holding ``q0_rad``, on ``bus``."""

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        q0_rad: np.ndarray | None = None,
        *,
        codec: FrameCodec | None = None,
        tamper: Tamper | None = None,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.codec = codec or frame_codec(cfg)  # the config's bus.dbc
        self.fd = cfg.bus.fd
        n = cfg.n_joints
        self.q0_rad = np.zeros(n) if q0_rad is None else np.asarray(q0_rad, dtype=float)
        dyn = RigidBodyModel.from_config(cfg)
        self.torque_nm = dyn.gravity(self.q0_rad)
        theta = self.q0_rad + self.torque_nm / cfg.joint_array("stiffness_nm_rad")
        self.motor_position_rad = theta * cfg.joint_array("gear_ratio")
        self.drive_status = np.full(n, int(DriveStatus.OPERATION_ENABLED))
        self.daq_status = int(DaqStatus.OK)
        self.counters = np.zeros(n + 1, dtype=int)  # encoders, then the DAQ
        self.tamper = tamper
        # The pose never changes, so each source's frame depends only on its alive counter
        # (0..14): build the 15 variants once and answer with ready messages. This keeps the
        # drives' CPU and cache footprint small, which matters where they share a thread with
        # the daemon being measured (the cycle benchmark).
        self._cached: list[list[can.Message]] | None = None
        self.cycle = -1
        self.stops_seen = 0
        self.syncs_seen = 0
        self.silent = False
        #: NMT state each node reports in its heartbeat (a test may make one BOOT_UP)
        self.nmt_state = int(NmtState.OPERATIONAL)
        self.heartbeats = True
        self._hb_nodes = list(range(1, n + 1)) + [self.codec.daq_node_id]
        self._hb_counter = [0] * len(self._hb_nodes)

    def service(self) -> bool:
        """Answer whatever is queued; True if anything was."""
        did = False
        while True:
            msg = self.bus.recv(timeout=0)
            if msg is None:
                return did
            did = True
            self.handle(msg)

    def handle(self, msg: can.Message) -> None:
        d = self.codec.decode(msg.arbitration_id, msg.data)
        if d.status is not FrameStatus.OK:
            return
        if d.kind is FrameKind.SYNC:
            self.syncs_seen += 1
            self.cycle = int(d.values[0])
            if not self.silent:
                self.answer(self.cycle)
        elif d.kind is FrameKind.STOP:
            self.stops_seen += 1

    def frames(self) -> list[tuple[int, bytes]]:
        """This cycle's frames, counters advanced."""
        c = self.codec
        out = []
        for j in range(self.cfg.n_joints):
            out.append(
                (
                    c.encoder_ids[j],
                    c.encode_encoder(
                        j,
                        float(self.motor_position_rad[j]),
                        0.0,
                        int(self.drive_status[j]),
                        int(self.counters[j]),
                    ),
                )
            )
            self.counters[j] = next_counter(int(self.counters[j]))
        # a list, as the codec takes (and as sim_bus.node hands it its gauge readings)
        out.extend(
            c.encode_torques(
                self.torque_nm.tolist(), self.daq_status, int(self.counters[-1]), fd=self.fd
            )
        )
        self.counters[-1] = next_counter(int(self.counters[-1]))
        return out

    def _ready_messages(self) -> list[can.Message]:
        if self._cached is None:
            self._cached = []
            for _ in range(15):
                self._cached.append(
                    [make_message(cid, data, fd=self.fd) for cid, data in self.frames()]
                )
            self.counters[:] = 0
        k = int(self.counters[0])
        self.counters[:] = next_counter(k)
        return self._cached[k]

    def _heartbeat(self, cycle: int) -> None:
        slot = cycle % HEARTBEAT_EVERY_CYCLES
        if not self.heartbeats or slot >= len(self._hb_nodes):
            return
        node = self._hb_nodes[slot]
        c = self.codec
        self.bus.send(
            make_message(
                c.heartbeat_ids[node],
                c.encode_heartbeat(node, self.nmt_state, self._hb_counter[slot]),
                fd=self.fd,
            )
        )
        self._hb_counter[slot] = next_counter(self._hb_counter[slot])

    def answer(self, cycle: int) -> None:
        self._heartbeat(cycle)
        if self.tamper is None:
            send = self.bus.send
            for msg in self._ready_messages():
                send(msg)  # the bus copies (virtual) or packs (socketcan) it
            return
        for can_id, data in self.frames():
            sends = [(can_id, data)] if self.tamper is None else self.tamper(cycle, can_id, data)
            for cid, payload in sends:
                self.bus.send(make_message(cid, payload, fd=self.fd))


def torque_offset(
    joint: int,
    from_cycle: int,
    extra_nm: float,
    *,
    fd: bool = True,
    codec: FrameCodec | None = None,
) -> Tamper:
    """A tamper: the DAQ reports ``extra_nm`` more on ``joint`` (0-based) from ``from_cycle`` on.

    With the link not moving, a measured torque the rigid-body model cannot explain is what an
    external torque looks like to the observers: the tests' stand-in for a collision.
    """
    c = codec or default_codec()
    ids = {c.torque_fd_id} if fd else set(c.torque_ids)

    def tamper(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        if can_id not in ids or cycle < from_cycle:
            return [(can_id, data)]
        d = c.decode(can_id, data)
        first = d.index
        values = list(d.values)
        if first <= joint < first + len(values):
            values[joint - first] += extra_nm
        if fd:
            return list(c.encode_torques(values, d.status_nibble, d.alive_counter, fd=True))
        k = c.torque_ids.index(can_id)
        return [(can_id, c.encode_torque(k, values, d.status_nibble, d.alive_counter))]

    return tamper
