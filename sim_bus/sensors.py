"""What the real arm's sensors report once per bus cycle, from the plant's exact state.

* Motor encoder: motor-side angle ``gear_ratio * theta`` plus uniform noise, then quantized to
  the encoder's counts per revolution (when the config gives a resolution). The config states
  the noise bound link-side (the paper's Sec. 4 figure is link-side, with no gear); the motor
  side sees it multiplied by the gear ratio, so its link-side equivalent stays as configured.
* Motor velocity: **the drive differences its own encoder readings** over the cycle period,
  ``(p_k - p_{k-1}) / period``. Noise and quantization steps therefore reach the velocity
  amplified by ``1 / period`` (uniform noise of bound ``a`` gives a triangular velocity noise of
  bound ``2 a / period`` and standard deviation ``a sqrt(2/3) / period``), and the velocity lags
  the true one by half a period. Exact integrator velocities would make every observer look
  quieter than it is on a real arm (README, "The paper's simulation").
* Strain gauge: ``K (theta - q)`` plus uniform noise, clipped to the gauge's full scale (a
  real bridge amplifier saturates there).

A scenario's ``plant:`` section (:mod:`sim_bus.plant_spec`) gives the gauge the errors of a
real one, per joint: ``reading = (1 + gain_error) tau + offset + drift t + noise`` (``t`` the
simulated time, drift in N m per minute), then clipped; and may override the noise bound and
the encoder's resolution. Without it the gauge is exact but for the config's noise.

Noise comes from one seeded :class:`numpy.random.Generator` (``cfg.sim.seed``), so a run is
reproducible draw for draw; a reading allocates nothing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rtdaemon.config import Config
from sim_bus.plant_spec import PlantSpec

__all__ = ["SensorReading", "JointSensors"]


@dataclass(eq=False)
class SensorReading:
    """One cycle's measurements; the arrays are overwritten in place by the next reading.

    Motor-side values are what the drive's frame carries; the link-side ones are the same
    measurements divided by the gear ratio, for the controller and for tests.
    """

    t_s: float
    motor_position_rad: np.ndarray  #: encoder, motor side, noisy and quantized
    motor_velocity_rad_s: np.ndarray  #: encoder difference / period, motor side
    theta_rad: np.ndarray  #: motor_position_rad / gear_ratio (link side)
    thetad_rad_s: np.ndarray  #: motor_velocity_rad_s / gear_ratio (link side)
    joint_torque_nm: np.ndarray  #: strain gauge, noisy, clipped to its range
    gear_ratio: np.ndarray  #: motor radians per link radian


class JointSensors:
    """The arm's encoders and strain gauges, sampled once per cycle with :meth:`sample`."""

    def __init__(
        self,
        *,
        gear_ratio: np.ndarray,
        period_s: float,
        encoder_noise_rad: float = 0.0,
        encoder_counts_per_rev: int = 0,
        torque_noise_nm: float = 0.0,
        torque_range_nm: np.ndarray | None = None,
        seed: int = 1,
        torque_offset_nm: np.ndarray | float = 0.0,
        torque_gain_error: np.ndarray | float = 0.0,
        torque_drift_nm_per_min: np.ndarray | float = 0.0,
    ) -> None:
        self.gear_ratio = np.array(gear_ratio, dtype=float).reshape(-1)
        n = self.gear_ratio.size
        self.n = n
        if not period_s > 0.0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        self.period_s = float(period_s)
        #: uniform noise bound on the motor-side position, per joint (link bound * ratio)
        self.encoder_noise_motor_rad = float(encoder_noise_rad) * self.gear_ratio
        #: motor-side encoder step (0: no quantization)
        self.encoder_step_rad = (
            2.0 * math.pi / encoder_counts_per_rev if encoder_counts_per_rev > 0 else 0.0
        )
        self.torque_noise_nm = float(torque_noise_nm)
        self.torque_range_nm = (
            np.full(n, np.inf)
            if torque_range_nm is None
            else np.array(torque_range_nm, dtype=float).reshape(-1)
        )
        self._encoder_width = 2.0 * self.encoder_noise_motor_rad
        self._torque_width = np.full(n, 2.0 * self.torque_noise_nm)

        def per_joint(v: np.ndarray | float) -> np.ndarray:
            return np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()

        #: gauge errors (see the module docstring)
        self.torque_offset_nm = per_joint(torque_offset_nm)
        self.torque_gain = 1.0 + per_joint(torque_gain_error)
        self.torque_drift_nm_s = per_joint(torque_drift_nm_per_min) / 60.0
        self._gauge_errors = bool(
            self.torque_offset_nm.any()
            or (self.torque_gain != 1.0).any()
            or self.torque_drift_nm_s.any()
        )
        self._bias = np.zeros(n)
        self._rng = np.random.default_rng(seed)
        self._u = np.zeros(n)
        self._pos = np.zeros(n)
        self._prev_pos = np.zeros(n)
        self._have_prev = False
        self._reading = SensorReading(
            t_s=0.0,
            motor_position_rad=self._pos,
            motor_velocity_rad_s=np.zeros(n),
            theta_rad=np.zeros(n),
            thetad_rad_s=np.zeros(n),
            joint_torque_nm=np.zeros(n),
            gear_ratio=self.gear_ratio,
        )

    @classmethod
    def from_config(cls, cfg: Config, plant: PlantSpec | None = None) -> JointSensors:
        """Sensors as ``cfg`` describes them, sampled every ``cfg.cycle.period_s``, with the
        errors of a scenario's ``plant:`` section when given."""
        counts = cfg.sim.encoder_counts_per_rev
        noise = cfg.sim.torque_noise_nm
        errors: dict[str, np.ndarray] = {}
        if plant is not None:
            if plant.encoder is not None and plant.encoder.counts_per_rev is not None:
                counts = plant.encoder.counts_per_rev
            ts = plant.torque_sensor
            if ts is not None:
                if ts.noise_nm is not None:
                    noise = ts.noise_nm
                errors = {
                    "torque_offset_nm": np.asarray(ts.offset_nm, dtype=float),
                    "torque_gain_error": np.asarray(ts.gain_error, dtype=float),
                    "torque_drift_nm_per_min": np.asarray(ts.drift_nm_per_min, dtype=float),
                }
        return cls(
            gear_ratio=cfg.joint_array("gear_ratio"),
            period_s=cfg.cycle.period_s,
            encoder_noise_rad=cfg.sim.encoder_noise_rad,
            encoder_counts_per_rev=counts,
            torque_noise_nm=noise,
            torque_range_nm=cfg.joint_array("torque_sensor_range_nm"),
            seed=cfg.sim.seed,
            **errors,
        )

    def _uniform(self, width: np.ndarray) -> np.ndarray:
        """Uniform noise in [-width/2, width/2] into the shared scratch array."""
        u = self._u
        self._rng.random(out=u)
        np.subtract(u, 0.5, out=u)
        np.multiply(u, width, out=u)
        return u

    def sample(
        self, t_s: float, theta_rad: np.ndarray, joint_torque_nm: np.ndarray
    ) -> SensorReading:
        """Measure the exact link-side motor angle and spring torque, once per cycle.

        Call exactly once per ``period_s``: the velocity is the difference to the previous
        call's encoder reading. The first call after construction or :meth:`reset` reports
        zero velocity (a drive that has just started has no previous reading).
        """
        r = self._reading
        pos = self._pos
        np.copyto(self._prev_pos, pos)
        np.multiply(theta_rad, self.gear_ratio, out=pos)
        if self.encoder_noise_motor_rad.any():
            np.add(pos, self._uniform(self._encoder_width), out=pos)
        if self.encoder_step_rad > 0.0:
            # Noise first, then the count: the encoder's reading jitters between counts.
            np.divide(pos, self.encoder_step_rad, out=pos)
            np.rint(pos, out=pos)
            np.multiply(pos, self.encoder_step_rad, out=pos)
        vel = r.motor_velocity_rad_s
        if self._have_prev:
            np.subtract(pos, self._prev_pos, out=vel)
            np.divide(vel, self.period_s, out=vel)
        else:
            vel[:] = 0.0
            self._have_prev = True
        np.divide(pos, self.gear_ratio, out=r.theta_rad)
        np.divide(vel, self.gear_ratio, out=r.thetad_rad_s)
        tau = r.joint_torque_nm
        if self.torque_noise_nm > 0.0:
            np.add(joint_torque_nm, self._uniform(self._torque_width), out=tau)
        else:
            np.copyto(tau, joint_torque_nm)
        if self._gauge_errors:
            # gain on the true torque (the noise is the amplifier's, after the bridge: its
            # scale error is the noise's too, a second-order difference), then the offset
            # with its drift at this time
            np.multiply(tau, self.torque_gain, out=tau)
            np.multiply(self.torque_drift_nm_s, float(t_s), out=self._bias)
            np.add(self._bias, self.torque_offset_nm, out=self._bias)
            np.add(tau, self._bias, out=tau)
        np.clip(tau, -self.torque_range_nm, self.torque_range_nm, out=tau)
        r.t_s = float(t_s)
        return r

    def reset(self) -> None:
        """Forget the previous encoder reading (the next velocity is zero); keeps the RNG."""
        self._have_prev = False
