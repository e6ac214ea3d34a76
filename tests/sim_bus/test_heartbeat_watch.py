"""The drives' own reaction to a silent daemon: heartbeat consumer (life guarding), SYNC loss.

Lockstep: the real daemon (:class:`rtdaemon.cycle.loop.CycleLoop`) against :class:`SimNode` on a
private virtual channel, with the daemon's heartbeats dropped on the way to the drives after
daemon cycle N: the drives must brake on an exact cycle. Standalone (``run_standalone``): wall
time, where the daemon's frames simply stop.
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections.abc import Callable

import can
import pytest
from moving import MOVING

from drivers import (
    FrameKind,
    FrameStatus,
    NmtState,
    default_codec,
    make_message,
    next_counter,
    open_bus,
)
from rtdaemon.config import load_config
from rtdaemon.cycle.clock import LockstepClock
from rtdaemon.cycle.loop import HEARTBEAT_PERIOD_S, State
from rtdaemon.tools.rig import Rig
from sim_bus.node import (
    DAEMON_HEARTBEAT_CONSUMER_S,
    DAEMON_HEARTBEAT_PERIOD_S,
    SimNode,
)
from sim_bus.scenario import scenario_from_mapping

CFG = load_config("config/dcra7.yaml")
CODEC = default_codec()
DAEMON_HB_ID = CODEC.heartbeat_ids[CODEC.daemon_node_id]
PERIOD_S = CFG.cycle.period_s
HB_EVERY = round(HEARTBEAT_PERIOD_S / PERIOD_S)  # daemon cycles between its heartbeats
CONSUMER_CYCLES = round(DAEMON_HEARTBEAT_CONSUMER_S / PERIOD_S)
OPERATIONAL = int(NmtState.OPERATIONAL)
_channels = itertools.count()


class DroppingBus:
    """The drives' end of the bus, losing the frames ``drop(msg)`` names (a broken link)."""

    def __init__(self, bus: can.BusABC, drop: Callable[[can.Message], bool]) -> None:
        self.bus, self.drop = bus, drop
        self.dropped = 0

    def recv(self, timeout: float | None = None) -> can.Message | None:
        while True:
            msg = self.bus.recv(timeout=timeout)
            if msg is None or not self.drop(msg):
                return msg
            self.dropped += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)


class LockstepRig(Rig):
    """The shared rig (:class:`rtdaemon.tools.rig.Rig`): daemon and simulated drives in
    lockstep, no audit trail; the drives' end of the bus loses the daemon's heartbeats after
    ``drop_after``."""

    def __init__(self, drop_after: int | None = None) -> None:
        node_ref: list[SimNode] = []

        def drop(msg: can.Message) -> bool:
            # The heartbeat of daemon cycle k follows SYNC k, so the last SYNC the drives
            # answered names the cycle it was sent in. Only the daemon's valid heartbeats are
            # lost: a test may forge corrupt ones, which must reach the drives.
            last = node_ref[0].last_sync_cycle
            return (
                drop_after is not None
                and msg.arbitration_id == DAEMON_HB_ID
                and last is not None
                and last > drop_after
                and CODEC.decode(msg.arbitration_id, msg.data).status is FrameStatus.OK
            )

        def drives(cfg, bus: can.BusABC) -> SimNode:
            self.link = DroppingBus(bus, drop)
            node = SimNode(cfg, scenario_from_mapping(MOVING, cfg), self.link)  # type: ignore[arg-type]
            node_ref.append(node)
            return node

        super().__init__(
            CFG,
            responder=drives,
            clock=LockstepClock,
            audit=False,
            bus_channel=f"hb-watch-{next(_channels)}",
        )
        self.daemon_bus = self.bus_daemon
        self.node_bus = self.bus_sim
        self.start()


@pytest.fixture
def rig():
    made: list[LockstepRig] = []

    def make(**kw) -> LockstepRig:
        r = LockstepRig(**kw)
        made.append(r)
        return r

    yield make
    for r in made:
        r.close()


def test_consumer_time_is_three_daemon_heartbeat_periods():
    # sim_bus restates the daemon's period (it never imports the loop): keep them equal
    assert DAEMON_HEARTBEAT_PERIOD_S == HEARTBEAT_PERIOD_S
    assert DAEMON_HEARTBEAT_CONSUMER_S == pytest.approx(3 * HEARTBEAT_PERIOD_S)
    assert CONSUMER_CYCLES == 30 and HB_EVERY == 10


@pytest.mark.parametrize("n_last", [200, 205, 209])
def test_lost_daemon_heartbeat_brakes_on_the_exact_cycle(rig, n_last):
    r = rig(drop_after=n_last)
    r.loop.run(n_last + 60)
    node = r.node
    # The daemon heartbeats in cycles 0, 10, 20, ...; the last one through is that of cycle h,
    # which the drives read before SYNC h+1 (plant time h+1 periods). The consumer time runs
    # out 30 cycles later: the drives brake in the controller update of SYNC h+1+30.
    h = n_last - n_last % HB_EVERY
    brake_cycle = h + 1 + CONSUMER_CYCLES
    assert node.brake_reason == "daemon_heartbeat_lost"
    assert node.heartbeat_lost_s == pytest.approx(brake_cycle * PERIOD_S, abs=1e-9)
    assert node.brake_applied_s == pytest.approx(brake_cycle * PERIOD_S, abs=1e-9)
    brake = node.truth_arrays()["brake"]
    assert not brake[:brake_cycle].any()
    assert brake[brake_cycle] and brake[brake_cycle:].all()  # the brake latches
    assert node.daemon_heartbeats == h // HB_EVERY + 1
    assert r.link.dropped >= 5  # the daemon kept heartbeating; the link lost them
    s = node.truth_summary()
    assert s["brake_reason"] == "daemon_heartbeat_lost"
    assert s["heartbeat_lost_s"] == pytest.approx(brake_cycle * PERIOD_S, abs=1e-9)
    assert s["brake_applied_s"] == s["heartbeat_lost_s"]


def test_with_daemon_heartbeats_the_drives_never_brake(rig):
    r = rig()
    r.loop.run(900)
    node = r.node
    assert r.loop.state is State.ARMED and not r.loop.trips
    assert node.daemon_heartbeats == 90
    assert node.brake_applied_s is None and node.brake_reason is None
    assert node.heartbeat_lost_s is None
    assert not node.truth_arrays()["brake"].any()
    s = node.truth_summary()
    assert s["heartbeat_lost_s"] is None and s["brake_reason"] is None


def test_a_stop_still_names_itself(rig):
    r = rig()
    r.loop.run(100)
    data = CODEC.encode_stop(1, 0b1, 100, 0)
    r.daemon_bus.send(make_message(CODEC.stop_id, data, fd=True))
    r.loop.run(50)
    assert r.node.brake_reason == "stop" and r.node.heartbeat_lost_s is None


def test_the_watch_waits_for_the_first_heartbeat_and_can_be_off():
    # No daemon heartbeat ever (a master that only SYNCs, the other tests' Master): not armed.
    node = SimNode(CFG, scenario_from_mapping(MOVING, CFG), None)
    node.run_cycles(200)
    assert node.brake_applied_s is None
    off = SimNode(CFG, scenario_from_mapping(MOVING, CFG), None, heartbeat_consumer_s=None)
    off.on_daemon_heartbeat()
    off.run_cycles(200)
    assert off.brake_applied_s is None
    on = SimNode(CFG, scenario_from_mapping(MOVING, CFG), None)
    on.on_daemon_heartbeat()
    on.run_cycles(CONSUMER_CYCLES)
    assert on.brake_applied_s is None  # run_cycles bypasses on_sync: only SYNCs count
    with pytest.raises(ValueError):
        SimNode(CFG, scenario_from_mapping(MOVING, CFG), None, heartbeat_consumer_s=0.0)


def test_a_corrupt_daemon_heartbeat_does_not_refresh_the_watch(rig):
    r = rig(drop_after=100)
    node = r.node
    # Forge corrupt heartbeats from the daemon's id in every cycle after 100: they must not
    # count as a living daemon, so the brake still comes on time.
    bad = bytearray(CODEC.encode_heartbeat(CODEC.daemon_node_id, OPERATIONAL, 0))
    bad[0] ^= 0x01
    r.loop.run(101)
    for _ in range(60):
        r.loop.run(1)
        r.daemon_bus.send(make_message(DAEMON_HB_ID, bytes(bad), fd=True))
    assert node.brake_reason == "daemon_heartbeat_lost"
    assert node.brake_applied_s == pytest.approx((100 + 1 + CONSUMER_CYCLES) * PERIOD_S)
    assert node.invalid_frames["bad_crc"] > 0


# --------------------------------------------------------------------------- wall time


@pytest.fixture
def standalone():
    channel = f"hb-watch-rt-{next(_channels)}"
    master = open_bus("virtual", channel, fd=True)
    robot = open_bus("virtual", channel, fd=True)
    node = SimNode(CFG, scenario_from_mapping(dict(MOVING, duration_s=30.0), CFG), robot)
    runner = threading.Thread(target=node.run_standalone, kwargs={"recv_timeout_s": 0.5})
    runner.start()
    yield master, node
    node.stop()
    runner.join(timeout=5)
    assert not runner.is_alive()
    master.shutdown()
    robot.shutdown()


def _play_daemon(master: can.BusABC, n_sync: int, heartbeats: bool) -> tuple[float, float]:
    """SYNCs, each waited for its answer (~1-2 ms apart), and with ``heartbeats`` a daemon
    heartbeat after every 5th; returns when the last SYNC and the last heartbeat were sent
    (monotonic, taken *before* the send: the drives cannot have seen either earlier)."""
    sync_alive = hb_alive = 0
    t_sync = t_hb = math.nan
    for k in range(n_sync):
        t_sync = time.monotonic()
        master.send(make_message(CODEC.sync_id, CODEC.encode_sync(k, sync_alive), fd=True))
        sync_alive = next_counter(sync_alive)
        if heartbeats and k % 5 == 0:
            t_hb = time.monotonic()
            master.send(
                make_message(
                    DAEMON_HB_ID,
                    CODEC.encode_heartbeat(CODEC.daemon_node_id, OPERATIONAL, hb_alive),
                    fd=True,
                )
            )
            hb_alive = next_counter(hb_alive)
        deadline = time.monotonic() + 2.0
        got = 0
        while got < 8 and time.monotonic() < deadline:  # wait for the answer: stay in step
            msg = master.recv(timeout=0.1)
            if msg is not None and CODEC.decode(msg.arbitration_id, msg.data).kind in (
                FrameKind.ENCODER,
                FrameKind.TORQUE_FD,
            ):
                got += 1
        assert got == 8
    return t_sync, t_hb


def _wait_brake(node: SimNode, timeout_s: float = 3.0) -> float:
    deadline = time.monotonic() + timeout_s
    while node.brake_reason is None and time.monotonic() < deadline:
        time.sleep(0.0005)
    return time.monotonic()


def test_standalone_daemon_dies_drives_brake_in_wall_time(standalone):
    master, node = standalone
    # The last heartbeat goes out with SYNC 40 and SYNCs 41..44 follow: as when a daemon
    # dies between two heartbeats, the heartbeat watch runs out before the SYNC watch.
    _, t_last_hb = _play_daemon(master, 45, heartbeats=True)
    t_brake = _wait_brake(node)
    assert node.brake_reason == "daemon_heartbeat_lost", node.brake_reason
    assert node.cycle == 45  # every SYNC answered, none since: the plant did not move
    waited = t_brake - t_last_hb
    # Never before the consumer time; the upper bound only catches a watch that never fires
    # (this VM pauses for tens of ms at times).
    assert DAEMON_HEARTBEAT_CONSUMER_S <= waited < 1.0, waited
    assert node.heartbeat_lost_s == pytest.approx(node.plant.t_s)
    assert node.truth_summary()["brake_reason"] == "daemon_heartbeat_lost"


def test_standalone_syncs_stop_drives_brake(standalone):
    master, node = standalone
    t_last, _ = _play_daemon(master, 20, heartbeats=False)
    t_brake = _wait_brake(node)
    assert node.brake_reason == "sync_lost"
    assert node.daemon_heartbeats == 0
    assert DAEMON_HEARTBEAT_CONSUMER_S <= t_brake - t_last < 1.0
    # the next SYNC (a daemon coming back) finds the drives braking, not following
    master.send(make_message(CODEC.sync_id, CODEC.encode_sync(20, 5), fd=True))
    deadline = time.monotonic() + 2.0
    while node.cycle < 21 and time.monotonic() < deadline:
        time.sleep(0.001)
    assert node.truth_arrays()["brake"][-1]


def test_standalone_silent_bus_never_arms(standalone):
    master, node = standalone
    time.sleep(0.2)  # nothing ever heard: no watch armed, nothing to brake for
    assert node.brake_reason is None
