"""Where a single contact is and how hard it pushes: the Cartesian force from τ_ext.

A single point contact on link k with force F (world frame, on the robot) at point p loads the
joints with ``τ_ext = J_p(q)ᵀ F`` (J_p: the point's 3 x n linear Jacobian; its columns after k
are zero). The observers' residual r estimates τ_ext, so for any candidate point p the force
that best explains it is the weighted least-squares solution

    F(p) = argmin ‖W (J_p(q)ᵀ F − r)‖²,       W = diag(1 / threshold_j)

(each joint weighed by its own noise scale, the collision level). A candidate is accepted when
its force presses into the surface (``F · n_out < 0``: a contact pushes, it does not pull), its
misfit is within the residual's own error of the best one, and it leaves no joint's residual
above :data:`JOINT_LEFT_MAX` of its level unexplained; with a friction coefficient, its force
lies within atan(μ) of the surface's inward normal (where none does, the half-space alone).
**The link** is the earliest link with an accepted point, unless it has three joints or more
before it and another accepted link's best point costs (misfit and priors, below) under
:data:`LINK_COST_RATIO` of its best: then the least-cost one. Every point on a line of action
gives the same ``J_pᵀ F``, so a later link's points can reproduce an earlier link's torques (a
force through the axes of the joints between loads none of them) with a longer lever and a
smaller force, and a force through the axes after its link is explained by the earlier links
its line meets. Where the force is determined (three joints before the link) the costs often
tell them apart: the other link's fits need a force off its surface's normal, or a much larger
one. With fewer, or a family of points along the earliest link, the force is free there and
the force prior would prefer the longer lever: the earliest link is named, eq. 31's reading
made on the fit, with the larger force (the safe side for a limit). **The point** is the
accepted one of that link with the smallest cost including the priors, and the force's line of
action is the line through it along F. This is the point where the line of action of the
identified force meets the link's geometry: a point off the line would need a moment the
joints did not see.

**Candidates.** The URDF's ``<collision>`` shapes of every link (cylinders, capsules, boxes,
spheres, meshes: Pinocchio's geometry loader) sampled on their surface every
:data:`SURFACE_STEP_M` with outward normals (a mesh: its triangles, each with its face normal
turned away from the mesh's centroid, which is right for the convex hulls links are); a link
without collision geometry gets the solid cylinder its inertia implies (radius
``sqrt(2 I_axis / m)`` about the segment from its joint to the next joint, the same rule
:mod:`sim_bus.generated` uses), and the estimate says so (``geometry: "inertia cylinder"``).

**What the joints cannot tell.** A force has 3 unknowns: a contact on link k with k < 3 joints
before it (or at a posture where J_p's rank is under 3) leaves F under-determined; the
estimate says ``force_identifiable: false`` and gives the minimum-norm force. Points whose fit
is as good as the best one within the noise (``ambiguity_m``: how far apart they lie) cannot
be told apart; the confidence falls with that spread and with the share of the residual the
fit leaves unexplained. A contact force through the axes of the joints after its link looks
like a contact on an earlier link (eq. 31's ambiguity): a force normal to a roll link's coaxial
surface (dcra7's upper arm about J3, flange about J7) passes through its own joint's axis, and
one along the tool axis through the wrist centre. From the third link on the costs mostly name
the right one; before it (the upper arm's force through J3 looks like link 2's) the earliest
is named. The note lists the other links that explain the torques as well.

Built once (:class:`ContactEstimator`: the model's Data, the surfaces); :meth:`estimate` runs
once per identification, not per cycle, and allocates freely.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

__all__ = [
    "SURFACE_STEP_M",
    "ContactEstimate",
    "ContactEstimator",
    "LinkSurface",
    "link_surfaces",
]

#: Spacing of the candidate points on a link's surface (m): well under the 3 cm point-error goal.
SURFACE_STEP_M = 0.01
#: A link without collision geometry is a cylinder of at least this radius (m).
MIN_RADIUS_M = 0.02
#: Candidates whose misfit is within this share of the signal of the best one are "as good"
#: (they set ``ambiguity_m``): the residual's own model error is a few % of a contact's.
AMBIGUITY_SHARE = 0.02
#: Confidence halves per this much ambiguity (m).
AMBIGUITY_SCALE_M = 0.05
#: Misfit per joint (weighted: 1 = the joint's collision level, squared) the residual's own
#: error may leave: a fit within it of the best one is as good.
NOISE_COST = 0.01
#: An accepted point leaves no joint's residual unexplained above this share of its level
#: (the daemon's isolation fraction: above it, a joint saw the contact).
JOINT_LEFT_MAX = 0.5
#: Scale of the force prior (N): a force of this size costs as much as a joint's full collision
#: level left unexplained.
FORCE_SCALE_N = 1000.0
#: Scale of the friction-cone prior (N): a tangential force of this size costs as much as a
#: joint's full collision level left unexplained.
TANGENT_SCALE_N = 100.0
#: Coarse candidates are every this many-th fine surface point; the chosen one is refined on
#: the fine surface within REFINE_RADIUS_M.
COARSE_STRIDE = 4
REFINE_RADIUS_M = 0.04
#: From the third link on, a link other than the earliest accepted one is named when its best
#: cost is under this share of the earliest's (estimate: the link rule). Measured on the
#: identification benchmark's first posture: 1 (the least cost alone) 73 % of the links right
#: and 0.67 64 %, both naming link 5 for the issue's clamp (config/scenarios/clamp_hand.yaml,
#: link 4); 0.5 61 %, the clamp's link 4 kept; 0.4 and 0.33 55 %; the earliest alone 48 %.
LINK_COST_RATIO = 0.5


@dataclass(frozen=True)
class LinkSurface:
    """Candidate contact points of one link, in its joint's frame, with outward normals."""

    joint: int  # 1-based: link k is the body moved by joint k
    fine_points: np.ndarray  # (P, 3), every SURFACE_STEP_M
    fine_normals: np.ndarray  # (P, 3)
    source: str  # "collision geometry" or "inertia cylinder"

    @property
    def points(self) -> np.ndarray:
        """The coarse candidates (every COARSE_STRIDE-th fine point)."""
        return self.fine_points[::COARSE_STRIDE]

    @property
    def normals(self) -> np.ndarray:
        return self.fine_normals[::COARSE_STRIDE]


@dataclass(frozen=True)
class ContactEstimate:
    """The single-contact estimate at one instant (world frame, SI units)."""

    link: int
    point_m: tuple[float, float, float]
    force_n: tuple[float, float, float]
    magnitude_n: float
    #: the smallest and largest force of the fits as good as the best one (the range the
    #: joints cannot narrow; a limit is checked against the largest)
    magnitude_range_n: tuple[float, float]
    normal: tuple[float, float, float]
    misfit: float  # weighted residual left unexplained / weighted residual, 0..1
    ambiguity_m: float
    confidence: float
    force_identifiable: bool
    joints_before: int
    geometry: str
    note: str

    def as_fields(self) -> dict[str, Any]:
        return {
            "link": self.link,
            "point_m": [round(x, 4) for x in self.point_m],
            "force_n": [round(x, 2) for x in self.force_n],
            "force_magnitude_n": round(self.magnitude_n, 2),
            "force_magnitude_range_n": [round(x, 2) for x in self.magnitude_range_n],
            "line_of_action": {
                "point_m": [round(x, 4) for x in self.point_m],
                "direction": [
                    round(x / self.magnitude_n, 4) if self.magnitude_n > 0 else 0.0
                    for x in self.force_n
                ],
            },
            "surface_normal": [round(x, 4) for x in self.normal],
            "misfit": round(self.misfit, 4),
            "ambiguity_m": round(self.ambiguity_m, 4),
            "confidence": round(self.confidence, 3),
            "force_identifiable": self.force_identifiable,
            "joints_before_contact": self.joints_before,
            "geometry": self.geometry,
            "note": self.note,
        }


# --------------------------------------------------------------------------- surfaces


def _cylinder(radius: float, half_length: float, caps: bool) -> tuple[np.ndarray, np.ndarray]:
    n_around = max(8, int(math.ceil(2 * math.pi * radius / SURFACE_STEP_M)))
    n_along = max(2, int(math.ceil(2 * half_length / SURFACE_STEP_M)) + 1)
    t = np.linspace(0.0, 2 * math.pi, n_around, endpoint=False)
    z = np.linspace(-half_length, half_length, n_along)
    tt, zz = np.meshgrid(t, z)
    c, s = np.cos(tt).ravel(), np.sin(tt).ravel()
    pts = np.column_stack([radius * c, radius * s, zz.ravel()])
    nrm = np.column_stack([c, s, np.zeros_like(c)])
    if caps:
        rings = np.arange(SURFACE_STEP_M, radius, SURFACE_STEP_M)
        cap_p: list[np.ndarray] = []
        cap_n: list[np.ndarray] = []
        for sign in (-1.0, 1.0):
            cap_p.append(np.array([[0.0, 0.0, sign * half_length]]))
            cap_n.append(np.array([[0.0, 0.0, sign]]))
            for r in rings:
                k = max(6, int(math.ceil(2 * math.pi * r / SURFACE_STEP_M)))
                a = np.linspace(0.0, 2 * math.pi, k, endpoint=False)
                cap_p.append(
                    np.column_stack([r * np.cos(a), r * np.sin(a), np.full(k, sign * half_length)])
                )
                cap_n.append(np.tile([0.0, 0.0, sign], (k, 1)))
        pts = np.vstack([pts, *cap_p])
        nrm = np.vstack([nrm, *cap_n])
    return pts, nrm


def _sphere(radius: float) -> tuple[np.ndarray, np.ndarray]:
    k = max(12, int(math.ceil(4 * math.pi * radius**2 / SURFACE_STEP_M**2)))
    i = np.arange(k) + 0.5
    phi = np.arccos(1 - 2 * i / k)
    theta = math.pi * (1 + 5**0.5) * i
    nrm = np.column_stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)])
    return radius * nrm, nrm


def _box(half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    pts, nrm = [], []
    for axis in range(3):
        u, v = [a for a in range(3) if a != axis]
        nu = max(2, int(math.ceil(2 * half[u] / SURFACE_STEP_M)) + 1)
        nv = max(2, int(math.ceil(2 * half[v] / SURFACE_STEP_M)) + 1)
        gu, gv = np.meshgrid(np.linspace(-half[u], half[u], nu), np.linspace(-half[v], half[v], nv))
        for sign in (-1.0, 1.0):
            p = np.zeros((gu.size, 3))
            p[:, u], p[:, v], p[:, axis] = gu.ravel(), gv.ravel(), sign * half[axis]
            n = np.zeros_like(p)
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
    return np.vstack(pts), np.vstack(nrm)


def _shape_surface(shape: Any) -> tuple[np.ndarray, np.ndarray] | None:
    kind = type(shape).__name__
    if kind == "Cylinder":
        return _cylinder(float(shape.radius), float(shape.halfLength), caps=True)
    if kind == "Capsule":
        r, hl = float(shape.radius), float(shape.halfLength)
        p, n = _cylinder(r, hl, caps=False)
        sp, sn = _sphere(r)
        top = sn[:, 2] >= 0
        sp = sp + np.where(top[:, None], [0.0, 0.0, hl], [0.0, 0.0, -hl])
        return np.vstack([p, sp]), np.vstack([n, sn])
    if kind == "Sphere":
        return _sphere(float(shape.radius))
    if kind == "Box":
        return _box(np.asarray(shape.halfSide, dtype=float))
    if hasattr(shape, "vertices") and callable(shape.vertices):
        return _mesh(shape)
    return None


def _mesh(shape: Any) -> tuple[np.ndarray, np.ndarray] | None:
    """A mesh's triangles sampled every SURFACE_STEP_M, each with its face normal turned away
    from the mesh's centroid (links are convex-ish hulls). Pinocchio's loader has already
    applied the URDF's ``scale`` to the vertices (they are not scaled again here)."""
    v = np.asarray(shape.vertices(), dtype=float)
    n_tris = int(getattr(shape, "num_tris", 0))
    if not len(v):
        return None
    if not n_tris:  # a point cloud: the vertices, normals away from the centroid
        d = v - v.mean(axis=0)
        norm = np.linalg.norm(d, axis=1, keepdims=True)
        return v, np.divide(d, norm, out=np.zeros_like(d), where=norm > 1e-9)
    centroid = v.mean(axis=0)
    pts: list[np.ndarray] = []
    nrm: list[np.ndarray] = []
    for t in range(n_tris):
        tri = shape.tri_indices(t)
        a, b, c = v[tri[0]], v[tri[1]], v[tri[2]]
        n = np.cross(b - a, c - a)
        area2 = float(np.linalg.norm(n))
        if area2 < 1e-12:
            continue
        n = n / area2
        if n @ ((a + b + c) / 3.0 - centroid) < 0.0:
            n = -n
        m = max(
            1, int(math.ceil(max(np.linalg.norm(b - a), np.linalg.norm(c - a)) / SURFACE_STEP_M))
        )
        # barycentric grid: (i, j) with i + j <= m, the vertices and edges included
        ij = np.array([(i, j) for i in range(m + 1) for j in range(m + 1 - i)], dtype=float) / m
        p = a + ij[:, :1] * (b - a) + ij[:, 1:] * (c - a)
        pts.append(p)
        nrm.append(np.tile(n, (len(p), 1)))
    if not pts:
        return None
    return np.vstack(pts), np.vstack(nrm)


def _inertia_cylinder(model: pin.Model, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The solid cylinder of link k's mass and inertia about the segment to the next joint."""
    nxt = [j for j in range(1, model.njoints) if model.parents[j] == k]
    if nxt:
        end = np.asarray(model.jointPlacements[nxt[0]].translation, dtype=float)
    else:  # the last link: to its centre of mass and as far again
        end = 2.0 * np.asarray(model.inertias[k].lever, dtype=float)
    length = float(np.linalg.norm(end))
    inertia = model.inertias[k]
    mass = max(float(inertia.mass), 1e-9)
    axis = end / length if length > 1e-9 else np.array([0.0, 0.0, 1.0])
    i_axis = float(axis @ np.asarray(inertia.inertia) @ axis)
    radius = max(MIN_RADIUS_M, math.sqrt(max(2.0 * i_axis / mass, 0.0)))
    if nxt and length > 1e-9:
        # The next link's body begins where this segment ends: stop short of it by its own
        # radius, so two links' surfaces do not overlap there (a point in both would be
        # either link's).
        child = model.inertias[nxt[0]]
        r_child = math.sqrt(
            max(2.0 * float(np.asarray(child.inertia)[2, 2]) / max(float(child.mass), 1e-9), 0.0)
        )
        if length > 2.0 * r_child:
            length -= r_child
            end = axis * length
    half = max(length / 2.0, radius)
    pts, nrm = _cylinder(radius, half, caps=True)
    # Shape frame z along the segment, centred on its middle.
    z = axis
    x = np.cross(z, [1.0, 0.0, 0.0])
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    rot = np.column_stack([x, y, z])
    centre = end / 2.0 if length > 1e-9 else np.zeros(3)
    return pts @ rot.T + centre, nrm @ rot.T


def link_surfaces(urdf_path: str | Path, model: pin.Model) -> dict[int, LinkSurface]:
    """Candidate surface points per movable joint of ``model`` (1-based), in the joint frames.

    Collision geometry is read with Pinocchio's loader on the URDF's own full model and matched
    to ``model``'s joints by name (a reduced model keeps its names); links without any get
    their inertia cylinder.
    """
    urdf = Path(urdf_path)
    by_joint: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] = {}
    try:
        text = urdf.read_text()
        has = "<collision" in text
    except OSError:
        has = False
    if has:
        try:
            full = pin.buildModelFromUrdf(str(urdf))
            dirs = [str(p) for p in urdf.resolve().parents]
            geom = pin.buildGeomFromUrdf(
                full, str(urdf), pin.GeometryType.COLLISION, package_dirs=dirs
            )
        except (OSError, RuntimeError, ValueError, ET.ParseError):
            geom = None
        if geom is not None:
            for obj in geom.geometryObjects:
                name = full.names[obj.parentJoint]
                if obj.parentJoint == 0 or not model.existJointName(name):
                    continue
                k = model.getJointId(name)
                got = _shape_surface(obj.geometry)
                if got is None:
                    continue
                rot = np.asarray(obj.placement.rotation)
                pts = got[0] @ rot.T + np.asarray(obj.placement.translation)
                nrm = got[1] @ rot.T
                by_joint.setdefault(k, ([], []))
                by_joint[k][0].append(pts)
                by_joint[k][1].append(nrm)
    out: dict[int, LinkSurface] = {}
    for k in range(1, model.njoints):
        if k in by_joint:
            ps, ns = by_joint[k]
            out[k] = LinkSurface(k, np.vstack(ps), np.vstack(ns), "collision geometry")
        else:
            p, n = _inertia_cylinder(model, k)
            out[k] = LinkSurface(k, p, n, "inertia cylinder")
    return out


# --------------------------------------------------------------------------- the estimator


class ContactEstimator:
    """Single-contact force and point from a residual vector (module docstring).

    ``model``: the daemon's own model (its Data is private to this object);
    ``weights``: 1 / noise scale per joint (the collision thresholds' inverse).
    """

    def __init__(
        self,
        model: pin.Model,
        surfaces: dict[int, LinkSurface],
        weights: np.ndarray,
        friction_coefficient: float | None = None,
    ) -> None:
        self.model = model
        self.data = model.createData()
        self.n = model.nv
        self.surfaces = surfaces
        self.weights = np.asarray(weights, dtype=float).copy()
        #: Coulomb's μ of the friction cone a candidate's force must lie in (None: no cone)
        self.friction_coefficient = friction_coefficient

    @classmethod
    def from_model(
        cls,
        urdf_path: str | Path,
        model: pin.Model,
        thresholds_nm: np.ndarray,
        friction_coefficient: float | None = None,
    ) -> ContactEstimator:
        w = 1.0 / np.maximum(np.asarray(thresholds_nm, dtype=float), 1e-9)
        return cls(model, link_surfaces(urdf_path, model), w, friction_coefficient)

    def _kinematics(self, q: np.ndarray) -> None:
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def point_jacobians(
        self, q: np.ndarray, k: int, points_local: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """World points and their (P, 3, n) linear Jacobians on link k (after _kinematics)."""
        placement = self.data.oMi[k]
        rot = np.asarray(placement.rotation)
        origin = np.asarray(placement.translation)
        pts = points_local @ rot.T + origin
        jac = pin.getJointJacobian(self.model, self.data, k, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        jv, jw = jac[:3], jac[3:]  # (3, n) at the joint origin
        r = pts - origin  # (P, 3)
        # v_p = v_o + w x r  ->  column c: jv[:, c] + jw[:, c] x r
        cross = np.cross(jw.T[None, :, :], r[:, None, :])  # (P, n, 3)
        return pts, jv.T[None, :, :] + cross

    def estimate(
        self, q: np.ndarray, residual_nm: np.ndarray, links: range | list[int] | None = None
    ) -> ContactEstimate:
        """The best single contact explaining ``residual_nm`` at posture ``q``."""
        q = np.asarray(q, dtype=float)
        r = np.asarray(residual_nm, dtype=float)
        self._kinematics(q)
        w = self.weights
        b = w * r
        signal = float(b @ b)
        cand = list(links) if links is not None else list(range(1, self.n + 1))
        per_link: dict[int, tuple[np.ndarray, ...]] = {}
        for k in cand:
            surf = self.surfaces.get(k)
            if surf is None:
                continue
            per_link[k] = self._fit(q, k, surf.points, surf.normals, b)
        if not per_link:
            return self._nothing(r, cand)
        data_min = min(float(v[5].min()) for v in per_link.values())
        if not math.isfinite(data_min):
            return self._nothing(r, cand)
        # What the torques alone accept: a fit within the residual's own error of the best one.
        tol = data_min + AMBIGUITY_SHARE * signal + NOISE_COST * self.n
        # The link (module docstring): the earliest accepted one, or from the third link on one
        # that explains the torques at a clearly lower cost. Within the link, the priors choose
        # among the accepted points.
        # A point is accepted when its torques' misfit is within tol of the best one and it
        # leaves no joint's residual unexplained above JOINT_LEFT_MAX of that joint's level
        # (eq. 31's rule: a joint above it saw the contact, the fit must account for it).
        for v in per_link.values():
            v[5][v[6] > JOINT_LEFT_MAX] = np.inf
        joint_rule = any(float(v[5].min()) <= tol for v in per_link.values())
        if not joint_rule:
            for v in per_link.values():  # none leaves every joint explained: the torques alone
                v[5][:] = v[7]
        # The friction cone: a contact force lies within atan(μ) of the surface's inward
        # normal. Only the surface separates points on one line of action (they all give the
        # same J^T F); where no accepted point's force lies in its cone, the half-space alone.
        cone = self.friction_coefficient is not None and any(
            float(v[5][v[8]].min(initial=math.inf)) <= tol for v in per_link.values()
        )
        if cone:
            for v in per_link.values():
                v[5][~v[8]] = np.inf
        k = min(kk for kk, v in per_link.items() if float(v[5].min()) <= tol)
        rule = "the earliest that does"
        if k >= 3:
            # From three joints before it on, the force is determined at every candidate, and
            # the accepted links compare on their best cost (the misfit and the priors: the
            # force's size, its part off the normal). The earliest link alone named a force
            # through a roll joint's axis (J5's housing, the flange) or along the tool axis the
            # link before (benchmarks/identification.py, README).
            best = {
                kk: float(np.where(v[5] <= tol, v[2], np.inf).min())
                for kk, v in per_link.items()
                if float(v[5].min()) <= tol
            }
            # Another link replaces the earliest only at under LINK_COST_RATIO of its cost:
            # where the earliest has a family of points along it (the clamp: the
            # forearm's 134-507 N, best 0.126), the next link's longer lever explains the
            # torques with a smaller force at a lower cost (link 5: 132 N, 0.069) and the
            # torques cannot tell the two; the earliest, with the larger force, is the safe side.
            others = [kk for kk in best if kk != k and best[kk] < LINK_COST_RATIO * best[k]]
            if others:
                k = min(others, key=lambda kk: (best[kk], kk))
                rule = "the one that explains them at the least cost"
        pts, f, cost, normals, ata, data = per_link[k][:6]
        i = int(np.argmin(np.where(data <= tol, cost, np.inf)))
        # Refine on the chosen link around the chosen point, on the fine surface.
        surf = self.surfaces[k]
        near = np.linalg.norm(surf.fine_points - surf.points[i], axis=1) <= REFINE_RADIUS_M
        if near.any():
            fp, ff, fc, fn, fa, fd, fj, _, fcone = self._fit(
                q, k, surf.fine_points[near], surf.fine_normals[near], b
            )
            if joint_rule:
                fd[fj > JOINT_LEFT_MAX] = np.inf
            if cone:
                fd[~fcone] = np.inf
            j = int(np.argmin(np.where(fd <= tol, fc, np.inf)))
            if math.isfinite(float(fc[j])) and fd[j] <= tol:
                pts, f, cost, normals, ata, data, i = fp, ff, fc, fn, fa, fd, j
        cost_best = float(data[i])
        force = f[i]
        point = pts[i]
        spread = 0.0
        mag = float(np.linalg.norm(force))
        lo, hi = mag, mag
        for p2, f2, _, _, _, d2, _, _, _ in per_link.values():
            near_best = d2 <= tol
            if near_best.any():
                spread = max(spread, float(np.linalg.norm(p2[near_best] - point, axis=1).max()))
                m2 = np.linalg.norm(f2[near_best], axis=1)
                lo, hi = min(lo, float(m2.min())), max(hi, float(m2.max()))
        sv = np.linalg.eigvalsh(ata[i])
        identifiable = k >= 3 and bool(sv[0] > 1e-6 * max(sv[-1], 1e-30))
        misfit = math.sqrt(cost_best / signal) if signal > 0 else 1.0
        confidence = max(0.0, 1.0 - misfit) * 0.5 ** (spread / AMBIGUITY_SCALE_M)
        notes = []
        if not identifiable:
            notes.append(
                f"force not identifiable: link {k} has {k} joint(s) before it "
                "(a force has 3 unknowns); minimum-norm force given"
                if k < 3
                else "force not identifiable at this posture (the point's Jacobian has rank < 3)"
            )
        also = [kk for kk, v in sorted(per_link.items()) if kk != k and float(v[5].min()) <= tol]
        if also:
            notes.append(
                f"link(s) {', '.join(map(str, also))} explain the torques as well; link {k} is "
                + rule
            )
        if spread > 3 * SURFACE_STEP_M:
            notes.append(f"points up to {spread:.3f} m apart explain the torques as well")
        if k < self.n:
            notes.append(
                f"joints {k + 1}..{self.n} see no torque from link {k}: a force on a later "
                "link through their axes would look the same"
            )
        return ContactEstimate(
            link=k,
            point_m=(float(point[0]), float(point[1]), float(point[2])),
            force_n=(float(force[0]), float(force[1]), float(force[2])),
            magnitude_n=mag,
            magnitude_range_n=(lo, hi),
            normal=tuple(float(x) for x in normals[i]),  # type: ignore[arg-type]
            misfit=misfit,
            ambiguity_m=spread,
            confidence=confidence,
            force_identifiable=identifiable,
            joints_before=k,
            geometry=self.surfaces[k].source,
            note="; ".join(notes),
        )

    def force_at(
        self, q: np.ndarray, link: int, point_local: np.ndarray, residual: np.ndarray
    ) -> np.ndarray:
        """The force (world) explaining ``residual`` at a fixed point of ``link`` (its joint
        frame): the kind's force profile over a window at the identified point."""
        self._kinematics(np.asarray(q, dtype=float))
        _, jp = self.point_jacobians(q, link, np.asarray(point_local, dtype=float)[None, :])
        a = jp[0] * self.weights[:, None]
        f, *_ = np.linalg.lstsq(a, self.weights * np.asarray(residual, dtype=float), rcond=None)
        return np.asarray(f)

    def force_map(self, q: np.ndarray, link: int, point_local: np.ndarray) -> np.ndarray:
        """The 3 x n matrix taking a residual to the force at a fixed point of ``link`` (the
        weighted least squares of :meth:`force_at`), at posture ``q``."""
        self._kinematics(np.asarray(q, dtype=float))
        _, jp = self.point_jacobians(q, link, np.asarray(point_local, dtype=float)[None, :])
        a = jp[0] * self.weights[:, None]
        return np.asarray(np.linalg.pinv(a) * self.weights[None, :])

    def local_point(self, q: np.ndarray, link: int, point_world: np.ndarray) -> np.ndarray:
        """A world point in link ``link``'s joint frame at posture ``q``."""
        pin.forwardKinematics(self.model, self.data, np.asarray(q, dtype=float))
        m = self.data.oMi[link]
        return np.asarray(m.rotation).T @ (
            np.asarray(point_world, dtype=float) - np.asarray(m.translation)
        )

    def point_velocity(
        self, q: np.ndarray, qd: np.ndarray, link: int, point_local: np.ndarray
    ) -> np.ndarray:
        """World velocity of a point fixed on ``link``."""
        self._kinematics(np.asarray(q, dtype=float))
        _, jp = self.point_jacobians(q, link, np.asarray(point_local, dtype=float)[None, :])
        return np.asarray(jp[0].T @ np.asarray(qd, dtype=float))

    def _fit(
        self, q: np.ndarray, k: int, points: np.ndarray, normals_local: np.ndarray, b: np.ndarray
    ) -> tuple[np.ndarray, ...]:
        """World points, forces, weighted costs with the priors (inf: the force would pull),
        world normals, normal matrices, the torques' own misfit (no priors; inf: pulls), the
        largest joint's unexplained part (weighted), a copy of the misfit and whether the force
        lies in the friction cone (all true without one), of every candidate on link k (after
        _kinematics)."""
        w = self.weights
        pts, jp = self.point_jacobians(q, k, points)  # jp: (P, n, 3), the rows of J_p^T
        a = jp * w[None, :, None]  # W J_p^T
        ata = np.einsum("pni,pnj->pij", a, a)
        atb = np.einsum("pni,n->pi", a, b)
        # Least squares per point with a weak prior on the force's size (ridge 1 / FORCE_SCALE_N
        # per newton): among points the torques cannot tell apart it prefers the one needing
        # the smaller force instead of an arbitrary one near a joint's axis, where any torque
        # is "explained" by an absurd force; the prior's share is part of the misfit.
        # A contact force lies near the surface normal (the friction cone): its tangential part
        # costs 1 / TANGENT_SCALE_N per newton, squared. With it, the family of points and
        # forces that explain the same torques where fewer than three joints carry
        # information (a clamp seen by two parallel axes) shrinks to the point whose normal
        # fits.
        normals = normals_local @ np.asarray(self.data.oMi[k].rotation).T
        ridge = (1.0 / FORCE_SCALE_N) ** 2
        tangent = (1.0 / TANGENT_SCALE_N) ** 2
        prior = ridge * np.eye(3)[None] + tangent * (
            np.eye(3)[None] - np.einsum("pi,pj->pij", normals, normals)
        )
        f = np.linalg.solve(ata + prior, atb[..., None])[..., 0]
        fit = np.einsum("pni,pi->pn", a, f)
        cost = np.sum((fit - b[None, :]) ** 2, axis=1) + np.einsum("pi,pij,pj->p", f, prior, f)
        pushes = np.einsum("pi,pi->p", f, normals) < 0.0
        left = np.abs(fit - b[None, :])
        data = np.where(pushes, np.sum(left**2, axis=1), np.inf)
        mu = self.friction_coefficient
        if mu is None:
            in_cone = np.ones(len(f), dtype=bool)
        else:  # -F . n >= |F| cos(atan(mu))
            in_cone = -np.einsum("pi,pi->p", f, normals) >= np.linalg.norm(f, axis=1) / math.sqrt(
                1.0 + mu * mu
            )
        return (
            pts,
            f,
            np.where(pushes, cost, np.inf),
            normals,
            ata,
            data,
            left.max(axis=1),
            data.copy(),
            in_cone,
        )

    def _nothing(self, r: np.ndarray, cand: list[int]) -> ContactEstimate:
        return ContactEstimate(
            link=max(cand) if cand else 0,
            point_m=(math.nan,) * 3,  # type: ignore[arg-type]
            force_n=(math.nan,) * 3,  # type: ignore[arg-type]
            magnitude_n=math.nan,
            magnitude_range_n=(math.nan, math.nan),
            normal=(math.nan,) * 3,  # type: ignore[arg-type]
            misfit=1.0,
            ambiguity_m=math.inf,
            confidence=0.0,
            force_identifiable=False,
            joints_before=0,
            geometry="",
            note="no candidate point explains the residual with a pushing force",
        )
