"""``rtdaemon calibrate``: friction, payload and thresholds identified from free-motion runs.

A robot's true arm is never its config: link masses and centres of mass are off by some
percent, the output bearings and seals add friction after the strain gauge (the observers see
it: ``r = tau_ext - tau_f``), a tool weighs something, the gauges carry an offset. Fixed
thresholds set by hand then either false-alarm or detect late. This tool reads one or more
recorded free-motion runs (``rtdaemon simulate`` or ``rtdaemon run`` directories; only
``trace.bin`` and its sidecar are needed) and proposes a config fragment:

1. **Raw residuals.** The daemon's own :class:`rtdaemon.core.pipeline.ResidualPipeline`
   (the loop's decision path) is run offline over the trace's (q, qd, torque) with friction
   compensation off and the config's payload (announced changes, the ``payload_changed``
   events, applied at their cycle). A cycle the loop could not compute (a frame missing:
   ``frames_ok`` below the frame set's source count) is a ``step_missing`` here too.
2. **Identification**, one linear least-squares problem over every usable sample of every
   joint (``_design``): per joint the link-side friction
   ``tau_f = (Fc + Fs exp(-(qd/vs)^2)) tanh(qd/eps) + Fv qd`` (linear in Fc, Fs, Fv for a
   fixed Stribeck velocity ``vs``, chosen per joint from a grid by the smallest squared error;
   ``eps`` is the config's smoothing velocity), a constant offset per joint (gauge offset
   after tare: not compensable by a config key, fitted so it does not bias the rest, reported)
   and the payload's gravity torque, linear in (m, m c) through the flange Jacobian
   (``payload_gravity_regressor``). The residual obeys ``r = -tau_f - g_payload - offset``
   (all three are torques the model misses). Standard errors are computed on samples thinned
   to one per ``SE_DECIMATION_S`` (the residual is low-pass filtered by the observer: adjacent
   1 kHz samples are not independent).
   The payload is **proposed, never applied**: it lands in the fragment as a comment.
3. **Thresholds.** Residuals recomputed with the identified friction compensation; per joint
   the collision level ``static + kv |qd| + min(ka |qdd_est|, cap)`` (``qdd_est`` the
   pipeline's own filtered estimate) is an upper envelope of ``margin * |r|`` over every sample,
   the one lowest on average (``envelope``); never below ``NOISE_FLOOR_SIGMAS`` times the
   residual noise at rest.
4. **Output.** A YAML fragment (``detection:``, ``compensation:``, ``robot.payload`` as a
   commented proposal) whose header names each run (path, sha256 of ``trace.bin``), the margin,
   the date and the rtdaemon version; and a table per joint: friction, the false-alarm margin
   along the runs (``min threshold / |r|``) and the smallest detectable torque at rest and at
   half the velocity limit (the collision level there: a contact torque must exceed it when
   the model error happens to be zero, the level plus the envelope when it opposes).

Exit codes (:mod:`rtdaemon.tools.output`): 0 ok, 2 bad input (a run that is unreadable, had a
collision or a contact, is too short or moves too little: each named), 1 identification failed
(named why: a singular problem, a joint whose friction cannot be separated).
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.audit.reader import open_run
from rtdaemon.config import Config, config_from_mapping, merge_mappings, read_yaml_file

__all__ = [
    "CalibrationError",
    "BadRunError",
    "RunData",
    "OfflineResult",
    "Calibration",
    "read_run",
    "run_pipeline_offline",
    "friction_features",
    "payload_gravity_regressor",
    "identify",
    "envelope",
    "calibrate",
    "write_fragment",
    "format_table",
    "load_config_with_fragment",
    "with_friction",
    "n_sources",
]

#: a run must have at least this much computed motion to identify anything from
MIN_RUN_S = 2.0
#: a joint is moving above this |qd| (the friction regressor's features are then developed:
#: tanh(qd/eps) ~ 1 at 5 eps with the usual eps = 0.01 rad/s)
MOVING_RAD_S = 0.05
#: near rest: |qd| and |qdd_est| below these (the static part of the threshold is set there)
REST_RAD_S = 0.05
REST_RAD_S2 = 0.5
#: each joint needs this much moving time, in each direction, over all runs
MIN_MOVING_S = 0.3
#: the observer needs this long after the start (its state is initialised from the first
#: sample; 5 time constants of a 200 rad/s observer are 25 ms) before a sample is used
SETTLE_S = 0.1
#: Stribeck velocities tried per joint, rad/s
STRIBECK_GRID_RAD_S = (0.02, 0.05, 0.1, 0.2)
#: samples one per this are taken as independent for the standard errors
SE_DECIMATION_S = 0.02
#: the threshold's static part is never below this many residual noise sigmas at rest
NOISE_FLOOR_SIGMAS = 5.0
#: window of the moving average the noise is measured against (s)
NOISE_WINDOW_S = 0.02


class CalibrationError(Exception):
    """Identification failed (exit 1); the message says why."""


class BadRunError(Exception):
    """A run cannot be used (exit 2); the message names the run and why."""


# --------------------------------------------------------------------------- config helpers


def load_config_with_fragment(config_path: str | Path, fragment_path: str | Path) -> Config:
    """The config at ``config_path`` with a calibrate fragment merged in, strictly validated.

    The result keeps ``config_path`` as its source (relative paths such as ``robot.urdf``
    resolve beside it); its sha256 covers both files' bytes, base first.
    """
    from rtdaemon.config import check_named_files

    base, raw_base = read_yaml_file(config_path)
    frag, raw_frag = read_yaml_file(fragment_path)
    if frag is None:
        frag = {}
    merged = merge_mappings(base, frag)
    cfg = config_from_mapping(
        merged, source_path=str(config_path), sha256=hashlib.sha256(raw_base + raw_frag).hexdigest()
    )
    check_named_files(cfg)
    return cfg


def with_friction(
    cfg: Config,
    coulomb_nm: Sequence[float] | np.ndarray,
    stribeck_nm: Sequence[float] | np.ndarray,
    stribeck_velocity_rad_s: Sequence[float] | np.ndarray,
    viscous_nms_rad: Sequence[float] | np.ndarray,
) -> Config:
    """``cfg`` with its link-side friction compensation replaced (smoothing kept)."""
    from rtdaemon.config import replace

    comp = cfg.compensation
    fr = dataclasses.replace(
        comp.friction,
        coulomb_nm=tuple(float(x) for x in coulomb_nm),
        stribeck_nm=tuple(float(x) for x in stribeck_nm),
        stribeck_velocity_rad_s=tuple(float(x) for x in stribeck_velocity_rad_s),
        viscous_nms_rad=tuple(float(x) for x in viscous_nms_rad),
    )
    return replace(cfg, compensation=dataclasses.replace(comp, friction=fr))


def _without_friction(cfg: Config) -> Config:
    n = cfg.n_joints
    vs = _per_joint(cfg.compensation.friction.stribeck_velocity_rad_s, n)
    return with_friction(cfg, np.zeros(n), np.zeros(n), vs, np.zeros(n))


def _per_joint(value: Any, n: int) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()


def n_sources(cfg: Config) -> int:
    """Frames a complete cycle decodes (the collector's sources): what ``frames_ok`` reaches."""
    from rtdaemon.config import frame_codec

    return cfg.n_joints + (1 if cfg.bus.fd else len(frame_codec(cfg).torque_ids))


# --------------------------------------------------------------------------- runs


@dataclass
class RunData:
    """One run's trace columns (float64, contiguous) and what the tool must know about it."""

    path: Path
    trace_sha256: str
    cycle: np.ndarray
    q_rad: np.ndarray
    qd_rad_s: np.ndarray
    torque_nm: np.ndarray
    complete: np.ndarray  # the loop computed this cycle (every source answered)
    live_residual_nm: np.ndarray
    state: np.ndarray
    period_s: float
    #: the live loop's detection level per cycle, when the trace records it
    live_level: np.ndarray | None = None
    payload_changes: list[
        tuple[int, float, tuple[float, float, float], tuple[float, float, float]]
    ] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        return float(self.complete.sum()) * self.period_s


def _events(run_dir: Path) -> list[dict[str, Any]]:
    p = run_dir / "events.jsonl"
    if not p.exists():
        return []
    out = []
    for line in p.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except ValueError:
            continue  # a torn last line after a crash
    return out


def payload_changes(
    events: Iterable[dict[str, Any]],
) -> list[tuple[int, float, tuple[float, float, float], tuple[float, float, float]]]:
    """``(cycle, mass_kg, com_m, inertia_kgm2)`` of each ``payload_changed`` event, in order."""
    from rtdaemon.core.payload import vec3

    out = []
    for e in events:
        if e.get("event") != "payload_changed" or e.get("cycle") is None:
            continue
        given = e.get("new")
        new: dict[str, Any] = given if isinstance(given, dict) else e
        inertia = new.get("inertia_kgm2") or (0.0, 0.0, 0.0)
        out.append(
            (
                int(e["cycle"]),
                float(new["mass_kg"]),
                vec3(new.get("com_m", (0.0, 0.0, 0.0))),
                vec3(inertia),
            )
        )
    return out


def read_run(
    run_dir: str | Path,
    cfg: Config,
    *,
    refuse_alarms: bool = True,
    refuse_contacts: bool = True,
    for_identification: bool = True,
) -> RunData:
    """A run directory's trace as :class:`RunData`; :class:`BadRunError` naming why not.

    ``refuse_alarms``: refuse a run whose events show a collision; ``refuse_contacts``: refuse
    a run whose simulator ground truth (``sim_truth.bin``, when there) shows a contact;
    ``for_identification``: refuse a run too short or with too little motion to identify from.
    """
    d = Path(run_dir)
    if not (d / "trace.bin").is_file() or not (d / "trace.dtype.json").is_file():
        raise BadRunError(f"{d}: no trace.bin with its trace.dtype.json sidecar")
    try:
        reader = open_run(d)  # every segment of a long run
        trace, meta = reader.trace()
    except (OSError, ValueError, KeyError) as exc:
        raise BadRunError(f"{d}: trace unreadable: {exc}") from None
    n = cfg.n_joints
    if int(meta.get("n_joints", n)) != n:
        raise BadRunError(f"{d}: trace has {meta.get('n_joints')} joints, the config {n}")
    period = float(meta.get("period_s", cfg.cycle.period_s))
    if abs(period - cfg.cycle.period_s) > 1e-12:
        raise BadRunError(
            f"{d}: recorded at a {period} s period, the config runs {cfg.cycle.period_s} s"
        )
    events = _events(d)
    if refuse_alarms:
        hits = [e for e in events if e.get("event") == "collision"]
        if hits:
            raise BadRunError(
                f"{d}: the daemon detected a collision at cycle "
                f"{hits[0].get('cycle')}: not a free-motion run"
            )
    if refuse_contacts:
        if (d / "sim_truth.bin").is_file():
            truth, _ = reader.stream("sim_truth")
            if len(truth) and (
                np.any(truth["contact_active"]) or np.any(np.abs(truth["tau_ext_nm"]) > 0.0)
            ):
                k = int(
                    np.flatnonzero(
                        np.any(np.abs(truth["tau_ext_nm"]) > 0.0, axis=1)
                        | np.any(truth["contact_active"] != 0, axis=1)
                    )[0]
                )
                raise BadRunError(
                    f"{d}: ground truth has a contact (from cycle "
                    f"{int(truth['cycle'][k])}): not a free-motion run"
                )
    complete = trace["frames_ok"] >= n_sources(cfg)
    run = RunData(
        path=d,
        trace_sha256=reader.sha256("trace"),
        cycle=trace["cycle"].astype(np.int64),
        q_rad=np.ascontiguousarray(trace["q_rad"], dtype=float),
        qd_rad_s=np.ascontiguousarray(trace["qd_rad_s"], dtype=float),
        torque_nm=np.ascontiguousarray(trace["torque_nm"], dtype=float),
        complete=complete,
        live_residual_nm=np.ascontiguousarray(trace["residual_nm"], dtype=float),
        state=trace["state"].copy(),
        period_s=period,
        live_level=trace["level"].astype(np.int8) if "level" in (trace.dtype.names or ()) else None,
        payload_changes=payload_changes(events),
        events=events,
    )
    if not for_identification:
        return run
    if run.duration_s < MIN_RUN_S:
        raise BadRunError(
            f"{d}: too short: {run.duration_s:.2f} s of computed cycles, at "
            f"least {MIN_RUN_S:g} s needed"
        )
    if not np.any(np.abs(run.qd_rad_s[complete]) > MOVING_RAD_S):
        raise BadRunError(
            f"{d}: too little motion: no joint ever moves faster than {MOVING_RAD_S} rad/s"
        )
    return run


# --------------------------------------------------------------------------- offline pipeline


@dataclass
class OfflineResult:
    """Per-cycle arrays of one offline pipeline pass (rows = the trace's rows)."""

    residual_nm: np.ndarray
    shadow_residual_nm: np.ndarray
    qdd_estimate_rad_s2: np.ndarray
    collision_threshold_nm: np.ndarray
    level: np.ndarray
    computed: np.ndarray


def run_pipeline_offline(
    cfg: Config, run: RunData, *, apply_payload_changes: bool = True
) -> OfflineResult:
    """The daemon's pipeline over a recorded trace, cycle by cycle, as the loop ran it.

    ``apply_payload_changes``: the run's ``payload_changed`` events are applied before the
    cycle they name (the loop applies a change at the start of a cycle, before its step).
    """
    from rtdaemon.core.pipeline import ResidualPipeline

    pipe = ResidualPipeline.from_config(cfg)
    rows = len(run.cycle)
    n = cfg.n_joints
    out = OfflineResult(
        residual_nm=np.zeros((rows, n)),
        shadow_residual_nm=np.zeros((rows, n)),
        qdd_estimate_rad_s2=np.zeros((rows, n)),
        collision_threshold_nm=np.zeros((rows, n)),
        level=np.zeros(rows, dtype=np.int8),
        computed=np.zeros(rows, dtype=bool),
    )
    changes = list(run.payload_changes) if apply_payload_changes else []
    ci = 0
    q, qd, tau, complete, cyc = run.q_rad, run.qd_rad_s, run.torque_nm, run.complete, run.cycle
    for k in range(rows):
        while ci < len(changes) and changes[ci][0] <= cyc[k]:
            _, m, c, inertia = changes[ci]
            pipe.set_payload(m, np.array(c), np.array(inertia))
            ci += 1
        if complete[k]:
            out.level[k] = pipe.step(q[k], qd[k], tau[k])
            out.computed[k] = True
        else:
            out.level[k] = pipe.step_missing()
        out.residual_nm[k] = pipe.residual_nm
        if pipe.shadow_residual_nm is not None:
            out.shadow_residual_nm[k] = pipe.shadow_residual_nm
        out.qdd_estimate_rad_s2[k] = pipe.qdd_estimate_rad_s2
        out.collision_threshold_nm[k] = pipe.collision_threshold_nm
    return out


# --------------------------------------------------------------------------- regressors


def friction_features(
    qd_rad_s: np.ndarray, stribeck_velocity_rad_s: float, smoothing_velocity_rad_s: float
) -> np.ndarray:
    """``(len(qd), 3)`` features of one joint's friction, linear in (Fc, Fs, Fv).

    ``tau_f = Fc * f[:, 0] + Fs * f[:, 1] + Fv * f[:, 2]`` with ``f = [tanh(qd/eps),
    exp(-(qd/vs)^2) tanh(qd/eps), qd]``: the friction model of
    :class:`rtdaemon.core.friction.FrictionModel` (the tests check the two agree).
    """
    qd = np.asarray(qd_rad_s, dtype=float)
    s = np.tanh(qd / smoothing_velocity_rad_s)
    return np.column_stack([s, np.exp(-((qd / stribeck_velocity_rad_s) ** 2)) * s, qd])


class PayloadRegressor:
    """``Y(q)`` with ``g_payload(q) = Y(q) @ [m, m cx, m cy, m cz]`` (``(n, 4)``).

    A payload of mass m with its centre of mass c in the flange frame adds the gravity torque
    ``-J_c^T m g`` (``J_c`` the linear Jacobian of its CoM, world axes). With the flange's
    linear and angular Jacobians ``J_v``, ``J_w`` (LOCAL_WORLD_ALIGNED) and rotation ``R``,
    ``J_c = J_v - [R c]x J_w``, so ``g_payload = -J_v^T g m + J_w^T [g]x R (m c)``.
    """

    def __init__(self, cfg: Config) -> None:
        import pinocchio as pin

        from rtdaemon.core.dynamics import flange_frame_id, model_from_config
        from rtdaemon.core.payload import Payload

        self._pin = pin
        self.model = model_from_config(cfg, payload=Payload(0.0))
        self.data = self.model.createData()
        self.frame = flange_frame_id(self.model)  # where the daemon's model puts a payload
        g = np.asarray(cfg.robot.gravity_m_s2, dtype=float)
        self._gx = np.array([[0.0, -g[2], g[1]], [g[2], 0.0, -g[0]], [-g[1], g[0], 0.0]])
        self._g = g

    def __call__(self, q_rad: np.ndarray) -> np.ndarray:
        pin = self._pin
        q = np.asarray(q_rad, dtype=float)
        pin.forwardKinematics(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        J = pin.computeFrameJacobian(
            self.model, self.data, q, self.frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        )
        R = self.data.oMf[self.frame].rotation
        y = np.empty((self.model.nv, 4))
        y[:, 0] = -J[:3].T @ self._g
        y[:, 1:] = J[3:].T @ self._gx @ R
        return y


def payload_gravity_regressor(cfg: Config, q_rad: np.ndarray) -> np.ndarray:
    """``(rows, n, 4)``: :class:`PayloadRegressor` at every row of ``q_rad``."""
    reg = PayloadRegressor(cfg)
    q = np.atleast_2d(q_rad)
    return np.stack([reg(row) for row in q])


# --------------------------------------------------------------------------- identification


@dataclass
class Identified:
    """What the least squares found (per joint arrays; payload with standard errors)."""

    coulomb_nm: np.ndarray
    stribeck_nm: np.ndarray
    stribeck_velocity_rad_s: np.ndarray
    viscous_nms_rad: np.ndarray
    offset_nm: np.ndarray
    friction_se: np.ndarray  # (n, 3) standard errors of Fc, Fs, Fv
    payload_mass_kg: float
    payload_mass_se_kg: float
    payload_com_m: np.ndarray
    payload_com_se_m: np.ndarray
    rms_before_nm: np.ndarray
    rms_after_nm: np.ndarray
    samples: int


def _design(qd: np.ndarray, ypl: np.ndarray, vs: np.ndarray, eps: float) -> np.ndarray:
    """The stacked design matrix: rows (sample, joint); columns 3 friction per joint, one
    offset per joint, 4 payload. Model: ``r = -(friction + offset + payload gravity)``."""
    s, n = qd.shape
    a = np.zeros((s, n, 4 * n + 4))
    for j in range(n):
        a[:, j, 3 * j : 3 * j + 3] = -friction_features(qd[:, j], vs[j], eps)
        a[:, j, 3 * n + j] = -1.0
    a[:, :, 4 * n :] = -ypl
    return a.reshape(s * n, 4 * n + 4)


def identify(
    qd_rad_s: np.ndarray,
    payload_regressor: np.ndarray,
    residual_nm: np.ndarray,
    smoothing_velocity_rad_s: float,
    period_s: float,
    *,
    fit_payload: bool = True,
    joint_names: Sequence[str] | None = None,
) -> Identified:
    """Least squares of friction, offsets and payload from raw residuals (see the module doc).

    ``qd_rad_s``, ``residual_nm``: ``(samples, n)``; ``payload_regressor``: ``(samples, n, 4)``
    (:func:`payload_gravity_regressor`). Raises :class:`CalibrationError` naming why when
    the problem cannot be solved.
    """
    qd = np.asarray(qd_rad_s, dtype=float)
    r = np.asarray(residual_nm, dtype=float)
    s, n = qd.shape
    names = list(joint_names or [f"j{j + 1}" for j in range(n)])
    short = []
    for j in range(n):
        pos = int(np.sum(qd[:, j] > MOVING_RAD_S))
        neg = int(np.sum(qd[:, j] < -MOVING_RAD_S))
        if min(pos, neg) < int(MIN_MOVING_S / period_s):
            short.append(
                f"joint {names[j]}: too little motion to identify its friction: "
                f"{pos * period_s:.2f} s forward, {neg * period_s:.2f} s backward"
            )
    if short:
        raise CalibrationError(
            "; ".join(short) + f" (above {MOVING_RAD_S} rad/s, {MIN_MOVING_S} s each way needed)"
        )
    ypl = payload_regressor if fit_payload else np.zeros((s, n, 4))
    y = r.reshape(-1)
    # the Stribeck velocity enters nonlinearly: it is chosen per joint on a grid
    best_vs = np.full(n, STRIBECK_GRID_RAD_S[0])

    def solve(vs: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # friction coefficients are >= 0 (the config and FrictionModel refuse less): a
        # coefficient the free fit makes negative is held at 0 and the rest refitted (an
        # active set; a few rounds settle it, there are three per joint)
        a = _design(qd, ypl, vs, smoothing_velocity_rad_s)
        keep = np.any(a != 0.0, axis=0)
        theta = np.zeros(a.shape[1])
        for _round in range(3 * n + 1):
            theta[:] = 0.0
            sol, *_ = np.linalg.lstsq(a[:, keep], y, rcond=None)
            theta[keep] = sol
            negative = np.flatnonzero(theta[: 3 * n] < 0.0)
            if not len(negative):
                break
            keep[negative[np.argmin(theta[negative])]] = False
        err = (y - a @ theta).reshape(s, n)
        return theta, err, keep

    # The joints couple only through the shared payload columns: one full solve at a middle
    # Stribeck velocity gives the payload; with it held, each joint's grid search is a
    # four-column problem of its own (three friction coefficients and its offset); then one
    # full solve at the chosen velocities.
    theta0, _, _ = solve(np.full(n, STRIBECK_GRID_RAD_S[len(STRIBECK_GRID_RAD_S) // 2]))
    r_wo_payload = r + np.einsum("sjk,k->sj", ypl, theta0[4 * n :])
    for j in range(n):
        sse = []
        for v in STRIBECK_GRID_RAD_S:
            a_j = np.column_stack(
                [-friction_features(qd[:, j], v, smoothing_velocity_rad_s), -np.ones(s)]
            )
            cols = np.ones(4, dtype=bool)
            for _round in range(4):
                sol = np.zeros(4)
                sol[cols], *_ = np.linalg.lstsq(a_j[:, cols], r_wo_payload[:, j], rcond=None)
                negative = np.flatnonzero(sol[:3] < 0.0)
                if not len(negative):
                    break
                cols[negative[np.argmin(sol[negative])]] = False
            sse.append(float(np.sum((r_wo_payload[:, j] - a_j @ sol) ** 2)))
        best_vs[j] = STRIBECK_GRID_RAD_S[int(np.argmin(sse))]
    theta, err, keep = solve(best_vs)
    a = _design(qd, ypl, best_vs, smoothing_velocity_rad_s)[:, keep]
    # standard errors on thinned samples (adjacent samples are correlated through the filter)
    step = max(1, int(round(SE_DECIMATION_S / period_s)))
    rows = (np.arange(s)[::step][:, None] * n + np.arange(n)[None, :]).reshape(-1)
    at, et = a[rows], err.reshape(-1)[rows]
    dof = max(1, len(et) - at.shape[1])
    sigma2 = float(et @ et) / dof
    cov = np.full((len(keep), len(keep)), np.nan)
    ata = at.T @ at
    if np.linalg.cond(ata) > 1e12:
        raise CalibrationError(
            "the least-squares problem is singular: friction, offsets and "
            "payload cannot be told apart from these runs (move every "
            "joint both ways, through more postures)"
        )
    cov_k = sigma2 * np.linalg.inv(ata)
    idx = np.flatnonzero(keep)
    cov[np.ix_(idx, idx)] = cov_k
    se = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    fr = theta[: 3 * n].reshape(n, 3)
    m = float(theta[4 * n]) if fit_payload else 0.0
    mc = theta[4 * n + 1 : 4 * n + 4] if fit_payload else np.zeros(3)
    if fit_payload and abs(m) > 1e-9:
        com = mc / m
        # first-order propagation of (m, m c) -> c
        j_ = np.zeros((3, 4))
        j_[:, 0] = -mc / m**2
        j_[:, 1:] = np.eye(3) / m
        cov_p = cov[4 * n :, 4 * n :]
        com_se = np.sqrt(np.clip(np.diag(j_ @ cov_p @ j_.T), 0.0, None))
    else:
        com, com_se = np.zeros(3), np.full(3, np.nan)
    return Identified(
        coulomb_nm=fr[:, 0].copy(),
        stribeck_nm=fr[:, 1].copy(),
        stribeck_velocity_rad_s=best_vs,
        viscous_nms_rad=fr[:, 2].copy(),
        offset_nm=theta[3 * n : 4 * n].copy(),
        friction_se=se[: 3 * n].reshape(n, 3),
        payload_mass_kg=m,
        payload_mass_se_kg=float(se[4 * n]) if fit_payload else np.nan,
        payload_com_m=com,
        payload_com_se_m=com_se,
        rms_before_nm=np.sqrt(np.mean(r**2, axis=0)),
        rms_after_nm=np.sqrt(np.mean(err**2, axis=0)),
        samples=s,
    )


# --------------------------------------------------------------------------- thresholds


@dataclass
class Envelope:
    """Proposed collision level per joint: ``static + kv |qd| + min(ka |qdd|, cap)``."""

    static_nm: np.ndarray
    velocity_gain_nms_rad: np.ndarray
    acceleration_gain_nms2_rad: np.ndarray
    acceleration_term_max_nm: np.ndarray
    noise_nm: np.ndarray
    floor_nm: np.ndarray

    def level(self, qd_rad_s: np.ndarray, qdd_rad_s2: np.ndarray) -> np.ndarray:
        acc = np.minimum(
            self.acceleration_gain_nms2_rad * np.abs(qdd_rad_s2), self.acceleration_term_max_nm
        )
        return self.static_nm + self.velocity_gain_nms_rad * np.abs(qd_rad_s) + acc


def _moving_average(x: np.ndarray, w: int) -> np.ndarray:
    if w <= 1 or len(x) < w:
        return x.copy()
    c = np.cumsum(np.vstack([np.zeros((1,) + x.shape[1:]), x]), axis=0)
    ma = (c[w:] - c[:-w]) / w
    pad_l = (w - 1) // 2
    pad_r = len(x) - len(ma) - pad_l
    return np.concatenate([np.repeat(ma[:1], pad_l, axis=0), ma, np.repeat(ma[-1:], pad_r, axis=0)])


#: the (|qd|, |qdd|) plane is cut into this many bins per axis for the envelope's search
ENVELOPE_BINS = 24
#: velocity and acceleration gains tried per axis
ENVELOPE_GAIN_STEPS = 41


def envelope(
    residual_nm: np.ndarray,
    qd_rad_s: np.ndarray,
    qdd_rad_s2: np.ndarray,
    margin: float,
    period_s: float,
    *,
    fixed: bool = False,
) -> Envelope:
    """The level ``static + kv |qd| + min(ka |qdd|, cap)`` above ``margin * |r|`` at every
    sample, lowest on average over the samples.

    Per joint, the samples are binned on (|qd|, |qdd|) and each bin keeps its largest
    ``margin |r|`` placed at the bin's lower edges: the level grows with both, so covering that
    point covers the whole bin (an upper envelope, not a fit through the middle). On a grid of
    ``(kv, ka)`` the smallest covering ``static`` follows; the pair whose mean level over the
    samples is lowest wins. (Covering only the extreme sample at each speed, gain by gain,
    would let one residual just above rest set a steep gain for the whole speed range.) The cap
    is the largest acceleration term the samples need, no more: a larger one could only mask
    the ``qdd`` an impact makes itself. ``static`` is never below ``NOISE_FLOOR_SIGMAS`` times
    the residual's noise at rest (its deviation from a ``NOISE_WINDOW_S`` moving average).
    ``fixed``: one static level covering every sample.
    """
    r = np.abs(np.asarray(residual_nm, dtype=float))
    aqd = np.abs(np.asarray(qd_rad_s, dtype=float))
    aqdd = np.abs(np.asarray(qdd_rad_s2, dtype=float))
    n = r.shape[1]
    rest = (aqd < REST_RAD_S) & (aqdd < REST_RAD_S2)
    w = max(2, int(round(NOISE_WINDOW_S / period_s)))
    raw = np.asarray(residual_nm, dtype=float)
    dev = raw - _moving_average(raw, w)
    noise = np.array(
        [
            float(np.std(dev[rest[:, j], j])) if rest[:, j].sum() > w else float(np.std(dev[:, j]))
            for j in range(n)
        ]
    )
    floor = NOISE_FLOOR_SIGMAS * noise
    need = margin * r
    static = np.empty(n)
    kv = np.zeros(n)
    ka = np.zeros(n)
    cap = np.zeros(n)
    for j in range(n):
        if fixed:
            static[j] = max(floor[j], float(need[:, j].max()))
            continue
        v_edges = np.linspace(0.0, aqd[:, j].max() + 1e-12, ENVELOPE_BINS + 1)
        a_edges = np.linspace(0.0, aqdd[:, j].max() + 1e-12, ENVELOPE_BINS + 1)
        iv = np.clip(np.searchsorted(v_edges, aqd[:, j], side="right") - 1, 0, ENVELOPE_BINS - 1)
        ia = np.clip(np.searchsorted(a_edges, aqdd[:, j], side="right") - 1, 0, ENVELOPE_BINS - 1)
        cell = iv * ENVELOPE_BINS + ia
        top = np.full(ENVELOPE_BINS * ENVELOPE_BINS, -np.inf)
        np.maximum.at(top, cell, need[:, j])
        used = np.isfinite(top)
        pv = v_edges[:-1].repeat(ENVELOPE_BINS)[used]
        pa = np.tile(a_edges[:-1], ENVELOPE_BINS)[used]
        pn = top[used]
        mean_v, mean_a = float(aqd[:, j].mean()), float(aqdd[:, j].mean())
        peak = float(pn.max())
        kvs = np.linspace(0.0, peak / max(0.5 * aqd[:, j].max(), 1e-9), ENVELOPE_GAIN_STEPS)
        kas = np.linspace(0.0, peak / max(0.5 * aqdd[:, j].max(), 1e-9), ENVELOPE_GAIN_STEPS)
        best = None
        for kv_ in kvs:
            rest_need = pn - kv_ * pv
            for ka_ in kas:
                st = max(floor[j], float(np.max(rest_need - ka_ * pa)))
                cost = st + kv_ * mean_v + ka_ * mean_a
                if best is None or cost < best[0]:
                    best = (cost, st, kv_, ka_)
        assert best is not None  # the gain grids are never empty (ENVELOPE_GAIN_STEPS >= 1)
        _, static[j], kv[j], ka[j] = best
        # the cap: the largest acceleration term a sample needs (exact samples, not bins)
        cap[j] = float(np.max(np.clip(need[:, j] - static[j] - kv[j] * aqd[:, j], 0.0, None)))
    return Envelope(static, kv, ka, cap, noise, floor)


# --------------------------------------------------------------------------- the command


@dataclass
class Calibration:
    """Everything ``rtdaemon calibrate`` found, and the fragment's values."""

    runs: list[tuple[str, str]]
    margin: float
    identified: Identified
    envelope: Envelope
    false_alarm_margin: np.ndarray  # min over samples of level / |r| (identified comp.)
    max_abs_residual_nm: np.ndarray
    detectable_rest_nm: np.ndarray
    detectable_half_speed_nm: np.ndarray
    joint_names: list[str]
    smoothing_velocity_rad_s: float
    config_path: str
    version: str
    date_utc: str


def _usable(run: RunData, res: OfflineResult) -> np.ndarray:
    settle = int(round(SETTLE_S / run.period_s))
    use = res.computed.copy()
    use[:settle] = False
    return use


def _usable_samples(
    cfg: Config, runs: list[RunData]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pipeline of ``cfg`` offline over every run: (qd, q, qdd estimate, residual) of
    the usable cycles, stacked."""
    parts: list[tuple[np.ndarray, ...]] = []
    for run in runs:
        res = run_pipeline_offline(cfg, run)
        use = _usable(run, res)
        parts.append(
            (run.qd_rad_s[use], run.q_rad[use], res.qdd_estimate_rad_s2[use], res.residual_nm[use])
        )
    qd, q, qdd, r = (np.vstack(col) for col in zip(*parts, strict=True))
    return qd, q, qdd, r


def calibrate(
    cfg: Config,
    run_dirs: Sequence[str | Path],
    margin: float = 1.5,
    *,
    accept_false_alarms: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> Calibration:
    """Identify and propose (see the module doc). ``BadRunError`` / ``CalibrationError``.

    ``progress(runs read, runs)`` after each run is read and replayed offline (the long part).

    ``accept_false_alarms``: a run in which the daemon alarmed is used when the simulator's
    ground truth (``sim_truth.bin``, required then) shows no contact: the alarm was false, and
    such runs are what a calibration is for. Without ground truth an alarm may have been a real
    contact, and the run is refused.
    """
    from rtdaemon.identity import software_version

    if not margin >= 1.0:
        raise BadRunError(
            f"--margin {margin}: must be >= 1 (a threshold below the observed "
            "residual would false-alarm on the very runs it was set from)"
        )
    if not run_dirs:
        raise BadRunError("no run directory given")
    runs = []
    for d in run_dirs:
        if accept_false_alarms and not (Path(d) / "sim_truth.bin").is_file():
            raise BadRunError(
                f"{d}: no sim_truth.bin: without ground truth an alarm cannot be told false"
            )
        runs.append(read_run(d, cfg, refuse_alarms=not accept_false_alarms))
        if progress is not None:
            progress(len(runs), len(run_dirs))
    names = [j.name for j in cfg.joints]
    eps = float(cfg.compensation.friction.smoothing_velocity_rad_s)
    qd, q, _, r = _usable_samples(_without_friction(cfg), runs)
    if not np.all(np.isfinite(r)):
        raise CalibrationError("the offline pipeline produced non-finite residuals")
    ypl = payload_gravity_regressor(cfg, q)
    ident = identify(qd, ypl, r, eps, cfg.cycle.period_s, joint_names=names)
    comp_cfg = with_friction(
        cfg,
        ident.coulomb_nm,
        ident.stribeck_nm,
        ident.stribeck_velocity_rad_s,
        ident.viscous_nms_rad,
    )
    qd, _, qdd, r = _usable_samples(comp_cfg, runs)
    env = envelope(r, qd, qdd, margin, cfg.cycle.period_s)
    level = env.level(qd, qdd)
    fam = np.min(level / np.maximum(np.abs(r), 1e-12), axis=0)
    vmax = cfg.joint_array("max_velocity_rad_s")
    return Calibration(
        runs=[(str(run.path), run.trace_sha256) for run in runs],
        margin=float(margin),
        identified=ident,
        envelope=env,
        false_alarm_margin=fam,
        max_abs_residual_nm=np.max(np.abs(r), axis=0),
        detectable_rest_nm=env.static_nm.copy(),
        detectable_half_speed_nm=env.static_nm + env.velocity_gain_nms_rad * 0.5 * vmax,
        joint_names=names,
        smoothing_velocity_rad_s=eps,
        config_path=str(cfg.source_path),
        version=software_version(),
        date_utc=_dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    )


def _fmt_list(values: Iterable[float], digits: int = 4) -> str:
    return "[" + ", ".join(f"{float(v):.{digits}g}" for v in values) + "]"


#: a payload is proposed only when its mass stands this many standard errors above zero
PAYLOAD_SIGNIFICANCE_SE = 3.0


def payload_significant(idn: Identified) -> bool:
    """The identified mass is clearly positive (else there is nothing to propose)."""
    return bool(idn.payload_mass_kg > PAYLOAD_SIGNIFICANCE_SE * idn.payload_mass_se_kg)


def payload_text(idn: Identified) -> str:
    """The payload estimate in words, with its standard errors."""
    est = (
        f"mass {idn.payload_mass_kg:.3f} +/- {idn.payload_mass_se_kg:.3f} kg, CoM "
        f"{_fmt_list(idn.payload_com_m, 3)} +/- {_fmt_list(idn.payload_com_se_m, 2)} m"
    )
    if payload_significant(idn):
        return est
    return (
        f"none identified (mass not {PAYLOAD_SIGNIFICANCE_SE:g} standard errors above 0: "
        f"{idn.payload_mass_kg:.3f} +/- {idn.payload_mass_se_kg:.3f} kg)"
    )


def fragment_text(cal: Calibration) -> str:
    """The YAML fragment (see the module doc)."""
    idn, env = cal.identified, cal.envelope
    lines = [
        "# rtdaemon calibrate: a config fragment proposed from free-motion runs",
        f"# rtdaemon {cal.version}, {cal.date_utc}, margin {cal.margin:g}, base config "
        f"{cal.config_path}",
        "# runs (path, sha256 of trace.bin):",
        *[f"#   {p}  {h}" for p, h in cal.runs],
        "# Merge over the base config (rtdaemon.tools.calibrate.load_config_with_fragment).",
        "detection:",
        "  # collision level = static + velocity_gain |qd| + min(acceleration_gain |qdd|, max)",
        f"  thresholds_nm: {_fmt_list(env.static_nm)}",
        f"  velocity_gain_nms_rad: {_fmt_list(env.velocity_gain_nms_rad)}",
        f"  acceleration_gain_nms2_rad: {_fmt_list(env.acceleration_gain_nms2_rad)}",
        f"  acceleration_term_max_nm: {_fmt_list(env.acceleration_term_max_nm)}",
        "compensation:",
        "  friction:   # link side (after the strain gauge), identified",
        f"    coulomb_nm: {_fmt_list(idn.coulomb_nm)}",
        f"    stribeck_nm: {_fmt_list(idn.stribeck_nm)}",
        f"    stribeck_velocity_rad_s: {_fmt_list(idn.stribeck_velocity_rad_s)}",
        f"    viscous_nms_rad: {_fmt_list(idn.viscous_nms_rad)}",
        f"    smoothing_velocity_rad_s: {cal.smoothing_velocity_rad_s:g}",
        "# Payload identified from gravity (a proposal: check it, then set it yourself):",
        f"#   {payload_text(idn)}",
        *(
            []
            if not payload_significant(idn)
            else [
                "# robot:",
                f"#   payload: {{mass_kg: {idn.payload_mass_kg:.3f}, com_m: "
                f"{_fmt_list(idn.payload_com_m, 3)}}}",
            ]
        ),
        "# Torque offsets identified (not compensated by any key; inside the static part): "
        f"{_fmt_list(idn.offset_nm, 3)} Nm",
    ]
    return "\n".join(lines) + "\n"


def write_fragment(cal: Calibration, path: str | Path) -> None:
    Path(path).write_text(fragment_text(cal))


def format_table(cal: Calibration) -> str:
    """The per-joint table printed by the command."""
    idn, env = cal.identified, cal.envelope
    head = (
        "joint",
        "Fc Nm",
        "Fs Nm",
        "vs rad/s",
        "Fv Nms/rad",
        "offset Nm",
        "rms r raw/comp",
        "static Nm",
        "kv Nms/rad",
        "ka Nms2/rad",
        "max|r| Nm",
        "FA margin",
        "min det. rest Nm",
        "min det. 50% vmax Nm",
    )
    rows = []
    for j, name in enumerate(cal.joint_names):
        rows.append(
            (
                name,
                f"{idn.coulomb_nm[j]:.3f}",
                f"{idn.stribeck_nm[j]:.3f}",
                f"{idn.stribeck_velocity_rad_s[j]:g}",
                f"{idn.viscous_nms_rad[j]:.3f}",
                f"{idn.offset_nm[j]:.3f}",
                f"{idn.rms_before_nm[j]:.2f}/{idn.rms_after_nm[j]:.2f}",
                f"{env.static_nm[j]:.2f}",
                f"{env.velocity_gain_nms_rad[j]:.2f}",
                f"{env.acceleration_gain_nms2_rad[j]:.3f}",
                f"{cal.max_abs_residual_nm[j]:.2f}",
                f"{cal.false_alarm_margin[j]:.2f}",
                f"{cal.detectable_rest_nm[j]:.2f}",
                f"{cal.detectable_half_speed_nm[j]:.2f}",
            )
        )
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    out.append(
        f"payload (a proposal, not applied): {payload_text(idn)}; {idn.samples} "
        f"samples; margin {cal.margin:g}"
    )
    out.append(
        "rms r raw/comp: residual RMS before / after the identified friction, offset "
        "and payload; FA margin: min over the runs of level / |r| (compensated); min "
        "det.: the collision level there (a contact torque must exceed it)"
    )
    return "\n".join(out)


def command(
    run_dirs: Sequence[str],
    config_path: str,
    margin: float,
    out: str | None,
    accept_false_alarms: bool = False,
) -> int:
    """``rtdaemon calibrate``: prints the table, writes the fragment; the exit code."""
    import sys

    from rtdaemon.config import load_config
    from rtdaemon.tools.output import EXIT_BAD_INPUT, EXIT_CHECK_FAILED, EXIT_OK
    from rtdaemon.tools.progress import Progress

    cfg = load_config(config_path)
    bar = Progress("calibrate: runs read", len(run_dirs))
    try:
        cal = calibrate(
            cfg,
            run_dirs,
            margin,
            accept_false_alarms=accept_false_alarms,
            progress=lambda done, _total: bar.update(done),
        )
    except BadRunError as exc:
        bar.done()
        print(f"rtdaemon: calibrate: bad input: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except CalibrationError as exc:
        bar.done()
        print(f"rtdaemon: calibrate: identification failed: {exc}", file=sys.stderr)
        return EXIT_CHECK_FAILED
    bar.done()
    print(format_table(cal))
    text = fragment_text(cal)
    if out:
        Path(out).write_text(text)
        print(f"\nfragment: {out}")
    else:
        print("\n" + text)
    return EXIT_OK
