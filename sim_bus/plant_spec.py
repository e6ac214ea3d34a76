"""The scenario's ``plant:`` section: how the simulated "true robot" differs from the model.

Without a ``plant:`` section the simulator builds its arm from the very config the daemon reads
(the exact model). With one, the arm the drives move is a copy of the config's URDF model with
the errors below, and the sensors have the errors of real ones. Schema (every key optional)::

    plant:
      base: as_built              # start from a shipped plant file: config/plants/
                                  #   <robot.name>_as_built.yaml, or a path (relative to the
                                  #   scenario file); the keys here override the base's
                                  #   (mappings merged key by key, lists and scalars replaced)
      payload:
        mass_kg: 0.5              # [0, 50] at the flange; replaces the config's robot.payload_kg
        com_m: [0.0, 0.0, 0.05]   # each in [-1, 1] m: CoM in the flange frame (the URDF's last
                                  #   body frame)
        inertia_kgm2: [1e-3, 1e-3, 1e-3]  # [0, 10] principal moments about the CoM (triangle
                                          #   inequality checked: a physical body)
        announce: false           # the robot controller publishes it to the daemon (PAYLOAD)
        changes:                  # picked up / put down during the run, at_s increasing
          - {at_s: 5.0, mass_kg: 2.0, com_m: [0, 0, 0.08], announce: true}
                                  # omitted com_m / inertia_kgm2 keep the previous payload's;
                                  # omitted announce is false (the controller stops publishing)
      link_mass_scale: 1.1        # (0.5, 2]: scalar or one per link (the bodies the moving
                                  #   joints carry)
      link_com_offset_m: 0.0      # each in [-0.1, 0.1] m: scalar (every axis of every link) or
                                  #   one [x, y, z] per link, in the link frame
      link_inertia_scale: 1.0     # (0.5, 2]: rotational inertia about the CoM, scalar or per link
      friction:                   # link-side joint friction, after the strain gauge (the
        coulomb_nm: 0.0           #   observers see it); per joint or scalar:
        viscous_nms_rad: 0.0      #   tau_f = (Fc + Fs exp(-(qd/vs)^2) + mu |tau|) tanh(qd/eps)
        stribeck_nm: 0.0          #           + Fv qd
        stribeck_velocity_rad_s: 0.05   # (0, 10]
        load_coefficient: 0.0     # mu, [0, 0.2]: the part growing with the joint torque |tau|
      torque_sensor:              # strain gauge errors, per joint or scalar
        offset_nm: 0.0            # [-20, 20] constant
        gain_error: 0.0           # [-0.1, 0.1] relative: 0.01 reads 1 % high
        drift_nm_per_min: 0.0     # [-1, 1] the offset grows linearly with simulated time
        noise_nm: 0.05            # [0, 10] uniform bound (overrides sim.torque_noise_nm)
      encoder:
        counts_per_rev: 524288    # [0, 2^31] (0: no quantization; overrides
                                  #   sim.encoder_counts_per_rev)
      lost_frames:
        probability: 1.0e-4       # [0, 0.5] per encoder / torque frame and cycle
        seed: 7                   # the losses' own generator (the sensor noise keeps sim.seed)

Ranges: a payload up to 50 kg and CoM within 1 m cover any arm this simulator models (7x the
dcra7's rating) while refusing unit slips (grams, millimetres); scales in (0.5, 2] and CoM
offsets of 0.1 m are far beyond CAD errors (a few %, mm) yet keep the model physical and the
controller stable; friction up to 50 Nm is a third of the dcra7's peak torque; a Stribeck
velocity must be > 0 (it divides); gauge offsets of 20 Nm, gain errors of 10 % and drifts of
1 Nm/min are far beyond a tared, calibrated gauge; more than half the frames lost is no bus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from rtdaemon.config import (
    SHIPPED_CONFIG_DIR,
    ConfigError,
    SchemaBuilder,
    describe_kind,
    merge_mappings,
    num,
    opt,
    read_yaml_file,
)

__all__ = [
    "FrictionSpec",
    "PayloadChangeSpec",
    "PayloadSpec",
    "PlantSpec",
    "TorqueSensorSpec",
    "build_plant_spec",
    "shipped_plant_path",
]

#: Stribeck velocity default: a typical value for harmonic drives (a few hundredths of a rad/s).
DEFAULT_STRIBECK_VELOCITY_RAD_S = 0.05
#: Default principal moments of a payload about its CoM: a ~0.1 m, 1 kg tool (small).
DEFAULT_PAYLOAD_INERTIA_KGM2 = (0.001, 0.001, 0.001)


def _xyz(lo: float, hi: float, default: Any = None, doc: str = "") -> Any:
    return num(lo, hi, default=default, doc=doc)


@dataclass(frozen=True, kw_only=True)
class PayloadChangeSpec:
    """The payload from ``at_s`` on (picked up, put down, exchanged)."""

    at_s: float = num(0.0, 1e4, doc="simulated time of the change")
    mass_kg: float = num(0.0, 50.0, doc="new payload mass")
    com_m: tuple[float, ...] | None = _xyz(-1.0, 1.0, doc="CoM in the flange frame (keep)")
    inertia_kgm2: tuple[float, ...] | None = _xyz(0.0, 10.0, doc="principal moments (keep)")
    announce: bool = opt(False, doc="the robot controller publishes it")


@dataclass(frozen=True, kw_only=True)
class PayloadSpec:
    """The payload at the flange from t = 0, and its changes."""

    mass_kg: float = num(0.0, 50.0, default=0.0, doc="payload mass")
    com_m: tuple[float, ...] = _xyz(
        -1.0, 1.0, default=(0.0, 0.0, 0.0), doc="CoM in the flange frame"
    )
    inertia_kgm2: tuple[float, ...] = _xyz(
        0.0, 10.0, default=DEFAULT_PAYLOAD_INERTIA_KGM2, doc="principal moments about the CoM"
    )
    announce: bool = opt(False, doc="the robot controller publishes it")
    changes: tuple[PayloadChangeSpec, ...] = opt((), doc="changes during the run")


@dataclass(frozen=True, kw_only=True)
class FrictionSpec:
    """Link-side joint friction (after the strain gauge), per joint."""

    coulomb_nm: tuple[float, ...] = num(0.0, 50.0, default=(0.0,), per_joint=True, doc="Fc")
    viscous_nms_rad: tuple[float, ...] = num(0.0, 50.0, default=(0.0,), per_joint=True, doc="Fv")
    stribeck_nm: tuple[float, ...] = num(0.0, 50.0, default=(0.0,), per_joint=True, doc="Fs")
    stribeck_velocity_rad_s: tuple[float, ...] = num(
        0.0,
        10.0,
        lo_open=True,
        default=(DEFAULT_STRIBECK_VELOCITY_RAD_S,),
        per_joint=True,
        doc="vs",
    )
    load_coefficient: tuple[float, ...] = num(
        0.0, 0.2, default=(0.0,), per_joint=True, doc="mu: friction per N m of joint torque"
    )


@dataclass(frozen=True, kw_only=True)
class TorqueSensorSpec:
    """Strain gauge errors, per joint."""

    offset_nm: tuple[float, ...] = num(
        -20.0, 20.0, default=(0.0,), per_joint=True, doc="constant offset"
    )
    gain_error: tuple[float, ...] = num(
        -0.1, 0.1, default=(0.0,), per_joint=True, doc="relative gain error"
    )
    drift_nm_per_min: tuple[float, ...] = num(
        -1.0, 1.0, default=(0.0,), per_joint=True, doc="offset drift"
    )
    noise_nm: float | None = num(0.0, 10.0, default=None, doc="uniform noise bound")


@dataclass(frozen=True, kw_only=True)
class EncoderSpec:
    counts_per_rev: int | None = num(0, 2**31, default=None, doc="motor encoder resolution")


@dataclass(frozen=True, kw_only=True)
class LostFramesSpec:
    probability: float = num(0.0, 0.5, default=0.0, doc="per frame and cycle")
    seed: int = num(0, 2**32 - 1, default=7, doc="the losses' generator seed")


@dataclass(frozen=True, kw_only=True)
class PlantSpec:
    """A loaded ``plant:`` section (frozen); per-link values expanded to one per joint."""

    base: str | None = opt(None, doc="as_built or a plant file path")
    payload: PayloadSpec | None = opt(None, doc="payload at the flange")
    link_mass_scale: tuple[float, ...] = num(
        0.5, 2.0, lo_open=True, default=(1.0,), per_joint=True, doc="link mass factor"
    )
    link_inertia_scale: tuple[float, ...] = num(
        0.5, 2.0, lo_open=True, default=(1.0,), per_joint=True, doc="link inertia factor"
    )
    friction: FrictionSpec | None = opt(None, doc="link-side friction")
    torque_sensor: TorqueSensorSpec | None = opt(None, doc="strain gauge errors")
    encoder: EncoderSpec | None = opt(None, doc="motor encoder")
    lost_frames: LostFramesSpec | None = opt(None, doc="frames lost on the bus")
    #: one [x, y, z] per link (built by hand: a scalar or a list of triples)
    link_com_offset_m: tuple[tuple[float, float, float], ...] = field(
        default=(), metadata={"internal": True}
    )
    source_path: str = field(default="<memory>", metadata={"internal": True})

    def link_com_offsets(self, n: int) -> tuple[tuple[float, float, float], ...]:
        return self.link_com_offset_m or ((0.0, 0.0, 0.0),) * n


def shipped_plant_path(robot_name: str) -> Path:
    """``config/plants/<robot>_as_built.yaml`` of the shipped config package."""
    return SHIPPED_CONFIG_DIR / "plants" / f"{robot_name}_as_built.yaml"


def build_plant_spec(
    data: Any, *, n_joints: int, robot_name: str, source_path: str, key: str = "plant"
) -> PlantSpec:
    """Validate a ``plant:`` mapping (resolving its ``base``); :class:`ConfigError` names the file
    and key of the first error (the base file's own errors name the base file)."""
    if not isinstance(data, dict):
        raise ConfigError(source_path, key, f"must be a mapping, got {describe_kind(data)}")
    base = data.get("base")
    merged = dict(data)
    if base is not None:
        if not isinstance(base, str) or not base:
            raise ConfigError(
                source_path,
                f"{key}.base",
                f"must be a non-empty string, got {describe_kind(base)} {base!r}",
            )
        if base == "as_built":
            path = shipped_plant_path(robot_name)
        else:
            path = Path(base)
            if not path.is_absolute():
                path = Path(source_path).parent / path
        if not path.is_file():
            raise ConfigError(source_path, f"{key}.base", f"plant file {path} not found")
        base_data, _ = read_yaml_file(path)
        if isinstance(base_data, dict) and "base" in base_data:
            raise ConfigError(str(path), "base", "a base plant file cannot name another base")
        # The base on its own first, so its errors name its file and its keys.
        build_plant_spec(
            base_data, n_joints=n_joints, robot_name=robot_name, source_path=str(path), key=""
        )
        merged = merge_mappings(base_data, {k: v for k, v in data.items() if k != "base"})
        merged["base"] = base
    builder = SchemaBuilder(source_path)
    builder.n_joints = n_joints
    values = dict(merged)
    offsets = _com_offsets(
        values.pop("link_com_offset_m", 0.0), n_joints, source_path, _join(key, "link_com_offset_m")
    )
    spec = builder.build(
        PlantSpec, values, key, extra={"link_com_offset_m": offsets, "source_path": source_path}
    )
    spec = _expand(spec, n_joints)
    _check(spec, source_path, key)
    return spec


def _expand(obj: Any, n: int) -> Any:
    """Per-joint fields left at their one-value default, repeated for every joint."""
    changes: dict[str, Any] = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if f.metadata.get("per_joint") and isinstance(v, tuple) and len(v) == 1:
            changes[f.name] = v * n
        elif is_dataclass(v):
            changes[f.name] = _expand(v, n)
    return replace(obj, **changes) if changes else obj


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def _com_offsets(v: Any, n: int, f: str, key: str) -> tuple[tuple[float, float, float], ...]:
    def number(x: Any, k: str) -> float:
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise ConfigError(f, k, f"must be a finite number, got {describe_kind(x)} {x!r}")
        if not -0.1 <= x <= 0.1:
            raise ConfigError(f, k, f"must be in [-0.1, 0.1] m, got {x:g}")
        return float(x)

    if not isinstance(v, list):
        s = number(v, key)
        return ((s, s, s),) * n
    if len(v) != n:
        raise ConfigError(
            f, key, f"needs a scalar or one [x, y, z] per link ({n}), got {len(v)} items"
        )
    out = []
    for i, item in enumerate(v):
        if not isinstance(item, list) or len(item) != 3:
            raise ConfigError(f, f"{key}[{i}]", f"must be [x, y, z], got {item!r}")
        x, y, z = (number(c, f"{key}[{i}][{j}]") for j, c in enumerate(item))
        out.append((x, y, z))
    return tuple(out)


def _check(spec: PlantSpec, f: str, key: str) -> None:
    p = spec.payload
    if p is None:
        return
    pk = _join(key, "payload")
    entries = [(pk, p.com_m, p.inertia_kgm2)] + [
        (f"{pk}.changes[{i}]", c.com_m, c.inertia_kgm2) for i, c in enumerate(p.changes)
    ]
    for k, com, inertia in entries:
        if com is not None and len(com) != 3:
            raise ConfigError(f, f"{k}.com_m", f"needs 3 values, got {len(com)}")
        if inertia is not None:
            if len(inertia) != 3:
                raise ConfigError(f, f"{k}.inertia_kgm2", f"needs 3 values, got {len(inertia)}")
            a, b, c = inertia
            if a > b + c + 1e-12 or b > a + c + 1e-12 or c > a + b + 1e-12:
                raise ConfigError(
                    f,
                    f"{k}.inertia_kgm2",
                    "principal moments violate the "
                    f"triangle inequality (no physical body): {list(inertia)}",
                )
    last = -1.0
    for i, change in enumerate(p.changes):
        if change.at_s <= last:
            raise ConfigError(
                f,
                f"{pk}.changes[{i}].at_s",
                f"must be after the previous change ({last:g} s), got {change.at_s:g}",
            )
        last = change.at_s
