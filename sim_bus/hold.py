"""``python -m sim_bus --config C --hold``: the holding drives (:class:`HoldingArm`) as a process.

The cheap counterpart of the simulated robot for the two-process SocketCAN run on a slow
machine: no plant is integrated (an emulated CPU runs the full plant ~25x slower than real
time), the drives hold one pose and answer every SYNC at once. A contact is stood in for by a
torque step (:func:`parse_torque_step`): from ``T_S`` seconds of the daemon's cycles after the
first SYNC, the DAQ reports ``NM`` more on one joint, which the rigid-body model cannot explain.

What it heard is kept in a :class:`HoldRecord` and written to ``--out`` as ``hold.json``: the
SYNCs answered, the cycle the step began in, and every STOP received (reason, joint mask, the
cycle the STOP names and the SYNC cycle it came after).
"""

from __future__ import annotations

import json
import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers import FrameKind, FrameStatus, StopReason, make_message, next_counter
from rtdaemon.config import Config
from sim_bus.responder import HoldingArm, torque_offset

__all__ = ["HoldRecord", "RecordingHoldingArm", "TorqueStep", "parse_torque_step", "run_hold"]

#: the SYNC and STOP frames carry the cycle modulo this (drivers.codec)
CYCLE_MODULO = 1 << 16
#: each node's heartbeat period, as the simulated drives' (HEARTBEAT_EVERY_CYCLES at 1 ms)
HEARTBEAT_PERIOD_S = 0.1
#: STOPs kept in full in the record (the daemon sends one every cycle while stopped); all of
#: them are counted
STOPS_KEPT = 64


@dataclass(frozen=True)
class TorqueStep:
    """The DAQ reports ``torque_nm`` more on ``joint`` (0-based) from ``t_s`` on."""

    joint: int
    t_s: float
    torque_nm: float


def parse_torque_step(text: str, n_joints: int) -> TorqueStep:
    """``JOINT:T_S:NM`` (JOINT 1-based, as the README and the STOP's mask name joints) into a
    :class:`TorqueStep`; raises ValueError saying which part is wrong."""
    parts = text.split(":")
    if len(parts) != 3:
        raise ValueError(f"{text!r}: expected JOINT:T_S:NM, e.g. 4:2.0:-20")
    try:
        joint = int(parts[0])
    except ValueError:
        raise ValueError(f"{text!r}: JOINT {parts[0]!r} is not an integer") from None
    if not 1 <= joint <= n_joints:
        raise ValueError(f"{text!r}: JOINT {joint} is not in 1..{n_joints}")
    try:
        t_s, torque_nm = float(parts[1]), float(parts[2])
    except ValueError:
        raise ValueError(f"{text!r}: T_S and NM must be numbers") from None
    if not np.isfinite(t_s) or t_s < 0:
        raise ValueError(f"{text!r}: T_S {t_s} must be a finite time >= 0")
    if not np.isfinite(torque_nm) or torque_nm == 0:
        raise ValueError(f"{text!r}: NM {torque_nm} must be a finite, non-zero torque")
    return TorqueStep(joint - 1, t_s, torque_nm)


@dataclass
class HoldRecord:
    """What the holding drives saw (written as ``hold.json``)."""

    syncs: int = 0
    first_sync_cycle: int | None = None
    #: the SYNC cycle (modulo 2^16) whose answer first carried the step; None: never reached
    step_cycle: int | None = None
    stops_received: int = 0
    #: the first :data:`STOPS_KEPT` STOPs: reason, joint_mask, cycle (the STOP's own field),
    #: after_sync_cycle (the last SYNC cycle heard before it)
    stops: list[dict[str, Any]] = field(default_factory=list)
    #: frames that did not decode (a wrong length, CRC or identifier): none are expected
    frames_undecodable: int = 0

    def as_dict(self, step: TorqueStep | None, period_s: float) -> dict[str, Any]:
        return {
            "syncs": self.syncs,
            "first_sync_cycle": self.first_sync_cycle,
            "period_s": period_s,
            "torque_step": None
            if step is None
            else {
                "joint": step.joint + 1,
                "t_s": step.t_s,
                "torque_nm": step.torque_nm,
                "cycle": self.step_cycle,
            },
            "stops_received": self.stops_received,
            "stops": self.stops,
            "frames_undecodable": self.frames_undecodable,
        }


class RecordingHoldingArm(HoldingArm):
    """A :class:`HoldingArm` that applies a :class:`TorqueStep` on the daemon's cycle count
    and records what it hears in :attr:`record`."""

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        q0_rad: np.ndarray | None = None,
        *,
        step: TorqueStep | None = None,
    ) -> None:
        super().__init__(cfg, bus, q0_rad)
        self.step = step
        # in the daemon's cycles (SYNC numbers), so a slow or paused host shifts nothing
        self._step_after_cycles = (
            None if step is None else int(round(step.t_s / cfg.cycle.period_s))
        )
        self.record = HoldRecord()
        # heartbeats by the daemon's cycle time, all nodes at once: HoldingArm's one node per
        # cycle number assumes 1 ms cycles and every number, and a slow daemon's clock skips
        # numbers (a skipped slot would silence that node for 100 more cycles)
        self._hb_every_cycles = max(1, int(round(HEARTBEAT_PERIOD_S / cfg.cycle.period_s)))
        self._hb_block: int | None = None

    def _heartbeat(self, cycle: int) -> None:
        block = cycle // self._hb_every_cycles
        if not self.heartbeats or block == self._hb_block:
            return
        self._hb_block = block
        c = self.codec
        for slot, node in enumerate(self._hb_nodes):
            self.bus.send(
                make_message(
                    c.heartbeat_ids[node],
                    c.encode_heartbeat(node, self.nmt_state, self._hb_counter[slot]),
                    fd=self.fd,
                )
            )
            self._hb_counter[slot] = next_counter(self._hb_counter[slot])

    def handle(self, msg: can.Message) -> None:
        d = self.codec.decode(msg.arbitration_id, msg.data)
        r = self.record
        if d.status is not FrameStatus.OK:
            r.frames_undecodable += 1
            return
        if d.kind is FrameKind.SYNC:
            cycle = int(d.values[0])
            r.syncs += 1
            if r.first_sync_cycle is None:
                r.first_sync_cycle = cycle
            if (
                self.step is not None
                and self.tamper is None
                and self._step_after_cycles is not None
                and (cycle - r.first_sync_cycle) % CYCLE_MODULO >= self._step_after_cycles
            ):
                s = self.step
                # from_cycle 0: applied from now on (the SYNC numbers wrap at 2^16)
                self.tamper = torque_offset(s.joint, 0, s.torque_nm, fd=self.fd, codec=self.codec)
                r.step_cycle = cycle
            self.syncs_seen += 1
            self.cycle = cycle
            if not self.silent:
                self.answer(cycle)
        elif d.kind is FrameKind.STOP:
            self.stops_seen += 1
            r.stops_received += 1
            if len(r.stops) < STOPS_KEPT:
                code = int(d.values[0])
                r.stops.append(
                    {
                        "reason": StopReason(code).name
                        if code in StopReason._value2member_map_
                        else code,
                        "joint_mask": int(d.values[1]),
                        "cycle": int(d.values[2]),
                        "after_sync_cycle": self.cycle,
                    }
                )


def run_hold(
    cfg: Config,
    bus: can.BusABC,
    *,
    step: TorqueStep | None = None,
    q0_rad: np.ndarray | None = None,
    duration_s: float | None = None,
    out: Path | None = None,
    recv_timeout_s: float = 0.1,
) -> HoldRecord:
    """Answer SYNCs until SIGTERM/SIGINT, or until ``duration_s`` of the daemon's cycles after
    the first SYNC; then write ``out/hold.json`` (when ``out`` is given)."""
    arm = RecordingHoldingArm(cfg, bus, q0_rad, step=step)
    stop = threading.Event()
    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    limit_cycles = None if duration_s is None else int(round(duration_s / cfg.cycle.period_s))
    r = arm.record
    try:
        while not stop.is_set():
            msg = bus.recv(timeout=recv_timeout_s)
            if msg is not None:
                arm.handle(msg)
            if (
                limit_cycles is not None
                and r.first_sync_cycle is not None
                and (arm.cycle - r.first_sync_cycle) % CYCLE_MODULO >= limit_cycles
            ):
                break
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if out is not None:
            out.mkdir(parents=True, exist_ok=True)
            (out / "hold.json").write_text(
                json.dumps(r.as_dict(step, cfg.cycle.period_s), indent=2) + "\n"
            )
    return r
