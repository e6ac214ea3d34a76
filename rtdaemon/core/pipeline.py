"""The residual pipeline: link state in, detection level out — the one chain the loop and the
offline tools (calibration, benchmarks) run.

Per cycle, :meth:`ResidualPipeline.step` with the link state and the measured joint torque:

1. the rigid-body terms (:class:`rtdaemon.core.dynamics.RigidBodyModel`: ``p``, ``tau_p``);
2. friction compensation (:mod:`rtdaemon.core.friction`): the modelled link-side friction is
   subtracted from ``tau_p`` (and ``tau_a``), so the residual estimates ``tau_ext`` alone
   rather than ``tau_ext - tau_f``;
3. the observers (:mod:`rtdaemon.core.observers`: the primary, whose residual is judged, and
   an optional shadow for the audit);
4. the levels in force (:mod:`rtdaemon.core.thresholds`: collision and contact, following
   ``qd`` and the filtered ``qdd``);
5. the decision (:class:`rtdaemon.core.detect.Detector`): 0 none, 1 contact, 2 collision.

A cycle without a complete measurement is :meth:`ResidualPipeline.step_missing`: the level is
0 (no decision on data nobody measured) and, with ``gap_policy="predict"`` (the default), the
observers carry their state one period (:meth:`rtdaemon.core.observers.Observer.predict`) so
the next measured cycle shows no residual step; ``"hold"`` keeps the state as it was (the
behaviour before the prediction existed, kept for comparison). Which one is better is
measured in ``tests/rtdaemon/test_pipeline.py`` on the simulated arm.

A model change (a payload) goes through :meth:`ResidualPipeline.set_payload` or
:meth:`ResidualPipeline.change_model`: the observers' momentum states are moved by the change
of ``M qd`` at the last measured state (the momentum the model computes jumps with the model,
the arm's does not), so the change itself leaves no residual step. The last prediction's
``tau_p`` is left as the old model computed it: the torque measured then was the old arm's.

The estimator of the link state (:class:`rtdaemon.core.joint_state.LinkStateEstimator`) is not
part of the pipeline: it is the decode side, fed by the frame collector.

Every output is an array allocated once and overwritten in place; a step allocates nothing.

Two implementations of a step, the same state (``kernels``, the config's ``cycle.kernels``,
chosen by :func:`rtdaemon.kernels.load_kernel`; :attr:`ResidualPipeline.kernel_path` says which
runs): the Python reference above, and the compiled kernel
(``rtdaemon.core._residual_kernel.ResidualKernel``): the three Pinocchio calls stay here, and one
C call does everything after them (the products with ``M`` and ``C^T``, friction, the
observers, the levels, the decision) on the very arrays the reference reads and writes, so
every other method (``step_missing``, ``reset``, ``change_model``) works unchanged on either,
and the paths mix: a step with an observer not yet started (the first after a reset, which
seeds its state) runs the reference, the next ones the kernel. The kernel covers GM and MESO
(their inputs are ``p`` and ``tau_p``); ESO and RESO (``M^-1``) run the reference. The
kernel's results are the reference's up to the last bits of its sums and of ``exp``/``tanh``
(libm's, not numpy's): ``tests/rtdaemon/test_residual_kernel.py`` says where and bounds it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

import numpy as np

from rtdaemon.config import Config
from rtdaemon.core.detect import Detector
from rtdaemon.core.dynamics import RigidBodyModel, Terms
from rtdaemon.core.friction import FrictionModel
from rtdaemon.core.observers import GM, MESO, Observer, make_observer
from rtdaemon.core.thresholds import StateThresholds
from rtdaemon.kernels import describe, load_kernel

__all__ = ["ResidualPipeline", "GAP_POLICIES", "LEVEL_NONE", "LEVEL_CONTACT", "LEVEL_COLLISION"]

LEVEL_NONE = 0
LEVEL_CONTACT = 1
LEVEL_COLLISION = 2

#: what a cycle without a measurement does to the observers
GAP_POLICIES = ("predict", "hold")

#: the compiled kernel's module (built by setup.py)
KERNEL_MODULE = "rtdaemon.core._residual_kernel"
#: the observers the kernel runs (exact types: y = p, u = tau_p, residual = the estimate)
_KERNEL_OBSERVERS = (GM, MESO)


class ResidualPipeline:
    """Dynamics → friction compensation → observers → state-dependent levels → decision."""

    def __init__(
        self,
        dynamics: RigidBodyModel,
        primary: Observer,
        shadow: Observer | None,
        friction: FrictionModel,
        thresholds: StateThresholds,
        *,
        isolation_fraction: float = 0.5,
        gap_policy: str = "predict",
        kernels: str = "auto",
    ) -> None:
        """``kernels``: ``auto`` | ``compiled`` | ``python`` (:func:`rtdaemon.kernels.load_kernel`);
        with ``compiled`` or ``auto``, a pipeline the kernel does not cover (ESO, RESO) still
        runs the reference, and :attr:`kernel_path` says so."""
        if gap_policy not in GAP_POLICIES:
            raise ValueError(f"gap_policy must be one of {GAP_POLICIES}, got {gap_policy!r}")
        n = dynamics.n
        for what, size in (
            ("primary", primary.n),
            ("friction", friction.n),
            ("thresholds", thresholds.n),
        ):
            if size != n:
                raise ValueError(f"{what} has {size} joints, the model {n}")
        self.dynamics = dynamics
        self.primary = primary
        self.shadow = shadow
        self.observers = [primary] + ([shadow] if shadow is not None else [])
        self.friction = friction
        self.thresholds = thresholds
        self.gap_policy = gap_policy
        self.n = n
        self.detector = Detector(
            thresholds.collision_nm,
            isolation_fraction,
            contact_nm=thresholds.contact_nm,
            share=True,
        )
        self.residual_nm = primary.residual
        self.shadow_residual_nm = shadow.residual if shadow is not None else np.zeros(n)
        self.friction_nm = friction.torque_nm
        self.collision_threshold_nm = thresholds.collision_nm
        self.contact_threshold_nm = thresholds.contact_nm
        self.qdd_estimate_rad_s2 = thresholds.qdd_estimate_rad_s2
        #: the level of the last step (0 none, 1 contact, 2 collision)
        self.level = LEVEL_NONE
        self._compensate = friction.enabled
        self._inverse = bool(dynamics.terms & Terms.INVERSE)
        self._q_last = np.zeros(n)
        self._qd_last = np.zeros(n)
        self._stepped = False
        self._kernel = self._build_kernel(load_kernel(KERNEL_MODULE, kernels))
        #: what :meth:`step` runs: ``compiled`` (the C kernel) or ``python`` (the reference)
        self.kernel_path = describe(self._kernel)

    def _build_kernel(self, module: ModuleType | None) -> Any:
        """The kernel over this pipeline's arrays, or None where it does not cover the
        pipeline (then the reference runs). Built once: every array it holds is allocated at
        construction and only ever overwritten in place."""
        if module is None or self._inverse:
            return None
        if any(type(ob) not in _KERNEL_OBSERVERS for ob in self.observers):
            return None
        if any(ob.residual is not ob._f_hat for ob in self.observers):
            return None  # the kernel reads the residual where GM and MESO keep it
        return module.ResidualKernel(self.n, *self._kernel_args())

    def _kernel_args(self) -> tuple[Any, ...]:
        """What the kernel holds (after ``n``): Pinocchio's data and, in its groups, every
        array a step reads or writes. None of them is ever rebound, only overwritten
        (tests/rtdaemon/test_residual_kernel.py checks it across every method)."""
        dyn, fr, th, det = self.dynamics, self.friction, self.thresholds, self.detector
        m_view, c_view, g_view = dyn.momentum_term_views()
        friction = (
            (fr._scales, fr.coulomb_nm, fr.stribeck_nm, fr.torque_nm) if self._compensate else None
        )
        return (
            dyn.data,  # the views of data.M, data.C, data.g do not keep it alive
            (m_view, c_view, g_view, dyn.p, dyn.tau_p, dyn._ctq),
            friction,
            tuple((ob._g, ob._s, ob._out, ob.order) for ob in self.observers),
            (
                th.fixed,
                th.contact_fraction,
                th.qdd_estimate_rad_s2,
                th._qd_prev,
                th._dyn,
                th.collision_nm,
                th.contact_nm,
                th.static_nm,
                th.velocity_gain_nms_rad,
                th.acceleration_gain_nms2_rad,
                th.acceleration_term_max_nm,
            ),
            (det.thresholds_nm, det.contact_nm, det._abs, det._over, det._over_contact),
            (self._q_last, self._qd_last),
        )

    @classmethod
    def from_config(
        cls, cfg: Config, *, gap_policy: str = "predict", kernels: str = "auto"
    ) -> ResidualPipeline:
        n, period = cfg.n_joints, cfg.cycle.period_s
        obs = cfg.observer
        kinds = [obs.primary] + ([obs.shadow] if obs.shadow else [])
        observers = [
            make_observer(
                k,
                n,
                period,
                omega_o_rad_s=obs.omega_o_rad_s,
                gm_gain_1_s=obs.gm_gain_1_s,
                discretization=obs.discretization,
            )
            for k in kinds
        ]
        needs = Terms(0)
        for ob in observers:
            needs |= ob.needs
        return cls(
            RigidBodyModel.from_config(cfg, needs),
            observers[0],
            observers[1] if len(observers) > 1 else None,
            FrictionModel.from_config(cfg),
            StateThresholds.from_config(cfg),
            isolation_fraction=cfg.detection.isolation_fraction,
            gap_policy=gap_policy,
            kernels=kernels,
        )

    def step(self, q_rad: np.ndarray, qd_rad_s: np.ndarray, torque_nm: np.ndarray) -> int:
        """One measured cycle; returns (and sets :attr:`level`) 0, 1 or 2."""
        kernel = self._kernel
        if kernel is not None:
            for ob in self.observers:
                if not ob._started:
                    break  # its first step seeds its state: the reference does it
            else:
                self.dynamics.compute_momentum_terms(q_rad, qd_rad_s)
                started, alpha, inv_dt = self.thresholds.begin_update()
                self.level = level = kernel.step(q_rad, qd_rad_s, torque_nm, started, alpha, inv_dt)
                self._stepped = True
                return level
        return self._step_reference(q_rad, qd_rad_s, torque_nm)

    def _step_reference(
        self, q_rad: np.ndarray, qd_rad_s: np.ndarray, torque_nm: np.ndarray
    ) -> int:
        """:meth:`step` in Python, one numpy call per operation: the reference."""
        dyn = self.dynamics
        dyn.step(q_rad, qd_rad_s, torque_nm)
        if self._compensate:
            tau_f = self.friction.torque(qd_rad_s)
            np.subtract(dyn.tau_p, tau_f, out=dyn.tau_p)
            if self._inverse:
                np.subtract(dyn.tau_a, tau_f, out=dyn.tau_a)
        for ob in self.observers:
            ob.step(dyn, q_rad, qd_rad_s)
        self.thresholds.update(qd_rad_s, self.residual_nm)
        self._q_last[:] = q_rad
        self._qd_last[:] = qd_rad_s
        self._stepped = True
        self.level = level = self.detector.level(self.residual_nm)
        return level

    def step_missing(self) -> int:
        """A cycle with no complete measurement: level 0; the observers carry or hold."""
        if self.gap_policy == "predict":
            for ob in self.observers:
                ob.predict(self.dynamics)
            self.thresholds.skip()
        self.level = LEVEL_NONE
        return LEVEL_NONE

    def set_payload(
        self,
        mass_kg: float,
        com_m: Sequence[float] | np.ndarray,
        inertia_kgm2: Sequence[float] | np.ndarray,
    ) -> None:
        """A new payload in the model (``RigidBodyModel.set_payload``), the observers re-based
        so it leaves no residual step. Between cycles, never inside a step."""
        self.change_model(lambda: self.dynamics.set_payload(mass_kg, com_m, inertia_kgm2))

    def change_model(self, change: Callable[[], None]) -> None:
        """Apply ``change()`` (anything that alters the rigid-body model) and move the
        observers' momentum states by the change of ``M(q) qd`` at the last measured state.
        Not on the hot path (it allocates)."""
        if not self._stepped:
            change()
            return
        dyn, q, qd = self.dynamics, self._q_last, self._qd_last
        p_before = dyn.mass_matrix(q) @ qd
        change()
        delta = dyn.mass_matrix(q) @ qd - p_before
        for ob in self.observers:
            ob.rebase_momentum(delta)

    def reset(self) -> None:
        """Forget the observers' and the levels' state: the next step starts afresh."""
        for ob in self.observers:
            ob.reset()
        self.thresholds.reset()
        self._stepped = False
        self.level = LEVEL_NONE
