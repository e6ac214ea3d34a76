"""Replaying recorded runs (frames.bin and BLF) reproduces the live decisions cycle for cycle:
collisions, fault trips, error-frame counts, and cycle numbers mapped by order across the
16-bit wrap of the SYNC counter."""

from __future__ import annotations

import can
import numpy as np
import pytest
import yaml
from replay_rig import CFG, CODEC, CONFIG_DIR, add_torque, corrupt, error_frame, trip_key

from rtdaemon.audit import read_trace
from rtdaemon.audit.framelog import write_blf
from rtdaemon.cycle.loop import State
from rtdaemon.tools.replay import LogReplayBus, read_log, replay_log, run_replay

SOURCES = ["run_dir", "blf"]


def _src(rec, which):
    return rec.run_dir if which == "run_dir" else rec.run_dir / "frames.blf"


def _frames(msgs):
    return [(m.arbitration_id, bytes(m.data)) for m in msgs]


@pytest.mark.parametrize("which", SOURCES)
def test_collision_replays_cycle_for_cycle(record, tmp_path, which):
    rec = record(300, tamper=add_torque(3, 100, -20.0))
    assert rec.trips and rec.trips[0][1] == "COLLISION"
    bus = LogReplayBus(read_log(_src(rec, which)))
    # the daemon marks its own frames is_rx=False, so the log carries direction
    assert bus.n_cycles == 300 and bus.direction == "flags"
    run = run_replay(bus, CFG, out_dir=tmp_path / "replay")
    assert [trip_key(t) for t in run.loop.trips] == rec.trips
    assert run.loop.state is State.STOPPED
    # every frame the replaying daemon sent equals the recorded daemon's, cycle by cycle:
    # SYNC, the latched STOPs (reason, mask, cycle field, alive counter) and the heartbeats
    sent = [[] for _ in range(bus.n_cycles)]
    for k, m in bus.sent:
        sent[k].append(m)
    assert [_frames(s) for s in sent] == [_frames(t) for t in bus.tx_cycles]
    # and the observers computed the same numbers: the traces agree exactly
    live, _ = read_trace(rec.run_dir)
    again, _ = read_trace(run.run_dir)
    assert len(again) == len(live) == 300
    for name in (
        "residual_nm",
        "shadow_residual_nm",
        "torque_nm",
        "q_rad",
        "state",
        "fault_code",
        "frames_ok",
        "frames_bad",
    ):
        np.testing.assert_array_equal(again[name], live[name], err_msg=name)
    s = run.result["scenarios"][0]
    trip = run.loop.trips[0]
    assert s["detected_cycle"] == trip.cycle and s["link"] == 4 and 4 in s["joints"]
    assert s["stop_cycle_lag"] == 0 and s["stop_sent_s"] == pytest.approx(trip.t_s)
    assert s["contact_onset_s"] is None and s["peak_force_n"] is None


FAULTS = {
    # a CRC burst on encoder 5: three consecutive bad cycles trip
    "crc_burst": dict(tamper=corrupt("crc", CODEC.encoder_ids[5], set(range(200, 210)))),
    # encoder 7 goes silent: FRAME_MISSING after faults.missing_frame_cycles
    "missing": dict(tamper=corrupt("drop", CODEC.encoder_ids[6], set(range(300, 10_000)))),
    # bus error frames in three consecutive cycles: BAD_FRAMES
    "error_frames": dict(error_frames={150: 2, 151: 1, 152: 1}),
}


@pytest.mark.parametrize("which", SOURCES)
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_fault_logs_reproduce_their_trips(record, fault, which):
    rec = record(400, **FAULTS[fault])
    assert rec.trips and rec.trips[0][2] != "NONE", rec.trips
    result = replay_log(_src(rec, which), CFG)
    got = [(t["cycle"], t["reason"], t["fault"], t["joint_mask"]) for t in result["trips"]]
    assert got == [k[:4] for k in rec.trips]
    assert result["agreement"]["same"], result["agreement"]
    assert result["frames_rejected"] == dict(rec.loop.collector.rejected)
    assert result["scenarios"][0]["detected_cycle"] is None  # a fault is not a detection
    assert result["scenarios"][0]["faults"] == [rec.trips[0][2]]
    if fault == "error_frames":
        assert result["frames_rejected"]["error_frame"] == 4
        assert result["trips"][0]["cycle"] == 152


def _insert_error_frames(msgs, plan):
    """Insert error frames into recorded cycles (by order) right after their SYNC."""
    out, k = [], -1
    for m in msgs:
        out.append(m)
        if m.arbitration_id == CODEC.sync_id and not m.is_error_frame:
            k += 1
            out.extend(error_frame() for _ in range(plan.get(k, 0)))
    return out


@pytest.mark.parametrize("as_blf", [False, True])
def test_error_frames_inserted_into_a_log_are_counted(record, tmp_path, as_blf):
    rec = record(300)
    assert rec.trips == []
    clean = read_log(rec.run_dir)

    def replay(plan, name):
        msgs = _insert_error_frames(clean, plan)
        if as_blf:  # python-can's BLF keeps them (can.player would skip them by default)
            path = tmp_path / f"{name}.blf"
            write_blf(msgs, path)
            msgs = read_log(path)
        assert sum(m.is_error_frame for m in msgs) == sum(plan.values())
        return run_replay(msgs, CFG)

    sparse = replay({100: 2, 250: 1}, "sparse")
    assert sparse.bus.n_cycles == 300  # the 0x080 error frames did not pass for SYNCs
    assert sparse.loop.collector.rejected["error_frame"] == 3
    assert sparse.loop.state is State.ARMED and sparse.loop.trips == []
    burst = replay({150: 1, 151: 1, 152: 1}, "burst")
    assert burst.loop.collector.rejected["error_frame"] == 3
    assert [(t.cycle, t.fault.name) for t in burst.loop.trips] == [(152, "BAD_FRAMES")]


def _renumber(msgs, offset):
    """The same log as if the live run had started at cycle ``offset`` (SYNC and STOP cycle
    fields modulo 2^16, re-encoded with valid CRCs)."""
    out = []
    for m in msgs:
        d = CODEC.decode(m.arbitration_id, m.data)
        if m.arbitration_id == CODEC.sync_id:
            data = CODEC.encode_sync((d.values[0] + offset) & 0xFFFF, d.alive_counter)
        elif m.arbitration_id == CODEC.stop_id:
            reason, mask, cycle, *reaction = d.values  # the reaction byte kept as it was
            data = CODEC.encode_stop(
                reason, mask, (cycle + offset) & 0xFFFF, d.alive_counter, reaction=sum(reaction)
            )
        else:
            out.append(m)
            continue
        out.append(
            can.Message(
                timestamp=m.timestamp,
                arbitration_id=m.arbitration_id,
                data=data,
                is_fd=m.is_fd,
                bitrate_switch=m.bitrate_switch,
                is_extended_id=False,
                is_rx=m.is_rx,
                channel=m.channel,
                check=False,
            )
        )
    return out


def test_cycles_map_by_order_across_the_16_bit_wrap(record):
    rec = record(300, tamper=add_torque(3, 100, -20.0))
    live_trip = rec.trips[0][0]
    offset = 65_500  # the SYNC counter wraps at recorded cycle 36, before the trip
    run = run_replay(_renumber(read_log(rec.run_dir), offset), CFG)
    assert run.loop.trips[0].cycle == live_trip
    (stop,) = run.result["original_stops"]
    assert stop["cycle_field"] == (live_trip + offset) & 0xFFFF
    assert stop["trip_cycle"] == live_trip == stop["first_log_cycle"]
    assert run.result["agreement"]["same"]


def test_a_demo_scenario_log_replays(tmp_path):
    from rtdaemon.cycle.clock import LockstepClock
    from rtdaemon.tools.rig import Rig
    from sim_bus.scenario import scenario_from_mapping

    # impact_fast (paper Sec. 6.1, the forearm hit) cut to 1 s: the hit comes at ~0.87 s
    data = yaml.safe_load((CONFIG_DIR / "scenarios" / "impact_fast.yaml").read_text())
    data["duration_s"] = 1.0
    scenario = scenario_from_mapping(data, CFG)
    with Rig(CFG, scenario=scenario, clock=LockstepClock, audit_parent=tmp_path) as rig:
        rig.run(duration_s=scenario.duration_s)
    loop, trail = rig.loop, rig.trail
    assert loop.trips and loop.trips[0].fields["link"] == 1
    result = replay_log(trail.run_dir, CFG)
    s = result["scenarios"][0]
    assert s["detected_cycle"] == loop.trips[0].cycle
    assert s["joints"] == list(loop.trips[0].fields["joints"]) and s["link"] == 1
    assert result["agreement"]["same"] and result["cycles"] == 1000
    assert result["notes"] == []


def test_a_run_that_started_latched_replays_as_latched_with_its_stop_reason(tmp_path):
    """A latched start is a trip of its own (LATCHED_AT_START, the persisted trip's STOP
    reason): its replay says so and agrees with the original, instead of "no trip"."""
    from replay_rig import Q_HOLD

    from drivers import StopReason
    from rtdaemon.tools.replay import replay_log
    from rtdaemon.tools.rig import Rig

    with Rig(
        CFG,
        hold_q=Q_HOLD,
        audit_parent=tmp_path,
        run_name="latched",
        start_latched="a persisted latch (test)",
        latched_reason=StopReason.COLLISION,
    ) as r:  # as the persisted trip said
        r.run(200)
        run_dir = r.trail.run_dir
    result = replay_log(run_dir, CFG)
    assert [(t["cycle"], t["fault"], t["reason"]) for t in result["trips"]] == [
        (0, "LATCHED_AT_START", "COLLISION")
    ]
    assert result["agreement"]["same"] is True
