"""Contacts: the external joint torque ``tau_ext(t, q, qd)`` the plant integrates.

Two kinds, each described by a frozen spec that :mod:`sim_bus.scenario` builds from YAML:

* :class:`ProfileSpec` — a prescribed joint torque on one joint (the paper's Sec. 4 test
  signals), zero outside ``[start_s, end_s)``:

  - ``step``: ``amplitude_nm`` throughout the window;
  - ``ramp``: linear from 0 at ``start_s`` to ``amplitude_nm`` at ``end_s`` (then 0);
  - ``square``: ``amplitude_nm`` in the first half of every ``period_s``, 0 in the second;
  - ``triangle``: 0 -> ``amplitude_nm`` over the first half of every ``period_s``, back to 0
    over the second. Square and triangle are unipolar (0..A) because a contact pushes, it
    does not alternate; a negative amplitude pushes the other way.

* :class:`ObstacleSpec` — a spring-damper obstacle touched by one point fixed in a link frame
  (``link``: a URDF link or frame name such as ``link4`` or ``flange``; ``point_m`` in that
  frame). The obstacle is a plane (a point ``position_m`` and the outward ``normal`` pointing
  into free space) or a sphere (centre ``position_m``, ``radius_m``). Kelvin-Voigt law along
  the surface normal ``n``, force only while penetrating and never pulling::

      delta = penetration depth (> 0 inside),   F = max(0, k delta + c delta') n   if delta > 0
      tau_ext = J_p(q)^T F                       (J_p: the point's linear Jacobian, world axes)

  With ``body_mass_kg`` set, the obstacle is not fixed: it is a free body of that effective
  mass on a soft mount (spring ``mount_stiffness_n_m`` and damper ``mount_damping_ns_m`` to its
  rest position, translating in 3-D), pushed by ``-F``. That is the paper's relaxed, unclamped
  human forearm (Sec. 6.1) and the cushion a person holds (Sec. 5): the force peaks while the
  body is accelerated and decays as it moves away, instead of growing as against a wall. With
  ``body_mass_kg: null`` the obstacle is rigidly supported (the clamp's elastomer block on its
  force sensor, Sec. 6.2). ``start_s``/``end_s`` bound when the obstacle is there at all (a
  person holds a cushion into the path and withdraws it).

Constants used by the scenario files (what the paper does not give is assumed, and says so):

* Human lower arm: effective mass 2 kg and effective spring constant 40 N/mm, ISO/TS 15066:2016
  Annex A, Table A.3 ("lower arms and wrist joints"); the upper arm/elbow row (3 kg, 30 N/mm)
  for contacts near the elbow. Damping: assumed, damping ratio ~0.2 of the tissue on the body
  mass (c = 2 * 0.2 * sqrt(k m)), soft tissue being strongly but not critically damped.
* Relaxed arm's mount (muscle tone, shoulder): assumed 200 N/m, 30 N s/m (a 2 kg arm swings
  back at ~1.6 Hz, near-critically damped); far softer than the contact, so the impact sees
  the free effective mass, as ISO/TS 15066's transient-contact model assumes.
* Cushion and the person holding it: assumed foam 5 N/mm; cushion plus hands 3 kg; mount as the
  relaxed arm's.
* Elastomer on the clamp's force sensor: assumed to mimic the upper arm/elbow tissue of
  ISO/TS 15066 Table A.3 (30 N/mm), fixed support.

Integration. A mounted body adds its own state, which the plant does not hold. The plant calls
``tau_ext_fn`` exactly four times per RK4 sub-step, in stage order (``tests/sim_bus/
test_plant.py::test_callback_sees_every_rk_stage``), so :class:`ContactModel` integrates each
body with the same RK4 stage by stage, in lockstep with the arm: the coupled system is then
integrated as one, and momentum is exchanged consistently. :meth:`ContactModel.begin_cycle`
must be called before each ``plant.advance`` (it resets the stage counter and decides whether
any contact can act this cycle; if none can, the plant runs without a callback and the bodies
are stepped by their exact linear transition).

Hot path: the model copy with one operational frame per contact point, its Data and every
buffer are built once; a stage allocates only what Pinocchio's binding returns (the Jacobian).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pinocchio as pin

from rtdaemon.config import num, opt

__all__ = [
    "ContactError",
    "ContactModel",
    "ObstacleSpec",
    "ProfileSpec",
    "ContactSpec",
    "contact_kind_of",
    "profile_value_nm",
]

ProfileKind = Literal["step", "ramp", "square", "triangle"]

#: A cycle is skipped (no callback) when every obstacle's gap exceeds what the point and the
#: body can close within the cycle times this factor, plus :data:`_SKIP_MARGIN_M`.
_SKIP_FACTOR = 3.0
_SKIP_MARGIN_M = 2e-3
#: Between checks the gap is assumed to close at most at _SKIP_FACTOR times the speed found at
#: the last check plus this (no arm here reaches a link-point speed change of 1 m/s in the few
#: tens of ms a check is skipped for: that would be > 30 m/s^2).
_SKIP_SPEED_M_S = 1.0


class ContactError(ValueError):
    """A contact spec does not fit the robot (unknown link, zero normal); ``key`` names it."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


@dataclass(frozen=True, kw_only=True)
class ProfileSpec:
    """A prescribed joint-torque profile on one joint."""

    kind: ProfileKind = opt(doc="step, ramp, square or triangle")
    name: str = opt("profile", doc="label in the ground truth")
    joint: int = num(1, 64, doc="joint number, 1-based")
    start_s: float = num(0.0, 1e4, doc="profile begins")
    end_s: float = num(0.0, 1e4, lo_open=True, doc="profile ends (exclusive)")
    amplitude_nm: float = num(-1000.0, 1000.0, doc="peak joint torque")
    period_s: float | None = num(
        0.0, 1e4, lo_open=True, default=None, doc="square and triangle only: period of the wave"
    )


@dataclass(frozen=True, kw_only=True)
class ObstacleSpec:
    """A spring-damper obstacle touched by a point fixed in a link frame."""

    kind: Literal["obstacle"] = opt(doc="obstacle")
    name: str = opt("obstacle", doc="label in the ground truth")
    link: str = opt(doc="URDF link/frame name the contact point is fixed in")
    point_m: tuple[float, ...] = num(-5.0, 5.0, doc="contact point in the link frame, 3 values")
    shape: Literal["plane", "sphere"] = opt("plane", doc="plane or sphere")
    position_m: tuple[float, ...] = num(-10.0, 10.0, doc="plane point or sphere centre, world")
    normal: tuple[float, ...] | None = num(
        -1.0, 1.0, default=None, doc="plane only: outward normal (normalized)"
    )
    radius_m: float | None = num(0.0, 10.0, lo_open=True, default=None, doc="sphere only: radius")
    stiffness_n_m: float = num(0.0, 1e8, lo_open=True, doc="contact spring k")
    damping_ns_m: float = num(0.0, 1e6, default=0.0, doc="contact damper c")
    body_mass_kg: float | None = num(
        0.0,
        1000.0,
        lo_open=True,
        default=None,
        doc="effective mass of a free obstacle (null: fixed)",
    )
    mount_stiffness_n_m: float = num(0.0, 1e7, default=0.0, doc="mounted body: spring to rest")
    mount_damping_ns_m: float = num(0.0, 1e5, default=0.0, doc="mounted body: damper")
    start_s: float = num(0.0, 1e4, default=0.0, doc="obstacle present from")
    end_s: float | None = num(
        0.0, 1e4, lo_open=True, default=None, doc="obstacle withdrawn at (null: never)"
    )


ContactSpec = ProfileSpec | ObstacleSpec


def contact_kind_of(spec: ContactSpec) -> str:
    """The kind of contact a spec makes, for the ground truth: a rigidly supported obstacle
    traps what it holds (``clamp``: the arm presses on and the force stays), a mounted body
    recoils (``impact``), a prescribed joint torque is a person pushing or guiding (``push``)."""
    if isinstance(spec, ProfileSpec):
        return "push"
    return "clamp" if spec.body_mass_kg is None else "impact"


def profile_value_nm(spec: ProfileSpec, t_s: float) -> float:
    """The profile's torque at ``t_s`` (scalar math: called at every RK stage)."""
    if t_s < spec.start_s or t_s >= spec.end_s:
        return 0.0
    a = spec.amplitude_nm
    if spec.kind == "step":
        return a
    if spec.kind == "ramp":
        return a * (t_s - spec.start_s) / (spec.end_s - spec.start_s)
    period = spec.period_s or (spec.end_s - spec.start_s)
    phase = ((t_s - spec.start_s) % period) / period
    if spec.kind == "square":
        return a if phase < 0.5 else 0.0
    return a * (2.0 * phase if phase < 0.5 else 2.0 - 2.0 * phase)  # triangle


class _Obstacle:
    """Runtime state of one obstacle: its frame, its body and its ground truth."""

    def __init__(self, spec: ObstacleSpec, frame_id: int, period_s: float, key: str) -> None:
        self.spec = spec
        self.frame_id = frame_id
        self.k = spec.stiffness_n_m
        self.c = spec.damping_ns_m
        self.plane = spec.shape == "plane"
        self.p0 = np.array(spec.position_m, dtype=float)
        if self.plane:
            n = np.array(spec.normal, dtype=float)
            norm = float(np.linalg.norm(n))
            if norm < 1e-9:
                raise ContactError(f"{key}.normal", "must not be zero")
            self.normal = n / norm
            self.radius = 0.0
        else:
            self.normal = np.zeros(3)
            self.radius = float(spec.radius_m or 0.0)
        self.t_from = spec.start_s
        self.t_to = math.inf if spec.end_s is None else spec.end_s
        self.mounted = spec.body_mass_kg is not None
        # Body: displacement Y from rest and velocity V (world, 3-D), RK4 stage buffers.
        self.y = np.zeros(3)
        self.v = np.zeros(3)
        self.ys = np.zeros(3)
        self.vs = np.zeros(3)
        self.ky = np.zeros(3)  # previous stage's slope
        self.kv = np.zeros(3)
        self.dy = np.zeros(3)  # weighted slope sum over the sub-step
        self.dv = np.zeros(3)
        if spec.body_mass_kg is not None:  # self.mounted
            m = float(spec.body_mass_kg)
            self.inv_m = 1.0 / m
            self.km_over_m = spec.mount_stiffness_n_m / m
            self.cm_over_m = spec.mount_damping_ns_m / m
            # Exact one-period transition of the free body (no contact): x' = A x per axis.
            a = np.array([[0.0, 1.0], [-self.km_over_m, -self.cm_over_m]])
            self.phi = _expm2(a * period_s)
        self.force = np.zeros(3)  # on the robot, N
        self.recheck_s = -math.inf  # begin_cycle skips the kinematics before this time
        # ground truth of the last evaluation
        self.active = False
        self.force_n = 0.0
        self.penetration_m = 0.0
        self.gap_m = math.inf

    def present(self, t_s: float) -> bool:
        return self.t_from <= t_s < self.t_to

    def law(self, p: np.ndarray, vp: np.ndarray, ys: np.ndarray, vs: np.ndarray) -> float:
        """Gap, normal and force at a point state; writes ``self.force``, returns the gap."""
        if self.plane:
            n = self.normal
            gap = float(n @ (p - self.p0 - ys))
        else:
            r = p - self.p0 - ys
            dist = float(np.linalg.norm(r))
            n = self.normal
            if dist > 1e-12:
                np.divide(r, dist, out=n)
            gap = dist - self.radius
        self.gap_m = gap
        if gap >= 0.0:
            self.force[:] = 0.0
            self.active = False
            self.force_n = 0.0
            self.penetration_m = 0.0
            return gap
        rate = -float(n @ (vp - vs))  # d(penetration)/dt
        f = self.k * -gap + self.c * rate
        if f < 0.0:
            f = 0.0  # a damper must not pull the surfaces together
        np.multiply(n, f, out=self.force)
        self.active = True
        self.force_n = f
        self.penetration_m = -gap
        return gap


def _expm2(a: np.ndarray) -> np.ndarray:
    """exp of a 2x2 matrix (scaling and squaring with a Taylor series: build time only)."""
    s = max(0, int(math.ceil(math.log2(max(np.abs(a).max(), 1e-300)))) + 1)
    b = a / 2.0**s
    out = np.eye(2)
    term = np.eye(2)
    for k in range(1, 20):
        term = term @ b / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


class ContactModel:
    """All contacts of a scenario as one ``tau_ext_fn`` for :meth:`FlexibleJointPlant.advance`.

    Per cycle::

        fn = contacts.begin_cycle(plant.t_s, plant.q, plant.qd)  # None: nothing can touch
        plant.advance(tau_m, period_s, fn)
        contacts.end_cycle(plant.t_s, plant.q, plant.qd)        # steps bodies, fills truth

    Ground truth after :meth:`end_cycle`, at the cycle's end state: :attr:`tau_ext_nm`
    (n), and per contact (specs order) :attr:`active`, :attr:`force_n`,
    :attr:`penetration_m` (profiles: force and penetration 0, active while nonzero).
    """

    def __init__(
        self,
        model: pin.Model,
        specs: tuple[ContactSpec, ...] | list[ContactSpec],
        *,
        period_s: float,
        substep_s: float,
        key_prefix: str = "contacts",
    ) -> None:
        self.n = model.nv
        self.specs = tuple(specs)
        self.period_s = float(period_s)
        steps = max(1, int(np.ceil(period_s / substep_s - 1e-9)))  # as the plant cuts a cycle
        h = period_s / steps
        self._weights = (h / 6.0, h / 3.0, h / 3.0, h / 6.0)
        self._offsets = (0.0, 0.5 * h, 0.5 * h, h)  # stage state = x + offset * previous slope
        # A private copy with one operational frame per contact point: the plant's model and
        # Data stay untouched (adding frames would invalidate a Data built before).
        self.model = pin.Model(model)
        self._profiles: list[tuple[int, ProfileSpec]] = []
        self._obstacles: list[tuple[int, _Obstacle]] = []
        for i, spec in enumerate(self.specs):
            key = f"{key_prefix}[{i}]"
            if isinstance(spec, ProfileSpec):
                if not 1 <= spec.joint <= self.n:
                    raise ContactError(f"{key}.joint", f"must be in 1..{self.n}, got {spec.joint}")
                self._profiles.append((i, spec))
                continue
            if not self.model.existFrame(spec.link):
                names = sorted({f.name for f in self.model.frames} - {"universe"})
                raise ContactError(
                    f"{key}.link",
                    f"no link or frame {spec.link!r} in the URDF (known: {', '.join(names)})",
                )
            parent = self.model.frames[self.model.getFrameId(spec.link)]
            placement = parent.placement * pin.SE3(np.eye(3), np.array(spec.point_m, float))
            fid = self.model.addFrame(
                pin.Frame(
                    f"contact_{i}_{spec.name}",
                    parent.parentJoint,
                    self.model.getFrameId(spec.link),
                    placement,
                    pin.FrameType.OP_FRAME,
                )
            )
            self._obstacles.append((i, _Obstacle(spec, fid, self.period_s, key)))
        self.data = self.model.createData()
        m = len(self.specs)
        #: per contact: the joint (1-based) whose body carries it (profiles: their joint), and
        #: the kind of contact it makes (:func:`contact_kind_of`)
        self.link = tuple(
            spec.joint
            if isinstance(spec, ProfileSpec)
            else int(self.model.frames[self.model.getFrameId(spec.link)].parentJoint)
            for spec in self.specs
        )
        self.kind = tuple(contact_kind_of(spec) for spec in self.specs)
        #: ground truth per contact at the cycle's end: the point (world; profiles NaN) and
        #: the force on the robot (world; profiles NaN)
        self.point_m = np.full((m, 3), np.nan)
        self.force_vec_n = np.zeros((m, 3))
        for i, spec in enumerate(self.specs):
            if isinstance(spec, ProfileSpec):
                self.force_vec_n[i] = np.nan
        self.tau_ext_nm = np.zeros(self.n)
        self.active = np.zeros(m, dtype=bool)
        self.force_n = np.zeros(m)
        self.penetration_m = np.zeros(m)
        self._tau = np.zeros(self.n)  # returned to the plant; overwritten every stage
        self._stage = 0
        self._integrate = True
        self._truth_zero = True

    # ------------------------------------------------------------------ per cycle

    def begin_cycle(self, t_s: float, q: np.ndarray, qd: np.ndarray) -> ContactModel | None:
        """The callback for this cycle's ``advance``, or None when no contact can act."""
        self._stage = 0
        t_end = t_s + self.period_s
        for _, spec in self._profiles:
            if spec.start_s < t_end and t_s < spec.end_s:
                return self
        for _, ob in self._obstacles:
            if not (ob.t_from < t_end and t_s < ob.t_to):
                continue
            if t_s < ob.recheck_s:
                continue  # out of reach until then, even at a much higher speed (below)
            p, vp = self._point(ob, q, qd)
            ob.law(p, vp, ob.y, ob.v)
            speed = float(np.linalg.norm(vp)) + float(np.linalg.norm(ob.v))
            if ob.gap_m < _SKIP_FACTOR * speed * self.period_s + _SKIP_MARGIN_M:
                ob.recheck_s = -math.inf
                return self
            # The gap cannot close before it would at _SKIP_FACTOR times the present speed
            # plus _SKIP_SPEED_M_S: skip the kinematics until then (never past the window).
            closing = _SKIP_FACTOR * speed + _SKIP_SPEED_M_S
            ob.recheck_s = (
                max(t_s, ob.t_from) + (ob.gap_m - _SKIP_MARGIN_M) / closing - self.period_s
            )
        return None

    def end_cycle(self, t_s: float, q: np.ndarray, qd: np.ndarray, *, stepped: bool) -> None:
        """After ``advance``: step the bodies if the plant ran without us, record the truth.

        ``stepped`` is whether the callback from :meth:`begin_cycle` was passed to the plant.
        """
        if not stepped:
            for _, ob in self._obstacles:
                if ob.mounted and (ob.y.any() or ob.v.any()):
                    for axis in range(3):
                        y, v = ob.y[axis], ob.v[axis]
                        ob.y[axis] = ob.phi[0, 0] * y + ob.phi[0, 1] * v
                        ob.v[axis] = ob.phi[1, 0] * y + ob.phi[1, 1] * v
            # begin_cycle found every contact out of reach for the whole cycle: all zero.
            if not self._truth_zero:
                for i, _ in self._obstacles:
                    self.point_m[i] = np.nan
                    self.force_vec_n[i] = 0.0
                self.tau_ext_nm[:] = 0.0
                self.active[:] = False
                self.force_n[:] = 0.0
                self.penetration_m[:] = 0.0
                self._truth_zero = True
            return
        self._truth_zero = False
        self._integrate = False
        try:
            self.tau_ext_nm[:] = self(t_s, q, qd)
        finally:
            self._integrate = True
            self._stage = 0
        for i, ob in self._obstacles:
            # the last evaluation (this one) left the frame's placement in data.oMf
            self.point_m[i] = self.data.oMf[ob.frame_id].translation
            self.force_vec_n[i] = ob.force

    def __call__(self, t_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """tau_ext at one RK stage (the plant's callback)."""
        tau = self._tau
        tau[:] = 0.0
        for i, spec in self._profiles:
            v = profile_value_nm(spec, t_s)
            tau[spec.joint - 1] += v
            self.active[i] = v != 0.0
        stage = self._stage
        integrate = self._integrate
        for i, ob in self._obstacles:
            if ob.mounted:
                # The body's stage state from the previous stage's slope, as RK4 does for x.
                a = self._offsets[stage] if integrate else 0.0
                np.multiply(ob.ky, a, out=ob.ys)
                np.add(ob.ys, ob.y, out=ob.ys)
                np.multiply(ob.kv, a, out=ob.vs)
                np.add(ob.vs, ob.v, out=ob.vs)
                ys, vs = ob.ys, ob.vs
            else:
                ys = vs = ob.y  # zeros: a fixed obstacle never moves
            if ob.present(t_s):
                jac = pin.computeFrameJacobian(
                    self.model, self.data, q, ob.frame_id, pin.LOCAL_WORLD_ALIGNED
                )
                lin = jac[:3]
                p = self.data.oMf[ob.frame_id].translation
                vp = lin @ qd
                ob.law(p, vp, ys, vs)
                if ob.active:
                    tau += ob.force @ lin  # J^T F
            else:
                ob.force[:] = 0.0
                ob.active = False
                ob.force_n = ob.penetration_m = 0.0
            self.active[i] = ob.active
            self.force_n[i] = ob.force_n
            self.penetration_m[i] = ob.penetration_m
            if ob.mounted and integrate:
                # m Y'' = -F - k_m Y - c_m Y'  (the robot pushes the body with -F)
                np.copyto(ob.ky, vs)
                kv = ob.kv
                np.multiply(ys, -ob.km_over_m, out=kv)
                kv -= ob.cm_over_m * vs
                kv -= ob.inv_m * ob.force
                w = self._weights[stage]
                if stage == 0:
                    np.multiply(ob.ky, w, out=ob.dy)
                    np.multiply(kv, w, out=ob.dv)
                else:
                    ob.dy += w * ob.ky
                    ob.dv += w * kv
                if stage == 3:
                    ob.y += ob.dy
                    ob.v += ob.dv
        if integrate:
            self._stage = (stage + 1) & 3
        return tau

    # ------------------------------------------------------------------ helpers

    def _point(self, ob: _Obstacle, q: np.ndarray, qd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        jac = pin.computeFrameJacobian(
            self.model, self.data, q, ob.frame_id, pin.LOCAL_WORLD_ALIGNED
        )
        return self.data.oMf[ob.frame_id].translation.copy(), jac[:3] @ qd

    def point_position_m(self, index: int, q: np.ndarray) -> np.ndarray:
        """World position of contact ``index``'s point at ``q`` (tests, scenario design)."""
        ob = self._obstacle(index)
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[ob.frame_id].translation.copy()

    def point_jacobian(self, index: int, q: np.ndarray) -> np.ndarray:
        """Linear Jacobian (3 x n, world axes) of contact ``index``'s point."""
        ob = self._obstacle(index)
        return pin.computeFrameJacobian(
            self.model, self.data, q, ob.frame_id, pin.LOCAL_WORLD_ALIGNED
        )[:3].copy()

    def body_state(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Displacement and velocity of contact ``index``'s body (copies)."""
        ob = self._obstacle(index)
        return ob.y.copy(), ob.v.copy()

    def _obstacle(self, index: int) -> _Obstacle:
        for i, ob in self._obstacles:
            if i == index:
                return ob
        raise IndexError(f"contact {index} is not an obstacle")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)
