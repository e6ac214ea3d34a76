"""Rigid-body terms the observers need, from a Pinocchio model built once.

Per step, for link angles ``q``, velocities ``qd`` and measured joint torques ``tau``:

* ``p = M(q) qd`` — generalized momentum;
* ``tau_p = tau + C(q, qd)^T qd - g(q)`` — eq. (22), the input of GM and MESO;
* ``tau_a = tau - C(q, qd) qd - g(q)`` — eq. (10), and ``M^-1`` for ESO and RESO (eq. 13, 16).

Like Pinocchio's own examples: the model and its ``Data`` are built once, every output lives in
an array allocated at construction, and a step writes into them (``out=``). What a step computes
is fixed at construction by :class:`Terms`, so MESO does not pay for ``M^-1``.
"""

from __future__ import annotations

import enum
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pinocchio as pin

from rtdaemon.config import Config
from rtdaemon.core.payload import Payload, vec3
from rtdaemon.core.urdf import UrdfError, pinocchio_urdf_text

__all__ = [
    "Terms",
    "RigidBodyModel",
    "DynamicsError",
    "build_model",
    "model_from_config",
    "config_payload",
    "flange_frame_id",
    "PAYLOAD_FRAME",
]

_crba = pin.crba
_coriolis = pin.computeCoriolisMatrix
_gravity = pin.computeGeneralizedGravity


class DynamicsError(RuntimeError):
    """The URDF cannot be turned into the model the config describes."""


class Terms(enum.Flag):
    """Which terms a step computes."""

    MOMENTUM = enum.auto()  # p, tau_p (GM, MESO)
    INVERSE = enum.auto()  # M, M^-1, tau_a (ESO, RESO)
    ALL = MOMENTUM | INVERSE


#: Name of the frame :func:`build_model` adds at the flange for the payload; its ``inertia``
#: holds the payload in flange coordinates (mass 0 when none).
PAYLOAD_FRAME = "payload"
#: Name of the frame that keeps the URDF's own last-link inertia, so that a payload can be
#: replaced at run time without re-reading the URDF (``RigidBodyModel.set_payload``).
LINK_INERTIA_FRAME = "payload_carrier_link"


def flange_frame_id(model: pin.Model) -> int:
    """The flange: the URDF's last body frame on the last joint (the payload frame excluded)."""
    last = model.njoints - 1
    found = 0
    for i, f in enumerate(model.frames):
        if f.parentJoint == last and f.type == pin.FrameType.BODY and f.name != PAYLOAD_FRAME:
            found = i
    if not found:
        raise DynamicsError(f"no body frame on the last joint {model.names[last]!r}")
    return found


def payload_inertia(payload: Payload) -> pin.Inertia:
    """The payload in flange coordinates: CoM lever, principal axes parallel to the flange."""
    return pin.Inertia(
        float(payload.mass_kg),
        np.asarray(payload.com_m, dtype=float),
        np.diag(np.asarray(payload.inertia_kgm2, dtype=float)),
    )


def build_model(
    urdf_path: str | Path,
    gravity_m_s2: tuple[float, ...] = (0.0, 0.0, -9.81),
    payload_kg: float = 0.0,
    *,
    payload: Payload | None = None,
    locked_joints: Mapping[str, float] | None = None,
) -> pin.Model:
    """A Pinocchio model from a URDF, with gravity set and a payload body at the flange.

    ``locked_joints`` (joint name -> position, rad or m) are removed through Pinocchio's
    ``buildReducedModel``: each becomes a fixed joint at that position, its child's inertia
    merged into the parent's, and its frames kept (a gripper's fingers, a tool changer). The
    URDF is never edited. A ``continuous`` joint is modelled as revolute (one angle, the same
    dynamics; :func:`rtdaemon.core.urdf.pinocchio_urdf_text`), so every joint has nq = nv = 1.

    The payload body is always there (mass 0 when none), so a payload can be set at run time
    by rewriting one inertia (:meth:`RigidBodyModel.set_payload`). ``payload_kg`` is the old
    point mass at the flange origin; ``payload`` the full body; not both. It sits on the last
    joint of the reduced model.

    A missing file is said here ("not found"), before urdfdom would print its own C++ line.
    """
    if not Path(urdf_path).is_file():
        raise DynamicsError(f"{urdf_path}: URDF not found")
    try:
        model = pin.buildModelFromXML(pinocchio_urdf_text(urdf_path))
    except UrdfError as exc:
        raise DynamicsError(f"cannot build a model: {exc}") from None
    except (RuntimeError, ValueError) as exc:
        raise DynamicsError(f"{urdf_path}: cannot build a model: {exc}") from None
    if locked_joints:
        model = _locked(model, urdf_path, locked_joints)
    model.gravity.linear = np.asarray(gravity_m_s2, dtype=float)
    if payload is not None and payload_kg > 0.0:
        raise DynamicsError("payload_kg and payload given both: one payload only")
    if payload is None:
        payload = Payload(float(payload_kg))
    last = model.njoints - 1
    flange = flange_frame_id(model)
    # A copy: the binding's placement is a reference into model.frames, which the first
    # addFrame below may reallocate; the payload frame then took its placement from freed
    # memory (whatever the heap held: a payload composed about a wrong point, now and then).
    placement = pin.SE3(model.frames[flange].placement)
    # Frames carry the two inertias set_payload needs; append_inertia=False: the joint's
    # inertia is written below, once, so a zero payload leaves it bit-identical to the URDF's.
    model.addFrame(
        pin.Frame(
            LINK_INERTIA_FRAME,
            last,
            flange,
            pin.SE3.Identity(),
            pin.FrameType.OP_FRAME,
            pin.Inertia(model.inertias[last]),
        ),
        False,
    )
    model.addFrame(
        pin.Frame(
            PAYLOAD_FRAME, last, flange, placement, pin.FrameType.BODY, payload_inertia(payload)
        ),
        False,
    )
    _write_last_inertia(model, payload)
    return model


def _locked(
    model: pin.Model, urdf_path: str | Path, locked_joints: Mapping[str, float]
) -> pin.Model:
    """The reduced model with ``locked_joints`` fixed at their positions."""
    q_ref = pin.neutral(model)
    ids = []
    for name, position in locked_joints.items():
        if not model.existJointName(name):
            movable = ", ".join(model.names[i] for i in range(1, model.njoints))
            raise DynamicsError(
                f"{urdf_path}: cannot lock {name!r}: no movable joint of that "
                f"name (movable: {movable})"
            )
        jid = model.getJointId(name)
        q_ref[model.joints[jid].idx_q] = float(position)
        ids.append(jid)
    if len(ids) == model.njoints - 1:
        raise DynamicsError(f"{urdf_path}: every movable joint is locked: no arm is left")
    return pin.buildReducedModel(model, sorted(ids), q_ref)


def _write_last_inertia(model: pin.Model, payload: Payload) -> None:
    last = model.njoints - 1
    link = pin.Inertia(model.frames[model.getFrameId(LINK_INERTIA_FRAME)].inertia)  # a copy
    pay = model.frames[model.getFrameId(PAYLOAD_FRAME)]
    pay.inertia = payload_inertia(payload)
    model.frames[model.getFrameId(PAYLOAD_FRAME)] = pay
    if payload.mass_kg == 0.0:
        # Inertia's + rescales the lever by m (1/m), not bit-exact: copy, so no payload is
        # exactly the URDF's model.
        model.inertias[last] = pin.Inertia(link)
    else:
        model.inertias[last] = link + pay.placement.act(pay.inertia)


def config_payload(cfg: Config) -> Payload:
    """The payload the config names: ``robot.payload`` or the point mass ``robot.payload_kg``."""
    p = cfg.robot.payload
    if p is None:
        return Payload(cfg.robot.payload_kg)
    return Payload(p.mass_kg, vec3(p.com_m), vec3(p.inertia_kgm2))


def model_from_config(cfg: Config, *, payload: Payload | None = None) -> pin.Model:
    """The config's URDF as the model every user takes (the daemon, the simulated plant, its
    controller, the true arm, scenarios, calibration): gravity from the config, the locked
    joints (``robot.locked_joints``) removed, checked to have the config's joints in its order.

    ``payload``: the body at the flange; ``None``: the config's (:func:`config_payload`).
    """
    model = build_model(
        cfg.urdf_path,
        cfg.robot.gravity_m_s2,
        payload=config_payload(cfg) if payload is None else payload,
        locked_joints=cfg.robot.locked_joints,
    )
    names = [model.names[i] for i in range(1, model.njoints)]
    want = [j.name for j in cfg.joints]
    if names != want:
        locked = (
            f" once {', '.join(cfg.robot.locked_joints)} are locked"
            if cfg.robot.locked_joints
            else ""
        )
        raise DynamicsError(
            f"{cfg.urdf_path}: joints {names}{locked} do not match the "
            f"config's joints {want} (same names, same order)"
        )
    return model


class RigidBodyModel:
    """The arm's rigid-body model and preallocated per-step outputs.

    ``step(q, qd, tau)`` fills ``p``, ``tau_p`` (and, with :attr:`Terms.INVERSE`, ``M``,
    ``m_inv`` and ``tau_a``); the arrays are overwritten in place every step, never replaced,
    so callers may keep references to them.
    """

    def __init__(
        self, model: pin.Model, terms: Terms = Terms.MOMENTUM, *, inverse: str = "aba"
    ) -> None:
        """``inverse``: how ``M^-1`` is computed for ESO/RESO: ``"aba"`` — Pinocchio's
        ``computeMinverse``, O(n^2) by the articulated-body algorithm; ``"lapack"`` — a generic
        O(n^3) inverse of the CRBA matrix, the cost model the paper's comparison assumes (kept
        for the benchmark that shows the difference)."""
        if inverse not in ("aba", "lapack"):
            raise ValueError(f"inverse must be 'aba' or 'lapack', got {inverse!r}")
        self.inverse = inverse
        if model.nq != model.nv:
            raise DynamicsError(
                f"model has nq={model.nq} != nv={model.nv}: only revolute and "
                "prismatic joints are supported"
            )
        self.model = model
        self.data = model.createData()
        self.terms = terms
        self._momentum = bool(terms & Terms.MOMENTUM)
        self._inverse = bool(terms & Terms.INVERSE)
        n = model.nv
        self.n = n
        self.p = np.zeros(n)
        self.tau_p = np.zeros(n)
        self.tau_a = np.zeros(n)
        self.M = np.zeros((n, n))
        self.m_inv = np.zeros((n, n))
        self.g = np.zeros(n)
        self._ctq = np.zeros(n)
        self.flange_frame_id = flange_frame_id(model)
        if not model.existFrame(PAYLOAD_FRAME):
            raise DynamicsError("model has no payload frame: build it with build_model")
        pay = model.frames[model.getFrameId(PAYLOAD_FRAME)].inertia
        self.payload = Payload(float(pay.mass), vec3(pay.lever), vec3(np.diag(pay.inertia)))

    def set_payload(
        self,
        mass_kg: float,
        com_m: Sequence[float] | np.ndarray,
        inertia_kgm2: Sequence[float] | np.ndarray,
    ) -> None:
        """Carry this payload from the next step on: rewrites the last link's inertia only.

        Nothing is rebuilt: ``model.inertias[last]`` becomes the URDF's last-link inertia plus
        the payload's, and ``data`` stays valid (every algorithm reads the model's inertias
        afresh). The caller checks plausibility first (``rtdaemon.core.payload.check_payload``).
        """
        payload = Payload(float(mass_kg), vec3(com_m), vec3(inertia_kgm2))
        _write_last_inertia(self.model, payload)
        self.payload = payload

    @classmethod
    def from_config(
        cls, cfg: Config, terms: Terms = Terms.MOMENTUM, *, inverse: str = "aba"
    ) -> RigidBodyModel:
        return cls(model_from_config(cfg), terms, inverse=inverse)

    def compute_momentum_terms(self, q: np.ndarray, qd: np.ndarray) -> None:
        """Pinocchio's part of a MOMENTUM step alone: ``M(q)``, ``C(q, qd)`` and ``g(q)`` into
        :attr:`data` (``data.M``, ``data.C``, ``data.g``), for a caller that does the
        arithmetic on them itself (the pipeline's compiled kernel). The copies Pinocchio's
        bindings return are dropped: those three arrays of ``data`` are views of storage
        ``Data`` allocates once, at ``createData``, with the model's size, and never again
        (:meth:`momentum_term_views`; tests/rtdaemon/test_residual_kernel.py checks it)."""
        m, d = self.model, self.data
        _crba(m, d, q)
        _coriolis(m, d, q, qd)
        _gravity(m, d, q)

    def momentum_term_views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(data.M, data.C, data.g)``: numpy views of Pinocchio's own storage, filled by
        :meth:`compute_momentum_terms` (M whole and symmetric, as crba's binding leaves it).
        The views do not keep ``data`` alive: hold it while they are used."""
        d = self.data
        return d.M, d.C, d.g

    def step(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        m, d = self.model, self.data
        if self._momentum:
            # crba fills the whole symmetric M in Pinocchio >= 3; C from the same q, qd.
            # (Locals and bound functions: this runs every cycle, attribute lookups count.)
            dot, tau_p = np.dot, self.tau_p
            dot(_crba(m, d, q), qd, out=self.p)
            dot(_coriolis(m, d, q, qd).T, qd, out=self._ctq)
            np.add(tau, self._ctq, out=tau_p)
            np.subtract(tau_p, _gravity(m, d, q), out=tau_p)
        if self._inverse:
            self.M[:] = pin.crba(m, d, q)
            if self.inverse == "aba":
                # Pinocchio >= 3 fills the whole symmetric inverse (test_dynamics checks it).
                self.m_inv[:] = pin.computeMinverse(m, d, q)
            else:
                self.m_inv[:] = np.linalg.inv(self.M)
            nle = pin.nonLinearEffects(m, d, q, qd)
            np.subtract(tau, nle, out=self.tau_a)

    # Helpers for tests and the plant; not on the daemon's hot path.

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        return pin.crba(self.model, self.data, q).copy()

    def coriolis_matrix(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return pin.computeCoriolisMatrix(self.model, self.data, q, qd).copy()

    def gravity(self, q: np.ndarray) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()
