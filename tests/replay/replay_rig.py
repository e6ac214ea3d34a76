"""Helpers of the replay tests: a recorded lockstep run, the daemon against drives holding
the arm still, with tampered frames and, optionally, bus error frames put on the wire in chosen
cycles (tests import this module by name: two ``conftest`` modules would shadow each other)."""

from __future__ import annotations

import time
from pathlib import Path

import can
import numpy as np

from drivers import default_codec
from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.tools.rig import Rig
from sim_bus.responder import torque_offset

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
CFG = load_config(CONFIG_DIR / "dcra7.yaml")
CODEC = default_codec()
Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])
#: SocketCAN's CAN_ERR_BUSERROR class is 0x080, the SYNC id: error frames must not split cycles
ERROR_FRAME_ID = 0x080


def error_frame() -> can.Message:
    return can.Message(
        arbitration_id=ERROR_FRAME_ID,
        is_error_frame=True,
        is_extended_id=False,
        dlc=8,
        data=bytes(8),
        check=False,
    )


def add_torque(joint, from_cycle, extra_nm):
    """Tamper: the DAQ's frame reports `extra_nm` more on `joint` from `from_cycle` on."""
    return torque_offset(joint, from_cycle, extra_nm)


def corrupt(kind: str, target_id: int, cycles: set[int]):
    def tamper(cycle, can_id, data):
        if can_id != target_id or cycle not in cycles:
            return [(can_id, data)]
        if kind == "crc":
            return [(can_id, data[:-1] + bytes([data[-1] ^ 0x5A]))]
        if kind == "drop":
            return []
        raise AssertionError(kind)

    return tamper


class Recorded:
    """A finished live run: its trips, trace and run directory."""

    def __init__(
        self,
        tmp_path: Path,
        n_cycles: int,
        tamper=None,
        error_frames: dict[int, int] | None = None,
        cfg=None,
        pause_every_cycles: int = 0,
    ) -> None:
        self.cfg = cfg if cfg is not None else CFG
        plan = dict(error_frames or {})
        done: set[int] = set()
        paused: set[int] = set()

        def inject(rig: Rig) -> bool:
            # after the drives answered SYNC k, the bus reports errors in cycle k
            k = rig.node.cycle
            if pause_every_cycles and k % pause_every_cycles == 0 and k not in paused:
                paused.add(k)
                time.sleep(0.06)  # let the audit writer tick (and roll over) mid-run
            if k in plan and k not in done:
                done.add(k)
                for _ in range(plan[k]):
                    rig.bus_sim.send(error_frame())
                return True
            return False

        rig = Rig(
            self.cfg,
            hold_q=Q_HOLD,
            tamper=tamper,
            clock=LockstepClock,
            peers=[inject],
            audit_parent=tmp_path / "live",
            run_name="live",
        )
        self.trail = rig.trail
        self.loop = rig.loop
        with rig:
            rig.run(n_cycles)
        self.run_dir = self.trail.run_dir
        self.trips = [trip_key(t) for t in self.loop.trips]


def trip_key(t) -> tuple:
    return (
        t.cycle,
        t.reason.name,
        t.fault.name,
        t.joint_mask,
        t.fields.get("link"),
        tuple(t.fields.get("joints", ())),
    )
