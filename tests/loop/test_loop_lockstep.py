"""The loop in lockstep on `virtual`: arming, detection with STOP in the same cycle, latching,
re-arm, and the reactions to bad, stale and missing frames."""

import numpy as np

from drivers import StopReason, default_codec
from rtdaemon.audit import read_events, read_frames, read_trace
from rtdaemon.cycle.faults import FaultCode
from rtdaemon.cycle.loop import State
from sim_bus.responder import torque_offset

CODEC = default_codec()


def _events(rig, kind):
    events, _ = read_events(rig.trail.run_dir)
    return [e for e in events if e["event"] == kind]


def test_arms_and_stays_quiet_on_a_still_arm(rig):
    r = rig()
    r.run(500)
    assert r.loop.state is State.ARMED
    assert r.loop.trips == []
    assert r.loop.observer_cycles == 500
    # gravity torques only, quantized to 0.01 Nm: residuals at the quantization level
    assert np.max(np.abs(r.loop.primary.residual)) < 0.05
    assert sum(r.loop.collector.rejected.values()) == 0
    assert r.arm.stops_seen == 0


def _add_torque(joint, from_cycle, extra_nm):
    """Tamper: the DAQ's frame reports `extra_nm` more on `joint` from `from_cycle` on."""
    return torque_offset(joint, from_cycle, extra_nm)


def test_collision_stops_in_the_same_cycle_and_latches(rig):
    # +20 Nm measured on joint 4 with the link not moving: tau - g is an external torque
    # on the observer's model (the joint torque is 'unexplained' by the rigid dynamics).
    r = rig(tamper=_add_torque(3, 100, -20.0))
    r.run(300)
    loop = r.loop
    assert loop.state is State.STOPPED
    trip = loop.trips[0]
    assert trip.reason is StopReason.COLLISION
    assert 100 <= trip.cycle <= 110
    assert trip.joint_mask & (1 << 3)
    assert trip.fields["link"] == 4
    r.trail.close()
    trace, _ = read_trace(r.trail.run_dir)
    row = trace[trace["cycle"] == trip.cycle][0]
    # STOP went out in the cycle of the crossing, and again every cycle after (latched)
    assert np.isfinite(row["t_stop_sent_s"])
    after = trace[trace["cycle"] > trip.cycle]
    assert np.all(np.isfinite(after["t_stop_sent_s"]))
    assert np.all(after["state"] == State.STOPPED)
    frames = read_frames(r.trail.run_dir)
    stops = frames[frames["arbitration_id"] == CODEC.stop_id]
    assert len(stops) == 300 - trip.cycle
    first = CODEC.decode(CODEC.stop_id, bytes(stops[0]["data"][:8]))
    assert first.values[0] == StopReason.COLLISION and first.values[2] == trip.cycle
    kinds = [e["event"] for e in read_events(r.trail.run_dir)[0]]
    assert kinds.index("collision") < kinds.index("stop_sent")
    # the drives received every STOP but the last, which they read at the next SYNC
    assert r.arm.stops_seen == 300 - trip.cycle - 1


def test_rearm_refused_while_the_residual_is_high_then_granted(rig):
    extra = {"on": True}
    base = _add_torque(3, 50, -20.0)

    def tamper(cycle, can_id, data):
        return base(cycle, can_id, data) if extra["on"] else [(can_id, data)]

    r = rig(tamper=tamper)
    r.run(200)
    assert r.loop.state is State.STOPPED
    ok, why = r.loop.rearm("test")
    assert not ok and "above its threshold" in why
    extra["on"] = False  # the contact is gone
    r.run(200)  # the residual decays; still latched: nothing re-arms itself
    assert r.loop.state is State.STOPPED
    ok, why = r.loop.rearm("test")
    assert ok, why
    r.run(100)
    assert r.loop.state is State.ARMED


def test_started_latched_stays_stopped_until_rearmed(rig):
    r = rig(start_latched=True)
    r.run(100)
    assert r.loop.state is State.STOPPED
    assert r.loop.observer_cycles == 100  # observing, but not armed
    ok, _ = r.loop.rearm("test")
    assert ok and r.loop.state is State.ARMED


def _corrupt(kind, can_id_target, cycles):
    def tamper(cycle, can_id, data):
        if can_id != can_id_target or cycle not in cycles:
            return [(can_id, data)]
        if kind == "crc":
            return [(can_id, data[:-1] + bytes([data[-1] ^ 0x5A]))]
        if kind == "length":
            return [(can_id, data[:-2])]
        if kind == "repeat":
            return [(can_id, data), (can_id, data)]
        if kind == "drop":
            return []
        raise AssertionError(kind)

    return tamper


def test_single_bad_crc_is_counted_logged_and_survived(rig):
    enc = CODEC.encoder_ids[2]
    r = rig(tamper=_corrupt("crc", enc, {200}))
    r.run(400)
    assert r.loop.state is State.ARMED  # one bad frame is below the trip bound
    assert r.loop.collector.rejected["bad_crc"] == 1
    r.trail.close()
    logged = _events(r, "frames_rejected")
    assert len(logged) == 1 and logged[0]["cycle"] == 200
    assert logged[0]["last_reason"] == "bad_crc" and logged[0]["last_can_id"] == f"0x{enc:03X}"
    assert r.loop.observer_cycles == 399  # the incomplete cycle held the observers


def test_wrong_length_is_counted(rig):
    r = rig(tamper=_corrupt("length", CODEC.torque_fd_id, {150}))
    r.run(300)
    assert r.loop.collector.rejected["wrong_length"] == 1
    assert r.loop.state is State.ARMED


def test_repeated_frame_in_a_cycle_is_counted(rig):
    r = rig(tamper=_corrupt("repeat", CODEC.encoder_ids[0], {120}))
    r.run(300)
    assert r.loop.collector.rejected["duplicate_in_cycle"] == 1
    assert r.loop.state is State.ARMED


def test_bad_frames_in_a_row_trip(rig):
    enc = CODEC.encoder_ids[5]
    r = rig(tamper=_corrupt("crc", enc, set(range(200, 210))))
    r.run(400)
    trip = r.loop.trips[0]
    assert trip.fault is FaultCode.FRAME_MISSING or trip.fault is FaultCode.BAD_FRAMES
    # the bound is 3 consecutive cycles: the trip comes at cycle 202
    assert trip.cycle == 202
    assert trip.reason in (StopReason.E2E_FAULT, StopReason.FRAME_TIMEOUT)


def test_missing_frames_stop_after_the_configured_cycles(rig):
    enc = CODEC.encoder_ids[6]
    r = rig(tamper=_corrupt("drop", enc, set(range(300, 10_000))))
    r.run(400)
    trip = r.loop.trips[0]
    assert trip.fault is FaultCode.FRAME_MISSING
    bound = r.cfg.faults.missing_frame_cycles
    assert trip.cycle == 300 + bound - 1
    assert trip.fields["sources"] == ["encoder_j7"]
    r.trail.close()
    faults = _events(r, "fault")
    assert faults[0]["code"] == "FRAME_MISSING" and faults[0]["cycle"] == trip.cycle
    assert list(r.trail.run_dir.glob("flight_*.npz"))


def test_startup_timeout_when_a_drive_never_answers(rig):
    enc = CODEC.encoder_ids[1]
    r = rig(tamper=_corrupt("drop", enc, set(range(0, 10_000))))
    r.run(700)
    trip = r.loop.trips[0]
    assert trip.fault is FaultCode.STARTUP_TIMEOUT
    assert r.loop.state is State.STOPPED
    # never armed
    assert not any(e["event"] == "arm" for e in read_events(r.trail.run_dir)[0])


def test_classical_can_frame_set_runs_the_same(rig):
    """fd: false — three torque frames instead of one; the same arming and detection."""
    import dataclasses
    from pathlib import Path

    from rtdaemon.config import load_config, replace

    cfg = load_config(Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml")
    cfg = replace(cfg, bus=dataclasses.replace(cfg.bus, fd=False, data_bitrate=None))
    r = rig(cfg=cfg)
    r.run(300)
    assert r.loop.collector.n_sources == 7 + 3
    assert r.loop.state is State.ARMED and r.loop.observer_cycles == 300
    assert sum(r.loop.collector.rejected.values()) == 0
