"""The simulated drives on a virtual bus: frames per SYNC, STOP handling, ground truth."""

from __future__ import annotations

import itertools
import json
import threading
import time

import numpy as np
import pytest
from moving import MOVING

from drivers import (
    DriveStatus,
    FrameKind,
    FrameStatus,
    default_codec,
    make_message,
    next_counter,
    open_bus,
)
from rtdaemon.config import load_config
from sim_bus.__main__ import main as sim_main
from sim_bus.node import SimNode
from sim_bus.scenario import load_scenario, scenario_from_mapping

CFG = load_config("config/dcra7.yaml")
CODEC = default_codec()
_channels = itertools.count()


@pytest.fixture
def buses():
    channel = f"sim_node_test_{next(_channels)}"
    daemon = open_bus("virtual", channel, fd=True)
    robot = open_bus("virtual", channel, fd=True)
    yield daemon, robot
    daemon.shutdown()
    robot.shutdown()


class Master:
    """The daemon's side, reduced to SYNC / STOP and collecting the answers."""

    def __init__(self, bus, node):
        self.bus, self.node = bus, node
        self.cycle = 0
        self.sync_alive = 0
        self.stop_alive = 0

    def sync(self):
        data = CODEC.encode_sync(self.cycle % 65536, self.sync_alive)
        self.bus.send(make_message(CODEC.sync_id, data, fd=True))
        self.sync_alive = next_counter(self.sync_alive)
        self.cycle += 1
        assert self.node.service()
        frames = []
        while (msg := self.bus.recv(timeout=0)) is not None:
            frames.append(CODEC.decode(msg.arbitration_id, msg.data))
        return frames

    def stop(self, corrupt=False):
        data = bytearray(CODEC.encode_stop(1, 0b1, self.cycle, self.stop_alive))
        if corrupt:
            data[0] ^= 0x40
        self.bus.send(make_message(CODEC.stop_id, bytes(data), fd=True))
        self.stop_alive = next_counter(self.stop_alive)
        self.node.service()


def _node(bus, data=MOVING, **kw):
    return SimNode(CFG, scenario_from_mapping(dict(data, **kw), CFG), bus)


def test_sync_answered_with_exactly_the_cycle_frames(buses):
    daemon, robot = buses
    node = _node(robot)
    master = Master(daemon, node)
    last_alive: dict[int, int] = {}
    for k in range(20):
        frames = master.sync()
        assert all(f.status is FrameStatus.OK for f in frames), frames  # CRC, length, counter
        kinds = [f.kind for f in frames]
        assert kinds.count(FrameKind.ENCODER) == 7
        assert kinds.count(FrameKind.TORQUE_FD) == 1  # dcra7 runs CAN FD: one torque frame
        assert kinds.count(FrameKind.TORQUE) == 0
        heartbeats = [f.index for f in frames if f.kind is FrameKind.HEARTBEAT]
        # staggered heartbeats: drive i in cycle i-1 of every 100, the DAQ (node 8) in cycle 8
        assert heartbeats == ([k + 1] if k < 8 else [])
        assert len(frames) == 8 + len(heartbeats)
        assert sorted(f.index for f in frames if f.kind is FrameKind.ENCODER) == list(range(7))
        for f in frames:
            if f.kind in (FrameKind.ENCODER, FrameKind.TORQUE_FD):
                if f.can_id in last_alive:
                    assert f.alive_counter == next_counter(last_alive[f.can_id])
                last_alive[f.can_id] = f.alive_counter
            if f.kind is FrameKind.ENCODER:
                assert f.status_nibble == DriveStatus.OPERATION_ENABLED
    assert node.cycle == 20 and node.plant.t_s == pytest.approx(0.020)
    assert last_alive[CODEC.encoder_ids[0]] == 19 % 15


def test_frames_carry_the_sensor_values(buses):
    daemon, robot = buses
    node = _node(robot)
    master = Master(daemon, node)
    master.sync()
    theta = node.plant.theta.copy()  # the state the next SYNC samples
    tau = node.plant.joint_torque_nm
    frames = master.sync()
    enc = {f.index: f.values for f in frames if f.kind is FrameKind.ENCODER}
    gear = CFG.joint_array("gear_ratio")
    pos = np.array([enc[j][0] for j in range(7)]) / gear
    np.testing.assert_allclose(pos, theta, atol=2e-5)
    (torque,) = [f.values for f in frames if f.kind is FrameKind.TORQUE_FD]
    np.testing.assert_allclose(torque, tau, atol=0.06)  # gauge noise 0.05 Nm + 0.01 Nm LSB


def test_stop_brakes_the_arm_from_the_next_period(buses):
    daemon, robot = buses
    node = _node(robot)
    master = Master(daemon, node)
    for _ in range(300):
        master.sync()
    speed_before = abs(node.plant.qd[0])
    assert speed_before > 1.2  # cruising at 75 deg/s = 1.31 rad/s
    master.stop()
    assert node.stops_received == 1 and node.brake_applied_s == pytest.approx(0.300)
    frames = master.sync()
    status = {f.status_nibble for f in frames if f.kind is FrameKind.ENCODER}
    assert status == {DriveStatus.QUICK_STOP_ACTIVE}
    for _ in range(60):
        master.sync()
    # category 1 at 10 rad/s^2: 0.6 rad/s slower after 60 ms (lag of the elastic joint aside)
    assert abs(node.plant.qd[0]) < speed_before - 0.4
    brake = node.truth_arrays()["brake"]
    assert not brake[:300].any() and brake[300:].all()
    s = node.truth_summary()
    assert s["brake_applied_s"] == pytest.approx(0.300) and s["stops_received"] == 1


def test_corrupt_stop_is_counted_not_obeyed(buses):
    daemon, robot = buses
    node = _node(robot)
    master = Master(daemon, node)
    master.sync()
    master.stop(corrupt=True)
    assert node.invalid_frames == {"bad_crc": 1}
    assert node.brake_applied_s is None and node.stops_received == 0


def test_stop_ignored_when_the_scenario_takes_no_reaction(buses):
    daemon, robot = buses
    node = _node(robot, obey_stop=False)
    master = Master(daemon, node)
    for _ in range(5):
        master.sync()
    master.stop()
    frames = master.sync()
    assert node.stops_received == 1 and node.brake_applied_s is None
    assert {f.status_nibble for f in frames if f.kind is FrameKind.ENCODER} == {
        DriveStatus.OPERATION_ENABLED
    }


def test_free_motion_has_no_contact():
    sc = load_scenario("config/scenarios/free_motion.yaml", CFG)
    node = SimNode(CFG, sc, None)
    node.run_cycles(int(round(sc.duration_s / CFG.cycle.period_s)))
    a = node.truth_arrays()
    assert a["t_s"].size == 3300
    assert not a["tau_ext_nm"].any()
    s = node.truth_summary()
    assert s["contact_onset_s"] is None and s["truth_link"] is None and s["episodes"] == []
    assert a["tcp_speed_m_s"].max() > 0.8  # it did move: J1 at 75 deg/s, TCP 0.69 m out


def test_truth_summary_fields_of_an_impact():
    sc = load_scenario("config/scenarios/impact_fast.yaml", CFG)
    node = SimNode(CFG, sc, None)
    node.run_cycles(860)  # just before the impact (0.867 s)
    assert node.truth_summary()["contact_onset_s"] is None
    node.run_cycles(30)
    node.on_stop()  # as the daemon would, 23 ms after the onset
    node.run_cycles(60)
    s = node.truth_summary()
    json.dumps(s)  # plain JSON types only
    assert s["contact_onset_s"] == pytest.approx(0.867, abs=0.003)
    assert s["brake_applied_s"] == pytest.approx(0.890)
    assert 50.0 < s["peak_force_n"] < 120.0
    assert 10.0 < s["force_duration_ms"] < 100.0
    assert s["truth_link"] == 1
    ep = s["episodes"][0]
    assert ep["contact"] == "forearm" and ep["onset_s"] == s["contact_onset_s"]
    a = node.truth_arrays()
    assert set(a) >= {
        "t_s",
        "tau_ext_nm",
        "contact_force_n",
        "contact_active",
        "brake",
        "tcp_speed_m_s",
    }
    assert a["contact_force_n"].shape == (950, 1) and a["tau_ext_nm"].shape == (950, 7)


def test_run_standalone_answers_until_stopped(buses):
    daemon, robot = buses
    node = _node(robot)
    runner = threading.Thread(target=node.run_standalone, kwargs={"recv_timeout_s": 0.01})
    runner.start()
    try:
        alive = 0
        for k in range(10):
            daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, alive), fd=True))
            alive = next_counter(alive)
            got = 0
            deadline = time.monotonic() + 2.0
            while got < 8 and time.monotonic() < deadline:
                msg = daemon.recv(timeout=0.1)
                if msg is not None and CODEC.decode(msg.arbitration_id, msg.data).kind in (
                    FrameKind.ENCODER,
                    FrameKind.TORQUE_FD,
                ):
                    got += 1
            assert got == 8
    finally:
        node.stop()
        runner.join(timeout=5)
    assert not runner.is_alive() and node.cycle == 10


def test_main_bad_scenario_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nspeed: 3\n")
    code = sim_main(["--config", "config/dcra7.yaml", "--scenario", str(bad)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and f"{bad}: speed: unknown key" in err
    code = sim_main(["--config", str(tmp_path / "nope.yaml"), "--scenario", str(bad)])
    assert code == 2 and "nope.yaml: cannot read" in capsys.readouterr().err


def test_main_writes_truth_and_summary(tmp_path):
    # The config's bus is virtual channel rtdaemon0: play the daemon on it.
    daemon = open_bus("virtual", CFG.bus.channel, fd=True)
    out = tmp_path / "run"
    result = {}
    runner = threading.Thread(
        target=lambda: result.setdefault(
            "code",
            sim_main(
                [
                    "--config",
                    "config/dcra7.yaml",
                    "--scenario",
                    "config/scenarios/free_motion.yaml",
                    "--out",
                    str(out),
                    "--duration-s",
                    "0.02",
                ]
            ),
        )
    )
    runner.start()
    try:
        time.sleep(0.3)  # let it open the bus
        alive = 0
        for k in range(20):
            daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, alive), fd=True))
            alive = next_counter(alive)
            deadline = time.monotonic() + 2.0
            got = 0
            while got < 8 and time.monotonic() < deadline:
                msg = daemon.recv(timeout=0.1)
                if msg is not None and CODEC.decode(msg.arbitration_id, msg.data).kind in (
                    FrameKind.ENCODER,
                    FrameKind.TORQUE_FD,
                ):
                    got += 1
        runner.join(timeout=10)
    finally:
        daemon.shutdown()
    assert result.get("code") == 0
    truth = np.load(out / "sim_truth.npz")
    assert truth["t_s"].size == 20
    summary = json.loads((out / "sim_summary.json").read_text())
    assert summary["scenario"] == "free_motion" and summary["cycles"] == 20
