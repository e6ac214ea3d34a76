"""Own frames: a sensor frame that comes from the daemon's own socket is dropped and counted,
never decoded as data (virtual with receive_own_messages=True)."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from drivers import default_codec, make_message  # noqa: E402
from rtdaemon.cycle.loop import State, local_frames_policy  # noqa: E402

CODEC = default_codec()


def test_forged_sensor_frame_from_own_bus_is_dropped_never_decoded(fault_rig):
    sent = {}

    def forge(rig):
        c = rig.arm.cycle
        if c == 50 and "done" not in sent:
            sent["done"] = True
            # a convincing forgery: valid CRC and counter, a position far from the real one
            # (decoded, it would be an implausible jump)
            data = CODEC.encode_encoder(3, 500.0, 0.0, 0, 0)
            rig.raw_daemon_bus.send(make_message(CODEC.encoder_ids[3], data, fd=True))
        return False

    r = fault_rig(receive_own_messages=True, tap=False, injectors=(forge,))
    r.run(200)
    c = r.loop.collector
    assert c.rejected["own_frame"] == 1
    assert c.rejected["implausible"] == 0  # never reached the decoder
    assert c.own_echoes > 0  # our own SYNC, heartbeat came back and were only counted
    assert c.motor_position_rad[3] < 200.0
    assert r.loop.state is State.ARMED  # one dropped frame is below the bad-frame bound
    assert not r.loop.trips


def test_policy_by_interface(fault_rig):
    r = fault_rig(tap=False)
    drop, why = local_frames_policy(r.raw_daemon_bus)
    assert drop and "dropped" in why
