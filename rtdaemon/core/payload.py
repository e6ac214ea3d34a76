"""The payload at the flange: what one is, whether one is plausible, and an estimate at rest.

A payload is a rigid body fixed to the flange (the URDF's last body frame): its mass, its centre
of mass in the flange frame and its three principal moments of inertia about that centre, the
principal axes taken parallel to the flange axes. :class:`~rtdaemon.core.dynamics.RigidBodyModel`
carries one in its last link (``set_payload``); this module says whether a requested one is
believable (:func:`check_payload`) and estimates the one the arm actually carries while it rests
(:class:`RestingPayloadEstimator`).

**Why at rest.** With ``qd = 0`` and ``qdd = 0`` the observers' residual is the gravity error
of the model, ``r = g_model(q) - g_true(q)``: an unmodelled payload shows as ``-g_payload(q)``.
The gravity torque of a body fixed to the flange is linear in its mass ``m`` and its first
moment ``h = m c`` (``c`` its centre of mass in the flange frame); with the flange Jacobian
``J = [J_v; J_w]`` in LOCAL_WORLD_ALIGNED (linear velocity of the flange origin and angular
velocity, both in world axes), the flange rotation ``R`` and the gravity vector ``g``:

    g_payload(q) = -J_v^T g m + J_w^T [g]x R h  =  Y(q) [m; h]

(the potential is ``-m g . p``, ``p = p_flange + R c``; ``d p = (J_v - [R c]x J_w) dq``).
Its inertia does not enter: at rest it cannot be seen, and the estimate gives none.

**What one posture shows.** A moment arm along gravity gives no torque, so in one posture the
component of ``R h`` along ``g`` is unobservable, and joints whose axes are vertical see nothing
at all: :meth:`PayloadEstimate.unobservable` names the directions the postures so far leave
open, from the rank of the accumulated normal matrix. A second posture that turns the flange
relative to gravity closes them (measured on the simulated dcra7: the smallest eigenvalue goes
from 7e-8 to 0.04 of the largest, ``tests/rtdaemon/test_payload.py``).

The estimate is reported, never applied by itself: the operator confirms it
(``rtdaemon payload --confirm-estimate``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

__all__ = [
    "Payload",
    "PayloadEstimate",
    "RestingPayloadEstimator",
    "check_payload",
    "vec3",
    "payload_gravity_regressor",
    "NO_PAYLOAD",
    "DEFAULT_MAX_COM_M",
]

#: Farthest centre of mass from the flange origin accepted by default (``robot.payload_max_com_m``):
#: a gripper and its part on a 7 kg arm sit within a few tenths of a metre of the flange.
DEFAULT_MAX_COM_M = 0.3


#: Relative eigenvalue of the normal matrix below which a parameter direction counts as
#: unobserved (see :meth:`RestingPayloadEstimator.estimate`).
RANK_TOLERANCE = 1e-4


@dataclass(frozen=True)
class Payload:
    """A rigid body at the flange: mass, CoM in the flange frame, principal moments about it."""

    mass_kg: float
    com_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia_kgm2: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def as_dict(self) -> dict[str, object]:
        return {
            "mass_kg": self.mass_kg,
            "com_m": list(self.com_m),
            "inertia_kgm2": list(self.inertia_kgm2),
        }


NO_PAYLOAD = Payload(0.0)


def vec3(values: Sequence[float] | np.ndarray) -> tuple[float, float, float]:
    """Three floats (a CoM, principal moments) as the tuple :class:`Payload` holds; any other
    length is a ValueError."""
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def check_payload(
    mass_kg: float,
    com_m: Sequence[float],
    inertia_kgm2: Sequence[float],
    *,
    rated_kg: float,
    max_com_m: float = DEFAULT_MAX_COM_M,
) -> str | None:
    """Why this payload is implausible, or None when it may be taken.

    Refused: a value that is not a finite number, a negative mass, a mass above the rated
    payload, a CoM farther than ``max_com_m`` from the flange origin, a negative principal
    moment or three moments that violate the triangle inequality (no rigid body has them:
    ``I_a + I_b >= I_c`` for every ordering).
    """
    try:
        m = float(mass_kg)
        c = [float(v) for v in com_m]
        inertia = [float(v) for v in inertia_kgm2]
    except (TypeError, ValueError):
        return "mass, CoM and inertia must be numbers"
    if len(c) != 3:
        return f"com_m needs 3 values, got {len(c)}"
    if len(inertia) != 3:
        return f"inertia_kgm2 needs 3 principal moments, got {len(inertia)}"
    if not all(math.isfinite(v) for v in [m, *c, *inertia]):
        return "mass, CoM and inertia must be finite"
    if m < 0.0:
        return f"mass {m:g} kg is negative"
    if m > rated_kg:
        return f"mass {m:g} kg is above the rated payload {rated_kg:g} kg"
    dist = math.sqrt(sum(v * v for v in c))
    if dist > max_com_m:
        return f"CoM {dist:.3f} m from the flange is farther than {max_com_m:g} m"
    if min(inertia) < 0.0:
        return f"a principal moment is negative: {inertia}"
    a, b, cc = sorted(inertia)
    # Relative tolerance: a thin rod or disc sits exactly on the bound (I_a + I_b = I_c).
    if a + b < cc * (1.0 - 1e-9):
        return (
            f"principal moments {inertia} violate the triangle inequality "
            f"({a:g} + {b:g} < {cc:g}): no rigid body has them"
        )
    return None


def payload_gravity_regressor(
    model: pin.Model, data: pin.Data, q: np.ndarray, frame_id: int, out: np.ndarray
) -> np.ndarray:
    """``Y(q)`` (n x 4) with ``g_payload(q) = Y(q) [m; h]`` for a body fixed to ``frame_id``.

    Writes ``out`` and returns it. Not for every cycle: Pinocchio allocates the Jacobian.
    """
    jac = pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL_WORLD_ALIGNED)
    rot = data.oMf[frame_id].rotation  # computeFrameJacobian updated the frame placements
    g = model.gravity.linear
    g_cross = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
    out[:, 0] = -(jac[:3].T @ g)
    out[:, 1:] = jac[3:].T @ g_cross @ rot
    return out


@dataclass(frozen=True)
class PayloadEstimate:
    """Least-squares payload from resting samples; standard errors from the fit's residual."""

    mass_kg: float
    com_m: tuple[float, float, float]
    mass_se_kg: float
    com_se_m: tuple[float, float, float]
    postures: int
    samples: int
    rank: int
    #: parameter directions in (m, h_x, h_y, h_z) the postures so far do not determine
    unobservable: tuple[tuple[float, float, float, float], ...]

    @property
    def complete(self) -> bool:
        """All four parameters determined (two or more postures whose flange orientations
        differ relative to gravity)."""
        return self.rank == 4

    def as_payload(self) -> Payload:
        return Payload(self.mass_kg, self.com_m)

    def as_dict(self) -> dict[str, object]:
        # an unknown standard error is null in JSON (strict JSON has no Infinity)
        return {
            "mass_kg": self.mass_kg,
            "com_m": list(self.com_m),
            "mass_se_kg": _finite_or_none(self.mass_se_kg),
            "com_se_m": [_finite_or_none(v) for v in self.com_se_m],
            "postures": self.postures,
            "samples": self.samples,
            "rank": self.rank,
            "complete": self.complete,
            "unobservable": [list(v) for v in self.unobservable],
        }


def _finite_or_none(v: float) -> float | None:
    return v if math.isfinite(v) else None


def _directions(v: np.ndarray, keep: np.ndarray) -> tuple[tuple[float, float, float, float], ...]:
    """The columns of ``v`` (4 x 4: the parameters m, m c) that ``keep`` leaves out, as tuples."""
    return tuple(
        (float(v[0, i]), float(v[1, i]), float(v[2, i]), float(v[3, i]))
        for i in np.flatnonzero(~keep)
    )


class RestingPayloadEstimator:
    """Accumulates least squares for (m, m c) over the postures the arm rests in.

    ``update(q, qd, residual)`` once per cycle. A cycle counts as resting when every
    ``|qd|`` is below ``qd_rest_rad_s``; after ``rest_cycles`` resting cycles in a row the
    window's mean posture and mean residual become one sample (n rows of the regression),
    and the window starts again. Per cycle it only adds into preallocated arrays; the
    Jacobian (which Pinocchio allocates) is computed once per window. A posture counts as new
    when it differs from every earlier one by more than ``posture_change_rad`` in some joint.

    ``model_payload`` is the payload the residual's model already carries: the estimate is of
    the true payload, that one plus what the residual shows.
    """

    def __init__(
        self,
        model: pin.Model,
        frame_id: int,
        *,
        qd_rest_rad_s: float = 0.01,
        rest_cycles: int = 200,
        posture_change_rad: float = 0.05,
        model_payload: Payload = NO_PAYLOAD,
    ) -> None:
        if rest_cycles < 1:
            raise ValueError("rest_cycles must be >= 1")
        self.model = model
        self.data = model.createData()
        self.frame_id = frame_id
        self.qd_rest_rad_s = qd_rest_rad_s
        self.rest_cycles = rest_cycles
        self.posture_change_rad = posture_change_rad
        n = model.nv
        self.n = n
        self._q_sum = np.zeros(n)
        self._r_sum = np.zeros(n)
        self._abs_qd = np.zeros(n)
        self._q_start = np.zeros(n)
        self._flags = np.zeros(n, dtype=bool)
        self._run = 0
        self._y = np.zeros((n, 4))
        self._q_mean = np.zeros(n)
        self._r_mean = np.zeros(n)
        self.set_model_payload(model_payload)
        self.reset()

    def set_model_payload(self, payload: Payload) -> None:
        """The residual's model now carries ``payload``: earlier samples no longer apply."""
        self._prior = np.array([payload.mass_kg, *(payload.mass_kg * v for v in payload.com_m)])
        self.reset()

    def reset(self) -> None:
        self._ata = np.zeros((4, 4))
        self._atb = np.zeros(4)
        self._btb = 0.0
        self._rows = 0
        self._samples = 0
        self._postures: list[np.ndarray] = []
        self._run = 0
        self._q_sum.fill(0.0)
        self._r_sum.fill(0.0)

    def _drop_window(self) -> None:
        if self._run:
            self._run = 0
            self._q_sum.fill(0.0)
            self._r_sum.fill(0.0)

    def update(self, q: np.ndarray, qd: np.ndarray, residual: np.ndarray) -> None:
        # out= everywhere and numpy's bool singletons from any(): nothing allocated per cycle
        np.abs(qd, out=self._abs_qd)
        np.greater_equal(self._abs_qd, self.qd_rest_rad_s, out=self._flags)
        if self._flags.any():
            self._drop_window()
            return
        if self._run:
            # A slow creep (or a jump the velocity missed) must not blend two postures: the
            # window starts again from this cycle.
            np.subtract(q, self._q_start, out=self._abs_qd)
            np.abs(self._abs_qd, out=self._abs_qd)
            np.greater(self._abs_qd, self.posture_change_rad, out=self._flags)
            if self._flags.any():
                self._drop_window()
        if not self._run:
            self._q_start[:] = q
        np.add(self._q_sum, q, out=self._q_sum)
        np.add(self._r_sum, residual, out=self._r_sum)
        self._run += 1
        if self._run >= self.rest_cycles:
            np.multiply(self._q_sum, 1.0 / self._run, out=self._q_mean)
            np.multiply(self._r_sum, 1.0 / self._run, out=self._r_mean)
            self.add_sample(self._q_mean, self._r_mean)
            self._run = 0
            self._q_sum.fill(0.0)
            self._r_sum.fill(0.0)

    def add_sample(self, q: np.ndarray, residual: np.ndarray) -> None:
        """One resting posture's (mean) residual: ``-residual`` is the unmodelled gravity."""
        y = payload_gravity_regressor(self.model, self.data, q, self.frame_id, self._y)
        # -r = g_true - g_model = Y (theta_true - theta_model); solve for theta_true directly.
        b = -np.asarray(residual, dtype=float) + y @ self._prior
        self._ata += y.T @ y
        self._atb += y.T @ b
        self._btb += float(b @ b)
        self._rows += self.n
        self._samples += 1
        if not any(np.max(np.abs(q - p)) <= self.posture_change_rad for p in self._postures):
            self._postures.append(np.array(q, dtype=float))

    @property
    def postures(self) -> int:
        return len(self._postures)

    def estimate(self) -> PayloadEstimate | None:
        """Mass and CoM with standard errors; None before a sample or when mass is unseen."""
        if not self._samples:
            return None
        ata = self._ata
        w, v = np.linalg.eigh(ata)
        # A direction with 1e-4 of the best one's information has a standard error 100 times
        # worse: in one posture the CoM component along gravity sits near 1e-7 (only the
        # creep inside a rest separates it), from two postures in general position none does.
        keep = w > RANK_TOLERANCE * max(float(w[-1]), 1e-300)
        rank = int(keep.sum())
        if rank == 0:
            return None
        # Minimum-norm solution in the observed subspace; unobserved directions take the prior.
        vk = v[:, keep]
        theta = self._prior + vk @ ((vk.T @ (self._atb - ata @ self._prior)) / w[keep])
        rss = max(self._btb - 2.0 * float(theta @ self._atb) + float(theta @ ata @ theta), 0.0)
        dof = self._rows - rank
        sigma2 = rss / dof if dof > 0 else float("nan")
        cov = (vk / w[keep]) @ vk.T * sigma2
        m = float(theta[0])
        if m <= 0.0:
            return PayloadEstimate(
                m,
                (0.0, 0.0, 0.0),
                math.sqrt(max(cov[0, 0], 0.0)),
                (math.inf,) * 3,
                self.postures,
                self._samples,
                rank,
                _directions(v, keep),
            )
        h = theta[1:]
        com = h / m
        # Delta method for c = h / m: dc/dh = I/m, dc/dm = -h/m^2.
        jac = np.hstack([-(h / m**2)[:, None], np.eye(3) / m])
        com_cov = jac @ cov @ jac.T
        se = [math.sqrt(max(float(com_cov[i, i]), 0.0)) for i in range(3)]
        mass_se = math.sqrt(max(float(cov[0, 0]), 0.0))
        # The covariance covers the observed subspace only: a component an unobserved direction
        # moves is not known to any precision (it is the prior's), so say so.
        for i in np.flatnonzero(~keep):
            if abs(v[0, i]) > 1e-3:
                mass_se = math.inf
            for k in range(3):
                if abs(v[1 + k, i]) > 1e-3:
                    se[k] = math.inf
        return PayloadEstimate(
            mass_kg=m,
            com_m=(float(com[0]), float(com[1]), float(com[2])),
            mass_se_kg=mass_se,
            com_se_m=(se[0], se[1], se[2]),
            postures=self.postures,
            samples=self._samples,
            rank=rank,
            unobservable=_directions(v, keep),
        )
