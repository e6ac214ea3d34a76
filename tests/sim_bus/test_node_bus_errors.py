"""The simulated drives survive any bus failure: every exception from recv/send is caught,
counted, reported once per onset on stderr and in the truth summary, and the node serves on.

python-can's udp_multicast raises ``can.CanOperationError`` from ``recv`` for a datagram it
cannot unpack; SocketCAN raises ``OSError`` (ENETDOWN) from recv and send. The cross-process
version (garbage datagrams at a running ``python -m sim_bus``) is in tests/two_process.
"""

from __future__ import annotations

import errno
import itertools
import threading
import time

import can
import pytest
from moving import MOVING

from drivers import FrameKind, default_codec, make_message, open_bus
from rtdaemon.config import load_config
from sim_bus import node as node_mod
from sim_bus.node import RECV_ERROR_BACKOFF_AFTER, SimNode
from sim_bus.scenario import scenario_from_mapping

CFG = load_config("config/dcra7.yaml")
CODEC = default_codec()
_channels = itertools.count()


UNPACK = can.CanOperationError("could not unpack received message")
DOWN = OSError(errno.ENETDOWN, "Network is down")


class FlakyBus:
    """A virtual bus whose recv/send raise what the test queues (``None``: behave)."""

    def __init__(self, inner: can.BusABC) -> None:
        self.inner = inner
        self.recv_raises: list[BaseException | None] = []
        self.send_raises: list[BaseException | None] = []
        self.always_raise: BaseException | None = None
        self.recv_calls = 0

    def recv(self, timeout=None):
        self.recv_calls += 1
        if self.always_raise is not None:
            raise self.always_raise
        if self.recv_raises:
            exc = self.recv_raises.pop(0)
            if exc is not None:
                raise exc
        return self.inner.recv(timeout=timeout)

    def send(self, msg, timeout=None):
        if self.send_raises:
            exc = self.send_raises.pop(0)
            if exc is not None:
                raise exc
        self.inner.send(msg, timeout)


@pytest.fixture
def rig():
    channel = f"sim_bus_errors_{next(_channels)}"
    daemon = open_bus("virtual", channel, fd=True)
    robot = FlakyBus(open_bus("virtual", channel, fd=True))
    yield daemon, robot
    daemon.shutdown()
    robot.inner.shutdown()


def _node(bus, **kw):
    return SimNode(CFG, scenario_from_mapping(MOVING, CFG), bus, **kw)


def _sync(daemon, k):
    daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k % 65536, k % 15), fd=True))


def _answers(daemon, timeout_s=0.0):
    frames = []
    deadline = time.monotonic() + timeout_s
    while True:
        msg = daemon.recv(timeout=max(0.0, deadline - time.monotonic()))
        if msg is None:
            return frames
        frames.append(CODEC.decode(msg.arbitration_id, msg.data).kind)


def test_recv_raising_is_counted_and_the_node_serves_on(rig, capsys):
    daemon, robot = rig
    node = _node(robot)
    for k in range(5):
        robot.recv_raises = [UNPACK, UNPACK]  # two undecodable datagrams before each SYNC
        _sync(daemon, k)
        assert node.service()
        kinds = _answers(daemon)
        assert kinds.count(FrameKind.ENCODER) == 7 and FrameKind.TORQUE_FD in kinds
    assert node.cycle == 5
    assert node.bus_errors == {"recv": 10}
    err = capsys.readouterr().err
    # ten errors within a second: one onset, one line
    assert err.count("sim_bus: bus recv error") == 1, err
    assert "CanOperationError: could not unpack received message" in err
    s = node.truth_summary()
    assert s["bus_errors"] == {"recv": 10, "send": 0}
    assert s["bus_error_onsets"] == 1
    assert s["bus_error_last"].startswith("recv: CanOperationError")


def test_each_onset_is_reported_again(rig, capsys, monkeypatch):
    daemon, robot = rig
    monkeypatch.setattr(node_mod, "BUS_ERROR_QUIET_S", 0.05)
    node = _node(robot)
    robot.recv_raises = [UNPACK]
    node.service()
    time.sleep(0.1)
    robot.recv_raises = [DOWN, DOWN]
    node.service()
    err = capsys.readouterr().err
    assert err.count("sim_bus: bus recv error") == 2, err
    assert "OSError: [Errno 100] Network is down" in err
    assert node.bus_error_onsets == 2 and node.bus_errors["recv"] == 3


def test_send_raising_loses_the_frame_not_the_cycle(rig, capsys):
    daemon, robot = rig
    node = _node(robot)
    # SocketCAN with the interface down: ENETDOWN from send, for the first three frames
    robot.send_raises = [DOWN, DOWN, DOWN]
    _sync(daemon, 0)
    assert node.service()
    kinds = _answers(daemon)
    assert kinds.count(FrameKind.ENCODER) == 4 and FrameKind.TORQUE_FD in kinds
    assert node.cycle == 1 and node.plant.t_s == pytest.approx(CFG.cycle.period_s)
    assert node.bus_errors == {"send": 3}
    _sync(daemon, 1)
    assert node.service()
    assert _answers(daemon).count(FrameKind.ENCODER) == 7
    assert node.frames_sent == 5 + 8 + sum(
        1 for k in range(2) for h in range(8) if k % node.heartbeat_period_cycles == h
    )
    assert "sim_bus: bus send error" in capsys.readouterr().err
    assert node.truth_summary()["bus_errors"] == {"recv": 0, "send": 3}


def test_service_returns_on_a_bus_that_only_fails(rig):
    _, robot = rig
    node = _node(robot)
    robot.always_raise = DOWN
    assert node.service() is False  # returns, does not loop forever
    assert node.bus_errors["recv"] == RECV_ERROR_BACKOFF_AFTER


def test_standalone_survives_recv_errors_and_answers(rig, capsys):
    daemon, robot = rig
    node = _node(robot)
    robot.recv_raises = [UNPACK] * 50 + [None, UNPACK] * 20
    runner = threading.Thread(target=node.run_standalone, kwargs={"recv_timeout_s": 0.01})
    runner.start()
    try:
        for k in range(10):
            _sync(daemon, k)
            kinds = _answers(daemon, 0.3)
            assert kinds.count(FrameKind.ENCODER) == 7, (k, kinds)
    finally:
        node.stop()
        runner.join(timeout=5)
    assert not runner.is_alive() and node.cycle == 10
    assert node.bus_errors["recv"] == 70
    assert capsys.readouterr().err.count("sim_bus: bus recv error") == 1


def test_standalone_on_a_dead_bus_backs_off_and_the_drives_brake(rig):
    """ENETDOWN forever: no busy spin (1 ms back-off), and with the daemon unheard the drives
    brake on their own within the consumer time, as on a real bus that went down."""
    daemon, robot = rig
    node = _node(robot, heartbeat_consumer_s=0.05)
    runner = threading.Thread(target=node.run_standalone, kwargs={"recv_timeout_s": 0.01})
    runner.start()
    try:
        _sync(daemon, 0)  # the SYNC watch is armed by the first SYNC
        deadline = time.monotonic() + 2.0
        while node.cycle < 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert node.cycle == 1
        robot.always_raise = DOWN
        calls0 = robot.recv_calls
        time.sleep(0.3)
        calls = robot.recv_calls - calls0
    finally:
        node.stop()
        runner.join(timeout=5)
    assert not runner.is_alive()
    # 0.3 s of a dead bus: 100 immediate retries, then about one per ms (not a spin)
    assert RECV_ERROR_BACKOFF_AFTER <= calls < RECV_ERROR_BACKOFF_AFTER + 400, calls
    assert node.brake_reason == "sync_lost"
