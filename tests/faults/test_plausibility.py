"""The IMPLAUSIBLE bounds: their values for the dcra7 config, and the collector's checks."""

from pathlib import Path

import pytest

from drivers import default_codec
from rtdaemon.config import load_config
from rtdaemon.core.plausibility import ENCODER_NOISE_MARGIN_RAD, PlausibilityBounds
from rtdaemon.fieldbus.collect import FrameCollector

CFG = load_config(Path(__file__).resolve().parents[2] / "config" / "dcra7.yaml")
CODEC = default_codec()
B = PlausibilityBounds.from_config(CFG, CODEC.encoder_resolution())


def test_bounds_for_dcra7():
    f = B.as_fields()
    assert f["torque_nm"] == [300.0, 300.0, 160.0, 160.0, 60.0, 60.0, 60.0]
    assert f["deflection_rad"][0] == pytest.approx(300.0 / 60000.0)
    # 2 x max velocity x period + 2 x noise margin
    assert f["position_jump_rad"][0] == pytest.approx(2 * 2.0 * 1e-3 + 2 * 2.75e-5)
    assert f["position_jump_rad"][6] == pytest.approx(2 * 3.0 * 1e-3 + 2 * 2.75e-5)
    # half a velocity LSB + a position LSB / T + 2 margin / T, link side (gear 100)
    v = (0.5 * 0.02 + 1e-6 / 1e-3) / 100 + 2 * ENCODER_NOISE_MARGIN_RAD / 1e-3
    assert f["velocity_vs_position_change_rad_s"][0] == pytest.approx(v, rel=1e-4)


def _collector():
    c = FrameCollector(CODEC, 7, fd=True, plausibility=B)
    c.begin_cycle()
    return c


def test_legitimate_motion_at_max_velocity_passes():
    c = _collector()
    vmax_motor = 2.0 * 100  # j1 at its limit, motor side
    pos = 0.0
    for k in range(10):
        c.begin_cycle()
        assert c.accept(CODEC.encoder_ids[0], CODEC.encode_encoder(0, pos, vmax_motor, 0, k), 0.0)
        c.end_cycle()
        pos += vmax_motor * 1e-3
    assert c.implausible is None


def test_a_gap_skips_the_rate_checks():
    c = _collector()
    c.accept(CODEC.encoder_ids[0], CODEC.encode_encoder(0, 0.0, 0.0, 0, 0), 0.0)
    c.end_cycle()
    c.begin_cycle()
    c.end_cycle()  # encoder j1 silent this cycle
    c.begin_cycle()
    assert c.accept(CODEC.encoder_ids[0], CODEC.encode_encoder(0, 0.3, 0.0, 0, 2), 0.0)
    c.end_cycle()
    c.begin_cycle()
    assert not c.accept(CODEC.encoder_ids[0], CODEC.encode_encoder(0, 1.0, 0.0, 0, 3), 0.0)
    assert c.implausible[:2] == (0, "position_jump_rad")
    assert c.rejected["implausible"] == 1


def test_torque_at_full_scale_passes_beyond_it_is_rejected():
    c = _collector()
    t = [300.0, -300.0, 160.0, 0.0, 60.0, -60.0, 0.0]
    assert c.accept(CODEC.torque_fd_id, CODEC.encode_torques(t, 0, 0, fd=True)[0][1], 0.0)
    c.begin_cycle()
    t[5] = -60.01
    assert not c.accept(CODEC.torque_fd_id, CODEC.encode_torques(t, 0, 1, fd=True)[0][1], 0.0)
    assert c.implausible[:2] == (5, "torque_nm")
    fields = B.explain(*c.implausible)
    assert fields["joint"] == 6 and fields["bound"] == 60.0
    assert fields["deflection_bound_rad"] == pytest.approx(60.0 / 16000.0)
