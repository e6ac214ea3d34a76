"""Scenarios generated for any robot from its config and model: a free motion, one contact per link.

The shipped scenarios (``config/scenarios``) are written for dcra7. For any other robot,
:func:`generate` builds the same :class:`sim_bus.scenario.Scenario` objects from the config
alone, as YAML mappings validated by :func:`sim_bus.scenario.scenario_from_mapping` (exactly as
a file would be), so each can be printed (:func:`scenario_yaml`), written
(:func:`write_scenarios`, ``rtdaemon demo --write-scenarios DIR``), edited and loaded back. The
numbers in a mapping are rounded once (1e-4 deg, 1e-5 m) before validation: the YAML is what
runs. Deterministic: the only randomness is the posture search, drawn from ``seed``.

**free_motion_all** (expect: no detection). Every joint moves at once, one trapezoidal move
each, starting at rest at the middle of its range (a range wider than a turn is centred on 0):

* amplitude :data:`FREE_RANGE_FRACTION` of the range, at most :data:`FREE_AMPLITUDE_MAX_RAD`,
  so the arm stays at least a quarter of each range away from either limit; the direction
  alternates joint by joint (+, -, +, ...), so the motions do not all add up;
* cruise :data:`VELOCITY_FRACTION` of each joint's velocity limit (less when the amplitude is
  covered sooner), reached in :data:`ACCEL_TIME_S`;
* then the whole motion is checked against what each joint's drive can give: the inverse
  dynamics ``M(q) qdd + C(q, qd) qd + g(q)`` plus the reflected rotor inertia ``B qdd`` along
  the reference, sampled every :data:`EFFORT_SAMPLE_S`, must stay within
  :data:`EFFORT_FRACTION` of ``min(peak_torque_nm, torque_sensor_range_nm)``; if not, the
  motion is slowed by time scaling (velocities x s, accelerations x s^2) until it does. A
  posture whose gravity alone is above that raises :class:`GenerationError`.

**contact_link<k>**, one per link (expect: detected, link named, within a bound). Link k is the
body of joint k. The contact point is on the link, in its URDF body frame:

1. on its collision geometry when the URDF has one (mesh vertices, box corners, cylinder rims,
   sphere poles; meshes are found through ``package://`` by walking up from the URDF);
2. else on the axis between its joint and the next joint (the last link: to the flange; a
   zero-length segment: to the link's centre of mass);
3. where no such axis point has a lever of :data:`MIN_LEVER_M` about joint k (a roll link
   whose segment lies on its own joint's axis: a force there loads no joint that moves it),
   on a ring around that axis at the link's equivalent radius ``sqrt(2 I_axis / m)`` (the
   solid cylinder with the link's mass and rotational inertia about the segment).

The point is hit while joint k moves (the only joint that moves; the others hold the posture).
For every posture of a seeded search (:data:`POSTURE_SAMPLES` or more, inside the middle
:data:`POSTURE_RANGE_FRACTION` of each range) and every candidate point, the model's forward
kinematics gives the point's velocity ``v = J_p[:, k] qd_k`` at the hit; the obstacle is a
plane through the point with its normal ``-v / |v|`` (facing the approaching point), rigidly
supported (the clamp scenario's law: :data:`CONTACT_STIFFNESS_MIN_N_M` or stiffer, see
:data:`DETECT_TARGET_S`). Its force ``F n`` loads the joints with ``tau = J_p^T n F``.

**Which link eq. (31) can name** (the rule used for ``expect.link``). Joints after k never see
the force (their Jacobian columns are zero); joint k sees it through its lever; a joint before
k sees what ``J_p^T n`` gives it. With ``b_j = |J_p[:, j]^T n| / threshold_j`` (per newton of
force), the first joint to cross its threshold as the force grows is ``argmax b``, at
``F* = 1 / max b``; the daemon then names the highest joint whose residual stands above
``isolation_fraction`` of its threshold (rtdaemon/core/detect.py), i.e. the highest j with
``b_j >= isolation_fraction * max b``, at the static thresholds (the force builds while the
point is blocked and joint k at rest). That is the link expected. The residuals of a real
impact stray from these quasi-static ratios (the observers' transients while the arm is
jolted), so the search wants a *clear* verdict (:data:`CLEAR_FACTOR`): the named joint well
above the isolation fraction, every joint after it well below, at the static thresholds and at
those raised by joint k's velocity term alike. It ranks a clear verdict naming joint k first,
then any clear verdict, then the widest margin ``b_k / max b``, a long lever, and the point of
the link that leads in the direction of motion; while no posture gives a clear verdict naming
joint k it draws more (up to :data:`POSTURE_SAMPLES_MAX`). When joint k cannot be named, the
link the rule gives is expected instead, and the YAML's ``description`` says so (and says when
the verdict is not clear).

Every start posture (the free motion's and each contact's) is first simulated at rest, the
plant and drives alone, for :data:`REST_CHECK_S`: a posture the config's servo gains cannot hold
still (an oscillation that grows, :data:`REST_GROWTH_MAX`) is refused, the next best is tried
(for the free motion: :class:`GenerationError`), since a run there would end in a clipped
gauge, not in a test of detection.

Timing of a contact scenario: joint k starts from rest at :data:`START_S`, accelerates in
:data:`ACCEL_TIME_S` (or less if the drive's effort says so, as for the free motion) to a
cruise velocity at which the point moves at :data:`CONTACT_POINT_SPEED_M_S` (at most
:data:`VELOCITY_FRACTION` of the joint's limit), cruises :data:`PRE_CRUISE_S` and meets the
obstacle on the reference path; the reference goes on past it (the drive presses). The
detection bound is :data:`DELAY_FACTOR` x the quasi-static estimate ``F* / (k_eff v_point) +
1 / omega_o`` (``k_eff``: the obstacle in series with joint k's spring seen at the point;
the observer's time constant), at least :data:`DELAY_MIN_MS`.
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import yaml

from rtdaemon.config import Config
from rtdaemon.core.dynamics import flange_frame_id, model_from_config
from sim_bus.node import SimNode
from sim_bus.scenario import Scenario, scenario_from_mapping
from sim_bus.trajectory import TrapezoidProfile

__all__ = [
    "GeneratedScenario",
    "GenerationError",
    "generate",
    "generate_scenarios",
    "scenario_yaml",
    "write_scenarios",
]

#: Free motion: fraction of each joint's range it travels (from the middle: a quarter of the
#: range stays between the arm and either limit).
FREE_RANGE_FRACTION = 0.25
#: Free motion: at most this far per joint (a joint of several turns need not spin one).
FREE_AMPLITUDE_MAX_RAD = math.radians(45.0)
#: Cruise velocity as a fraction of the joint's velocity limit: fast enough to move every
#: dynamics term, with the other half of the limit left to the robot's own margin.
VELOCITY_FRACTION = 0.5
#: Time to reach cruise velocity (acceleration = v / this), before the effort check.
ACCEL_TIME_S = 0.2
#: Share of min(peak torque, strain-gauge range) a generated motion may use: the controller's
#: tracking and the contact still need headroom, and a gauge at full scale is a fault.
EFFORT_FRACTION = 0.6
#: Reference sampled this often for the effort check.
EFFORT_SAMPLE_S = 0.005
#: Every move starts after the arm has rested this long (the observers settle).
START_S = 0.2
#: The free motion's scenario ends this long after the last joint came to rest.
REST_AFTER_S = 0.3
#: Postures are drawn inside this middle fraction of each joint's range (clipped to +/- pi).
POSTURE_RANGE_FRACTION = 0.6
#: Postures tried per link (the first is the free motion's start posture), and how many more
#: are drawn, batch by batch, while none gives a clear verdict with joint k named.
POSTURE_SAMPLES = 48
POSTURE_SAMPLES_MAX = 480
#: A verdict is clear when the named joint's b is at least CLEAR_FACTOR x isolation_fraction
#: of max b and every joint after it at most isolation_fraction / CLEAR_FACTOR: the residuals
#: of a real impact stray from the quasi-static ratios (the observers' transients; measured up
#: to ~30 % on dcra7), so a ratio near the isolation fraction could fall either way.
CLEAR_FACTOR = 1.4
#: At most this many candidate points per link (evenly strided over the geometry's vertices).
MAX_POINTS = 240
#: A point closer than this to joint k's axis cannot be hit by joint k's motion.
MIN_LEVER_M = 0.02
#: Speed of the contact point at the hit: the paper's clamp (0.03 m/s) and its slow impacts
#: (0.5 m/s) bracket it.
CONTACT_POINT_SPEED_M_S = 0.2
#: Joint k cruises this long before the hit (the acceleration's transient has passed).
PRE_CRUISE_S = 0.15
#: The obstacle, rigidly supported: at least the clamp scenario's elastomer (ISO/TS 15066
#: Table A.3, upper arm/elbow, 30 N/mm; sim_bus/contact.py), stiffer where a short lever would
#: make that soft contact take longer than :data:`DETECT_TARGET_S` to load the joint to its
#: threshold, up to a hard fixture (1000 N/mm). Damping as the clamp's.
CONTACT_STIFFNESS_MIN_N_M = 30000.0
CONTACT_STIFFNESS_MAX_N_M = 1.0e6
CONTACT_DAMPING_NS_M = 100.0
#: Quasi-static time to the threshold the stiffness is chosen for.
DETECT_TARGET_S = 0.05
#: Detection bound: this many times the quasi-static estimate (the arm's other joints, the
#: servo and the daemon's reduced-speed request make the force grow slower than the estimate).
DELAY_FACTOR = 4.0
DELAY_MIN_MS = 60.0
#: The reference must go on past the obstacle at least this many times the angle that loads
#: joint k to the first threshold crossing (else the posture is not used).
PRESS_MARGIN = 3.0
#: Every start posture is first simulated at rest (the plant and drives alone) for this long:
#: the config's servo gains may not hold every posture still (a growing oscillation ends in a
#: clipped gauge, a sensor fault, not a test of detection). The posture is refused when the
#: joints' largest excursion from the start in the last quarter of that time is more than
#: REST_GROWTH_MAX times that of the second quarter (the first holds the start's transient)
#: and above REST_EXCURSION_FLOOR_RAD (below it, a settled arm's noise-level motion).
REST_CHECK_S = 0.4
REST_GROWTH_MAX = 1.5
REST_EXCURSION_FLOOR_RAD = 1e-4
#: The contact scenario ends this long after its detection bound.
CONTACT_TAIL_S = 0.2


class GenerationError(ValueError):
    """The robot's config leaves no motion the generator can make (said with the joint)."""


@dataclass(frozen=True)
class GeneratedScenario:
    """One generated scenario: the validated object, its YAML mapping and how it was planned."""

    scenario: Scenario
    mapping: dict[str, Any]
    #: contact scenarios: link number, frame, point source, margin, b per joint; {} otherwise
    plan: dict[str, Any]


# --------------------------------------------------------------------------- public API


def generate(cfg: Config, *, seed: int = 0) -> list[GeneratedScenario]:
    """The free motion and one contact per link, validated against ``cfg``."""
    gen = _Generator(cfg, seed)
    out = [gen.free_motion()]
    out += [gen.contact(k) for k in range(1, cfg.n_joints + 1)]
    return out


def generate_scenarios(cfg: Config, *, seed: int = 0) -> list[Scenario]:
    """Just the :class:`Scenario` objects of :func:`generate`."""
    return [g.scenario for g in generate(cfg, seed=seed)]


def scenario_yaml(g: GeneratedScenario) -> str:
    """The scenario as a YAML file a user can read, edit and load back."""
    head = [
        f"# Generated by sim_bus.generated for {g.mapping['name']}: edit freely, "
        "load with `rtdaemon simulate --scenario FILE`."
    ]
    if g.plan:
        p = g.plan
        head.append(
            f"# Contact point from the link's {p['point_source']}; margin "
            f"b_k / max b = {p['margin']:.2f} (1: joint {p['joint']} crosses first); "
            f"b per joint (1/N): {', '.join(f'{b:.3g}' for b in p['b_per_n'])}."
        )
    return "\n".join(head) + "\n" + yaml.safe_dump(_plain(g.mapping), sort_keys=False, width=96)


def write_scenarios(cfg: Config, directory: str | Path, *, seed: int = 0) -> list[Path]:
    """Write every generated scenario as ``<name>.yaml`` into ``directory``."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    paths = []
    for g in generate(cfg, seed=seed):
        p = d / f"{g.mapping['name']}.yaml"
        p.write_text(scenario_yaml(g))
        paths.append(p)
    return paths


# --------------------------------------------------------------------------- helpers


def _plain(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple | np.ndarray):
        return [_plain(x) for x in v]
    if isinstance(v, np.floating | float):
        return float(v)
    if isinstance(v, np.integer):
        return int(v)
    return v


def _deg(rad: float) -> float:
    return round(math.degrees(float(rad)), 4)


def _deg_in(rad: float, lo: float, hi: float) -> float:
    """Rounded degrees, kept inside [lo, hi] (rad) after rounding."""
    d = _deg(rad)
    lo_d, hi_d = math.ceil(math.degrees(lo) * 1e4) / 1e4, math.floor(math.degrees(hi) * 1e4) / 1e4
    return min(max(d, lo_d), hi_d)


def _m(x: Any) -> list[float]:
    return [round(float(v), 5) for v in x]


def _move_profile(q_from: float, mv: dict[str, Any]) -> TrapezoidProfile:
    return TrapezoidProfile(
        [q_from],
        [math.radians(mv["to_deg"])],
        math.radians(mv["velocity_deg_s"]),
        math.radians(mv["acceleration_deg_s2"]),
        t_start_s=mv["start_s"],
    )


class _Generator:
    def __init__(self, cfg: Config, seed: int) -> None:
        self.cfg = cfg
        self.rng = np.random.default_rng(seed)
        self.model = model_from_config(cfg)
        self.data = self.model.createData()
        self.n = cfg.n_joints
        self.lo = cfg.joint_array("position_min_rad").astype(float)
        self.hi = cfg.joint_array("position_max_rad").astype(float)
        self.vmax = cfg.joint_array("max_velocity_rad_s").astype(float)
        self.b_rotor = cfg.joint_array("motor_inertia_kgm2").astype(float)
        self.k_joint = cfg.joint_array("stiffness_nm_rad").astype(float)
        self.effort = EFFORT_FRACTION * np.minimum(
            cfg.joint_array("peak_torque_nm"), cfg.joint_array("torque_sensor_range_nm")
        )
        det = cfg.detection
        self.thr = np.asarray(det.thresholds_nm, dtype=float)
        self.kv = np.asarray(det.velocity_gain_nms_rad, dtype=float)
        self.iso = det.isolation_fraction
        self.omega_o = float(np.min(cfg.observer.omega_o_rad_s))
        # the middle of each range; a range of more than a turn is centred on 0
        mid = 0.5 * (self.lo + self.hi)
        wide = (self.hi - self.lo) > 2.0 * math.pi
        self.q_mid = np.where(wide, np.clip(0.0, self.lo, self.hi), mid)
        half = 0.5 * POSTURE_RANGE_FRACTION * np.minimum(self.hi - self.lo, 2.0 * math.pi)
        self.post_lo = np.maximum(self.q_mid - half, self.lo)
        self.post_hi = np.minimum(self.q_mid + half, self.hi)
        self.points = _link_points(cfg, self.model)

    # ------------------------------------------------------------------ effort

    def _gravity(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(pin.computeGeneralizedGravity(self.model, self.data, q))

    def _effort_scale(self, q0: np.ndarray, moves: list[dict[str, Any]], t_end_s: float) -> float:
        """Largest s <= 1 with |g| + s^2 |tau_dyn| within the effort at every sample."""
        profiles = [(mv["joint"] - 1, _move_profile(q0[mv["joint"] - 1], mv)) for mv in moves]
        s2 = 1.0
        q, qd, qdd = q0.copy(), np.zeros(self.n), np.zeros(self.n)
        for t in np.arange(0.0, t_end_s + EFFORT_SAMPLE_S, EFFORT_SAMPLE_S):
            for j, prof in profiles:
                pq, pqd = prof.sample(float(t))
                q[j], qd[j], qdd[j] = pq[0], pqd[0], prof.acceleration(float(t))[0]
            g = self._gravity(q)
            tau = np.asarray(pin.rnea(self.model, self.data, q, qd, qdd)) + self.b_rotor * qdd
            room = self.effort - np.abs(g)
            if np.any(room <= 0.0):
                j = int(np.argmin(room))
                raise GenerationError(
                    f"joint {j + 1} ({self.cfg.joints[j].name}): gravity alone "
                    f"{abs(g[j]):.1f} Nm at the generated posture is above "
                    f"{EFFORT_FRACTION:g} x its torque limit ({self.effort[j]:.1f} Nm)"
                )
            dyn = np.abs(tau - g)
            with np.errstate(divide="ignore"):
                s2 = min(
                    s2, float(np.min(np.where(dyn > 0, room / np.maximum(dyn, 1e-12), np.inf)))
                )
        return math.sqrt(min(s2, 1.0))

    def _fit_moves(self, q0: np.ndarray, moves: list[dict[str, Any]]) -> float:
        """Slow ``moves`` (in place) until the drives can give them; returns their end time."""
        for _ in range(8):
            t_end = max(
                mv["start_s"] + _move_profile(q0[mv["joint"] - 1], mv).move_duration_s[0]
                for mv in moves
            )
            s = self._effort_scale(q0, moves, t_end)
            if s >= 0.999:
                return t_end
            for mv in moves:
                mv["velocity_deg_s"] = round(mv["velocity_deg_s"] * s * 0.98, 4)
                mv["acceleration_deg_s2"] = round(mv["acceleration_deg_s2"] * (s * 0.98) ** 2, 4)
        raise GenerationError(
            "the generated motion does not fit the drives' torque limits after 8 slow-downs"
        )

    # ------------------------------------------------------------------ free motion

    def free_motion(self) -> GeneratedScenario:
        q0 = self.q_mid.copy()
        rng = np.minimum(self.hi - self.lo, 2.0 * math.pi)
        moves = []
        for j in range(self.n):
            amp = min(FREE_RANGE_FRACTION * rng[j], FREE_AMPLITUDE_MAX_RAD)
            sign = 1.0 if j % 2 == 0 else -1.0
            v = VELOCITY_FRACTION * self.vmax[j]
            moves.append(
                {
                    "joint": j + 1,
                    "to_deg": _deg_in(q0[j] + sign * amp, self.lo[j], self.hi[j]),
                    "velocity_deg_s": round(math.degrees(v), 4),
                    "acceleration_deg_s2": round(math.degrees(v / ACCEL_TIME_S), 4),
                    "start_s": START_S,
                }
            )
        q0 = np.radians([_deg(x) for x in q0])
        t_end = self._fit_moves(q0, moves)
        self._holds_still(q0)
        mapping = {
            "name": "free_motion_all",
            "description": (
                f"Generated for {self.cfg.robot.name}: every joint moves at once "
                f"from the middle of its range, {FREE_RANGE_FRACTION:g} of the "
                f"range (at most {math.degrees(FREE_AMPLITUDE_MAX_RAD):g} deg), at "
                f"up to {VELOCITY_FRACTION:g} of its velocity limit, within "
                f"{EFFORT_FRACTION:g} of its torque limit; no contact: no alarm "
                "allowed."
            ),
            "duration_s": round(t_end + REST_AFTER_S, 3),
            "initial_q_deg": [_deg(x) for x in q0],
            "trajectory": moves,
            "contacts": [],
            "obey_stop": True,
            "expect": {"detect": False, "link": None},
        }
        return GeneratedScenario(self._build(mapping), mapping, {})

    # ------------------------------------------------------------------ contacts

    def _postures(self, first: bool) -> np.ndarray:
        draws = self.rng.uniform(
            self.post_lo,
            self.post_hi,
            size=(POSTURE_SAMPLES - 1 if first else POSTURE_SAMPLES, self.n),
        )
        return np.vstack([self.q_mid[None, :], draws]) if first else draws

    def _verdict(self, b: np.ndarray, k: int) -> tuple[int, bool]:
        """The link eq. 31 names for joint sensitivities ``b`` (the module docstring's rule)
        and whether that verdict is clear (:data:`CLEAR_FACTOR`)."""
        ratio = b / b.max()
        named = int(np.flatnonzero(ratio >= self.iso)[-1]) + 1
        clear = bool(
            ratio[named - 1] >= CLEAR_FACTOR * self.iso
            and np.all(ratio[named:k] <= self.iso / CLEAR_FACTOR)
        )
        return named, clear

    def _jacobians(self, q: np.ndarray, k: int, pts_world: np.ndarray) -> np.ndarray:
        """Linear Jacobians (m x 3 x n) of points fixed to joint k's body, world axes."""
        pin.computeJointJacobians(self.model, self.data, q)
        j6 = np.asarray(
            pin.getJointJacobian(self.model, self.data, k, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        )
        r = pts_world - self.data.oMi[k].translation  # m x 3
        w = j6[3:].T  # n x 3: angular part, column by column
        cross = np.cross(w[None, :, :], r[:, None, :])  # m x n x 3: w_j x r_i
        return j6[None, :3, :] + cross.transpose(0, 2, 1)

    def contact(self, k: int) -> GeneratedScenario:
        frame_name, frame_id, pts_local, source = self.points[k]
        j = k - 1
        # the best point of each posture, then the postures best first
        found: list[tuple[tuple[float, ...], int, dict[str, Any]]] = []
        postures = self._postures(first=True)
        n_posture = -1
        while True:
            n_posture += 1
            if n_posture == len(postures):
                clear_k = any(f[0][0] == 2 for f in found)
                if clear_k or len(postures) >= POSTURE_SAMPLES_MAX:
                    break
                postures = np.vstack([postures, self._postures(first=False)])
            q = postures[n_posture]
            best: tuple[float, ...] | None = None
            best_data: dict[str, Any] = {}
            if np.any(np.abs(self._gravity(q)) >= self.effort):
                continue
            pin.framesForwardKinematics(self.model, self.data, q)
            of = self.data.oMf[frame_id]
            pw = pts_local @ np.asarray(of.rotation).T + np.asarray(of.translation)
            jl = self._jacobians(q, k, pw)
            v = jl[:, :, j]  # m x 3: the point's velocity per rad/s of joint k
            lever = np.linalg.norm(v, axis=1)
            ok = lever >= MIN_LEVER_M
            if not ok.any():
                continue
            vhat = v / np.maximum(lever, 1e-12)[:, None]
            a = np.abs(np.einsum("mij,mi->mj", jl, vhat))  # |J_p^T n| per newton
            qd_hit = np.minimum(
                VELOCITY_FRACTION * self.vmax[j], CONTACT_POINT_SPEED_M_S / np.maximum(lever, 1e-12)
            )
            b_static = a / self.thr
            thr_moving = self.thr[None, :].repeat(len(a), 0)
            thr_moving[:, j] += self.kv[j] * qd_hit
            b_moving = a / thr_moving
            margin = np.minimum(
                b_static[:, j] / b_static.max(axis=1), b_moving[:, j] / b_moving.max(axis=1)
            )
            lead = np.einsum("mi,mi->m", vhat, pw - pw.mean(axis=0))
            span = max(float(lead.max() - lead.min()), 1e-9)
            for sign in (1.0, -1.0):
                for i in np.flatnonzero(ok & self._fits(j, q[j], sign, qd_hit)):
                    # a clear verdict naming joint k, then any clear one, then joint k
                    # first, then a long lever (a faster, clearer contact), then the point
                    # that leads in the direction of motion
                    named, clear = self._verdict(b_static[i], k)
                    named_m, clear_m = self._verdict(b_moving[i], k)
                    clear = clear and clear_m and named == named_m
                    rank = 2 if clear and named == k else 1 if clear else 0
                    score = (
                        rank,
                        round(min(float(margin[i]), 1.0), 1),
                        round(float(lever[i]), 2),
                        float((lead[i] - lead.min()) / span),
                    )
                    if best is None or score > best:
                        best = score
                        best_data = {
                            "q": q.copy(),
                            "i": int(i),
                            "sign": sign,
                            "lever": float(lever[i]),
                            "qd": float(qd_hit[i]),
                            "point_world": pw[i].copy(),
                            "n": -sign * vhat[i],
                            "b": b_moving[i].copy(),
                            "b_static": b_static[i].copy(),
                            "margin": float(margin[i]),
                            "clear": clear,
                        }
            if best is not None:
                found.append((best, -n_posture, best_data))
        found.sort(key=lambda f: (f[0], f[1]), reverse=True)
        refused = []
        for _, _, data in found:
            try:
                return self._contact_scenario(k, frame_name, pts_local, source, data)
            except GenerationError as err:  # the run-up is beyond the drives: next posture
                refused.append(str(err))
        raise GenerationError(
            f"link {k} ({frame_name}): no posture and point that joint "
            f"{k} ({self.cfg.joints[j].name}) moves within its limits"
            + (f" ({refused[0]})" if refused else "")
        )

    def _fits(self, j: int, q_hit: float, sign: float, qd_hit: np.ndarray) -> np.ndarray:
        """Per point: joint j's run-up to the hit (at that point's speed) inside the limits,
        with room past the hit to press (a tenth of the run-up at least)."""
        pre = qd_hit * ACCEL_TIME_S / 2.0 + qd_hit * PRE_CRUISE_S
        start = q_hit - sign * pre
        past = q_hit + sign * 0.1 * pre
        return (
            (start >= self.lo[j])
            & (start <= self.hi[j])
            & (past >= self.lo[j])
            & (past <= self.hi[j])
        )

    def _contact_scenario(
        self, k: int, frame_name: str, pts_local: np.ndarray, source: str, d: dict[str, Any]
    ) -> GeneratedScenario:
        j = k - 1
        sign, qd = d["sign"], d["qd"]
        q_hit = np.radians([_deg(x) for x in d["q"]])
        acc = qd / ACCEL_TIME_S
        pre = qd * ACCEL_TIME_S / 2.0 + qd * PRE_CRUISE_S
        q0 = q_hit.copy()
        q0[j] = math.radians(_deg(q_hit[j] - sign * pre))
        # the expected link by the rule of the module docstring, at the static thresholds
        # (the force builds while the point is blocked, joint k at rest)
        b = d["b_static"]
        named, _ = self._verdict(b, k)
        f_star = 1.0 / float(d["b"].max())  # the first crossing, velocity term included
        # stiffness for F* in DETECT_TARGET_S at the point's speed, within the bounds; in
        # series with joint k's spring seen at the point
        v_point = d["lever"] * qd
        k_c = float(
            np.clip(
                f_star / (DETECT_TARGET_S * v_point),
                CONTACT_STIFFNESS_MIN_N_M,
                CONTACT_STIFFNESS_MAX_N_M,
            )
        )
        k_c = float(round(k_c, -3))
        k_eff = 1.0 / (1.0 / k_c + d["lever"] ** 2 / self.k_joint[j])
        t_est_s = f_star / (k_eff * d["lever"] * qd) + 1.0 / self.omega_o
        bound_ms = max(DELAY_MIN_MS, DELAY_FACTOR * t_est_s * 1e3)
        # the reference presses on past the obstacle for the whole bound, within the limits
        press = qd * (bound_ms / 1e3 + CONTACT_TAIL_S)
        to = q_hit[j] + sign * press
        to = float(np.clip(to, self.lo[j], self.hi[j]))
        # a limit close behind the obstacle would stop the drive before it presses hard
        # enough: the joint needs PRESS_MARGIN x the angle that loads it to F* (quasi-static)
        if abs(to - q_hit[j]) < PRESS_MARGIN * f_star / (k_eff * d["lever"]):
            raise GenerationError(
                f"joint {k}: its limit is too close past the obstacle to press it to the threshold"
            )
        mv = {
            "joint": k,
            "to_deg": _deg_in(to, self.lo[j], self.hi[j]),
            "velocity_deg_s": round(math.degrees(qd), 4),
            "acceleration_deg_s2": round(math.degrees(acc), 4),
            "start_s": START_S,
        }
        moves = [mv]
        self._fit_moves(q0, moves)
        self._holds_still(q0)
        # where the reference meets the obstacle (after any slow-down): the obstacle is placed
        # at the point's position on the reference path at q_hit, so only the time moves
        prof = _move_profile(q0[j], mv)
        t_hit = _time_at(prof, q_hit[j])
        duration = t_hit + bound_ms / 1e3 + CONTACT_TAIL_S
        point = _m(pts_local[d["i"]])
        pin.framesForwardKinematics(self.model, self.data, q_hit)
        of = self.data.oMf[self.model.getFrameId(frame_name)]
        p_hit = np.asarray(of.rotation) @ np.asarray(point) + np.asarray(of.translation)
        normal = d["n"] / np.linalg.norm(d["n"])
        why = (
            ""
            if named == k
            else f" No posture tried names joint {k} clearly (margin {d['margin']:.2f}): eq. 31 "
            f"names link {named}."
        ) + (
            ""
            if d["clear"]
            else " The verdict is not clear: the ratios lie near the isolation fraction."
        )
        mapping = {
            "name": f"contact_link{k}",
            "description": (
                f"Generated for {self.cfg.robot.name}: joint {k} "
                f"({self.cfg.joints[j].name}) moves {frame_name} at "
                f"{math.degrees(qd):.1f} deg/s into a rigidly supported plane "
                f"({k_c / 1e3:g} N/mm); the point ({source}, lever "
                f"{d['lever']:.3f} m) meets it at "
                f"{d['lever'] * qd:.2f} m/s at t = {t_hit:.3f} s on the reference." + why
            ),
            "duration_s": round(duration, 3),
            "initial_q_deg": [_deg(x) for x in q0],
            "trajectory": moves,
            "contacts": [
                {
                    "kind": "obstacle",
                    "name": f"plane_link{k}",
                    "link": frame_name,
                    "point_m": point,
                    "shape": "plane",
                    "position_m": _m(p_hit),
                    "normal": [round(float(x), 6) + 0.0 for x in normal],
                    "stiffness_n_m": k_c,
                    "damping_ns_m": CONTACT_DAMPING_NS_M,
                }
            ],
            "obey_stop": True,
            "expect": {"detect": True, "link": named, "max_delay_ms": round(bound_ms, 1)},
        }
        plan = {
            "link": k,
            "joint": k,
            "frame": frame_name,
            "point_source": source,
            "margin": d["margin"],
            "clear": d["clear"],
            "b_per_n": [float(x) for x in b],
            "named": named,
            "t_hit_s": t_hit,
            "lever_m": d["lever"],
            "point_speed_m_s": d["lever"] * qd,
            "estimate_ms": t_est_s * 1e3,
        }
        return GeneratedScenario(self._build(mapping), mapping, plan)

    def _holds_still(self, q0: np.ndarray) -> None:
        """Raise :class:`GenerationError` if the simulated arm cannot rest at ``q0``."""
        rest = self._build(
            {
                "name": "rest_check",
                "description": "the start posture at rest",
                "duration_s": REST_CHECK_S,
                "initial_q_deg": [_deg(x) for x in q0],
                "obey_stop": True,
                "expect": {"detect": False, "link": None},
            }
        )
        node = SimNode(self.cfg, rest, None)
        node.run_cycles(int(round(REST_CHECK_S / self.cfg.cycle.period_s)))
        q = node.truth_arrays()["q_rad"]
        excursion = np.abs(q - q[0]).max(axis=1)
        quarter = max(len(excursion) // 4, 1)
        first = float(excursion[quarter : 2 * quarter].max())
        last = float(excursion[-quarter:].max())
        if last > REST_GROWTH_MAX * max(first, REST_EXCURSION_FLOOR_RAD):
            raise GenerationError(
                f"the simulated arm does not hold the posture {np.round(np.degrees(q0), 1)} "
                f"deg still: its excursion grows from {first * 1e3:.2f} to {last * 1e3:.2f} "
                f"mrad in {REST_CHECK_S:g} s (sim gains)"
            )

    def _build(self, mapping: dict[str, Any]) -> Scenario:
        return scenario_from_mapping(
            _plain(mapping), self.cfg, source_path=f"<generated {mapping['name']}>"
        )


def _time_at(prof: TrapezoidProfile, q: float) -> float:
    """First time the (single-joint, monotonic) profile reaches ``q`` (bisection)."""
    t0 = prof.t_start_s
    t1 = t0 + float(prof.move_duration_s[0])
    q_from = float(prof.q_from_rad[0])
    total = float(prof.q_to_rad[0]) - q_from
    want = (q - q_from) / total if total else 1.0
    for _ in range(60):
        tm = 0.5 * (t0 + t1)
        s = (float(prof.sample(tm)[0][0]) - q_from) / total if total else 1.0
        t0, t1 = (tm, t1) if s < want else (t0, tm)
    return round(t1, 4)


# --------------------------------------------------------------------------- contact points


def _link_points(cfg: Config, model: pin.Model) -> dict[int, tuple[str, int, np.ndarray, str]]:
    """Per joint k (1-based): the body frame of its link, candidate points in that frame and
    where they come from (see the module docstring for the order)."""
    geometry = _collision_points(cfg, model)
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    flange = flange_frame_id(model)
    out = {}
    for k in range(1, model.njoints):
        fid = next(
            i
            for i, f in enumerate(model.frames)
            if f.parentJoint == k and f.type == pin.FrameType.BODY
        )
        frame = model.frames[fid]
        in_frame = frame.placement  # the body frame in its joint's frame
        pts_joint = geometry.get(k)
        source = "collision geometry"
        if pts_joint is None or len(pts_joint) == 0:
            pts_joint, source = _axis_points(model, k, flange)
        pts = np.asarray([in_frame.actInv(p) for p in pts_joint], dtype=float)
        if len(pts) > MAX_POINTS:
            pts = pts[np.linspace(0, len(pts) - 1, MAX_POINTS).round().astype(int)]
        out[k] = (frame.name, fid, pts, source)
    return out


def _axis_points(model: pin.Model, k: int, flange: int) -> tuple[np.ndarray, str]:
    """Points on the axis from joint k to the next joint (in joint k's frame), plus a ring at
    the link's equivalent radius when the axis has no lever about joint k."""
    children = [i for i in range(k + 1, model.njoints) if model.parents[i] == k]
    if children:
        end = np.asarray(model.jointPlacements[children[0]].translation)
    else:
        fr = model.frames[flange]
        end = np.asarray(fr.placement.translation) if fr.parentJoint == k else np.zeros(3)
    inertia = model.inertias[k]
    if np.linalg.norm(end) < 1e-6:
        end = np.asarray(inertia.lever)
    axis_pts = np.outer(np.linspace(0.25, 1.0, 4), end)
    axis = _joint_axis(model, k)
    lever = np.linalg.norm(np.cross(axis[None, :], axis_pts), axis=1)
    if np.any(lever >= MIN_LEVER_M):
        return axis_pts, "axis to the next joint"
    # the segment's direction (none at all: a ring around the joint's own axis)
    seg = end / float(np.linalg.norm(end)) if np.linalg.norm(end) > 1e-9 else axis
    mass = max(float(inertia.mass), 1e-9)
    i_axis = float(seg @ np.asarray(inertia.inertia) @ seg)
    radius = max(math.sqrt(2.0 * i_axis / mass), MIN_LEVER_M * 1.5)
    e1 = np.cross(seg, [1.0, 0.0, 0.0])
    if np.linalg.norm(e1) < 1e-6:
        e1 = np.cross(seg, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(seg, e1)
    ring = [
        c + radius * (math.cos(t) * e1 + math.sin(t) * e2)
        for c in axis_pts
        for t in np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
    ]
    return np.asarray(ring), f"surface at its equivalent radius {radius:.3f} m"


def _joint_axis(model: pin.Model, k: int) -> np.ndarray:
    """Joint k's motion axis in its own frame (the angular part of its motion subspace)."""
    data = model.createData()
    q = pin.neutral(model)
    pin.computeJointJacobians(model, data, q)
    jac = np.asarray(pin.getJointJacobian(model, data, k, pin.ReferenceFrame.LOCAL))
    w = jac[3:, model.idx_vs[k]]
    n = float(np.linalg.norm(w))
    return w / n if n > 1e-12 else np.zeros(3)


def _collision_points(cfg: Config, model: pin.Model) -> dict[int, np.ndarray]:
    """Collision-geometry points per joint of ``model`` (in the joint's frame), from the URDF.

    Read with Pinocchio's geometry loader on the URDF's own model (the config's model may have
    locked joints: geometry is matched by joint name). A URDF without collision elements, or
    whose meshes cannot be found, gives {} for the links concerned.
    """
    urdf = Path(cfg.urdf_path)
    try:
        if "<collision" not in urdf.read_text():
            return {}
        full = pin.buildModelFromUrdf(str(urdf))
        dirs = [str(p) for p in urdf.resolve().parents]
        geom = pin.buildGeomFromUrdf(full, str(urdf), pin.GeometryType.COLLISION, package_dirs=dirs)
    except (OSError, RuntimeError, ValueError, ET.ParseError):
        return {}
    out: dict[int, list[np.ndarray]] = {}
    for obj in geom.geometryObjects:
        name = full.names[obj.parentJoint]
        if obj.parentJoint == 0 or not model.existJointName(name):
            continue
        k = model.getJointId(name)
        local = _shape_points(obj.geometry)
        if local is None or not len(local):
            continue
        pts = local @ np.asarray(obj.placement.rotation).T + np.asarray(obj.placement.translation)
        out.setdefault(k, []).append(pts)
    return {k: np.vstack(v) for k, v in out.items()}


def _shape_points(shape: Any) -> np.ndarray | None:
    """Surface points of one collision shape in its own frame (None: a kind not handled).
    A mesh's vertices come scaled: Pinocchio's loader applied the URDF's ``scale`` (the
    geometry object's ``meshScale`` says what it was; applying it again put the points off
    the surface)."""
    kind = type(shape).__name__
    if hasattr(shape, "vertices") and callable(shape.vertices):
        return np.asarray(shape.vertices(), dtype=float)
    if kind == "Box":
        h = np.asarray(shape.halfSide, dtype=float)
        corners = np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
        )
        return corners * h
    if kind in ("Cylinder", "Capsule"):
        r, hl = float(shape.radius), float(shape.halfLength)
        ts = np.linspace(0.0, 2 * math.pi, 12, endpoint=False)
        return np.array([[r * math.cos(t), r * math.sin(t), z] for z in (-hl, 0.0, hl) for t in ts])
    if kind == "Sphere":
        r = float(shape.radius)
        return np.vstack([np.eye(3) * r, -np.eye(3) * r])
    return None
