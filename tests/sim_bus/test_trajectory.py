"""References: steps (the paper's Sec. 4) and trapezoidal profiles (Sec. 5 and 6.1)."""

from __future__ import annotations

import numpy as np
import pytest

from sim_bus.trajectory import StepReference, TrapezoidProfile, deg, paper_square_wave


def _sampled(ref, t_end_s, dt_s=5e-4):
    ts = np.arange(0.0, t_end_s, dt_s)
    q, qd = zip(*(ref.sample(t) for t in ts), strict=True)
    qdd = np.array([ref.acceleration(t) for t in ts])
    return ts, np.array(q), np.array(qd), qdd


def test_paper_square_wave_edges():
    ref = paper_square_wave([0.4, -0.3])
    assert np.array_equal(ref.sample(0.99)[0], [0.0, 0.0])
    assert np.array_equal(ref.sample(1.0)[0], [0.4, -0.3])
    assert np.array_equal(ref.sample(2.99)[0], [0.4, -0.3])
    assert np.array_equal(ref.sample(3.0)[0], [0.0, 0.0])
    assert np.array_equal(ref.sample(5.5)[0], [0.4, -0.3])
    assert np.array_equal(ref.sample(9.0)[0], [0.0, 0.0])
    assert np.all(ref.sample(1.0)[1] == 0.0)


def test_step_reference_rejects_unordered_times():
    with pytest.raises(ValueError):
        StepReference([0.0], [2.0, 1.0], [[1.0], [2.0]])


def test_paper_j1_back_and_forth_hits_its_limits():
    # Sec. 5: J1 back and forth at 280 deg/s^2 and 60 deg/s, here over 90 deg.
    ref = TrapezoidProfile(
        deg([0.0]), deg([90.0]), deg(60.0), deg(280.0), back_and_forth=True, dwell_s=0.2
    )
    ts, q, qd, qdd = _sampled(ref, 2 * ref.period_s)
    assert np.abs(qd).max() == pytest.approx(float(deg(60.0)), rel=1e-9)
    assert np.abs(qdd).max() == pytest.approx(float(deg(280.0)), rel=1e-9)
    assert q.max() == pytest.approx(float(deg(90.0)), abs=1e-9)
    assert q.min() == pytest.approx(0.0, abs=1e-9)
    # velocity is the derivative of position, acceleration of velocity (no jumps in q or qd)
    np.testing.assert_allclose(np.gradient(q[:, 0], ts), qd[:, 0], atol=float(deg(280.0)) * 1e-3)
    assert np.abs(np.diff(qd[:, 0])).max() <= float(deg(280.0)) * 5e-4 * (1 + 1e-9)
    # one move: d / v + v / a
    assert ref.move_duration_s[0] == pytest.approx(90 / 60 + 60 / 280)
    # it comes back: at one period it is at the start again
    np.testing.assert_allclose(ref.sample(ref.period_s)[0], 0.0, atol=1e-12)


def test_sec61_three_joints_each_at_their_own_speed():
    q_from = deg([0.0, 10.0, 0.0, -20.0])
    q_to = deg([60.0, 40.0, 0.0, 40.0])
    v = deg([75.0, 40.0, 50.0, 80.0])
    ref = TrapezoidProfile(q_from, q_to, v, deg(200.0), t_start_s=0.5)
    ts, q, qd, _ = _sampled(ref, 2.5)
    np.testing.assert_allclose(np.abs(qd).max(axis=0)[[0, 1, 3]], v[[0, 1, 3]], rtol=1e-9)
    assert np.all(q[:, 2] == 0.0) and np.all(qd[:, 2] == 0.0)  # a joint with nowhere to go
    np.testing.assert_allclose(q[ts < 0.5], np.tile(q_from, (int(np.sum(ts < 0.5)), 1)))
    np.testing.assert_allclose(q[-1], q_to, atol=1e-12)
    np.testing.assert_allclose(qd[-1], 0.0, atol=1e-12)


def test_short_move_is_triangular():
    ref = TrapezoidProfile([0.0], [0.01], 1.0, 2.0)
    _, q, qd, _ = _sampled(ref, 0.5)
    assert np.abs(qd).max() == pytest.approx(np.sqrt(2.0 * 0.01), rel=1e-2)
    assert ref.peak_velocity_rad_s[0] == pytest.approx(np.sqrt(0.02))
    assert q[-1, 0] == pytest.approx(0.01)
