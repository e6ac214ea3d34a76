"""The fault matrix: every fault the daemon can raise (and the collision), injected on a
lockstep rig, with the reaction, the exact number of cycles from injection to STOP on the bus,
the latch, and what the audit directory holds afterwards.

The table below is the data the test asserts, row by row;
``python tests/faults/test_fault_matrix.py`` prints it as the README's Markdown table.
"Cycles to STOP" counts from the first cycle that carries the fault (0: the STOP goes out in
that same cycle).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))  # faultrig, also as a script

from faultrig import raise_in_residual_step  # noqa: E402

from drivers import DaqStatus, DriveStatus, StopReason, default_codec, make_message  # noqa: E402
from rtdaemon.audit import read_events  # noqa: E402
from rtdaemon.config import load_config  # noqa: E402
from rtdaemon.cycle.clock import LockstepClock  # noqa: E402
from rtdaemon.cycle.loop import State  # noqa: E402
from rtdaemon.fieldbus.bus_errors import CAN_ERR, CAN_ERR_CRTL  # noqa: E402

CODEC = default_codec()
N = 100  #: the cycle a fault is injected in (the daemon armed at cycle 0)
CONFIG = Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml"

#: fault, how injected, reaction (STOP reason_code / event code), cycles to STOP, audit contents
MATRIX: list[tuple[str, str, str, str, int | None, str]] = [
    # id, fault (event code), injection, STOP reason, cycles to STOP, audit afterwards
    (
        "collision",
        "COLLISION",
        "DAQ reports -20 Nm more on j4 from cycle N (tamper)",
        "COLLISION",
        0,
        "collision (joints, link 4), stop_sent, flight dump",
    ),
    (
        "frame_missing",
        "FRAME_MISSING",
        "encoder j7 frames dropped from N",
        "FRAME_TIMEOUT",
        2,
        "fault {sources: [encoder_j7], cycles: 3}, stop_sent, flight dump",
    ),
    (
        "startup_timeout",
        "STARTUP_TIMEOUT",
        "encoder j2 never answers (N = 0)",
        "FRAME_TIMEOUT",
        501,
        "no arm event; fault {sources: [encoder_j2]}, flight dump",
    ),
    (
        "stale_data",
        "STALE_DATA",
        "encoder j7 dropped from N; missing_frame_cycles 10, stale_s 5.5 ms",
        "FRAME_TIMEOUT",
        5,
        "fault {age_s: 0.006}, stop_sent, flight dump",
    ),
    (
        "bad_frames",
        "BAD_FRAMES",
        "encoder j1 frame sent twice every cycle from N",
        "E2E_FAULT",
        2,
        "fault {counts: duplicate_in_cycle}, stop_sent, flight dump",
    ),
    (
        "own_frame",
        "BAD_FRAMES",
        "receive_own_messages on; a forged encoder j1 frame sent from "
        "the daemon's own bus every cycle from N",
        "E2E_FAULT",
        2,
        "fault {last: own_frame}, own echoes counted, flight dump",
    ),
    (
        "error_frames_protocol",
        "BAD_FRAMES",
        "CAN_ERR_PROT error frame every cycle from N",
        "E2E_FAULT",
        2,
        "fault {error_classes: prot}, flight dump",
    ),
    (
        "drive_fault",
        "DRIVE_FAULT",
        "drive j3 status FAULT from N",
        "DRIVE_FAULT",
        0,
        "fault {joint: 3, drive_status: FAULT}, flight dump",
    ),
    (
        "sensor_fault",
        "SENSOR_FAULT",
        "DAQ status SENSOR_FAULT from N",
        "DRIVE_FAULT",
        0,
        "fault {daq_status: 3}, flight dump",
    ),
    (
        "deadline_late",
        "DEADLINE_MISS",
        "clock wakes 2.5 ms late every cycle from N",
        "DEADLINE_MISS",
        4,
        "fault {consecutive: 5}, flight dump",
    ),
    (
        "deadline_overrun",
        "DEADLINE_MISS",
        "clock: each cycle's work ends 1.5 periods after its "
        "start from N (judged in the next cycle)",
        "DEADLINE_MISS",
        5,
        "fault {overrun: true}, flight dump",
    ),
    (
        "deadline_skipped",
        "DEADLINE_MISS",
        "clock skips 5 whole periods before cycle N",
        "DEADLINE_MISS",
        0,
        "fault {skipped_cycles: 5}, flight dump",
    ),
    (
        "foreign_master",
        "FOREIGN_MASTER",
        "a second SYNC on the bus at N",
        "E2E_FAULT",
        0,
        "fault {last: foreign_master_frame}, flight dump",
    ),
    (
        "bus_off",
        "BUS_ERROR",
        "CAN_ERR_BUSOFF error frame at N",
        "E2E_FAULT",
        0,
        "fault {error_class: bus_off}, flight dump",
    ),
    (
        "error_passive",
        "BUS_ERROR",
        "CAN_ERR_CRTL error frame, data[1] TX_PASSIVE, at N",
        "E2E_FAULT",
        0,
        "fault {error_class: error_passive}, flight dump",
    ),
    (
        "no_ack",
        "BUS_ERROR",
        "CAN_ERR_ACK error frame at N",
        "E2E_FAULT",
        0,
        "fault {error_class: no_ack}, flight dump",
    ),
    (
        "send_fails_once",
        "BUS_ERROR",
        "bus.send raises CanOperationError for the SYNC of N",
        "E2E_FAULT",
        0,
        "bus_send_error, fault {error_class: send_failed, safe_state}, dump",
    ),
    (
        "interface_down",
        "BUS_ERROR",
        "bus.send raises for every frame from N",
        "(none: STOP cannot go out)",
        None,
        "bus_send_error, fault, stop_send_failed {safe_state: drives' "
        "heartbeat-loss reaction}, flight dump; no daemon frame after N-1",
    ),
    (
        "self_test",
        "BUS_ERROR",
        "socketcan socket without CAN_RAW_ERR_FILTER (N = 0)",
        "E2E_FAULT",
        0,
        "start {self_test_passed: false}, no arm event, fault {self_test}",
    ),
    (
        "implausible_torque",
        "IMPLAUSIBLE",
        "DAQ reports 61 Nm on j5 (range 60 Nm) at N",
        "E2E_FAULT",
        0,
        "fault {joint: 5, quantity: torque_nm, value, bound}, flight dump",
    ),
    (
        "implausible_jump",
        "IMPLAUSIBLE",
        "encoder j3 position +1 rad (motor) at N",
        "E2E_FAULT",
        0,
        "fault {joint: 3, quantity: position_jump_rad}, flight dump",
    ),
    (
        "implausible_velocity",
        "IMPLAUSIBLE",
        "encoder j2 reports 10 rad/s (motor) with its position frozen, from N",
        "E2E_FAULT",
        0,
        "fault {joint: 2, quantity: velocity_vs_position_change_rad_s}, flight dump",
    ),
    (
        "internal_error",
        "INTERNAL_ERROR",
        "the primary observer's step (the kernel's, compiled) raises at N",
        "INTERNAL_ERROR",
        0,
        "fault {error: FloatingPointError}, flight dump",
    ),
    (
        "receive_raises",
        "BUS_ERROR",
        "bus.recv raises CanOperationError (an undecodable datagram) once at N",
        "E2E_FAULT",
        0,
        "fault {error_class: receive_failed, error}, flight dump; the loop keeps cycling",
    ),
    (
        "flood",
        "BAD_FRAMES",
        "5000 unknown-id frames queued in cycle N",
        "E2E_FAULT",
        0,
        "fault {reason: flood, frames_over_budget: 64}; the rest left unread, flight dump",
    ),
    (
        "foreign_heartbeat",
        "FOREIGN_MASTER",
        "a second producer of the daemon's heartbeat (0x77F) at N",
        "E2E_FAULT",
        0,
        "fault {last: foreign_master_frame}, flight dump",
    ),
    (
        "node_boot_up",
        "DRIVE_FAULT",
        "drive j3 heartbeat BOOT_UP at N (it restarted)",
        "DRIVE_FAULT",
        0,
        "fault {node: 3, nmt_state: BOOT_UP}, flight dump",
    ),
    (
        "heartbeat_silent",
        "DRIVE_FAULT",
        "no drive or DAQ heartbeat from N (node 1 last at 0; consumer time 0.3 s)",
        "DRIVE_FAULT",
        201,
        "fault {node: 1, heartbeat: silent, consumer_s: 0.3}, flight dump",
    ),
    (
        "foreign_quick_stop",
        "DRIVE_FAULT",
        "drive j2 status QUICK_STOP_ACTIVE from N (someone else stopped it)",
        "DRIVE_FAULT",
        0,
        "fault {joint: 2, drive_status: QUICK_STOP_ACTIVE}, flight dump",
    ),
    (
        "latched_at_start",
        "LATCHED_AT_START",
        "start latched (a persisted latch, an unclean exit, an unreadable state file; N = 0)",
        "INTERNAL_ERROR",
        0,
        "latched_at_start {reason}, no arm event, STOP every cycle, flight dump",
    ),
]

COLUMNS = (
    "fault",
    "how injected",
    "reaction (STOP reason_code)",
    "cycles to STOP",
    "audit afterwards",
)


def markdown_table() -> str:
    """The matrix as the README's Markdown table (the numbers the test asserts)."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for _id, code, how, reaction, cycles, audit in MATRIX:
        n = "—" if cycles is None else str(cycles)
        lines.append(f"| {code} | {how} | {reaction} | {n} | {audit} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- injections


def _tamper_encoder(
    joint: int, change: Callable[[float, float], tuple[float, float]], cycles: Callable[[int], bool]
) -> Callable:
    def tamper(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        if can_id == CODEC.encoder_ids[joint] and cycles(cycle):
            d = CODEC.decode(can_id, data)
            pos, vel = change(*d.values)
            return [
                (can_id, CODEC.encode_encoder(joint, pos, vel, d.status_nibble, d.alive_counter))
            ]
        return [(can_id, data)]

    return tamper


def _tamper_torque(joint: int, change: Callable[[float], float]) -> Callable:
    def tamper(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        if can_id == CODEC.torque_fd_id and cycle >= N:
            d = CODEC.decode(can_id, data)
            t = np.array(d.values)
            t[joint] = change(t[joint])
            return list(CODEC.encode_torques(t, d.status_nibble, d.alive_counter, fd=True))
        return [(can_id, data)]

    return tamper


def _drop(can_id_target: int, start: int) -> Callable:
    def tamper(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        return [] if can_id == can_id_target and cycle >= start else [(can_id, data)]

    return tamper


def _repeat(can_id_target: int) -> Callable:
    def tamper(cycle: int, can_id: int, data: bytes) -> list[tuple[int, bytes]]:
        if can_id == can_id_target and cycle >= N:
            return [(can_id, data), (can_id, data)]
        return [(can_id, data)]

    return tamper


def _error_frame(err_class: int, data: bytes = bytes(8), every: bool = False) -> Callable:
    """An injector: the drives' side of the bus puts an error frame on it at N."""
    done: set[int] = set()

    def inject(rig: Any) -> bool:
        c = rig.arm.cycle
        if (c == N or (every and c >= N)) and c not in done:
            done.add(c)
            rig.arm_bus.send(
                can.Message(
                    arbitration_id=err_class, is_error_frame=True, is_extended_id=False, data=data
                )
            )
        return False

    return inject


def _foreign_sync(rig: Any) -> bool:
    if rig.arm.cycle == N and not getattr(rig, "_forged", False):
        rig._forged = True
        rig.arm_bus.send(make_message(CODEC.sync_id, CODEC.encode_sync(N, 0), fd=True))
    return False


def _own_sensor_frame(rig: Any) -> bool:
    """From the daemon's own bus object: an encoder j1 frame, CRC and counter valid."""
    c = rig.arm.cycle
    if c >= N and getattr(rig, "_own_sent", -1) != c:
        rig._own_sent = c
        data = CODEC.encode_encoder(0, 0.0, 0.0, 0, c % 15)
        rig.raw_daemon_bus.send(make_message(CODEC.encoder_ids[0], data, fd=True))
    return False


def _flood(rig: Any) -> bool:
    if rig.arm.cycle == N and not getattr(rig, "_flooded", False):
        rig._flooded = True
        for k in range(5000):
            rig.arm_bus.send(make_message(0x5A0 + k % 16, bytes(8), fd=True))
    return False


def _foreign_heartbeat(rig: Any) -> bool:
    if rig.arm.cycle == N and not getattr(rig, "_hb_forged", False):
        rig._hb_forged = True
        node = CODEC.daemon_node_id
        rig.arm_bus.send(
            make_message(CODEC.heartbeat_ids[node], CODEC.encode_heartbeat(node, 5, 0), fd=True)
        )
    return False


def _boot_up(rig: Any) -> bool:
    if rig.arm.cycle == N and not getattr(rig, "_booted", False):
        rig._booted = True
        rig.arm_bus.send(
            make_message(CODEC.heartbeat_ids[3], CODEC.encode_heartbeat(3, 0, 0), fd=True)
        )
    return False


def _heartbeats_off(rig: Any) -> bool:
    if rig.arm.cycle == N - 1:
        rig.arm.heartbeats = False
    return False


def _set_status(what: str, value: int) -> Callable[[Any], bool]:
    def inject(rig: Any) -> bool:
        if rig.arm.cycle == N - 1:
            # the arm answers cycle N with this status (its frames are built at the SYNC)
            if what == "drive":
                rig.arm.drive_status[2] = value
            elif what == "drive_j2":
                rig.arm.drive_status[1] = value
            else:
                rig.arm.daq_status = value
            rig.arm._cached = None
            rig.arm.tamper = rig.arm.tamper or (lambda _c, i, d: [(i, d)])
        return False

    return inject


class LateClock(LockstepClock):
    """Wakes 2.5 ms late (lateness_max_s is 2 ms) from cycle N on."""

    LATE_S = 0.0025

    def wait_next_cycle(self) -> float:
        super().wait_next_cycle()
        return self.LATE_S if self.cycle >= N else 0.0

    def now(self) -> float:
        return self._t + (self.LATE_S if self.cycle >= N else 0.0)


class OverrunClock(LockstepClock):
    """From cycle N each cycle's work ends 1.5 periods after its start: the first reading of
    the clock in a cycle is its start, every later one is 1.5 periods on."""

    def wait_next_cycle(self) -> float:
        self._reads = 0
        return super().wait_next_cycle()

    def now(self) -> float:
        self._reads = getattr(self, "_reads", 0) + 1
        if self.cycle >= N and self._reads > 1:
            return self._t + 1.5 * self.period_s
        return self._t


class SkipClock(LockstepClock):
    """Like the realtime clock after a host pause: 5 whole periods skipped before cycle N."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.skipped_cycles = 0

    def wait_next_cycle(self) -> float:
        lateness = super().wait_next_cycle()
        if self.cycle == N - 5:
            self.cycle += 5
            self.skipped_cycles += 5
            self._t = self.cycle * self.period_s
        return lateness


def _raise_in_observer(rig: Any) -> None:
    raise_in_residual_step(
        rig, lambda: rig.clock.cycle >= N, FloatingPointError("injected: observer step")
    )


def _stale_cfg() -> Any:
    cfg = load_config(CONFIG)
    return dataclasses.replace(
        cfg, faults=dataclasses.replace(cfg.faults, missing_frame_cycles=10, stale_s=0.0055)
    )


@dataclass
class Injection:
    rig: dict[str, Any] = field(default_factory=dict)
    inject_cycle: int = N
    cfg: Callable[[], Any] | None = None


INJECT: dict[str, Injection] = {
    "collision": Injection({"tamper": _tamper_torque(3, lambda t: t - 20.0)}),
    "frame_missing": Injection({"tamper": _drop(CODEC.encoder_ids[6], N)}),
    "startup_timeout": Injection({"tamper": _drop(CODEC.encoder_ids[1], 0)}, inject_cycle=0),
    "stale_data": Injection({"tamper": _drop(CODEC.encoder_ids[6], N)}, cfg=_stale_cfg),
    "bad_frames": Injection({"tamper": _repeat(CODEC.encoder_ids[0])}),
    "own_frame": Injection({"receive_own_messages": True, "injectors": (_own_sensor_frame,)}),
    "error_frames_protocol": Injection({"injectors": (_error_frame(CAN_ERR.PROT, every=True),)}),
    "drive_fault": Injection({"injectors": (_set_status("drive", DriveStatus.FAULT),)}),
    "sensor_fault": Injection({"injectors": (_set_status("daq", DaqStatus.SENSOR_FAULT),)}),
    "deadline_late": Injection({"clock": LateClock}),
    "deadline_overrun": Injection({"clock": OverrunClock}),
    "deadline_skipped": Injection({"clock": SkipClock}),
    "foreign_master": Injection({"injectors": (_foreign_sync,)}),
    "bus_off": Injection({"injectors": (_error_frame(CAN_ERR.BUSOFF),)}),
    "error_passive": Injection(
        {
            "injectors": (
                _error_frame(CAN_ERR.CRTL, bytes([0, CAN_ERR_CRTL.TX_PASSIVE, 0, 0, 0, 0, 0, 0])),
            )
        }
    ),
    "no_ack": Injection({"injectors": (_error_frame(CAN_ERR.ACK),)}),
    "send_fails_once": Injection(
        {"fail_send": lambda rig, m: m.arbitration_id == CODEC.sync_id and rig.clock.cycle == N}
    ),
    "interface_down": Injection({"fail_send": lambda rig, m: rig.clock.cycle >= N}),
    "self_test": Injection({"err_filter_mask": 0}, inject_cycle=0),
    "implausible_torque": Injection({"tamper": _tamper_torque(4, lambda t: 61.0)}),
    "implausible_jump": Injection(
        {"tamper": _tamper_encoder(2, lambda p, v: (p + 1.0, v), lambda c: c == N)}
    ),
    "implausible_velocity": Injection(
        {"tamper": _tamper_encoder(1, lambda p, v: (p, 10.0), lambda c: c >= N)}
    ),
    "internal_error": Injection({"setup": _raise_in_observer}),
    "receive_raises": Injection(
        {
            "fail_recv": lambda rig: (
                rig.clock.cycle == N
                and not rig.__dict__.setdefault("_recv_failed", []).append(1)
                and len(rig._recv_failed) == 1
            )
        }
    ),
    "flood": Injection({"injectors": (_flood,)}),
    "foreign_heartbeat": Injection({"injectors": (_foreign_heartbeat,)}),
    "node_boot_up": Injection({"injectors": (_boot_up,)}),
    "heartbeat_silent": Injection({"injectors": (_heartbeats_off,)}),
    "foreign_quick_stop": Injection(
        {"injectors": (_set_status("drive_j2", DriveStatus.QUICK_STOP_ACTIVE),)}
    ),
    "latched_at_start": Injection({"start_latched": "a persisted latch (test)"}, inject_cycle=0),
}

_AFTER = 30  #: cycles run after the expected STOP, to see it stay latched


@pytest.mark.parametrize("row", MATRIX, ids=[r[0] for r in MATRIX])
def test_fault_matrix(fault_rig, row):
    name, code, _how, reaction, cycles, _audit = row
    inj = INJECT[name]
    kw = dict(inj.rig)
    if inj.cfg is not None:
        kw["cfg"] = inj.cfg()
    r = fault_rig(**kw)
    n_run = inj.inject_cycle + (cycles if cycles is not None else 0) + 1 + _AFTER
    r.run(n_run)
    loop = r.loop

    # --- the reaction: one latched trip, its code, the STOP's reason and cycle on the bus
    assert loop.state is State.STOPPED
    assert len(loop.trips) == 1, [(t.cycle, t.fault.name) for t in loop.trips]
    trip = loop.trips[0]
    got_code = "COLLISION" if trip.reason is StopReason.COLLISION else trip.fault.name
    assert got_code == code
    stops = r.stops_sent()
    if cycles is None:
        # the STOP could not go out: nothing of the daemon's is on the bus after the fault,
        # its heartbeat included, so the drives' heartbeat-loss reaction takes over
        assert stops == []
        assert r.daemon_frames_after(inj.inject_cycle - 1) == 0
        expected_reason = {"BUS_ERROR": StopReason.E2E_FAULT}[code]
        assert trip.reason is expected_reason and trip.cycle == inj.inject_cycle
    else:
        assert StopReason(stops[0][1]).name == reaction
        first_cycle = stops[0][0]
        assert first_cycle - inj.inject_cycle == cycles, (first_cycle, stops[:3])
        assert stops[0][2] == trip.cycle == first_cycle
        # latched: a STOP every cycle from then on, same reason, naming the trip cycle
        assert [s[0] for s in stops] == list(range(first_cycle, loop.clock.cycle + 1))
        assert {(s[1], s[2]) for s in stops} == {(stops[0][1], trip.cycle)}
        # and these are the frames the other nodes saw on the channel
        assert len(r.stops_on_bus()) == len(stops)

    # --- the audit directory
    r.close()
    run_dir = r.trail.run_dir
    events, _ = read_events(run_dir)
    kinds = [e["event"] for e in events]
    ev_kind = {"COLLISION": "collision", "LATCHED_AT_START": "latched_at_start"}.get(code, "fault")
    # the trip's event; what happens while latched is recorded too, marked while_stopped
    hits = [e for e in events if e["event"] == ev_kind and not e.get("while_stopped")]
    assert len(hits) == 1 and hits[0]["cycle"] == trip.cycle
    if ev_kind != "collision":
        assert hits[0]["code"] == code and hits[0]["reason_code"] == int(trip.reason)
    if cycles is None:
        # stop_sent is logged once the STOP is on the bus: never, here
        assert "stop_sent" not in kinds
    else:
        assert kinds.index(ev_kind) < kinds.index("stop_sent")
    dumps = sorted(run_dir.glob("flight_*.npz"))
    assert len(dumps) == 1 and dumps[0].name.startswith(f"flight_{trip.cycle}_")
    with np.load(dumps[0], allow_pickle=False) as z:
        rec_cycles = z["records"]["cycle"] if z["records"].size else np.zeros(0, int)
    if trip.cycle > 0:
        # the cycles before the trip, up to the one before it (the trip's own row is written
        # after the decision), from the start or the recorder's depth
        before = trip.cycle - 1 - (5 if name == "deadline_skipped" else 0)
        assert rec_cycles.max() == before
        assert min(before, inj.inject_cycle - 1) in rec_cycles or inj.inject_cycle == 0
    _check_row_details(name, events, hits[0], loop)


def _check_row_details(name: str, events: list[dict], hit: dict, loop: Any) -> None:
    kinds = [e["event"] for e in events]
    start = events[0]
    assert start["event"] == "start"
    if name == "collision":
        assert hit["link"] == 4 and 4 in hit["joints"]
    elif name in ("frame_missing", "startup_timeout"):
        assert hit["sources"] == ["encoder_j7" if name == "frame_missing" else "encoder_j2"]
        assert ("arm" in kinds) is (name == "frame_missing")
    elif name == "stale_data":
        assert hit["age_s"] == pytest.approx(0.006)
    elif name == "bad_frames":
        assert hit["counts"]["duplicate_in_cycle"] == 3
    elif name == "own_frame":
        assert hit["last"][0] == "own_frame"
        assert loop.collector.own_echoes > 0  # our own SYNC/heartbeat/STOP came back, dropped
    elif name == "error_frames_protocol":
        assert hit["error_classes"] == {"prot": 3}
    elif name == "drive_fault":
        assert hit["joint"] == 3 and hit["drive_status"] == "FAULT"
    elif name == "sensor_fault":
        assert hit["daq_status"] == int(DaqStatus.SENSOR_FAULT)
    elif name.startswith("deadline"):
        assert hit["consecutive"] == 5
        assert hit["overrun"] is (name == "deadline_overrun")
        assert (hit["lateness_s"] > 0.002) is (name == "deadline_late")
        assert hit["skipped_cycles"] == (5 if name == "deadline_skipped" else 0)
    elif name == "foreign_master":
        assert hit["last"][0] == "foreign_master_frame"
    elif name in ("bus_off", "error_passive", "no_ack"):
        assert hit["error_class"] == name
    elif name in ("send_fails_once", "interface_down"):
        assert hit["error_class"] == "send_failed" and "heartbeat-loss" in hit["safe_state"]
        assert "bus_send_error" in kinds
        if name == "interface_down":
            failed = [e for e in events if e["event"] == "stop_send_failed"]
            assert len(failed) == 1 and "heartbeat-loss" in failed[0]["safe_state"]
        else:
            assert "bus_send_recovered" in kinds
    elif name == "self_test":
        assert start["self_test_passed"] is False and "arm" not in kinds
        assert hit["error_class"] == "self_test" and "CAN_RAW_ERR_FILTER" in hit["reason"]
    elif name.startswith("implausible"):
        joint, quantity = {
            "implausible_torque": (5, "torque_nm"),
            "implausible_jump": (3, "position_jump_rad"),
            "implausible_velocity": (2, "velocity_vs_position_change_rad_s"),
        }[name]
        assert (hit["joint"], hit["quantity"]) == (joint, quantity)
        assert abs(hit["value"]) > hit["bound"]
    elif name == "internal_error":
        assert hit["error"].startswith("FloatingPointError")
    elif name == "receive_raises":
        assert hit["error_class"] == "receive_failed"
        assert hit["error"].startswith("CanOperationError")
        assert loop.cycles_run == loop.clock.cycle + 1  # kept cycling
    elif name == "flood":
        assert hit["reason"] == "flood" and hit["frames_over_budget"] == 64
    elif name == "foreign_heartbeat":
        assert hit["last"] == ["foreign_master_frame", CODEC.heartbeat_ids[CODEC.daemon_node_id]]
    elif name == "node_boot_up":
        assert hit["node"] == 3 and hit["nmt_state"] == "BOOT_UP"
    elif name == "heartbeat_silent":
        assert hit["node"] == 1 and hit["heartbeat"] == "silent"
    elif name == "foreign_quick_stop":
        assert hit["joint"] == 2 and hit["drive_status"] == "QUICK_STOP_ACTIVE"
    elif name == "latched_at_start":
        assert start["start_latched"] is True and "arm" not in kinds
        assert hit["reason"] == "a persisted latch (test)"
    if name not in ("startup_timeout", "self_test"):
        assert start["error_frames"] == "not available on TapBus (simulation)"


def test_matrix_covers_every_fault_code_the_daemon_raises():
    from rtdaemon.cycle.faults import FaultCode

    codes = {row[1] for row in MATRIX}
    assert codes == {c.name for c in FaultCode if c is not FaultCode.NONE} | {"COLLISION"}
    assert set(INJECT) == {row[0] for row in MATRIX}


if __name__ == "__main__":
    print(markdown_table())
