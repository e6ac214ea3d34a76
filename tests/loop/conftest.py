"""A daemon in lockstep against drives that hold the arm still, on a private virtual channel."""

import itertools
from pathlib import Path

import numpy as np
import pytest

from drivers import open_bus
from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.loop import CycleLoop
from rtdaemon.cycle.service import open_trail
from sim_bus.responder import HoldingArm

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
_channels = itertools.count()

Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])


class Rig:
    def __init__(self, tmp_path, tamper=None, start_latched=False, audit=True, cfg=None,
                 notifier=None):
        self.cfg = cfg or load_config(CONFIG_DIR / "dcra7.yaml")
        channel = f"loop-test-{next(_channels)}"
        self.daemon_bus = open_bus("virtual", channel, fd=self.cfg.bus.fd)
        self.arm_bus = open_bus("virtual", channel, fd=self.cfg.bus.fd)
        self.arm = HoldingArm(self.cfg, self.arm_bus, Q_HOLD, tamper=tamper)
        self.clock = LockstepClock(self.cfg.cycle.period_s, [self.arm.service])
        self.trail = open_trail(self.cfg, "test", tmp_path) if audit else None
        self.loop = CycleLoop(self.cfg, self.daemon_bus, self.clock, self.trail,
                              start_latched=start_latched, notifier=notifier)
        self.loop.start()

    def run(self, n):
        self.loop.run(n)

    def close(self):
        self.loop.close()
        if self.trail is not None:
            self.trail.close()
        self.daemon_bus.shutdown()
        self.arm_bus.shutdown()


@pytest.fixture
def rig(tmp_path):
    made = []

    def make(**kw):
        r = Rig(tmp_path, **kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()
