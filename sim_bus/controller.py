"""The drives' position controller: joint PID on the motor side with gravity compensation.

Like a real elastic-joint drive it sees only its own motor encoder (``theta``, and ``thetad``
differenced from it, both scaled to the link side by the gear ratio), never the link angle::

    theta_d = q_d + K^-1 g(q_d)                # where the motor must be for the link at q_d
    tau_m   = g(q_d) + Kp (theta_d - theta) + Ki int(theta_d - theta) dt + Kd (qd_d - thetad)

``theta_d`` includes the spring's static deflection under gravity, so at rest the link settles
on ``q_d`` with a zero integrator; ``thetad_d`` is taken as ``qd_d`` (the deflection's rate,
``K^-1 dg/dq qd_d``, is below 0.2 % of ``qd_d`` for the configs here). Feedback on the motor
side only is collocated: a PD on it cannot destabilize the spring modes, whatever the gains.

The output saturates at each joint's ``peak_torque_nm``. Anti-windup by conditional
integration: the integrator stops while the output is saturated and the error would drive it
further into saturation, and while the error is outside :data:`INTEGRAL_BAND_RAD` (integral
separation: with exact gravity compensation the PD alone settles a step without overshoot, and
an integrator charged during the step's transient is what overshoots); its contribution is
clamped to +/- peak torque.

:meth:`PidGravityController.brake` is how a drive obeys a STOP frame (IEC 60204-1 stop
categories, as far as a plant without mechanical brakes can show them):

* category 1 (and 2): controlled stop. From the measured motor state at the moment of the stop,
  each joint's reference velocity ramps to zero at ``brake_decel_rad_s2`` (default
  :data:`BRAKE_DECEL_RAD_S2` = 10 rad/s^2, 573 deg/s^2, twice the paper's 280 deg/s^2 working
  acceleration: 60 deg/s stops in 0.1 s over 5 deg), then the reached position is held. On a
  real arm category 1 would then remove power and close the brakes, category 2 keeps the servo
  on; the plant has no brakes, so both hold by servo here.
* category 0: immediate stop; the reference freezes at the measured position and the drive
  brakes at whatever torque the saturation allows (what closing a brake at speed would do).

The brake latches: :meth:`reset` (a new run) is the only way back to following references.

:meth:`PidGravityController.release` is what follows a stop once the arm holds, when the STOP
asked for it (``drivers.tables.StopRelease``; a clamp's release, so the trapped body is freed):

* ``back_off``: the held reference moves by a given link-side offset ``delta_q`` (the node
  computes it, see :mod:`sim_bus.node`) along a cosine profile over ``duration_s``, then holds
  there;
* ``float``: gravity-compensated, torque-free: ``tau_m = g(theta) - kd_f thetad`` with
  ``kd_f`` = :data:`FLOAT_DAMPING_FRACTION` of the position loop's damping (a little damping so
  the freed arm does not swing; none of the position loop's stiffness), so the body's force
  pushes the arm away and nothing pushes back but the arm's inertia and that damping.

A release, like the brake, is taken once (the first wins) and latches.
"""

from __future__ import annotations

import enum

import numpy as np
import pinocchio as pin

from rtdaemon.config import Config
from rtdaemon.core.dynamics import model_from_config
from rtdaemon.core.payload import Payload

__all__ = [
    "BRAKE_DECEL_RAD_S2",
    "FLOAT_DAMPING_FRACTION",
    "INTEGRAL_BAND_RAD",
    "ControlMode",
    "PidGravityController",
]

#: Default controlled-stop deceleration of every joint, link side.
BRAKE_DECEL_RAD_S2 = 10.0

#: The integrator runs only while |theta_d - theta| is below this (link side, rad): its job is
#: the small residual offsets (friction, payload error), not the transient of a step, where it
#: would wind up and overshoot.
INTEGRAL_BAND_RAD = 0.01

#: Floating (a release): the motor-side damping kept, as a fraction of the position loop's kd.
FLOAT_DAMPING_FRACTION = 0.1


class ControlMode(enum.Enum):
    FOLLOW = "follow"  #: tracking the caller's reference
    BRAKING = "braking"  #: category 1/2 ramp to standstill
    HOLDING = "holding"  #: stopped, holding the stop position
    RELEASING = "releasing"  #: after a stop: backing off to an offset position, then holding
    FLOATING = "floating"  #: after a stop: gravity-compensated, torque-free


class PidGravityController:
    """Motor-side PID + gravity compensation for n elastic joints; call :meth:`update` per cycle."""

    def __init__(
        self,
        model: pin.Model,
        *,
        stiffness_nm_rad: np.ndarray,
        kp_nm_rad: np.ndarray,
        ki_nm_rad_s: np.ndarray,
        kd_nms_rad: np.ndarray,
        peak_torque_nm: np.ndarray,
        brake_decel_rad_s2: float | np.ndarray = BRAKE_DECEL_RAD_S2,
        integral_band_rad: float | np.ndarray = INTEGRAL_BAND_RAD,
    ) -> None:
        self.model = model
        self.data = model.createData()
        n = model.nv
        self.n = n

        def per_joint(v: float | np.ndarray) -> np.ndarray:
            return np.broadcast_to(np.asarray(v, dtype=float), (n,)).copy()

        self.K = per_joint(stiffness_nm_rad)
        self.kp = per_joint(kp_nm_rad)
        self.ki = per_joint(ki_nm_rad_s)
        self.kd = per_joint(kd_nms_rad)
        self.peak_torque_nm = per_joint(peak_torque_nm)
        self.brake_decel_rad_s2 = per_joint(brake_decel_rad_s2)
        self.integral_band_rad = per_joint(integral_band_rad)
        if np.any(self.brake_decel_rad_s2 <= 0):
            raise ValueError("brake_decel_rad_s2 must be > 0")
        self._integral = np.zeros(n)  # int(theta_d - theta) dt, rad s
        self._tau_m = np.zeros(n)
        self.saturated = np.zeros(n, dtype=bool)  #: joints at their torque limit last update
        self.mode = ControlMode.FOLLOW
        self._pending_category: int | None = None
        self._brake_q0 = np.zeros(n)
        self._brake_v0 = np.zeros(n)
        self._brake_elapsed_s = 0.0
        self._q_ref = np.zeros(n)
        self._qd_ref = np.zeros(n)
        self._release_pending: tuple[str, np.ndarray, float] | None = None
        self._release_taken = False
        self._release_q0 = np.zeros(n)
        self._release_dq = np.zeros(n)
        self._release_duration_s = 0.0
        self._release_elapsed_s = 0.0
        #: plant-time bookkeeping for the truth: when the release began (None: not yet)
        self.release_started = False

    @classmethod
    def from_config(
        cls, cfg: Config, brake_decel_rad_s2: float | np.ndarray = BRAKE_DECEL_RAD_S2
    ) -> PidGravityController:
        # The point mass robot.payload_kg only, as the drives have always compensated it.
        model = model_from_config(cfg, payload=Payload(cfg.robot.payload_kg))
        return cls(
            model,
            stiffness_nm_rad=cfg.joint_array("stiffness_nm_rad"),
            kp_nm_rad=np.asarray(cfg.sim.kp_nm_rad, dtype=float),
            ki_nm_rad_s=np.asarray(cfg.sim.ki_nm_rad_s, dtype=float),
            kd_nms_rad=np.asarray(cfg.sim.kd_nms_rad, dtype=float),
            peak_torque_nm=cfg.joint_array("peak_torque_nm"),
            brake_decel_rad_s2=brake_decel_rad_s2,
        )

    def reset(self) -> None:
        """Clear the integrator and any brake: follow references again."""
        self._integral[:] = 0.0
        self.mode = ControlMode.FOLLOW
        self._pending_category = None
        self._release_pending = None
        self._release_taken = False
        self.release_started = False

    def brake(self, category: int = 1) -> None:
        """Stop: category 1 or 2 is a controlled ramp to standstill, 0 an immediate hold.

        Takes effect at the next :meth:`update`, from the state measured there. Repeated calls
        while braking or holding change nothing (the first stop wins, as on a drive).
        """
        if category not in (0, 1, 2):
            raise ValueError(f"stop category must be 0, 1 or 2, got {category!r}")
        if self.mode is ControlMode.FOLLOW and self._pending_category is None:
            self._pending_category = category

    def release(
        self, mode: str, delta_q_rad: np.ndarray | None = None, duration_s: float = 0.2
    ) -> None:
        """After a stop: ``back_off`` by ``delta_q_rad`` over ``duration_s``, or ``float``.

        Taken once the arm holds (a stop still braking finishes first); the first request wins.
        """
        if mode not in ("back_off", "float"):
            raise ValueError(f"release must be back_off or float, got {mode!r}")
        if mode == "back_off" and (delta_q_rad is None or not duration_s > 0):
            raise ValueError("back_off needs delta_q_rad and a duration > 0")
        if self._release_taken or self._release_pending is not None:
            return
        dq = np.zeros(self.n) if delta_q_rad is None else np.asarray(delta_q_rad, float).copy()
        self._release_pending = (mode, dq, float(duration_s))

    @property
    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """The link reference ``(q_d, qd_d)`` used in the last update (copies)."""
        return self._q_ref.copy(), self._qd_ref.copy()

    def update(
        self,
        q_d_rad: np.ndarray,
        qd_d_rad_s: np.ndarray,
        theta_rad: np.ndarray,
        thetad_rad_s: np.ndarray,
        dt_s: float,
    ) -> np.ndarray:
        """Motor torque command for this cycle (link side, N m; overwritten next call).

        ``theta_rad`` and ``thetad_rad_s`` are the measured motor angle and velocity scaled to
        the link side; ``dt_s`` is the time since the previous update (the cycle period).
        While braking or holding, ``q_d_rad`` and ``qd_d_rad_s`` are ignored.
        """
        q_ref, qd_ref = self._q_ref, self._qd_ref
        if self._pending_category is not None:
            self._start_brake(self._pending_category, theta_rad, thetad_rad_s)
            self._pending_category = None
        if self._release_pending is not None and self.mode is ControlMode.HOLDING:
            self._start_release()
        if self.mode is ControlMode.FLOATING:
            return self._float(theta_rad, thetad_rad_s)
        if self.mode is ControlMode.FOLLOW:
            np.copyto(q_ref, q_d_rad)
            np.copyto(qd_ref, qd_d_rad_s)
        elif self.mode is ControlMode.RELEASING:
            self._release_reference(dt_s)
        else:
            self._brake_reference(dt_s)

        g = pin.computeGeneralizedGravity(self.model, self.data, q_ref)
        err = q_ref + g / self.K - theta_rad  # theta_d - theta
        raw = g + self.kp * err + self.ki * self._integral + self.kd * (qd_ref - thetad_rad_s)
        peak = self.peak_torque_nm
        tau = self._tau_m
        np.clip(raw, -peak, peak, out=tau)
        self.saturated[:] = raw != tau
        # Conditional integration: no integrating into the limit the output is already at, nor
        # during a large transient (integral separation).
        winding = (self.saturated & (np.sign(err) == np.sign(raw))) | (
            np.abs(err) > self.integral_band_rad
        )
        self._integral += np.where(winding, 0.0, err * dt_s)
        limit = np.divide(peak, self.ki, out=np.full(self.n, np.inf), where=self.ki > 0)
        np.clip(self._integral, -limit, limit, out=self._integral)
        return tau

    # ------------------------------------------------------------------ stop reaction

    def _start_brake(self, category: int, theta_rad: np.ndarray, thetad_rad_s: np.ndarray) -> None:
        # The link position the measured motor angle corresponds to, removing the static
        # deflection the reference space does not contain.
        g = pin.computeGeneralizedGravity(self.model, self.data, self._q_ref)
        self._brake_q0[:] = theta_rad - g / self.K
        self._brake_v0[:] = 0.0 if category == 0 else thetad_rad_s
        self._brake_elapsed_s = 0.0
        self.mode = ControlMode.HOLDING if category == 0 else ControlMode.BRAKING

    def _start_release(self) -> None:
        assert self._release_pending is not None
        mode, dq, duration = self._release_pending
        self._release_pending = None
        self._release_taken = True
        self.release_started = True
        self._integral[:] = 0.0  # the hold's integrator would fight the new position
        if mode == "float":
            self.mode = ControlMode.FLOATING
            return
        np.copyto(self._release_q0, self._q_ref)
        np.copyto(self._release_dq, dq)
        self._release_duration_s = duration
        self._release_elapsed_s = 0.0
        self.mode = ControlMode.RELEASING

    def _release_reference(self, dt_s: float) -> None:
        # Cosine profile: zero velocity at both ends, peak pi/2 x the mean.
        self._release_elapsed_s += dt_s
        s = min(self._release_elapsed_s / self._release_duration_s, 1.0)
        shape = 0.5 * (1.0 - np.cos(np.pi * s))
        rate = 0.0 if s >= 1.0 else 0.5 * np.pi * np.sin(np.pi * s) / self._release_duration_s
        np.multiply(self._release_dq, shape, out=self._q_ref)
        self._q_ref += self._release_q0
        np.multiply(self._release_dq, rate, out=self._qd_ref)
        if s >= 1.0:
            self.mode = ControlMode.HOLDING  # hold the backed-off position
            self._brake_v0[:] = 0.0
            np.copyto(self._brake_q0, self._q_ref)
            self._brake_elapsed_s = 0.0

    def _float(self, theta_rad: np.ndarray, thetad_rad_s: np.ndarray) -> np.ndarray:
        g = pin.computeGeneralizedGravity(self.model, self.data, theta_rad)
        np.copyto(self._q_ref, theta_rad)
        self._qd_ref[:] = 0.0
        raw = g - FLOAT_DAMPING_FRACTION * self.kd * thetad_rad_s
        np.clip(raw, -self.peak_torque_nm, self.peak_torque_nm, out=self._tau_m)
        self.saturated[:] = raw != self._tau_m
        return self._tau_m

    def _brake_reference(self, dt_s: float) -> None:
        self._brake_elapsed_s += dt_s
        t = self._brake_elapsed_s
        v0, a = self._brake_v0, self.brake_decel_rad_s2
        t_stop = np.abs(v0) / a
        tt = np.minimum(t, t_stop)
        self._qd_ref[:] = np.where(t < t_stop, v0 - np.sign(v0) * a * tt, 0.0)
        self._q_ref[:] = self._brake_q0 + v0 * tt - 0.5 * np.sign(v0) * a * tt**2
        if self.mode is ControlMode.BRAKING and np.all(t >= t_stop):
            self.mode = ControlMode.HOLDING
