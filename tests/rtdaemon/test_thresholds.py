"""State-dependent detection levels: defaults are the fixed thresholds, the velocity and
acceleration terms, the filter's lag, the cap and the guard against an impact masking itself,
gaps, and the config."""

import copy
from pathlib import Path

import numpy as np
import pytest
import yaml
from alloc_check import net_bytes

from rtdaemon.config import ConfigError, config_from_mapping
from rtdaemon.core.thresholds import StateThresholds
from tests.detection_settings import paper_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
T = 1e-3
STATIC = np.array([15.0, 8.0])


def _levels(**kw):
    return StateThresholds(STATIC, T, **kw)


def test_defaults_are_the_fixed_thresholds_whatever_the_motion():
    th = _levels()
    rng = np.random.default_rng(0)
    for k in range(500):
        qd = np.array([np.sin(k * 0.05) * 2.0, rng.normal(0, 1.0)])
        th.update(qd, np.zeros(2))
        assert np.array_equal(th.collision_nm, STATIC)
        assert np.array_equal(th.contact_nm, STATIC)
    # a config that sets only the static thresholds (and a contact fraction): the schema's
    # default gains are zero, so its levels are those thresholds, fixed
    cfg = paper_config(contact_fraction=0.6)
    assert set(cfg.detection.velocity_gain_nms_rad) == {0.0}
    assert set(cfg.detection.acceleration_gain_nms2_rad) == {0.0}
    from_cfg = StateThresholds.from_config(cfg)
    assert from_cfg.fixed and np.array_equal(from_cfg.collision_nm, cfg.detection.thresholds_nm)
    assert np.allclose(from_cfg.contact_nm, 0.6 * np.array(cfg.detection.thresholds_nm))
    # and without a contact_fraction, no separate contact level
    alone = StateThresholds.from_config(paper_config())
    assert np.array_equal(alone.contact_nm, alone.collision_nm)


def test_velocity_term_and_contact_fraction():
    th = _levels(velocity_gain_nms_rad=[2.0, 0.5], contact_fraction=0.6)
    th.update(np.array([1.5, -2.0]), np.zeros(2))
    assert np.allclose(th.collision_nm, STATIC + [3.0, 1.0])
    assert np.allclose(th.contact_nm, 0.6 * (STATIC + [3.0, 1.0]))


def _ramp_response(filter_hz, accel=5.0, cycles=400):
    """qd ramping at ``accel`` from cycle 100: the estimate's 50 % crossing delay, ms, and its
    noise (std, rad/s^2) with a 1e-3 rad/s velocity noise at rest."""
    th = _levels(
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=100.0,
        acceleration_filter_hz=filter_hz,
    )
    est = []
    for k in range(cycles):
        qd = max(0, k - 100) * T * accel
        th.update(np.array([qd, 0.0]), np.zeros(2))
        est.append(th.qdd_estimate_rad_s2[0])
    est = np.array(est)
    half = int(np.argmax(est >= 0.5 * accel)) - 100
    noisy = _levels(
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=100.0,
        acceleration_filter_hz=filter_hz,
    )
    rng = np.random.default_rng(3)
    n = []
    for _ in range(2000):
        noisy.update(np.array([rng.normal(0, 1e-3), 0.0]), np.zeros(2))
        n.append(noisy.qdd_estimate_rad_s2[0])
    return half * T * 1e3, float(np.std(n[200:])), est[-1]


def test_acceleration_estimate_lag_and_noise_of_the_filter():
    # the trade-off the cutoff sets: measured here, printed with -s
    rows = {hz: _ramp_response(hz) for hz in (5.0, 20.0, 50.0, 200.0)}
    for hz, (lag_ms, noise, final) in rows.items():
        print(
            f"acceleration filter {hz:5.0f} Hz: 50 % of a step in qdd after {lag_ms:4.0f} ms, "
            f"noise {noise:6.3f} rad/s^2 at 1e-3 rad/s velocity noise"
        )
        assert final == pytest.approx(5.0, rel=0.02)  # a steady acceleration: no bias
    # the shipped 20 Hz: a step in acceleration half-seen within 6 ms (first order: ln 2 /
    # (2 pi 20 Hz) = 5.5 ms), at under a fifth of the noise of the 200 Hz one
    assert rows[20.0][0] <= 6.0
    assert rows[20.0][1] < 0.2 * rows[200.0][1]


def test_acceleration_term_is_capped():
    th = _levels(
        acceleration_gain_nms2_rad=[1.0, 1.0],
        acceleration_term_max_nm=[4.0, 2.0],
        acceleration_filter_hz=200.0,
    )
    for k in range(200):
        th.update(np.array([k * T * 50.0, -k * T * 1.0]), np.zeros(2))  # 50 and 1 rad/s^2
    assert np.allclose(th.collision_nm, STATIC + [4.0, 1.0], atol=0.01)


def test_a_joint_above_its_contact_level_cannot_raise_its_own_level():
    # an impact decelerates the link: its qdd would raise the level it has to cross
    kw = dict(
        acceleration_gain_nms2_rad=[1.0, 1.0],
        acceleration_term_max_nm=[10.0, 10.0],
        acceleration_filter_hz=50.0,
        contact_fraction=0.6,
    )
    guarded, free = _levels(**kw), _levels(**kw)
    residual = np.zeros(2)
    levels = []
    for k in range(300):
        if k >= 100:
            residual[0] = 12.0  # above 0.6 x 15 from cycle 100 on
        qd = np.array([0.0 if k < 100 else -(k - 100) * T * 20.0, 0.0])  # -20 rad/s^2
        guarded.update(qd, residual)
        free.update(qd, np.zeros(2))
        levels.append(guarded.collision_nm[0])
    assert max(levels[100:]) == pytest.approx(STATIC[0])  # held at the level before
    assert free.collision_nm[0] > STATIC[0] + 9.0  # what it would have been
    # the guard lets it fall: after the contact is gone, the level may rise again
    for _ in range(100):
        guarded.update(np.zeros(2), np.zeros(2))
    assert guarded.collision_nm[0] == pytest.approx(STATIC[0], abs=0.1)


def test_a_gap_differences_over_the_elapsed_time():
    th = _levels(
        acceleration_gain_nms2_rad=1.0, acceleration_term_max_nm=100.0, acceleration_filter_hz=20.0
    )
    for k in range(300):
        th.update(np.array([k * T * 5.0, 0.0]), np.zeros(2))
    steady = th.qdd_estimate_rad_s2[0]
    th.skip()
    th.skip()  # two cycles without a measurement: qd moved three periods' worth
    th.update(np.array([302 * T * 5.0, 0.0]), np.zeros(2))
    assert th.qdd_estimate_rad_s2[0] == pytest.approx(steady, rel=1e-6)


def test_update_allocates_nothing():
    th = _levels(
        velocity_gain_nms_rad=1.0,
        acceleration_gain_nms2_rad=1.0,
        acceleration_term_max_nm=5.0,
        contact_fraction=0.5,
    )
    qd, r = np.array([0.2, -0.1]), np.array([1.0, 9.0])
    assert net_bytes(lambda: th.update(qd, r)) < 2_000


def _dcra7():
    return yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())


def test_config_keys_load():
    data = _dcra7()
    data["detection"].update(
        velocity_gain_nms_rad=2.0,
        acceleration_gain_nms2_rad=0.1,
        acceleration_term_max_nm=[5.0] * 7,
        contact_fraction=0.5,
    )
    th = StateThresholds.from_config(config_from_mapping(data, source_path="x.yaml"))
    assert not th.fixed and np.all(th.velocity_gain_nms_rad == 2.0)
    assert th.contact_fraction == 0.5


@pytest.mark.parametrize(
    "key, value, message",
    [
        ("contact_fraction", 0.0, "must be > 0"),
        ("contact_fraction", 1.5, "must be <= 1"),
        ("velocity_gain_nms_rad", [1.0, 2.0], "one value per joint"),
        ("acceleration_gain_nms2_rad", -1.0, "must be >= 0"),
        ("acceleration_filter_hz", 0.0, "must be > 0"),
        ("acceleration_term_max_nm", "big", "must be a number"),
    ],
)
def test_bad_detection_config_names_file_and_key(key, value, message):
    data = copy.deepcopy(_dcra7())
    data["detection"][key] = value
    with pytest.raises(ConfigError) as err:
        config_from_mapping(data, source_path="robot.yaml")
    assert err.value.file == "robot.yaml" and err.value.key.startswith(f"detection.{key}")
    assert message in err.value.message


class _ReferenceThresholds:
    """StateThresholds.update as it was, one numpy call per elementwise step on arrays: the
    formula the plain-float update must reproduce bit for bit (same parameters, own state)."""

    def __init__(self, th: StateThresholds) -> None:
        n = th.n
        self.th = th  # for the parameters and the coefficients only
        self.qdd = np.zeros(n)
        self.qd_prev = np.zeros(n)
        self.dyn = np.zeros(n)
        self.new, self.tmp = np.zeros(n), np.zeros(n)
        self.above = np.zeros(n, dtype=bool)
        self.collision_nm = th.static_nm.copy()
        self.contact_nm = th.static_nm * th.contact_fraction
        self.started, self.gap = False, 0

    def skip(self) -> None:
        self.gap += 1

    def reset(self) -> None:
        self.started, self.gap = False, 0
        self.qdd[:] = 0.0
        self.dyn[:] = 0.0
        self.collision_nm[:] = self.th.static_nm
        np.multiply(self.th.static_nm, self.th.contact_fraction, out=self.contact_nm)

    def update(self, qd_rad_s: np.ndarray, residual_nm: np.ndarray) -> None:
        th, qdd, tmp = self.th, self.qdd, self.tmp
        if self.started:
            alpha, inv_dt = th._coefficients(self.gap)
            np.subtract(qd_rad_s, self.qd_prev, out=tmp)
            np.multiply(tmp, inv_dt, out=tmp)
            np.subtract(tmp, qdd, out=tmp)
            np.multiply(tmp, alpha, out=tmp)
            np.add(qdd, tmp, out=qdd)
        self.started, self.gap = True, 0
        self.qd_prev[:] = qd_rad_s
        if th.fixed:
            return
        new = self.new
        np.abs(qdd, out=new)
        np.multiply(new, th.acceleration_gain_nms2_rad, out=new)
        np.minimum(new, th.acceleration_term_max_nm, out=new)
        np.abs(qd_rad_s, out=tmp)
        np.multiply(tmp, th.velocity_gain_nms_rad, out=tmp)
        np.add(new, tmp, out=new)
        np.abs(residual_nm, out=tmp)
        np.greater(tmp, self.contact_nm, out=self.above)
        np.minimum(new, self.dyn, out=tmp)
        np.copyto(new, tmp, where=self.above)
        self.dyn[:] = new
        np.add(th.static_nm, new, out=self.collision_nm)
        np.multiply(self.collision_nm, th.contact_fraction, out=self.contact_nm)


@pytest.mark.parametrize("seed", range(4))
def test_update_is_the_reference_formula_bit_for_bit(seed):
    """The plain-float update against the numpy reference: random gains, caps (zero ones
    too), velocities with NaN, inf and huge values, residuals that hold joints (the guard),
    gaps and resets; the levels, the estimate and the part in force identical to the last bit
    (sign of zero and NaN included), every cycle."""
    rng = np.random.default_rng(seed)
    n = 7
    kw = {
        "n": n,
        "velocity_gain_nms_rad": rng.uniform(0, 3, n) * (rng.random(n) < 0.6),
        "acceleration_gain_nms2_rad": rng.uniform(0, 2, n) * (rng.random(n) < 0.6),
        "acceleration_term_max_nm": rng.uniform(0, 5, n) * (rng.random(n) < 0.8),
        "acceleration_filter_hz": float(rng.uniform(5, 50)),
        "contact_fraction": float(rng.uniform(0.3, 1.0)),
    }
    static = rng.uniform(1, 20, n)
    fast = StateThresholds(static, T, **kw)
    ref = _ReferenceThresholds(fast)
    assert not fast.fixed
    for k in range(3000):
        qd = rng.normal(0, 2.0, n)
        if k % 97 == 5:
            qd[rng.integers(n)] = np.nan
        if k % 89 == 7:
            qd[rng.integers(n)] = rng.choice([1e300, np.inf, -np.inf])
        residual = rng.normal(0, 1.0, n) * fast.contact_nm * rng.uniform(0, 2)
        if k % 61 == 3:
            residual[rng.integers(n)] = np.nan
        if k % 50 == 0:
            fast.skip()
            ref.skip()
        if k % 700 == 699:
            fast.reset()
            ref.reset()
        fast.update(qd, residual)
        with np.errstate(invalid="ignore", over="ignore"):  # inf x 0 gains: NaN, as wanted
            ref.update(qd, residual)
        pairs = (
            (fast.collision_nm, ref.collision_nm),
            (fast.contact_nm, ref.contact_nm),
            (fast.qdd_estimate_rad_s2, ref.qdd),
            (np.array(fast._dyn), ref.dyn),
        )
        for i, (a, b) in enumerate(pairs):
            assert np.array_equal(a, b, equal_nan=True), (k, i)
            assert np.array_equal(np.signbit(a), np.signbit(b)), (k, i)


def test_fixed_levels_keep_the_estimate_of_the_reference():
    """All gains zero: the levels stay the static ones and the estimate is the reference's."""
    fast = StateThresholds(STATIC, T)
    ref = _ReferenceThresholds(fast)
    rng = np.random.default_rng(9)
    for _ in range(500):
        qd = rng.normal(0, 1.0, 2)
        fast.update(qd, np.zeros(2))
        ref.update(qd, np.zeros(2))
        assert np.array_equal(fast.qdd_estimate_rad_s2, ref.qdd)
        assert np.array_equal(fast.collision_nm, STATIC)
