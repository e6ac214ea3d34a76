"""A scenario: the timeline one simulated run plays (motion, contacts, stop reaction, verdict).

Scenario files live in ``config/scenarios/*.yaml`` and are loaded as strictly as the robot
config (``yaml.safe_load``; unknown keys, wrong types, out-of-range numbers and inconsistent
combinations raise :class:`rtdaemon.config.ConfigError` naming the file and the key). The
loader reuses :mod:`rtdaemon.config`'s declarative builder: the dataclasses below are the
schema. Degrees at this edge (as the paper states its motions), SI everywhere else. The
shipped files are written for dcra7; :mod:`sim_bus.generated` builds the same objects, through
:func:`scenario_from_mapping`, for any robot from its config.

Schema::

    name: cushion                  # required, non-empty string
    description: "..."             # required, one line or more
    duration_s: 3.0                # required, (0, 600]: simulated length of the run
    initial_q_deg: [0, 30, 0, ...] # required, one value per joint (or one scalar for all),
                                   # inside the joint limits; the arm starts at rest there
    trajectory:                    # optional list; at most one move per joint, others hold
      - joint: 1                   # 1-based
        to_deg: 30.0               # target, inside the joint limits (from = initial_q_deg)
        velocity_deg_s: 60.0       # cruise velocity, (0, joint's max velocity]
        acceleration_deg_s2: 280.0 # (0, 10000]
        start_s: 0.2               # default 0
        back_and_forth: false      # default false: return to the start and repeat forever
        dwell_s: 0.0               # default 0: rest at each end of a back-and-forth move
    contacts:                      # optional list, each one of:
      - kind: step | ramp | square | triangle    # prescribed joint torque
        name: push                 # default "profile"
        joint: 2                   # 1-based
        start_s: 2.0
        end_s: 4.0                 # > start_s (exclusive end)
        amplitude_nm: 5.0          # [-1000, 1000]
        period_s: 1.0              # square and triangle only (required there)
      - kind: obstacle             # spring-damper obstacle at a point of a link
        name: forearm              # default "obstacle"
        link: flange               # URDF link/frame the point is fixed in
        point_m: [0, 0, 0]         # the point in that frame
        shape: plane               # plane (needs normal) or sphere (needs radius_m)
        position_m: [0.5, 0, 1.2]  # plane point / sphere centre, world (base) frame
        normal: [-1, 0, 0]         # plane: outward normal, into free space
        radius_m: 0.1              # sphere
        stiffness_n_m: 40000.0     # contact spring k, > 0
        damping_ns_m: 110.0        # contact damper c, default 0
        body_mass_kg: 2.0          # null/absent: fixed support; else a free body of this
        mount_stiffness_n_m: 200.0 #   effective mass on this soft mount (mounted body only)
        mount_damping_ns_m: 30.0
        start_s: 0.0               # obstacle present from (default 0) ...
        end_s: null                # ... until (default: always)
    obey_stop: true                # required: brake (category 1) on a valid STOP frame;
                                   # false replays an experiment that takes no reaction
    plant: {base: as_built}        # optional: the "true robot" (sim_bus.plant_spec); absent:
                                   # the config's exact arm
    expect:                        # required: what a demo run must show
      detect: true                 # the daemon must (or must not) detect a collision
      link: 1                      # joint number the daemon must name (eq. 31), or null
      max_delay_ms: 60.0           # detection within this after the true contact onset
                                   # (null: no bound)

See :mod:`sim_bus.contact` for the contact laws and the constants the shipped scenarios use.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.config import (
    Config,
    ConfigError,
    SchemaBuilder,
    describe_kind,
    num,
    opt,
    read_yaml_file,
)
from rtdaemon.core.dynamics import DynamicsError, model_from_config
from rtdaemon.core.payload import Payload
from sim_bus.contact import ContactSpec, ObstacleSpec, ProfileSpec
from sim_bus.plant_spec import PlantSpec, build_plant_spec

__all__ = [
    "ExpectSpec",
    "MoveSpec",
    "Scenario",
    "ScenarioReference",
    "load_scenario",
    "scenario_from_mapping",
]


@dataclass(frozen=True, kw_only=True)
class MoveSpec:
    """One joint's trapezoidal move, from its initial angle."""

    joint: int = num(1, 64, doc="joint number, 1-based")
    to_deg: float = num(-360.0, 360.0, doc="target angle")
    velocity_deg_s: float = num(0.0, 1000.0, lo_open=True, doc="cruise velocity")
    acceleration_deg_s2: float = num(0.0, 10000.0, lo_open=True, doc="acceleration")
    start_s: float = num(0.0, 1e4, default=0.0, doc="move starts")
    back_and_forth: bool = opt(False, doc="return and repeat forever")
    dwell_s: float = num(0.0, 100.0, default=0.0, doc="rest at each end when back and forth")


@dataclass(frozen=True, kw_only=True)
class ExpectSpec:
    """The verdict a demo run asserts."""

    detect: bool = opt(doc="a collision must be detected (false: must not)")
    link: int | None = num(1, 64, default=None, doc="joint the daemon must name, or null")
    max_delay_ms: float | None = num(
        0.0, 1e5, lo_open=True, default=None, doc="detection within this after contact onset"
    )


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A loaded scenario (frozen). ``contacts`` are :mod:`sim_bus.contact` specs."""

    name: str = opt(doc="scenario name")
    description: str = opt(doc="what it reproduces")
    duration_s: float = num(0.0, 600.0, lo_open=True, doc="simulated length")
    initial_q_deg: tuple[float, ...] = num(
        -360.0, 360.0, per_joint=True, doc="start pose, one per joint"
    )
    trajectory: tuple[MoveSpec, ...] = opt((), doc="per-joint moves")
    obey_stop: bool = opt(doc="brake on STOP")
    expect: ExpectSpec = opt(doc="verdict")
    # Built separately (a list of differently shaped items), then passed in.
    contacts: tuple[ContactSpec, ...] = field(default=(), metadata={"internal": True})
    #: the true robot (None: the config's exact arm)
    plant: PlantSpec | None = field(default=None, metadata={"internal": True})
    source_path: str = field(default="<memory>", metadata={"internal": True})

    @property
    def initial_q_rad(self) -> np.ndarray:
        return np.radians(np.asarray(self.initial_q_deg, dtype=float))


_CONTACT_KINDS: dict[str, type] = {
    "step": ProfileSpec,
    "ramp": ProfileSpec,
    "square": ProfileSpec,
    "triangle": ProfileSpec,
    "obstacle": ObstacleSpec,
}


def load_scenario(path: str | Path, cfg: Config) -> Scenario:
    """Load and validate a scenario for the robot of ``cfg``; raises :class:`ConfigError` only."""
    data, _ = read_yaml_file(path)
    return scenario_from_mapping(data, cfg, source_path=str(path))


def scenario_from_mapping(data: Any, cfg: Config, *, source_path: str = "<memory>") -> Scenario:
    """Validate an already-parsed mapping against the robot of ``cfg``."""
    if not isinstance(data, dict):
        raise ConfigError(
            source_path, "", f"top level must be a mapping, got {describe_kind(data)}"
        )
    builder = SchemaBuilder(source_path)
    builder.n_joints = cfg.n_joints
    values = dict(data)
    contacts_raw = values.pop("contacts", [])
    if contacts_raw is None:
        contacts_raw = []
    if not isinstance(contacts_raw, list):
        raise ConfigError(
            source_path, "contacts", f"must be a list, got {describe_kind(contacts_raw)}"
        )
    contacts = tuple(
        _build_contact(builder, item, f"contacts[{i}]") for i, item in enumerate(contacts_raw)
    )
    plant = None
    if "plant" in values:
        plant = build_plant_spec(
            values.pop("plant"),
            n_joints=cfg.n_joints,
            robot_name=cfg.robot.name,
            source_path=source_path,
        )
    sc = builder.build(
        Scenario,
        values,
        "",
        extra={"contacts": contacts, "plant": plant, "source_path": source_path},
    )
    _cross_check(sc, cfg)
    return sc


def _build_contact(builder: SchemaBuilder, item: Any, key: str) -> ContactSpec:
    if not isinstance(item, dict):
        builder.fail(key, f"must be a mapping, got {describe_kind(item)}")
    kind = item.get("kind")
    cls = _CONTACT_KINDS.get(kind) if isinstance(kind, str) else None
    if cls is None:
        builder.fail(
            f"{key}.kind", f"must be one of {', '.join(map(repr, _CONTACT_KINDS))}, got {kind!r}"
        )
    return builder.build(cls, item, key)


def _cross_check(sc: Scenario, cfg: Config) -> None:
    f = sc.source_path
    n = cfg.n_joints

    def fail(key: str, message: str) -> None:
        raise ConfigError(f, key, message)

    lo = np.degrees(cfg.joint_array("position_min_rad"))
    hi = np.degrees(cfg.joint_array("position_max_rad"))
    vmax = np.degrees(cfg.joint_array("max_velocity_rad_s"))
    for j, v in enumerate(sc.initial_q_deg):
        if not lo[j] <= v <= hi[j]:
            fail(
                f"initial_q_deg[{j}]",
                f"{v:g} deg outside joint {j + 1}'s limits [{lo[j]:.1f}, {hi[j]:.1f}] deg",
            )
    seen: set[int] = set()
    for i, mv in enumerate(sc.trajectory):
        key = f"trajectory[{i}]"
        if not 1 <= mv.joint <= n:
            fail(f"{key}.joint", f"must be in 1..{n}, got {mv.joint}")
        if mv.joint in seen:
            fail(f"{key}.joint", f"joint {mv.joint} already has a move (one per joint)")
        seen.add(mv.joint)
        j = mv.joint - 1
        if not lo[j] <= mv.to_deg <= hi[j]:
            fail(
                f"{key}.to_deg",
                f"{mv.to_deg:g} deg outside joint {mv.joint}'s limits "
                f"[{lo[j]:.1f}, {hi[j]:.1f}] deg",
            )
        if mv.velocity_deg_s > vmax[j] + 1e-9:
            fail(
                f"{key}.velocity_deg_s",
                f"{mv.velocity_deg_s:g} deg/s above joint {mv.joint}'s limit ({vmax[j]:.1f} deg/s)",
            )
        if mv.dwell_s and not mv.back_and_forth:
            fail(f"{key}.dwell_s", "only with back_and_forth: true")
    try:
        model = model_from_config(cfg, payload=Payload(cfg.robot.payload_kg))
    except DynamicsError as exc:
        raise ConfigError(f, "contacts", str(exc)) from None
    frames = {fr.name for fr in model.frames} - {"universe"}
    for i, c in enumerate(sc.contacts):
        key = f"contacts[{i}]"
        if c.end_s is not None and c.end_s <= c.start_s:
            fail(f"{key}.end_s", f"must be after start_s ({c.start_s:g} s), got {c.end_s:g}")
        if isinstance(c, ProfileSpec):
            if not 1 <= c.joint <= n:
                fail(f"{key}.joint", f"must be in 1..{n}, got {c.joint}")
            periodic = c.kind in ("square", "triangle")
            if periodic and c.period_s is None:
                fail(f"{key}.period_s", f"required for a {c.kind} profile")
            if not periodic and c.period_s is not None:
                fail(f"{key}.period_s", f"not used by a {c.kind} profile; remove it")
            continue
        assert isinstance(c, ObstacleSpec)
        if c.link not in frames:
            fail(
                f"{key}.link",
                f"no link or frame {c.link!r} in {cfg.urdf_path.name} "
                f"(known: {', '.join(sorted(frames))})",
            )
        for name in ("point_m", "position_m"):
            if len(getattr(c, name)) != 3:
                fail(f"{key}.{name}", f"needs 3 values, got {len(getattr(c, name))}")
        if c.shape == "plane":
            if c.normal is None:
                fail(f"{key}.normal", "required for a plane")
            elif len(c.normal) != 3 or math.hypot(*c.normal) < 1e-6:
                fail(f"{key}.normal", "needs 3 values, not all zero")
            if c.radius_m is not None:
                fail(f"{key}.radius_m", "only for a sphere")
        else:
            if c.radius_m is None:
                fail(f"{key}.radius_m", "required for a sphere")
            if c.normal is not None:
                fail(f"{key}.normal", "only for a plane")
        if c.body_mass_kg is None and (c.mount_stiffness_n_m or c.mount_damping_ns_m):
            fail(
                f"{key}.mount_stiffness_n_m"
                if c.mount_stiffness_n_m
                else f"{key}.mount_damping_ns_m",
                "only for a mounted body (set body_mass_kg)",
            )
    if sc.expect.link is not None and not 1 <= sc.expect.link <= n:
        fail("expect.link", f"must be in 1..{n} or null, got {sc.expect.link}")
    if sc.expect.link is not None and not sc.expect.detect:
        fail("expect.link", "must be null when expect.detect is false")


class ScenarioReference:
    """The scenario's joint reference: each joint with a move follows its trapezoid, the rest
    hold their initial angle.

    The profile is :class:`sim_bus.trajectory.TrapezoidProfile`'s (tested equal to it), but
    evaluated in scalar math into preallocated arrays by :meth:`sample_into`: a 3-joint
    trajectory then costs a few microseconds per cycle instead of a dozen numpy temporaries.
    """

    def __init__(self, scenario: Scenario) -> None:
        q0 = scenario.initial_q_rad
        self.n = q0.size
        self._q0 = q0.copy()
        self._moves = []
        for mv in scenario.trajectory:
            j = mv.joint - 1
            d = math.radians(mv.to_deg) - q0[j]
            v = math.radians(mv.velocity_deg_s)
            a = math.radians(mv.acceleration_deg_s2)
            dist = abs(d)
            vp = min(v, math.sqrt(a * dist))
            t_acc = vp / a
            t_cruise = max((dist - vp * t_acc) / vp, 0.0) if vp > 0 else 0.0
            dur = 2.0 * t_acc + t_cruise
            self._moves.append(
                (
                    j,
                    q0[j],
                    math.copysign(1.0, d) if d else 0.0,
                    dist,
                    vp,
                    a,
                    t_acc,
                    t_cruise,
                    dur,
                    mv.start_s,
                    mv.back_and_forth,
                    mv.dwell_s,
                )
            )
        self.q_rad = q0.copy()
        self.qd_rad_s = np.zeros(self.n)

    def sample_into(self, t_s: float, q_out: np.ndarray, qd_out: np.ndarray) -> None:
        """Write ``q_d`` and ``qd_d`` at ``t_s`` into the given arrays."""
        q_out[:] = self._q0
        qd_out[:] = 0.0
        for j, q_from, direction, dist, vp, a, t_acc, t_cruise, dur, t0, bnf, dwell in self._moves:
            tau = t_s - t0
            if tau < 0.0:
                tau = 0.0
            sign = 1.0
            if bnf:
                period = 2.0 * (dur + dwell)
                if period > 0.0:
                    tau %= period
                half = dur + dwell
                if tau >= half:
                    tau -= half
                    sign = -1.0
            if tau > dur:
                tau = dur
            if tau < t_acc:
                s, v = 0.5 * a * tau * tau, a * tau
            elif tau > t_acc + t_cruise:
                left = dur - tau
                s, v = dist - 0.5 * a * left * left, a * left
            else:
                s, v = 0.5 * a * t_acc * t_acc + vp * (tau - t_acc), vp
            step = direction * sign
            start = q_from if sign > 0 else q_from + direction * dist
            q_out[j] = start + step * s
            qd_out[j] = step * v

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(q_d_rad, qd_d_rad_s)`` at ``t_s`` (new arrays; the Reference protocol)."""
        q, qd = np.zeros(self.n), np.zeros(self.n)
        self.sample_into(t_s, q, qd)
        return q, qd


def replace(sc: Scenario, cfg: Config, **changes: Any) -> Scenario:
    """A copy with fields replaced (tests), re-checked."""
    new = dataclasses.replace(sc, **changes)
    _cross_check(new, cfg)
    return new
