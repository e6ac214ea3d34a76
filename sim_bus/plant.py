"""The flexible-joint arm the simulated drives move: eq. (1) and (2) of the paper together.

Link side (eq. 1), rigid body from Pinocchio::

    M(q) q'' + C(q, q') q' + g(q) = tau + tau_ext

Actuator (eq. 2), one elastic joint per link, all values reflected to the link side::

    B theta'' + D theta' + tau = tau_m - tau_f,     tau = K (theta - q)

Friction is motor-side (before the strain gauge, so an observer that trusts the gauge never
sees it): ``tau_f = F_c tanh(theta' / eps) + F_v theta'``. The Coulomb part is smoothed because
``sign(theta')`` flips every sub-step around standstill and a fixed-step integrator then chatters
(the derivative is discontinuous, RK4 loses its order and can limit-cycle). With
:data:`COULOMB_SMOOTHING_RAD_S` = 1e-3 rad/s (link side, 0.1 rad/s at a 1:100 motor) the friction
reaches 76 % of ``F_c`` at 1 mrad/s and 99.9 % at 4 mrad/s; the stiffness it adds,
``F_c / (eps B)``, is at most ~2000 1/s for the configs here, far inside RK4's real-axis
stability bound (2.78 / h). What the smoothing loses is stiction: a joint at rest under a
torque below ``F_c`` creeps slowly instead of sticking. The controller's integrator holds it.

A "true robot" (:mod:`sim_bus.true_arm`) may add **link-side** friction
(:class:`LinkFriction`: after the gauge, so the observers see it), with a load-dependent part
growing with ``|K (theta - q)|``; it is evaluated at every RK stage from the stage's state.

Integration is classical RK4 at a fixed sub-step. The stiff part of the system is the spring K
between motor and link; the fastest modes (see ``tests/sim_bus/test_plant.py``) are the light
wrist links against their springs: ~530 rad/s for planar2 and ~4100-5400 rad/s for dcra7
(j7, with j5 where its axis lines up with j7). RK4 is stable to ``omega h < 2.83``; the sub-step
is chosen for accuracy far inside that (planar2 1e-4 s: omega h = 0.05; dcra7 5e-5 s:
omega h = 0.27). An implicit or symplectic scheme would allow longer steps, but the plant is
nonlinear through M(q), friction and the contact callback, and RK4 evaluates the callback at
every stage state, which the stiff spring-damper contacts need.

Speed, as Pinocchio's examples do it: the model and its Data are built once, the state is one
flat array ``x = [q, qd, theta, thetad]`` with views for each part, the linear part of the
derivative (``qd``, ``thetad``, the spring torque and the motor's linear terms) is one
preallocated ``4n x 4n`` matrix times ``x``, and only ``pin.aba`` runs per stage on top.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from rtdaemon.config import Config
from rtdaemon.core.dynamics import DynamicsError, model_from_config

__all__ = ["COULOMB_SMOOTHING_RAD_S", "ExternalTorqueFn", "FlexibleJointPlant", "LinkFriction"]

#: Velocity scale eps of the smoothed Coulomb friction ``F_c tanh(theta' / eps)``, link side.
COULOMB_SMOOTHING_RAD_S = 1e-3

#: ``tau_ext_fn(t_s, q, qd) -> tau_ext_nm``, called at every RK stage with the stage's time and
#: link state. ``q`` and ``qd`` are views into the integrator's buffers, valid during the call
#: only: read them, do not keep or modify them. Must return an array of n joint torques (N m).
ExternalTorqueFn = Callable[[float, np.ndarray, np.ndarray], np.ndarray]


@dataclass(frozen=True)
class LinkFriction:
    """Link-side joint friction, after the strain gauge (output bearing, seals, cable harness),
    per joint::

        tau_f = (Fc + Fs exp(-(qd / vs)^2) + mu |tau|) tanh(qd / eps) + Fv qd

    with ``tau = K (theta - q)`` the joint (gauge) torque and eps = :data:`COULOMB_SMOOTHING_RAD_S`
    (smoothed for the same reason as the motor-side Coulomb term). It opposes the link's motion:
    the link side of eq. (1) is driven by ``tau - tau_f``. The gauge measures ``tau``, so an
    observer trusting it sees ``-tau_f`` as an external torque: this is the friction it cannot
    tell from a contact.
    """

    coulomb_nm: np.ndarray
    viscous_nms_rad: np.ndarray
    stribeck_nm: np.ndarray
    stribeck_velocity_rad_s: np.ndarray
    load_coefficient: np.ndarray

    def torque_nm(self, qd: np.ndarray, joint_torque_nm: np.ndarray) -> np.ndarray:
        """``tau_f`` (a new array; tests and ground truth, not the integrator's path)."""
        qd = np.asarray(qd, dtype=float)
        level = (
            self.coulomb_nm
            + self.stribeck_nm * np.exp(-((qd / self.stribeck_velocity_rad_s) ** 2))
            + self.load_coefficient * np.abs(joint_torque_nm)
        )
        return level * np.tanh(qd / COULOMB_SMOOTHING_RAD_S) + self.viscous_nms_rad * qd


class FlexibleJointPlant:
    """An n-joint elastic-joint arm integrated with fixed-sub-step RK4.

    State (link side, SI): ``t_s``, ``q``, ``qd``, ``theta``, ``thetad``, views into one array
    that :meth:`advance` updates in place (keep references if you like; copy to record).
    ``tau_m_nm`` is held constant over each :meth:`advance` call, as a drive holds its current
    command between two bus cycles (zero-order hold). The parameters (K, B, D, friction) are
    baked into the integrator at construction and exposed read-only.
    """

    def __init__(
        self,
        model: pin.Model,
        *,
        stiffness_nm_rad: np.ndarray,
        motor_inertia_kgm2: np.ndarray,
        motor_damping_nms_rad: np.ndarray,
        coulomb_friction_nm: np.ndarray | None = None,
        viscous_friction_nms_rad: np.ndarray | None = None,
        substep_s: float = 1e-4,
        link_friction: LinkFriction | None = None,
    ) -> None:
        if model.nq != model.nv:
            raise DynamicsError(
                f"model has nq={model.nq} != nv={model.nv}: only revolute and "
                "prismatic joints are supported"
            )
        n = model.nv
        self.n = n
        self.model = model
        self.data = model.createData()
        self.substep_s = float(substep_s)
        if not self.substep_s > 0.0:
            raise ValueError(f"substep_s must be > 0, got {substep_s}")

        def per_joint(v: np.ndarray | None, what: str) -> np.ndarray:
            a = np.zeros(n) if v is None else np.array(v, dtype=float).reshape(-1)
            if a.shape != (n,):
                raise ValueError(f"{what}: need {n} values, got {a.shape}")
            return a

        self.K = per_joint(stiffness_nm_rad, "stiffness_nm_rad")
        self.B = per_joint(motor_inertia_kgm2, "motor_inertia_kgm2")
        self.D = per_joint(motor_damping_nms_rad, "motor_damping_nms_rad")
        self.Fc = per_joint(coulomb_friction_nm, "coulomb_friction_nm")
        self.Fv = per_joint(viscous_friction_nms_rad, "viscous_friction_nms_rad")
        if np.any(self.K <= 0) or np.any(self.B <= 0):
            raise ValueError("stiffness and motor inertia must be > 0")
        for a in (self.K, self.B, self.D, self.Fc, self.Fv):
            a.flags.writeable = False
        self._has_coulomb = bool(np.any(self.Fc != 0.0))
        self._fc_over_b = self.Fc / self.B
        #: link-side friction (after the gauge), or None (the config's exact arm has none)
        self.link_friction = link_friction
        lf = link_friction
        if lf is not None:
            lf = LinkFriction(
                *(
                    per_joint(getattr(lf, f.name), f"link_friction.{f.name}")
                    for f in dataclasses.fields(LinkFriction)
                )
            )
            if np.any(lf.stribeck_velocity_rad_s <= 0):
                raise ValueError("link_friction.stribeck_velocity_rad_s must be > 0")
            self.link_friction = lf
        self._link_fc = None if lf is None else lf.coulomb_nm
        self._link_fs = None if lf is None or not np.any(lf.stribeck_nm) else lf.stribeck_nm
        self._link_mu = (
            None if lf is None or not np.any(lf.load_coefficient) else lf.load_coefficient
        )
        self._link_f_out = np.zeros(n)

        # State x = [q, qd, theta, thetad, 1]; the public arrays are views of it. The trailing
        # constant 1 lets the matrix product below add the held input tau_m / B for free.
        m = 4 * n + 1
        self._x = np.zeros(m)
        self._x[-1] = 1.0
        s = [slice(i * n, (i + 1) * n) for i in range(5)]
        self.q, self.qd, self.theta, self.thetad = (self._x[si] for si in s[:4])
        self.t_s = 0.0

        # Linear part of the slope, k = A x: q' = qd, theta' = thetad,
        # theta'' = (K q - K theta - (D + F_v) thetad + tau_m) / B, (1)' = 0. The q'' rows get the
        # spring torque K (theta - q) instead, which aba turns into q'' in place; n extra rows
        # past the slope hold thetad / eps, the argument of the friction's tanh.
        # With link friction, 4 n more scratch rows: qd / eps (the link tanh's argument),
        # qd / vs and -qd / vs (their product is the Stribeck exponent) and mu K (theta - q)
        # (its load term, |.| taken per stage); its viscous part is linear and goes straight
        # into the q'' rows. Each row saves a numpy call per stage (they dominate the cost).
        rows = 5 * n + 1 + (4 * n if lf is not None else 0)
        A = np.zeros((rows, m))
        i = np.arange(n)
        A[s[0], s[1]] = np.eye(n)
        A[s[2], s[3]] = np.eye(n)
        A[i + n, i] = -self.K
        A[i + n, i + 2 * n] = self.K
        A[i + 3 * n, i] = self.K / self.B
        A[i + 3 * n, i + 2 * n] = -self.K / self.B
        A[i + 3 * n, i + 3 * n] = -(self.D + self.Fv) / self.B
        A[i + 4 * n + 1, i + 3 * n] = 1.0 / COULOMB_SMOOTHING_RAD_S
        if lf is not None:
            A[i + n, i + n] = -lf.viscous_nms_rad
            A[i + 5 * n + 1, i + n] = 1.0 / COULOMB_SMOOTHING_RAD_S
            A[i + 6 * n + 1, i + n] = 1.0 / lf.stribeck_velocity_rad_s
            A[i + 7 * n + 1, i + n] = -1.0 / lf.stribeck_velocity_rad_s
            A[i + 8 * n + 1, i] = -self.K * lf.load_coefficient
            A[i + 8 * n + 1, i + 2 * n] = self.K * lf.load_coefficient
        self._A = A
        self._A_input = A[s[3], 4 * n]  # column of the constant: tau_m / B, set per advance

        # RK4 work arrays, allocated once: the stage state, the four slopes and their views.
        xs = np.zeros(m)
        self._xs = xs
        self._k = np.zeros((4, rows))
        self._w = np.zeros(4)
        self._dx = np.zeros(m)
        self._tau_link = np.zeros(n)
        link_x = (self._x, self.q, self.qd)
        link_xs = (xs, xs[s[0]], xs[s[1]])
        # Per stage: where its state is, and its slope's parts (whole, the slope proper,
        # q'' rows, theta'' rows, tanh scratch).
        self._stages = tuple(
            (link_x if j == 0 else link_xs)
            + (
                k,
                k[:m],
                k[s[1]],
                k[s[3]],
                k[4 * n + 1 : 5 * n + 1],
                k[5 * n + 1 : 6 * n + 1],
                k[6 * n + 1 : 7 * n + 1],
                k[7 * n + 1 : 8 * n + 1],
                k[8 * n + 1 : 9 * n + 1],
            )
            for j, k in enumerate(self._k)
        )

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        q0: np.ndarray | None = None,
        *,
        model: pin.Model | None = None,
        link_friction: LinkFriction | None = None,
    ) -> FlexibleJointPlant:
        """The config's arm, at rest in static equilibrium at ``q0`` (default: all zeros).

        ``model`` replaces the config's URDF model (a "true robot" that differs from the
        daemon's, :mod:`sim_bus.true_arm`); ``link_friction`` adds friction after the gauge.
        Equilibrium means ``theta = q0 + K^-1 g(q0)``: the springs already carry gravity, so a
        motor torque of :meth:`gravity_nm` ``(q0)`` holds the arm still from t = 0.
        """
        plant = cls(
            model_from_config(cfg) if model is None else model,
            stiffness_nm_rad=cfg.joint_array("stiffness_nm_rad"),
            motor_inertia_kgm2=cfg.joint_array("motor_inertia_kgm2"),
            motor_damping_nms_rad=cfg.joint_array("motor_damping_nms_rad"),
            coulomb_friction_nm=cfg.joint_array("coulomb_friction_nm"),
            viscous_friction_nms_rad=cfg.joint_array("viscous_friction_nms_rad"),
            substep_s=cfg.sim.substep_s,
            link_friction=link_friction,
        )
        plant.reset_to_equilibrium(np.zeros(plant.n) if q0 is None else q0)
        return plant

    # ------------------------------------------------------------------ state

    def reset_to_equilibrium(self, q0: np.ndarray, t_s: float = 0.0) -> None:
        """Put the arm at rest at ``q0`` with the springs deflected by gravity."""
        q0 = np.asarray(q0, dtype=float)
        self.q[:] = q0
        self.qd[:] = 0.0
        self.theta[:] = q0 + self.gravity_nm(q0) / self.K
        self.thetad[:] = 0.0
        self.t_s = float(t_s)

    def set_state(
        self,
        q: np.ndarray,
        qd: np.ndarray,
        theta: np.ndarray,
        thetad: np.ndarray,
        t_s: float | None = None,
    ) -> None:
        """Overwrite the state (tests, scenario starts)."""
        self.q[:] = q
        self.qd[:] = qd
        self.theta[:] = theta
        self.thetad[:] = thetad
        if t_s is not None:
            self.t_s = float(t_s)

    @property
    def joint_torque_nm(self) -> np.ndarray:
        """What an ideal strain gauge reads: ``K (theta - q)`` (a new array)."""
        return self.K * (self.theta - self.q)

    def gravity_nm(self, q: np.ndarray) -> np.ndarray:
        """g(q), link side (a new array): the motor torque that holds the arm at rest at q."""
        return pin.computeGeneralizedGravity(
            self.model, self.data, np.asarray(q, dtype=float)
        ).copy()

    def energy_j(self) -> float:
        """Total mechanical energy: link kinetic + rotor kinetic + spring + gravity potential.

        ``1/2 qd' M qd + 1/2 sum B thetad^2 + 1/2 sum K (theta - q)^2 + U_grav(q)``; it is
        conserved when D, friction, tau_m and tau_ext are zero, and otherwise changes by the
        work they do. The gravity potential's zero is Pinocchio's (the base frame origin).
        """
        m, d = self.model, self.data
        kin = pin.computeKineticEnergy(m, d, self.q, self.qd)
        pot = pin.computePotentialEnergy(m, d, self.q)
        rotor = 0.5 * float(np.dot(self.B, self.thetad * self.thetad))
        dq = self.theta - self.q
        spring = 0.5 * float(np.dot(self.K, dq * dq))
        return float(kin) + float(pot) + rotor + spring

    # ------------------------------------------------------------------ integration

    def advance(
        self, tau_m_nm: np.ndarray, duration_s: float, tau_ext_fn: ExternalTorqueFn | None = None
    ) -> None:
        """Integrate ``duration_s`` with the motor torque held at ``tau_m_nm``.

        The duration is cut into whole sub-steps of at most :attr:`substep_s` (equal length,
        so a cycle period that is not a multiple of the sub-step is still hit exactly).
        ``tau_ext_fn`` (or ``None`` for no contact) is evaluated at every RK stage.
        """
        if duration_s <= 0.0:
            if duration_s == 0.0:
                return
            raise ValueError(f"duration_s must be >= 0, got {duration_s}")
        steps = max(1, int(np.ceil(duration_s / self.substep_s - 1e-9)))
        h = duration_s / steps
        np.divide(tau_m_nm, self.B, out=self._A_input)
        self._w[:] = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
        # One sub-step: stage j's slope at (t + c_j h, x + a_j h k_{j-1}); written out flat
        # rather than as a method per stage because Python call overhead is a sizeable part of
        # a 7-joint sub-step.
        x, xs, dx, w = self._x, self._xs, self._dx, self._w
        A, model, data, tau_link = self._A, self.model, self.data, self._tau_link
        fc_over_b = self._fc_over_b
        coulomb = self._has_coulomb
        link_fc, link_fs, link_mu = self._link_fc, self._link_fs, self._link_mu
        k_all = self._k[:, : x.shape[0]]
        half_h = 0.5 * h
        plan = tuple(
            zip(self._stages, (0.0, half_h, half_h, h), (half_h, half_h, h, 0.0), strict=True)
        )
        t0 = self.t_s
        for i in range(steps):
            t = t0 + i * h
            for (
                x_in,
                q,
                qd,
                k,
                k_slope,
                k_qdd,
                k_thdd,
                k_scr,
                l_tanh,
                l_str,
                l_nstr,
                l_tau,
            ), c, a_next in plan:
                np.dot(A, x_in, out=k)  # k_qdd now holds the spring torque K (theta - q)
                if coulomb:
                    np.tanh(k_scr, out=k_scr)
                    np.multiply(k_scr, fc_over_b, out=k_scr)
                    np.subtract(k_thdd, k_scr, out=k_thdd)
                if link_fc is not None:
                    # k_qdd is K (theta - q) - Fv qd here; subtract the nonlinear rest of tau_f
                    # (in place in the scratch rows: l_str becomes the friction level).
                    if link_fs is not None:
                        np.multiply(l_str, l_nstr, out=l_str)  # -(qd / vs)^2
                        np.exp(l_str, out=l_str)
                        np.multiply(l_str, link_fs, out=l_str)
                        np.add(l_str, link_fc, out=l_str)
                    else:
                        np.copyto(l_str, link_fc)
                    if link_mu is not None:
                        np.abs(l_tau, out=l_tau)  # mu |K (theta - q)|
                        np.add(l_str, l_tau, out=l_str)
                    np.tanh(l_tanh, out=l_tanh)
                    np.multiply(l_str, l_tanh, out=l_str)
                    np.subtract(k_qdd, l_str, out=k_qdd)
                if tau_ext_fn is None:
                    k_qdd[:] = pin.aba(model, data, q, qd, k_qdd)
                else:
                    np.add(k_qdd, tau_ext_fn(t + c, q, qd), out=tau_link)
                    k_qdd[:] = pin.aba(model, data, q, qd, tau_link)
                if a_next:
                    np.multiply(k_slope, a_next, out=xs)
                    np.add(xs, x, out=xs)
            np.dot(w, k_all, out=dx)
            np.add(x, dx, out=x)
        self.t_s = t0 + steps * h

    def link_friction_nm(self) -> np.ndarray:
        """The link-side friction torque ``tau_f`` at the current state (zeros without link
        friction); overwritten in place by the next call."""
        out = self._link_f_out
        if self.link_friction is None:
            return out
        np.copyto(out, self.link_friction.torque_nm(self.qd, self.joint_torque_nm))
        return out
