"""The simulated drives read the STOP's reaction byte: the stop category it asks, and a release
begun once the arm holds; a STOP without one (0) is the drives' own category 1 stop."""

import numpy as np
import pytest

from drivers.tables import StopRelease, encode_reaction
from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from sim_bus.controller import ControlMode
from sim_bus.node import STOP_CATEGORY, SimNode
from sim_bus.scenario import scenario_from_mapping

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")


def _node() -> SimNode:
    sc = scenario_from_mapping(
        {
            "name": "hold",
            "description": "the arm holds a posture",
            "duration_s": 0.5,
            "initial_q_deg": [0, 30, 0, 70, 0, 40, 0],
            "trajectory": [],
            "contacts": [],
            "obey_stop": True,
            "expect": {"detect": False},
        },
        CFG,
    )
    node = SimNode(CFG, sc, None)
    node.run_cycles(20)
    return node


@pytest.mark.parametrize("category", [0, 1, 2])
def test_the_category_asked_is_the_one_applied(category):
    node = _node()
    node.on_stop((1, 0b1, 20, encode_reaction(category)))
    assert node.stop_category == category
    node.run_cycles(5)
    assert node.controller.mode is not ControlMode.FOLLOW


def test_a_stop_that_says_nothing_is_the_drives_own_stop():
    node = _node()
    node.on_stop((1, 0b1, 20, 0))
    assert node.stop_category == STOP_CATEGORY
    node2 = _node()
    node2.on_stop()  # a frame set without the reaction byte
    assert node2.stop_category == STOP_CATEGORY and node2.release_mode is None


def test_a_release_asked_later_is_taken_once_the_arm_holds():
    node = _node()
    node.on_stop((1, 0b1, 20, encode_reaction(1)))
    node.run_cycles(50)
    assert node.controller.mode is ControlMode.HOLDING
    node.on_stop((1, 0b1, 20, encode_reaction(1, StopRelease.FLOAT)))
    node.run_cycles(2)
    assert node.release_mode == "float"
    assert node.controller.mode is ControlMode.FLOATING
    # the arm at rest in free space with its gravity compensated stays near where it was
    q0 = node.plant.q.copy()
    node.run_cycles(100)
    assert np.abs(node.plant.q - q0).max() < 0.05
