"""The loop's two levels: a contact-level residual opens one contact episode (an event, a
count, a reduced-speed request) and no stop; the collision level stops as before. The trace
carries the level and the collision threshold in force. A payload request is applied between
two cycles."""

import numpy as np

from drivers import StopReason, default_codec
from rtdaemon.audit import read_events, read_frames, read_trace
from rtdaemon.cycle.loop import CONTACT_EPISODE_END_CYCLES, CONTACT_SPEED_SCALE, State
from sim_bus.responder import torque_offset
from tests.detection_settings import paper_config

CODEC = default_codec()


def _events(rig, kind):
    events, _ = read_events(rig.trail.run_dir)
    return [e for e in events if e["event"] == kind]


def _pulses(joint, pulses, ramp_cycles=20):
    """Tamper: ``extra_nm`` more on ``joint`` in each ``(from, to, extra_nm)`` cycle range,
    ramped in over ``ramp_cycles`` (a step in the gauge reading is a step in q = theta -
    tau / K too, whose one-cycle qd spike shows on the neighbouring joints' residuals)."""

    def extra(cycle):
        for a, b, nm in pulses:
            if a <= cycle < b:
                return nm * min(1.0, (cycle - a + 1) / ramp_cycles)
        return 0.0

    def tamper(cycle, can_id, data):
        nm = extra(cycle)
        return torque_offset(joint, 0, nm)(cycle, can_id, data) if nm else [(can_id, data)]

    return tamper


def test_contact_level_is_one_episode_without_a_stop_then_collision_stops(rig):
    # J4 (8 Nm collision level, 0.6 x 8 = 4.8 Nm contact level, both fixed, stated here: not
    # the shipped calibrated levels): 6 Nm twice, flickering off for 20 cycles in between (one
    # episode), gone for good, then 12 Nm
    r = rig(
        cfg=paper_config(contact_fraction=0.6),
        tamper=_pulses(3, [(100, 200, -6.0), (220, 300, -6.0), (600, 700, -12.0)]),
    )
    r.run(500)
    loop = r.loop
    assert loop.state is State.ARMED and loop.trips == []
    assert loop.contacts == 1
    r.run(300)
    assert loop.state is State.STOPPED
    trip = loop.trips[0]
    assert trip.reason is StopReason.COLLISION and 600 <= trip.cycle <= 630
    assert trip.fields["link"] == 4
    r.trail.close()
    contact = _events(r, "contact")
    # the flicker is one episode; the collision's own rise through the contact level is a
    # second one, a few cycles before its stop
    assert len(contact) == 2 and contact[1]["episode"] == 2
    assert 0 < trip.cycle - contact[1]["cycle"] < 20
    c = contact[0]
    assert 100 <= c["cycle"] <= 130 and c["joints"] == [4] and c["episode"] == 1
    assert abs(c["residual_nm"][3]) > c["contact_threshold_nm"][3]
    assert c["contact_threshold_nm"][3] == 0.6 * 8.0 and c["collision_threshold_nm"][3] == 8.0
    assert c["speed_scale"] == CONTACT_SPEED_SCALE and c["speed_request_sent"] is True
    ended = _events(r, "contact_ended")
    # the second ends after the collision's torque is gone, the arm stopped
    assert len(ended) == 2 and ended[0]["quiet_cycles"] == CONTACT_EPISODE_END_CYCLES
    assert 300 + CONTACT_EPISODE_END_CYCLES <= ended[0]["cycle"] <= 320 + CONTACT_EPISODE_END_CYCLES
    trace, _ = read_trace(r.trail.run_dir)
    level = dict(zip(trace["cycle"].tolist(), trace["level"].tolist(), strict=True))
    assert level[180] == 1 and level[50] == 0 and level[400] == 0 and level[trip.cycle] == 2
    assert np.all(trace["collision_threshold_nm"] == np.float32(loop.cfg.detection.thresholds_nm))
    frames = read_frames(r.trail.run_dir)
    speed = frames[frames["arbitration_id"] == CODEC.speed_request_id]
    assert len(speed) == 4  # slow down at an episode's start, full speed at its end
    scale, mask = CODEC.decode_speed_request(bytes(speed[0]["data"][: speed[0]["dlc"]])).values[:2]
    assert abs(scale - CONTACT_SPEED_SCALE) <= 1 / 255 and mask == 1 << 3
    scale, mask = CODEC.decode_speed_request(bytes(speed[1]["data"][: speed[1]["dlc"]])).values[:2]
    assert scale == 1.0 and mask == 0


def test_a_payload_request_is_checked_and_applied_between_cycles(rig):
    r = rig()
    r.run(50)
    loop = r.loop
    ok, why = loop.request_payload(200.0, (0, 0, 0.05), (0.01, 0.01, 0.01), who="test")
    assert not ok and why
    ok, why = loop.request_payload(2.0, (0.0, 0.0, 0.08), (0.004, 0.004, 0.002), who="test")
    assert ok, why
    assert loop.dynamics.payload.mass_kg == 0.0  # not inside the cycle that was asked
    r.run(1)
    assert loop.dynamics.payload.mass_kg == 2.0
    r.run(5)
    r.trail.close()
    changed = _events(r, "payload_changed")
    assert len(changed) == 1 and changed[0]["who"] == "test"
    assert changed[0]["old"]["mass_kg"] == 0.0 and changed[0]["new"]["mass_kg"] == 2.0
    assert _events(r, "payload_refused")[0]["mass_kg"] == 200.0
