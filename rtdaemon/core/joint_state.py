"""Link-side joint state from what the drives measure (motor side) and the strain gauges.

The joints are elastic (eq. 2: ``tau = K (theta - q)``), so the link angle is not the motor
angle. As the paper does on DCRA, the observers get

* ``theta = motor_position / gear_ratio`` (link-side motor angle),
* ``q = theta - tau / K``,
* ``qd = theta_dot - tau_dot / K``, with ``tau_dot`` differenced from consecutive strain-gauge
  samples over the cycle period (the drives send ``theta_dot``; nobody sends ``tau_dot``).

After cycles without a reading (:meth:`LinkStateEstimator.skip`), ``tau_dot`` is the difference
to the last torque sample over the real elapsed time, not over one period (which would
multiply it by the number of periods) and not zero (:meth:`LinkStateEstimator.reset`, which
drops the ``tau_dot / K`` term of ``qd`` for one cycle: in fast motion that is a step in the
momentum the observers see).

Everything is written into arrays allocated once; ``update`` allocates nothing.
"""

from __future__ import annotations

import numpy as np

__all__ = ["LinkStateEstimator"]


class LinkStateEstimator:
    """Turns motor-side encoder and strain-gauge readings into link ``q``, ``qd``.

    The readings live in one stacked buffer ``[motor position, motor velocity, torque,
    previous torque]`` whose slices are exposed as ``motor_position_rad``,
    ``motor_velocity_rad_s`` and ``torque_nm``: the frame collector decodes straight into them,
    and one matrix-vector product gives ``[q; qd]``.
    """

    def __init__(
        self, gear_ratio: np.ndarray, stiffness_nm_rad: np.ndarray, period_s: float
    ) -> None:
        self.gear_ratio = np.asarray(gear_ratio, dtype=float).copy()
        stiffness = np.asarray(stiffness_nm_rad, dtype=float)
        self.period_s = float(period_s)
        n = self.gear_ratio.size
        self.n = n
        self._s = np.zeros(4 * n)
        self.motor_position_rad = self._s[:n]
        self.motor_velocity_rad_s = self._s[n : 2 * n]
        self.torque_nm = self._s[2 * n : 3 * n]
        self._tau_prev = self._s[3 * n :]
        self._out = np.zeros(2 * n)
        self.q_rad = self._out[:n]
        self.qd_rad_s = self._out[n:]
        inv_n, inv_k = 1.0 / self.gear_ratio, 1.0 / stiffness
        eye = np.eye(n)
        # q  = pos / N - tau / K
        # qd = vel / N - (tau - tau_prev) / (K T)
        self._a = np.block(
            [
                [eye * inv_n, 0 * eye, -eye * inv_k, 0 * eye],
                [0 * eye, eye * inv_n, -eye * inv_k / period_s, eye * inv_k / period_s],
            ]
        )
        self._first = True
        self._gap_cycles = 0
        self._scratch = np.zeros(n)

    @property
    def theta_rad(self) -> np.ndarray:
        """Link-side motor angle (not on the hot path)."""
        return self.motor_position_rad / self.gear_ratio

    def update(
        self,
        motor_position_rad: np.ndarray | None = None,
        motor_velocity_rad_s: np.ndarray | None = None,
        torque_nm: np.ndarray | None = None,
    ) -> None:
        """One cycle's readings (already in the buffer when called without arguments)."""
        if motor_position_rad is not None:
            self.motor_position_rad[:] = motor_position_rad
        if motor_velocity_rad_s is not None:
            self.motor_velocity_rad_s[:] = motor_velocity_rad_s
        if torque_nm is not None:
            self.torque_nm[:] = torque_nm
        if self._first:
            # no previous torque sample: take tau_dot = 0 rather than a jump from zero
            self._tau_prev[:] = self.torque_nm
            self._first = False
        elif self._gap_cycles:
            # the last sample is (gap + 1) periods old: move it towards this one so that the
            # one-period difference the matrix takes is the difference over the elapsed time
            w = 1.0 / (self._gap_cycles + 1)
            np.multiply(self.torque_nm, 1.0 - w, out=self._scratch)
            np.multiply(self._tau_prev, w, out=self._tau_prev)
            np.add(self._tau_prev, self._scratch, out=self._tau_prev)
        self._gap_cycles = 0
        np.dot(self._a, self._s, out=self._out)
        self._tau_prev[:] = self.torque_nm

    def skip(self) -> None:
        """A cycle without a reading: the next ``tau_dot`` spans the real elapsed time."""
        self._gap_cycles += 1

    def reset(self) -> None:
        """Forget the previous torque sample: the next cycle takes ``tau_dot = 0``."""
        self._first = True
        self._gap_cycles = 0
