"""``python -m sim_bus --hold``: the holding drives, their torque step and what they record."""

from __future__ import annotations

import itertools
import json
import threading

import numpy as np
import pytest

from drivers import FrameKind, StopReason, default_codec, make_message, open_bus
from rtdaemon.config import load_config
from sim_bus.__main__ import main as sim_main
from sim_bus.hold import RecordingHoldingArm, TorqueStep, parse_torque_step, run_hold

CFG = load_config("config/dcra7.yaml")
CODEC = default_codec()
_channels = itertools.count()


@pytest.fixture
def buses():
    channel = f"sim_hold_test_{next(_channels)}"
    daemon = open_bus("virtual", channel, fd=True)
    drives = open_bus("virtual", channel, fd=True)
    yield daemon, drives
    daemon.shutdown()
    drives.shutdown()


def _torque(daemon, joint: int) -> float | None:
    """The DAQ's torque on ``joint`` in what the daemon's socket holds now."""
    got = None
    while (m := daemon.recv(timeout=0)) is not None:
        d = CODEC.decode(m.arbitration_id, m.data)
        if d.kind in (FrameKind.TORQUE, FrameKind.TORQUE_FD) and d.index <= joint < d.index + len(
            d.values
        ):
            got = float(d.values[joint - d.index])
    return got


def test_the_step_begins_after_its_time_of_the_daemons_cycles_and_stops_are_recorded(buses):
    daemon, drives = buses
    # 1 ms cycles: the step at 5 ms is 5 SYNCs after the first (which is cycle 100 here)
    arm = RecordingHoldingArm(CFG, drives, step=TorqueStep(3, 0.005, -30.0))
    seen = []
    for k in range(100, 108):
        daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, k % 15), fd=True))
        arm.handle(drives.recv(timeout=1))
        seen.append(_torque(daemon, 3))
    held = seen[0]
    assert seen[:5] == [held] * 5
    assert seen[5:] == pytest.approx([held - 30.0] * 3, abs=0.05)
    assert arm.record.step_cycle == 105 and arm.record.first_sync_cycle == 100
    stop = CODEC.encode_stop(int(StopReason.COLLISION), 0b1000, 107, 0)
    daemon.send(make_message(CODEC.stop_id, stop, fd=True))
    arm.handle(drives.recv(timeout=1))
    assert arm.record.stops == [
        {"reason": "COLLISION", "joint_mask": 8, "cycle": 107, "after_sync_cycle": 107}
    ]
    assert arm.record.syncs == 8 and arm.record.frames_undecodable == 0


def test_run_hold_writes_its_record_and_ends_after_its_duration(buses, tmp_path):
    daemon, drives = buses
    t = threading.Thread(
        target=run_hold,
        args=(CFG, drives),
        kwargs={"duration_s": 0.003, "out": tmp_path, "recv_timeout_s": 0.01},
    )
    t.start()
    for k in range(4):
        daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, k), fd=True))
    t.join(timeout=10)
    assert not t.is_alive()
    rec = json.loads((tmp_path / "hold.json").read_text())
    assert rec["syncs"] == 4 and rec["torque_step"] is None and rec["stops_received"] == 0


@pytest.mark.parametrize(
    ("text", "why"),
    [
        ("4:1", "expected JOINT:T_S:NM"),
        ("0:1:2", "not in 1..7"),
        ("x:1:2", "not an integer"),
        ("4:a:2", "must be numbers"),
        ("4:-1:2", ">= 0"),
        ("4:1:0", "non-zero"),
        ("4:1:nan", "non-zero"),
    ],
)
def test_a_bad_torque_step_is_refused_saying_why(text, why):
    with pytest.raises(ValueError, match=why):
        parse_torque_step(text, 7)
    assert parse_torque_step("4:1.5:-30", 7) == TorqueStep(3, 1.5, -30.0)


@pytest.mark.parametrize(
    ("argv", "why"),
    [
        (["--hold", "--torque-step", "9:1:2"], "JOINT 9 is not in 1..7"),
        (["--hold", "--scenario", "x.yaml"], "--hold takes no --scenario"),
        (["--torque-step", "4:1:2", "--scenario", "x.yaml"], "need --hold"),
        (["--hold", "--hold-q-rad", "1,2"], "7 finite angles"),
        (["--hold", "--hold-q-rad", "1,a"], "not comma-separated numbers"),
        (["--hold", "--duration-s", "0"], "finite time > 0"),
        (["--hold", "--fault", "x@1"], "no --fault"),
        ([], "--scenario is required"),
    ],
)
def test_bad_hold_options_are_usage_errors(argv, why, capsys):
    with pytest.raises(SystemExit) as exc:
        sim_main(["--config", "config/dcra7.yaml", *argv])
    assert exc.value.code == 2
    assert why in capsys.readouterr().err


def test_hold_refuses_a_profile_it_does_not_speak(capsys):
    with pytest.raises(SystemExit) as exc:
        sim_main(["--config", "config/dcra7-cia402.yaml", "--hold"])
    assert exc.value.code == 2
    assert "native profile only" in capsys.readouterr().err


def test_the_held_pose_is_the_one_asked(buses):
    _, drives = buses
    q = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])
    arm = RecordingHoldingArm(CFG, drives, q)
    np.testing.assert_array_equal(arm.q0_rad, q)


def test_heartbeats_keep_coming_when_the_daemons_clock_skips_cycle_numbers(buses):
    """A slow daemon's clock skips cycle numbers: every node still sends a heartbeat every
    100 ms of the daemon's cycles (HoldingArm's one node per cycle number would skip nodes)."""
    from dataclasses import replace

    daemon, drives = buses
    cfg = replace(CFG, cycle=replace(CFG.cycle, period_s=0.02))
    arm = RecordingHoldingArm(cfg, drives)
    heard: dict[int, list[int]] = {}
    for k in range(0, 140, 7):  # every 7th number: 140 ms of cycles per 7 SYNCs seen
        daemon.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, k % 15), fd=True))
        arm.handle(drives.recv(timeout=1))
        while (m := daemon.recv(timeout=0)) is not None:
            d = CODEC.decode(m.arbitration_id, m.data)
            if d.kind is FrameKind.HEARTBEAT:
                heard.setdefault(m.arbitration_id, []).append(k)
    assert len(heard) == CFG.n_joints + 1  # every drive and the DAQ
    for cycles in heard.values():
        assert np.diff(cycles).max() * 0.02 <= 0.1 + 7 * 0.02, cycles
