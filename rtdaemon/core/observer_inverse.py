"""The external torque from an observer's residual: its transfer function inverted on samples.

Every observer of :mod:`rtdaemon.core.observers` places all its poles at one value ``g`` per
joint (eq. 29: ``w`` for ESO, RESO and MESO, ``K`` for GM), and reproduces a constant τ_ext
with unit gain, so its residual is τ_ext through ``g^m / (s + g)^m`` with ``m`` the observer's
order (GM 1, RESO and MESO 2, ESO 3). Inverted,

    τ_ext = (1 + s / g)^m r = Σ_j C(m, j) r^(j) / g^j

(MESO: ``r + (2 / w) r' + r'' / w²``). The derivatives come from a least-squares polynomial of
degree ``m`` fitted to the residual over a window of samples around the instant asked for: at
the ``identified`` decision the window is over, so samples after the estimate's sample are
recorded and the fit can be centred on it. A first-order lead ``r + (m / g) r'`` from a
one-sided slope (what came before) is exact for a ramp only; at an impact's residual peak the
slope of the rise before it over-reads the force by tens of %, and the curvature term, which
is negative there (the force already falls when its residual peaks), is what it missed.

The inversion amplifies the noise the observer filtered out (its derivatives of order ``j``
by ``g^j``): the window trades that noise against the polynomial's bias over it. Pure
functions on small arrays: they run once per identification, not per cycle.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["OBSERVER_ORDER", "inverse_coefficients", "external_torque"]

#: Each observer's order: the poles its residual's transfer function has at ``-g``.
OBSERVER_ORDER = {"GM": 1, "MESO": 2, "RESO": 2, "ESO": 3}


def inverse_coefficients(
    kind: str,
    omega_o_rad_s: np.ndarray | tuple[float, ...],
    gm_gain_1_s: np.ndarray | tuple[float, ...],
    n: int,
) -> np.ndarray:
    """``(m + 1, n)``: row ``j`` multiplies the residual's ``j``-th derivative (s^-j) in
    τ_ext = Σ_j c_j r^(j), ``c_j = C(m, j) / g^j`` (module docstring); row 0 is ones."""
    m = OBSERVER_ORDER[kind]
    gain = np.broadcast_to(
        np.asarray(gm_gain_1_s if kind == "GM" else omega_o_rad_s, dtype=float), (n,)
    )
    return np.array([math.comb(m, j) / gain**j for j in range(m + 1)])


def external_torque(
    t_s: np.ndarray, residual: np.ndarray, t_at_s: float, coefficients: np.ndarray
) -> np.ndarray:
    """τ_ext at ``t_at_s`` (n,) from residual samples ``residual`` (k, n) at times ``t_s`` (k,):
    a least-squares polynomial of the observer's order (``len(coefficients) - 1``; lower when
    fewer samples are given) per joint, its value and derivatives at ``t_at_s`` weighed by
    ``coefficients`` (:func:`inverse_coefficients`)."""
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(residual, dtype=float)
    c = np.asarray(coefficients, dtype=float)
    degree = min(len(c) - 1, len(t) - 1)
    if degree < 1:
        return r[int(np.argmin(np.abs(t - t_at_s)))].copy()
    # time in units of the window's spread, centred on the instant: the powers stay O(1)
    scale = max(float(np.abs(t - t_at_s).max()), 1e-12)
    u = (t - t_at_s) / scale
    vander = u[:, None] ** np.arange(degree + 1)[None, :]
    poly, *_ = np.linalg.lstsq(vander, r, rcond=None)  # (degree + 1, n)
    # the j-th derivative at u = 0 is j! poly[j] / scale^j
    out = np.zeros(r.shape[1])
    for j in range(degree + 1):
        out += c[j] * math.factorial(j) * poly[j] / scale**j
    return out
