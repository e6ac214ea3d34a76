"""Helpers of the cia402 tests: the shipped config, its scenarios, and the daemon's profile
against the simulated drives without the loop (:class:`Pair`, a manual cycle)."""

from __future__ import annotations

import itertools
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from drivers import open_bus
from rtdaemon.config import Config
from rtdaemon.fieldbus.cia402 import Cia402Fieldbus
from rtdaemon.fieldbus.interface import ReadWindow
from sim_bus.cia402 import Cia402SimNode
from sim_bus.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "config" / "dcra7-cia402.yaml"
SCENARIOS = ROOT / "config" / "scenarios"
_channels = itertools.count()


def scenario(cfg: Config, name: str = "free_motion") -> Scenario:
    return load_scenario(str(SCENARIOS / f"{name}.yaml"), cfg)


class _Evidence:
    def __init__(self) -> None:
        self.receive_errors: list[str] = []
        self.frames_over_budget = 0


class Pair:
    """The daemon's cia402 profile and the simulated drives on one private virtual channel,
    cycled by hand (SYNC, the drives answer, read, heartbeat) as the lockstep loop does."""

    def __init__(self, cfg: Config, name: str = "free_motion", **sim: Any) -> None:
        ch = f"cia402-test-{os.getpid()}-{next(_channels)}"
        self.bus_daemon = open_bus("virtual", ch, fd=False)
        self.bus_sim = open_bus("virtual", ch, fd=False)
        self.bus_tool = open_bus("virtual", ch, fd=False)  # a third node: a tool, an intruder
        self.sim = Cia402SimNode(cfg, scenario(cfg, name), self.bus_sim, **sim)
        n = cfg.n_joints
        self.fb = Cia402Fieldbus(
            cfg,
            self.bus_daemon,
            motor_position_rad=np.zeros(n),
            motor_velocity_rad_s=np.zeros(n),
            torque_nm=np.zeros(n),
            plausibility=None,
        )
        self.window = ReadWindow(time.monotonic)
        self.window.lockstep = True
        self.cycle = 0
        self.faults: list[tuple[int, tuple[str, dict[str, Any]]]] = []

    def run(self, cycles: int, *, before_read: Any = None) -> None:
        for _ in range(cycles):
            fb = self.fb
            fb.begin_cycle(self.cycle)
            self.sim.service()
            if before_read is not None:
                before_read(self)
            fb.read(_Evidence(), self.window)
            if fb.book.profile_fault is not None:
                self.faults.append((self.cycle, fb.book.profile_fault))
            fb.write_heartbeat(5)
            self.sim.service()
            self.cycle += 1

    def close(self) -> None:
        for b in (self.bus_daemon, self.bus_sim, self.bus_tool):
            b.shutdown()
        self.sim.stop_pump()
