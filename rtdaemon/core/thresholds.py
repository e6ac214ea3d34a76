"""Detection levels that follow the arm's state: a collision (STOP) level and a contact level.

A fixed threshold must sit above the largest model error of the whole workspace, and model error
(inertia, payload, friction left over after compensation) grows with speed and acceleration,
so a threshold set for fast motion is blind at rest and one set at rest false-alarms in fast
motion. The adaptive bands of published detectors add those terms; per joint j::

    collision_j = static_j + velocity_gain_j |qd_j| + min(acceleration_gain_j |qdd_j|, cap_j)
    contact_j   = contact_fraction * collision_j

``qdd`` is not measured: it is the difference of consecutive ``qd`` over the real elapsed time,
through a first-order low-pass (``acceleration_filter_hz``; the difference of a differenced
encoder is noise without it).

An impact decelerates the link, so it makes ``qdd`` too and would raise the level it has to
cross. Two guards keep the acceleration term from masking an impact:

* the term is capped (``acceleration_term_max_nm``), so the level can never rise by more;
* while a joint's ``|residual|`` stands above its contact level, that joint's state-dependent
  part may fall but not rise: the level stays at (or below) the value it had before the
  excursion began. A real contact is judged against the level of the motion before it.

With all gains zero (the default) the levels are the static thresholds, exactly, and
:meth:`StateThresholds.update` does nothing but keep the acceleration estimate current.
Every array is allocated once; :meth:`update` allocates nothing.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from rtdaemon.config import Config

__all__ = ["StateThresholds"]


def _per_joint(value: float | Sequence[float] | np.ndarray, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


class StateThresholds:
    """Per-joint collision and contact levels, Nm, updated each cycle from ``qd``."""

    def __init__(
        self,
        static_nm: float | Sequence[float] | np.ndarray,
        period_s: float,
        *,
        n: int | None = None,
        velocity_gain_nms_rad: float | Sequence[float] = 0.0,
        acceleration_gain_nms2_rad: float | Sequence[float] = 0.0,
        acceleration_filter_hz: float = 20.0,
        acceleration_term_max_nm: float | Sequence[float] = 0.0,
        contact_fraction: float = 1.0,
    ) -> None:
        n = n if n is not None else int(np.size(static_nm))
        self.n = n
        self.period_s = float(period_s)
        self.static_nm = _per_joint(static_nm, n)
        if np.any(self.static_nm <= 0):
            raise ValueError("static thresholds must be > 0")
        self.velocity_gain_nms_rad = _per_joint(velocity_gain_nms_rad, n)
        self.acceleration_gain_nms2_rad = _per_joint(acceleration_gain_nms2_rad, n)
        self.acceleration_term_max_nm = _per_joint(acceleration_term_max_nm, n)
        if (
            np.any(self.velocity_gain_nms_rad < 0)
            or np.any(self.acceleration_gain_nms2_rad < 0)
            or np.any(self.acceleration_term_max_nm < 0)
        ):
            raise ValueError("gains and the acceleration cap must be >= 0")
        if not 0.0 < contact_fraction <= 1.0:
            raise ValueError("contact_fraction must be in (0, 1]")
        if not acceleration_filter_hz > 0:
            raise ValueError("acceleration_filter_hz must be > 0")
        self.contact_fraction = float(contact_fraction)
        self.acceleration_filter_hz = float(acceleration_filter_hz)
        self.fixed = not (
            np.any(self.velocity_gain_nms_rad) or np.any(self.acceleration_gain_nms2_rad)
        )
        #: the levels, overwritten in place each update (start: the static thresholds)
        self.collision_nm = self.static_nm.copy()
        self.contact_nm = self.static_nm * self.contact_fraction
        #: the filtered acceleration estimate, rad/s^2
        self.qdd_estimate_rad_s2 = np.zeros(n)
        # The state between cycles lives in arrays allocated here and overwritten in place, so
        # the compiled kernel (rtdaemon.core._residual_kernel, run by the pipeline) updates the
        # same memory this reference reads: the acceleration estimate is
        # ``qdd_estimate_rad_s2`` itself, the levels in force are ``collision_nm`` and
        # ``contact_nm``.
        self._qd_prev = np.zeros(n)
        self._dyn = np.zeros(n)  # the state-dependent part in force
        # The reference update runs on plain floats, joint by joint: IEEE double arithmetic, so
        # every sum, product, |.| and comparison is what numpy's elementwise call on the same
        # operands in the same order gives, bit for bit (tests/rtdaemon/test_thresholds.py
        # holds the numpy formula as the reference), cheaper than its 19 numpy calls on 7
        # floats. The state arrays are read with tolist() and written once at the end.
        self._joints = range(n)
        self._static = self.static_nm.tolist()
        self._kv = self.velocity_gain_nms_rad.tolist()
        self._ka = self.acceleration_gain_nms2_rad.tolist()
        self._cap = self.acceleration_term_max_nm.tolist()
        self._started = False
        self._gap_cycles = 0
        self._alpha_by_gap: list[float] = []
        self._raw_scale_by_gap: list[float] = []
        self._coefficients(0)

    @classmethod
    def from_config(cls, cfg: Config) -> StateThresholds:
        d = cfg.detection
        return cls(
            d.thresholds_nm,
            cfg.cycle.period_s,
            n=cfg.n_joints,
            velocity_gain_nms_rad=d.velocity_gain_nms_rad,
            acceleration_gain_nms2_rad=d.acceleration_gain_nms2_rad,
            acceleration_filter_hz=d.acceleration_filter_hz,
            acceleration_term_max_nm=d.acceleration_term_max_nm,
            contact_fraction=d.contact_fraction,
        )

    def _coefficients(self, gap: int) -> tuple[float, float]:
        """(low-pass weight, 1 / elapsed time) after ``gap`` missed cycles, computed once."""
        while len(self._alpha_by_gap) <= gap:
            dt = self.period_s * (len(self._alpha_by_gap) + 1)
            self._alpha_by_gap.append(
                1.0 - math.exp(-2.0 * math.pi * self.acceleration_filter_hz * dt)
            )
            self._raw_scale_by_gap.append(1.0 / dt)
        return self._alpha_by_gap[gap], self._raw_scale_by_gap[gap]

    def skip(self) -> None:
        """A cycle without a measurement: the next difference spans the real elapsed time."""
        self._gap_cycles += 1

    def begin_update(self) -> tuple[bool, float, float]:
        """The bookkeeping of an update done elsewhere (the compiled kernel): (started,
        low-pass weight, 1 / elapsed time) for this cycle's difference; afterwards the
        thresholds count as started with no gap, as :meth:`update` leaves them."""
        started, gap = self._started, self._gap_cycles
        self._started = True
        self._gap_cycles = 0
        if not started:
            return False, 0.0, 0.0
        if gap < len(self._alpha_by_gap):
            return True, self._alpha_by_gap[gap], self._raw_scale_by_gap[gap]
        alpha, inv_dt = self._coefficients(gap)
        return True, alpha, inv_dt

    def update(self, qd_rad_s: np.ndarray, residual_nm: np.ndarray) -> None:
        """This cycle's levels from its ``qd`` (and, for the guard, its residual)."""
        qd = qd_rad_s.tolist()
        if self._started:
            qdd = self.qdd_estimate_rad_s2.tolist()
            prev = self._qd_prev.tolist()
            gap = self._gap_cycles
            if gap < len(self._alpha_by_gap):
                alpha, inv_dt = self._alpha_by_gap[gap], self._raw_scale_by_gap[gap]
            else:
                alpha, inv_dt = self._coefficients(gap)
            for j in self._joints:
                e = qdd[j]
                # the low-pass of the raw difference quotient: e + ((qd - prev) / dt - e) alpha
                qdd[j] = e + ((qd[j] - prev[j]) * inv_dt - e) * alpha
            self.qdd_estimate_rad_s2[:] = qdd
        self._started = True
        self._gap_cycles = 0
        self._qd_prev[:] = qd_rad_s
        if self.fixed:
            return
        qdd = self.qdd_estimate_rad_s2.tolist()
        res = residual_nm.tolist()
        dyn, contact = self._dyn.tolist(), self.contact_nm.tolist()
        collision = [0.0] * self.n
        static, kv, ka, cap = self._static, self._kv, self._ka, self._cap
        frac = self.contact_fraction
        for j in self._joints:
            t = abs(qdd[j]) * ka[j]
            c = cap[j]
            if not (t <= c or t != t):  # np.minimum: the smaller, NaN if either is NaN
                t = c
            new = t + abs(qd[j]) * kv[j]
            # the guard: a joint above its contact level keeps the lower of old and new
            if abs(res[j]) > contact[j]:
                d = dyn[j]
                if not (new <= d or new != new):
                    new = d
            dyn[j] = new
            level = static[j] + new
            collision[j] = level
            contact[j] = level * frac
        self._dyn[:] = dyn
        self.collision_nm[:] = collision
        self.contact_nm[:] = contact

    def reset(self) -> None:
        """Back to the static levels and no acceleration history."""
        self._started = False
        self._gap_cycles = 0
        self._dyn[:] = 0.0
        self.qdd_estimate_rad_s2[:] = 0.0
        self.collision_nm[:] = self.static_nm
        np.multiply(self.static_nm, self.contact_fraction, out=self.contact_nm)
