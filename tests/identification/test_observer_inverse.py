"""The observer's residual inverted to τ_ext (rtdaemon.core.observer_inverse), against theory:
a known τ_ext is passed through each observer's transfer function g^m / (s + g)^m (integrated
finely, sampled at the daemon's 1 kHz) and the inversion, fitted over the identification's
window centred on each sample, must give τ_ext back for a ramp, a half-sine pulse (an impact)
and a step and hold; and the identification, on an impact's residual, must read the force at
its sample, where the one-sided lead before over-read it by tens of %."""

import math

import numpy as np
import pytest

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.core.contact_kind import KindRules
from rtdaemon.core.contact_wrench import ContactEstimator
from rtdaemon.core.dynamics import model_from_config
from rtdaemon.core.isolation import LEAD_FIT_HALF_SAMPLES, ContactIdentifier, residual_lag_s
from rtdaemon.core.observer_inverse import OBSERVER_ORDER, external_torque, inverse_coefficients

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
PERIOD_S = 0.001
W_RAD_S = 200.0  # the shipped ESO-family bandwidth
K_1_S = 45.0  # the shipped GM gain


def _through_observer(kind: str, tau, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Samples (every PERIOD_S) of τ_ext through g^m / (s + g)^m: m first-order lags in
    cascade, RK4 at 10 µs on the continuous τ_ext."""
    m = OBSERVER_ORDER[kind]
    g = K_1_S if kind == "GM" else W_RAD_S
    h = 1e-5
    sub = int(round(PERIOD_S / h))
    x = np.zeros(m)

    def deriv(t: float, x: np.ndarray) -> np.ndarray:
        inp = np.concatenate([[tau(t)], x[:-1]])
        return g * (inp - x)

    n = int(round(duration_s / PERIOD_S))
    t_out = np.arange(n) * PERIOD_S
    r = np.zeros(n)
    t = 0.0
    for k in range(n):
        r[k] = x[-1]
        for _ in range(sub):
            k1 = deriv(t, x)
            k2 = deriv(t + h / 2, x + h / 2 * k1)
            k3 = deriv(t + h / 2, x + h / 2 * k2)
            k4 = deriv(t + h, x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += h
    return t_out, r


def _inverted(kind: str, t: np.ndarray, r: np.ndarray, k: int) -> float:
    """The inversion at sample k, fitted over the identification's centred window."""
    c = inverse_coefficients(kind, (W_RAD_S,), (K_1_S,), 1)
    lo, hi = max(k - LEAD_FIT_HALF_SAMPLES, 0), min(k + LEAD_FIT_HALF_SAMPLES, len(t) - 1)
    return float(external_torque(t[lo : hi + 1], r[lo : hi + 1, None], t[k], c)[0])


def test_the_coefficients_are_the_binomial_expansion_of_the_inverse():
    c = inverse_coefficients("MESO", (200.0,), (45.0,), 2)
    assert np.allclose(c, [[1, 1], [2 / 200, 2 / 200], [1 / 200**2, 1 / 200**2]])
    assert np.allclose(inverse_coefficients("GM", (200.0,), (45.0,), 1), [[1], [1 / 45]])
    assert np.allclose(
        inverse_coefficients("ESO", (100.0,), (45.0,), 1)[:, 0], [1, 3e-2, 3e-4, 1e-6]
    )
    # the first-order part is the observer's lag (residual_lag_s): the ramp's lead
    for kind in OBSERVER_ORDER:
        lag = residual_lag_s(kind, (200.0,), (45.0,), 1)
        assert inverse_coefficients(kind, (200.0,), (45.0,), 1)[1, 0] == pytest.approx(lag[0])


ONSET_S = 0.02


def _ramp(t: float) -> float:
    return 1000.0 * max(0.0, t - ONSET_S)  # N m/s


def _half_sine(t: float) -> float:
    d = 0.04  # a 40 ms impact, as the soft bodies give
    return 50.0 * math.sin(math.pi * (t - ONSET_S) / d) if ONSET_S <= t <= ONSET_S + d else 0.0


def _step(t: float) -> float:
    return 30.0 if t >= ONSET_S else 0.0


@pytest.mark.parametrize("kind", ["GM", "MESO", "RESO", "ESO"])
@pytest.mark.parametrize(
    "name, tau, kinks_s, scale_nm",
    [
        ("ramp", _ramp, (ONSET_S,), 60.0),
        ("half-sine", _half_sine, (ONSET_S, ONSET_S + 0.04), 50.0),
        ("step and hold", _step, (ONSET_S,), 30.0),
    ],
)
def test_the_inversion_recovers_tau_ext_through_each_observer(kind, name, tau, kinks_s, scale_nm):
    t, r = _through_observer(kind, tau, 0.08)
    # samples whose fit window does not straddle a kink of τ_ext (a polynomial cannot bend
    # there), one sample of margin for the sampling
    clear = [
        k
        for k in range(LEAD_FIT_HALF_SAMPLES, len(t) - LEAD_FIT_HALF_SAMPLES)
        if all(abs(t[k] - s) > (LEAD_FIT_HALF_SAMPLES + 1) * PERIOD_S for s in kinks_s)
    ]
    err = np.array([_inverted(kind, t, r, k) - tau(t[k]) for k in clear])
    raw = np.array([r[k] - tau(t[k]) for k in clear])
    # within 3 % of the signal's scale everywhere clear of the kinks, where the residual
    # itself is off by far more (the lag it trails by)
    assert np.abs(err).max() < 0.03 * scale_nm, (name, kind, np.abs(err).max())
    assert np.abs(raw).max() > 5 * np.abs(err).max()


def test_at_an_impacts_residual_peak_the_one_sided_lead_overreads_and_the_inversion_does_not():
    t, r = _through_observer("MESO", _half_sine, 0.08)
    k = int(np.argmax(r))  # the identification's sample: the window's strongest residual
    truth = _half_sine(t[k])
    inverted = _inverted("MESO", t, r, k)
    slope = np.polyfit(t[k - 4 : k + 1], r[k - 4 : k + 1], 1)[0]  # the lead before
    one_sided = r[k] + 2 / W_RAD_S * slope
    assert abs(inverted - truth) < 0.03 * truth
    assert one_sided > truth * 1.05


@pytest.fixture(scope="module")
def estimator():
    model = model_from_config(CFG)
    return ContactEstimator.from_model(
        CFG.urdf_path, model, np.asarray(CFG.detection.thresholds_nm, dtype=float)
    )


def test_the_identification_reads_an_impact_at_its_sample(estimator):
    # a half-sine force on the forearm (link 4, 45 N along its tube's inward normal), its
    # torques through MESO's transfer function (linear: the unit torque times the scalar
    # response); identified 10 ms after the trip, the force must be what the estimator makes of
    # the true torques at the sample the identification chose
    q = np.array([0.3, 0.5, 0.2, 1.2, 0.3, 0.4, 0.1])
    surf = estimator.surfaces[4]
    i = int(np.argmin(np.linalg.norm(surf.fine_points - [0.045, 0.0, 0.3], axis=1)))
    estimator._kinematics(q)
    _, jp = estimator.point_jacobians(q, 4, surf.fine_points[i : i + 1])
    normal = np.asarray(estimator.data.oMi[4].rotation) @ surf.fine_normals[i]
    unit = jp[0] @ (-normal)  # N m per N
    thr = np.asarray(CFG.detection.thresholds_nm, dtype=float)
    ident = ContactIdentifier(
        estimator,
        thr,
        period_s=PERIOD_S,
        window_s=0.01,
        kind_window_s=0.06,
        kind_window_max_s=0.3,
        isolation_fraction=0.5,
        rules=KindRules(),
        regions_by_link={},
        residual_lag_s=residual_lag_s("MESO", (W_RAD_S,), (K_1_S,), 7),
        inverse_coefficients=inverse_coefficients("MESO", (W_RAD_S,), (K_1_S,), 7),
    )

    def force(t: float) -> float:
        return 4.5 * _half_sine(t)  # 225 N peak

    t, r = _through_observer("MESO", force, 0.1)
    trip = next(k for k in range(len(t)) if np.any(np.abs(r[k] * unit) > thr))
    for k in range(len(t)):
        ident.record(t[k], q, np.zeros(7), r[k] * unit)
        if k == trip:
            ident.trip()
        if ident.tripped and ident.step() == 1:
            fields = ident.identify()
            break
    else:
        raise AssertionError("no identification")
    at = fields["at_s"]
    # the window's strongest sample is the residual's peak, near the force's fall
    assert at > ONSET_S + 0.02
    true = estimator.estimate(q, unit * force(at))
    assert fields["force_magnitude_n"] == pytest.approx(true.magnitude_n, rel=0.05), (
        fields["force_magnitude_n"],
        true.magnitude_n,
    )
