"""A daemon in lockstep against drives that hold the arm still, on a private virtual channel
(the shared rig, :class:`rtdaemon.tools.rig.Rig`)."""

from pathlib import Path

import numpy as np
import pytest

from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.tools.rig import Rig as _Rig

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

Q_HOLD = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])


class Rig(_Rig):
    """Started at once; ``arm`` is the drives."""

    def __init__(
        self, tmp_path, tamper=None, start_latched=False, audit=True, cfg=None, notifier=None
    ):
        super().__init__(
            cfg or load_config(CONFIG_DIR / "dcra7.yaml"),
            hold_q=Q_HOLD,
            tamper=tamper,
            clock=LockstepClock,
            audit=audit,
            audit_parent=tmp_path,
            run_name="test",
            start_latched=start_latched,
            notifier=notifier,
        )
        self.start()

    arm = property(lambda self: self.node)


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
