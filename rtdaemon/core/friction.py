"""Link-side joint friction, the part of the joint torque the rigid-body model does not carry.

The strain gauge sits between the gear and the link, so friction on the link side of it (seals,
the output bearing) is a torque the link feels that the gauge does not measure. Left out of the
model, it shows in every residual as ``-tau_f``: a joint moving at speed carries a false
residual of its friction, and thresholds must be raised above it. With it modelled, the
residual estimates ``tau_ext`` alone.

Per joint (Coulomb + Stribeck + viscous, smoothed through zero velocity)::

    tau_f = (Fc + Fs exp(-(qd / vs)^2)) tanh(qd / eps) + Fv qd

``eps`` (``smoothing_velocity_rad_s``) replaces ``sign(qd)`` by ``tanh(qd / eps)``: a sign
function would turn the velocity noise of a joint at rest into a torque chattering between
``+Fc`` and ``-Fc`` on the residual.

For fixed ``vs`` and ``eps`` the model is linear in ``(Fc, Fs, Fv)``:
``tau_f_j = regressor(qd)[j] @ (Fc_j, Fs_j, Fv_j)`` with the columns
``(tanh(qd/eps), exp(-(qd/vs)^2) tanh(qd/eps), qd)`` (:meth:`FrictionModel.regressor`),
so a calibration fits the three coefficients of each joint by least squares over recorded
``(qd, residual)`` samples (:meth:`FrictionModel.fit` does it for one joint).

:meth:`FrictionModel.torque` writes into an array allocated once; a model whose coefficients are
all zero (the shipped default) is :attr:`FrictionModel.enabled` False and costs nothing.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rtdaemon.config import Config

__all__ = ["FrictionModel", "REGRESSOR_COLUMNS"]

#: the coefficient each column of :meth:`FrictionModel.regressor` multiplies
REGRESSOR_COLUMNS = ("coulomb_nm", "stribeck_nm", "viscous_nms_rad")


def _per_joint(
    value: float | Sequence[float] | np.ndarray, n: int, what: str, *, positive: bool = False
) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} must be finite, got {arr}")
    if positive and np.any(arr <= 0):
        raise ValueError(f"{what} must be > 0 per joint, got {arr}")
    if not positive and np.any(arr < 0):
        raise ValueError(f"{what} must be >= 0 per joint, got {arr}")
    return arr


class FrictionModel:
    """Per-joint link-side friction torque ``tau_f(qd)``, Nm (signed like ``qd``)."""

    def __init__(
        self,
        n: int,
        *,
        coulomb_nm: float | Sequence[float] = 0.0,
        stribeck_nm: float | Sequence[float] = 0.0,
        stribeck_velocity_rad_s: float | Sequence[float] = 0.1,
        viscous_nms_rad: float | Sequence[float] = 0.0,
        smoothing_velocity_rad_s: float = 0.01,
    ) -> None:
        self.n = n
        self.coulomb_nm = _per_joint(coulomb_nm, n, "coulomb_nm")
        self.stribeck_nm = _per_joint(stribeck_nm, n, "stribeck_nm")
        self.stribeck_velocity_rad_s = _per_joint(
            stribeck_velocity_rad_s, n, "stribeck_velocity_rad_s", positive=True
        )
        self.viscous_nms_rad = _per_joint(viscous_nms_rad, n, "viscous_nms_rad")
        if not smoothing_velocity_rad_s > 0:
            raise ValueError(
                f"smoothing_velocity_rad_s must be > 0, got {smoothing_velocity_rad_s}"
            )
        self.smoothing_velocity_rad_s = float(smoothing_velocity_rad_s)
        #: False when every coefficient is zero: nothing to compensate, :meth:`torque` skipped
        self.enabled = bool(
            np.any(self.coulomb_nm) or np.any(self.stribeck_nm) or np.any(self.viscous_nms_rad)
        )
        #: the last :meth:`torque`, overwritten in place
        self.torque_nm = np.zeros(n)
        self._inv_vs = 1.0 / self.stribeck_velocity_rad_s
        self._inv_eps = 1.0 / self.smoothing_velocity_rad_s
        # The four products of qd one torque needs, as rows of one array so one numpy call
        # makes them all (a call on 7 floats costs ~0.7 µs whatever it computes): qd / vs,
        # -qd / vs (their product is -(qd / vs)^2 exactly: negation is exact), qd / eps, Fv qd
        self._scales = np.stack(
            [self._inv_vs, -self._inv_vs, np.full(n, self._inv_eps), self.viscous_nms_rad]
        )
        self._rows = np.zeros((4, n))
        self._stribeck, self._minus_sq, self._smooth, self._viscous = self._rows

    @classmethod
    def from_config(cls, cfg: Config) -> FrictionModel:
        f = cfg.compensation.friction
        return cls(
            cfg.n_joints,
            coulomb_nm=f.coulomb_nm,
            stribeck_nm=f.stribeck_nm,
            stribeck_velocity_rad_s=f.stribeck_velocity_rad_s,
            viscous_nms_rad=f.viscous_nms_rad,
            smoothing_velocity_rad_s=f.smoothing_velocity_rad_s,
        )

    def torque(self, qd_rad_s: np.ndarray) -> np.ndarray:
        """``tau_f(qd)`` into :attr:`torque_nm` (returned); allocates nothing.

        Eight numpy calls (the same operations on the same operands as one call per step,
        bit for bit: ``tests/rtdaemon/test_friction.py`` keeps that formula as the reference)."""
        a, out = self._stribeck, self.torque_nm
        np.multiply(qd_rad_s, self._scales, out=self._rows)
        np.multiply(a, self._minus_sq, out=a)  # -(qd/vs)^2
        np.exp(a, out=a)
        np.multiply(a, self.stribeck_nm, out=a)
        np.add(a, self.coulomb_nm, out=a)  # Fc + Fs exp(-(qd/vs)^2)
        b = self._smooth
        np.tanh(b, out=b)
        np.multiply(a, b, out=out)
        np.add(out, self._viscous, out=out)
        return out

    def regressor(self, qd_rad_s: np.ndarray) -> np.ndarray:
        """Features of one sample, shape ``(n, 3)``: row j times ``(Fc_j, Fs_j, Fv_j)`` is
        joint j's ``tau_f`` (columns :data:`REGRESSOR_COLUMNS`). Not for the hot path."""
        qd = np.asarray(qd_rad_s, dtype=float)
        s = np.tanh(qd * self._inv_eps)
        return np.stack([s, np.exp(-np.square(qd * self._inv_vs)) * s, qd], axis=-1)

    def joint_regressor(self, j: int, qd_rad_s: np.ndarray) -> np.ndarray:
        """Joint j's features over many samples of its velocity, shape ``(samples, 3)``."""
        qd = np.asarray(qd_rad_s, dtype=float)
        s = np.tanh(qd * self._inv_eps)
        return np.column_stack([s, np.exp(-np.square(qd * self._inv_vs[j])) * s, qd])

    def fit(self, j: int, qd_rad_s: np.ndarray, friction_nm: np.ndarray) -> np.ndarray:
        """Least-squares ``(Fc, Fs, Fv)`` of joint j from velocity samples and the friction
        torque seen at them (e.g. minus the uncompensated residual in free motion)."""
        phi = self.joint_regressor(j, qd_rad_s)
        coef, *_ = np.linalg.lstsq(phi, np.asarray(friction_nm, dtype=float), rcond=None)
        return coef
