"""``rtdaemon config from-urdf URDF [--lock JOINT[=POS] ...] [--out FILE]``: a config for a URDF.

What the URDF gives is taken from it unchanged: the joints the model moves (in Pinocchio's
order, locked joints removed through its reduced model), each joint's position limits,
velocity and effort (``peak_torque_nm``). The loader later refuses a config wider than its
URDF (:func:`rtdaemon.config.check_against_urdf`), so these are the widest values it accepts.

What a URDF cannot give is filled with a stated, conservative default, and every such line
ends in ``# assumed: <the rule>``. The rules, per joint of effort ``e``:

* thresholds ``0.1 e``: the paper's rule (15 Nm on its 150 Nm joints); ``rtdaemon calibrate``
  proposes measured ones;
* torque sensor range ``2 e`` (the shipped configs' rule: a collision on top of full effort
  is still measured, and the thresholds sit far below the range);
* joint stiffness ``K = 400 e`` Nm/rad (per Nm of effort: the paper's DCRA shoulder and elbow,
  60000/150 and 32700/80);
* reflected motor inertia ``B = K / (2 omega_o)^2``: the motor's resonance on its spring,
  ``sqrt(K / B)``, is twice the observer bandwidth, so the observers see a stiff joint;
* motor damping 0.01 N m s/rad (the paper's), no motor friction, gear ratio 100 (only scales
  the encoder to the link side);
* the simulated drives' PID: ``Kp = 100 e`` Nm/rad (full effort at 10 mrad of error),
  ``Ki = 5 Kp``, ``Kd = 0.08 Kp`` (the shipped dcra7's ratios), but never more than
  ``Kd T / B = 0.5``: the drive's damping acts on the motor through a 1 ms zero-order hold,
  and above ``Kd T / B`` of about 1 the held velocity feedback overshoots each cycle (at 3.2,
  a light arm's ratio with 0.08 Kp, the arm oscillates at rest and diverges in some
  postures; at 0.8 it holds still);
* the simulator's sub-step: the 1 ms period divided into the fewest sub-steps of a whole
  number of microseconds (:data:`SUBSTEP_COUNTS`) with ``omega_max h <= 0.25``,
  ``omega_max`` the fastest mode of the linearized closed loop (M(q) at mid-range, K, B, D,
  Kp, Kd); RK4 is stable to 2.78 and accurate well inside it;
* the paper's observers (MESO, shadow GM, omega_o 200 rad/s, GM gain 45 1/s), a 1 kHz cycle,
  CAN FD on the virtual bus, rated payload 1 kg.

A joint the URDF does not bound: ``continuous`` gets +/-2 pi (one turn each way), a missing
velocity 1 rad/s; a missing effort is refused (every derived value scales with it). Values
outside the schema's ranges (velocity 20 rad/s, position +/-10, effort 5000) are narrowed to
them, said on the line. A prismatic joint's values are in m, m/s and N (the keys say rad).

With ``--out FILE`` the config names the URDF by a path relative to FILE (the pair can move
together), and the robot's frame set is written next to it (``FILE`` with ``.dbc``,
:func:`drivers.frameset_gen.generate_dbc`) and named in ``bus.dbc``. An existing file is
not overwritten without ``--force``: a generated config replacing a calibrated one would lose
its measured values silently. Without ``--out`` the config goes to stdout with the URDF's
absolute path and no frame set (``bus.dbc`` unset: the shipped 7-joint ``dcra7.dbc``); write
one with ``rtdaemon frameset``.

The text is validated with the loader before anything is written.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.config import ConfigError, check_against_urdf, config_from_mapping, load_config
from rtdaemon.core.urdf import UrdfError, UrdfJoint, read_urdf_joints

__all__ = ["FromUrdfError", "Generated", "generate_config", "parse_locks", "write_config"]

#: The rules' constants (module docstring); each is named in the line it produces.
THRESHOLD_FRACTION = 0.1
SENSOR_RANGE_FACTOR = 2.0
STIFFNESS_PER_NM = 400.0
RESONANCE_OVER_BANDWIDTH = 2.0
MOTOR_DAMPING_NMS_RAD = 0.01
GEAR_RATIO = 100.0
KP_PER_NM = 100.0
KI_OVER_KP = 5.0
KD_OVER_KP = 0.08
#: the largest Kd T / B the 1 kHz zero-order hold keeps well damped (see the docstring)
KD_T_OVER_B_MAX = 0.5
OMEGA_O_RAD_S = 200.0
GM_GAIN_1_S = 45.0
PERIOD_S = 0.001
OMEGA_H_MAX = 0.25
#: Sub-steps per 1 ms cycle: whole divisors of 1000 us, so the sub-step is a short decimal.
SUBSTEP_COUNTS = (1, 2, 4, 5, 8, 10, 20, 25, 40, 50, 100, 125, 200, 250, 500, 1000)
CONTINUOUS_RANGE_RAD = 2.0 * math.pi
MISSING_VELOCITY_RAD_S = 1.0
RATED_PAYLOAD_KG = 1.0
#: the schema's bounds (rtdaemon.config.JointConfig)
SCHEMA_VELOCITY_MAX = 20.0
SCHEMA_POSITION_MAX = 10.0
SCHEMA_EFFORT_MAX = 5000.0


class FromUrdfError(ValueError):
    """The URDF or a ``--lock`` cannot make a config (the message says why)."""


@dataclass(frozen=True)
class Generated:
    """A generated config: its YAML text and, with ``--out``, its frame set's."""

    yaml_text: str
    dbc_text: str | None
    joint_names: tuple[str, ...]


def _num(v: float) -> str:
    """A derived value, 4 significant digits, always a YAML float."""
    return repr(float(f"{v:.4g}"))


def _exact(v: float) -> str:
    """A value taken from the URDF: exactly its number."""
    return repr(float(v))


def parse_locks(specs: Sequence[str], joints: dict[str, UrdfJoint]) -> dict[str, float]:
    """``JOINT[=POS]`` strings as ``{name: position}``; no position: 0 clamped into the range."""
    locks: dict[str, float] = {}
    for spec in specs:
        name, sep, pos = spec.partition("=")
        uj = joints.get(name)
        if uj is None or not uj.movable:
            movable = ", ".join(j.name for j in joints.values() if j.movable)
            what = "no joint of that name" if uj is None else f"a {uj.type} joint"
            raise FromUrdfError(f"--lock {spec}: {what} (movable joints: {movable})")
        if name in locks:
            raise FromUrdfError(f"--lock {spec}: {name} is locked twice")
        if sep:
            try:
                value = float(pos)
            except ValueError:
                raise FromUrdfError(f"--lock {spec}: {pos!r} is not a number") from None
        else:
            value = 0.0
            if uj.lower is not None and uj.upper is not None:
                value = min(max(0.0, uj.lower), uj.upper)
        if not math.isfinite(value):
            raise FromUrdfError(f"--lock {spec}: not a finite position")
        if uj.lower is not None and uj.upper is not None and not uj.lower <= value <= uj.upper:
            raise FromUrdfError(
                f"--lock {spec}: {value:g} {uj.unit} is outside the joint's "
                f"range [{uj.lower:g}, {uj.upper:g}] {uj.unit}"
            )
        locks[name] = value
    return locks


def _fastest_mode_rad_s(
    model: Any,
    q_mid: np.ndarray,
    k: np.ndarray,
    b: np.ndarray,
    d: np.ndarray,
    kp: np.ndarray,
    kd: np.ndarray,
) -> float:
    """The largest |eigenvalue| of the linearized closed loop (link on spring, motor on PD).

    ``M q'' = K (theta - q)``, ``B theta'' = -(D + Kd) theta' - K (theta - q) - Kp theta``:
    gravity and velocity products are slow next to these, the integrator slower still.
    """
    import pinocchio as pin

    n = k.size
    m_inv = np.linalg.inv(pin.crba(model, model.createData(), q_mid))
    a = np.zeros((4 * n, 4 * n))
    i_n = np.eye(n)
    a[:n, n : 2 * n] = i_n
    a[2 * n : 3 * n, 3 * n :] = i_n
    a[n : 2 * n, :n] = -m_inv @ np.diag(k)
    a[n : 2 * n, 2 * n : 3 * n] = m_inv @ np.diag(k)
    a[3 * n :, :n] = np.diag(k / b)
    a[3 * n :, 2 * n : 3 * n] = -np.diag((k + kp) / b)
    a[3 * n :, 3 * n :] = -np.diag((d + kd) / b)
    return float(np.max(np.abs(np.linalg.eigvals(a))))


def _list(values: Sequence[str]) -> str:
    return "[" + ", ".join(values) + "]"


def generate_config(
    urdf: Path,
    lock_specs: Sequence[str] = (),
    *,
    urdf_ref: str,
    dbc_ref: str | None = None,
    name: str | None = None,
) -> Generated:
    """The config text for ``urdf``; ``urdf_ref`` is how the config names it (``robot.urdf``),
    ``dbc_ref`` its frame set (``bus.dbc``; None: unset).

    :raises FromUrdfError: the URDF cannot be read, a lock is wrong, a joint has no effort.
    """
    from rtdaemon.core.dynamics import DynamicsError, build_model

    try:
        joints = read_urdf_joints(urdf)
    except UrdfError as exc:
        raise FromUrdfError(str(exc)) from None
    locks = parse_locks(lock_specs, joints)
    try:
        model = build_model(urdf, locked_joints=locks)
    except DynamicsError as exc:
        raise FromUrdfError(str(exc)) from None
    order = [model.names[i] for i in range(1, model.njoints)]
    robot = name or _robot_name(urdf)

    rows: list[list[str]] = []
    efforts: list[float] = []
    lowers: list[float] = []
    uppers: list[float] = []
    for jn in order:
        uj = joints[jn]
        if uj.effort is None:
            raise FromUrdfError(
                f"{urdf}: joint {jn!r} has no effort limit: every assumed "
                "value (thresholds, sensor range, K, B, gains) scales with "
                f"it; give it one in the URDF, or lock it (--lock {jn})"
            )
        lines = [f"  - name: {jn}   # the URDF's {uj.type} joint"]
        unit = uj.unit
        torque = "N" if uj.type == "prismatic" else "Nm"
        if uj.type == "prismatic":
            lines[0] += ": positions in m, velocity in m/s, forces in N"
        e = uj.effort
        e_line = f"    peak_torque_nm: {_exact(e)}   # the URDF's effort"
        if e > SCHEMA_EFFORT_MAX:
            e = SCHEMA_EFFORT_MAX
            e_line = (
                f"    peak_torque_nm: {_exact(e)}   # assumed: the URDF's effort "
                f"{uj.effort:g} {torque} narrowed to the schema's bound"
            )
        k = STIFFNESS_PER_NM * e
        b = k / (RESONANCE_OVER_BANDWIDTH * OMEGA_O_RAD_S) ** 2
        lines += [
            f"    gear_ratio: {_num(GEAR_RATIO)}   # assumed: only scales the motor encoder "
            "to the link side",
            f"    motor_inertia_kgm2: {_num(b)}   # assumed: B = K / (2 omega_o)^2, the motor "
            "on its spring at twice the observer bandwidth",
            f"    motor_damping_nms_rad: {_num(MOTOR_DAMPING_NMS_RAD)}   # assumed: the paper's D",
            f"    stiffness_nm_rad: {_num(k)}   # assumed: K = {STIFFNESS_PER_NM:g} per Nm of "
            "effort (the paper's DCRA shoulder and elbow)",
            "    coulomb_friction_nm: 0.0   # assumed: no motor friction known",
            "    viscous_friction_nms_rad: 0.0   # assumed: no motor friction known",
            e_line,
            f"    torque_sensor_range_nm: {_num(SENSOR_RANGE_FACTOR * e)}   # assumed: "
            f"{SENSOR_RANGE_FACTOR:g} x effort, a collision on top of full effort still "
            "measured",
        ]
        if uj.velocity is None:
            lines.append(
                f"    max_velocity_rad_s: {_num(MISSING_VELOCITY_RAD_S)}   # assumed: "
                "the URDF gives no velocity; a slow default"
            )
        elif uj.velocity > SCHEMA_VELOCITY_MAX:
            lines.append(
                f"    max_velocity_rad_s: {_num(SCHEMA_VELOCITY_MAX)}   # assumed: "
                f"the URDF's {uj.velocity:g} {unit}/s narrowed to the schema's bound"
            )
        else:
            lines.append(f"    max_velocity_rad_s: {_exact(uj.velocity)}   # the URDF's velocity")
        for key, value, bound in (
            ("position_min_rad", uj.lower, -1.0),
            ("position_max_rad", uj.upper, 1.0),
        ):
            if value is None:
                what = (
                    "continuous: one turn each way"
                    if uj.type == "continuous"
                    else "the URDF gives no range: one turn each way"
                )
                value = bound * CONTINUOUS_RANGE_RAD
                lines.append(f"    {key}: {_num(value)}   # assumed: {what}")
            elif abs(value) > SCHEMA_POSITION_MAX:
                lines.append(
                    f"    {key}: {_num(bound * SCHEMA_POSITION_MAX)}   # assumed: the "
                    f"URDF's {value:g} {unit} narrowed to the schema's bound"
                )
                value = bound * SCHEMA_POSITION_MAX
            else:
                lines.append(
                    f"    {key}: {_exact(value)}   # the URDF's "
                    f"{'lower' if bound < 0 else 'upper'} limit"
                )
            (lowers if bound < 0 else uppers).append(float(value))
        efforts.append(e)
        rows.append(lines)

    eff = np.array(efforts)
    k_arr = STIFFNESS_PER_NM * eff
    b_arr = np.array(
        [float(_num(x)) for x in k_arr / (RESONANCE_OVER_BANDWIDTH * OMEGA_O_RAD_S) ** 2]
    )
    k_arr = np.array([float(_num(x)) for x in k_arr])
    kp = np.array([float(_num(x)) for x in KP_PER_NM * eff])
    kd = np.array(
        [float(_num(x)) for x in np.minimum(KD_OVER_KP * kp, KD_T_OVER_B_MAX * b_arr / PERIOD_S)]
    )
    ki = np.array([float(_num(x)) for x in KI_OVER_KP * kp])
    q_mid = 0.5 * (np.array(lowers) + np.array(uppers))
    omega = _fastest_mode_rad_s(
        model, q_mid, k_arr, b_arr, np.full(eff.size, MOTOR_DAMPING_NMS_RAD), kp, kd
    )
    needed = omega * PERIOD_S / OMEGA_H_MAX
    substeps = next(k for k in SUBSTEP_COUNTS if k >= needed)
    substep = PERIOD_S / substeps

    locked = ""
    if locks:
        locked = "  locked_joints:   # fixed through Pinocchio's reduced model, URDF untouched\n"
        locked += "".join(f"    {n}: {_exact(p)}   # --lock {n}={p:g}\n" for n, p in locks.items())
    thresholds = _list([_num(THRESHOLD_FRACTION * x) for x in eff])
    dbc_line = (
        f"  dbc: {dbc_ref}   # generated with this file (rtdaemon frameset)\n"
        if dbc_ref
        else "  # dbc unset: the shipped 7-joint dcra7.dbc; write this robot's with\n"
        "  # `rtdaemon frameset THIS.yaml --out ROBOT.dbc` and name it here\n"
    )
    text = (
        f"# {robot}: generated by `rtdaemon config from-urdf` from {urdf.name}.\n"
        "# Joint names, position limits, velocities and efforts are the URDF's; every line\n"
        "# marked `# assumed:` is a default a URDF cannot give (rules: rtdaemon/tools/\n"
        "# config_from_urdf.py). Replace them with the arm's data sheet and\n"
        "# `rtdaemon calibrate`.\n"
        "robot:\n"
        f"  name: {robot}   # the URDF's robot name\n"
        f"  urdf: {urdf_ref}   # the URDF this config was generated from\n"
        "  gravity_m_s2: [0.0, 0.0, -9.81]   # assumed: the URDF's base z points up\n"
        f"{locked}"
        "  payload_kg: 0.0   # assumed: nothing at the flange at start-up\n"
        f"  rated_payload_kg: {_num(RATED_PAYLOAD_KG)}   # assumed: the arm's rating is not in "
        "a URDF; heavier payloads are refused\n"
        "  payload_max_com_m: 0.3   # assumed: a gripper and its part within 0.3 m\n"
        "joints:\n" + "".join("\n".join(r) + "\n" for r in rows) + "observer:\n"
        "  primary: MESO   # assumed: the paper's recommendation\n"
        "  shadow: GM   # assumed: the paper's baseline, run for the audit\n"
        f"  omega_o_rad_s: {_num(OMEGA_O_RAD_S)}   # assumed: the paper's bandwidth\n"
        f"  gm_gain_1_s: {_num(GM_GAIN_1_S)}   # assumed: the paper's GM gain\n"
        "  discretization: exact   # assumed: the shipped default\n"
        "detection:\n"
        f"  thresholds_nm: {thresholds}   # assumed: {THRESHOLD_FRACTION:g} x effort, the "
        "paper's rule\n"
        "  isolation_fraction: 0.5   # assumed: the shipped default\n"
        "  velocity_gain_nms_rad: 0.0   # assumed: fixed thresholds until calibrated\n"
        "  acceleration_gain_nms2_rad: 0.0   # assumed: fixed thresholds until calibrated\n"
        "  acceleration_filter_hz: 20.0   # assumed: the shipped default\n"
        "  acceleration_term_max_nm: 0.0   # assumed: fixed thresholds until calibrated\n"
        "  contact_fraction: 1.0   # assumed: no separate contact level\n"
        "compensation:\n"
        "  friction:   # assumed: no link friction known; `rtdaemon calibrate` identifies it\n"
        "    coulomb_nm: 0.0   # assumed: none known\n"
        "    stribeck_nm: 0.0   # assumed: none known\n"
        "    stribeck_velocity_rad_s: 0.1   # assumed: the shipped default\n"
        "    viscous_nms_rad: 0.0   # assumed: none known\n"
        "    smoothing_velocity_rad_s: 0.01   # assumed: the shipped default\n"
        "cycle:\n"
        f"  period_s: {PERIOD_S!r}   # assumed: 1 kHz, the shipped configs' cycle\n"
        "  clock: lockstep   # assumed: simulation; `realtime` on a robot\n"
        "  collect_deadline_fraction: 0.6   # assumed: the shipped default\n"
        "bus:\n"
        "  interface: virtual   # assumed: simulation; socketcan on a robot\n"
        "  channel: rtdaemon0   # assumed: the shipped default\n"
        "  fd: true   # assumed: CAN FD, all torques in one frame\n"
        "  bitrate: 1000000   # assumed: the shipped configs'\n"
        "  data_bitrate: 5000000   # assumed: the shipped configs'\n"
        "  receive_own_messages: false   # assumed: false, as production requires\n"
        f"{dbc_line}"
        "audit:\n"
        "  directory: runs   # assumed: the shipped default (relative to the working directory)\n"
        "  flight_recorder_cycles: 2000   # assumed: the shipped default\n"
        "faults:\n"
        "  profile: standard   # assumed: the production timing bounds\n"
        "sim:\n"
        f"  substep_s: {substep!r}   # assumed: {substeps} RK4 steps per cycle, omega_max h "
        f"<= {OMEGA_H_MAX:g} (omega_max {omega:.0f} rad/s, linearized closed loop)\n"
        "  encoder_noise_rad: 2.75e-7   # assumed: the paper's bound through the 1:100 gear\n"
        "  encoder_counts_per_rev: 524288   # assumed: a 19-bit motor encoder\n"
        "  torque_noise_nm: 0.05   # assumed: the shipped dcra7's strain-gauge noise\n"
        f"  kp_nm_rad: {_list([_num(x) for x in kp])}   # assumed: {KP_PER_NM:g} x effort "
        "(full effort at 10 mrad)\n"
        f"  ki_nm_rad_s: {_list([_num(x) for x in ki])}   # assumed: {KI_OVER_KP:g} x Kp, dcra7's "
        "ratio\n"
        f"  kd_nms_rad: {_list([_num(x) for x in kd])}   # assumed: {KD_OVER_KP:g} x Kp, dcra7's "
        f"ratio, at most Kd T / B = {KD_T_OVER_B_MAX:g} (the 1 ms hold)\n"
        "  seed: 1   # assumed: any seed; runs are reproducible\n"
    )
    return Generated(text, None, tuple(order))


def _robot_name(urdf: Path) -> str:
    import xml.etree.ElementTree as ET

    name = ET.parse(urdf).getroot().get("name")
    return name or urdf.stem


def write_config(
    urdf: str | Path, lock_specs: Sequence[str] = (), *, out: str | Path | None, force: bool = False
) -> Generated:
    """Generate, validate and write (``out``) or return (``out`` None) the config.

    With ``out``: the frame set goes to ``out`` with suffix ``.dbc``; neither file is
    overwritten unless ``force``. The written pair is loaded back with
    :func:`rtdaemon.config.load_config` (every check the daemon makes on start).

    :raises FromUrdfError: bad URDF or lock, an existing file without ``force``.
    """
    import yaml

    from rtdaemon.config import StrictLoader
    from rtdaemon.tools.frameset import frameset_for_config

    urdf = Path(urdf)
    if not urdf.is_file():
        raise FromUrdfError(
            f"{urdf}: " + ("is a directory, not a file" if urdf.is_dir() else "not found")
        )
    if out is None:
        gen = generate_config(urdf, lock_specs, urdf_ref=str(urdf.resolve()))
        source = str(Path.cwd() / "<stdout>.yaml")
    else:
        out = Path(out)
        dbc = out.with_suffix(".dbc")
        for p in (out, dbc):
            if p.exists() and not force:
                raise FromUrdfError(
                    f"{p}: exists; --force to overwrite it (a calibrated "
                    "config would lose its measured values)"
                )
        out.parent.mkdir(parents=True, exist_ok=True)  # the relative path goes through it
        ref = os.path.relpath(urdf.resolve(), out.resolve().parent)
        gen = generate_config(urdf, lock_specs, urdf_ref=ref, dbc_ref=dbc.name)
        source = str(out)
    # Validate before writing: the schema, the cross-checks, the URDF's limits.
    try:
        cfg = config_from_mapping(
            yaml.load(gen.yaml_text, Loader=StrictLoader),  # noqa: S506
            source_path=source,
        )
        check_against_urdf(cfg)
    except ConfigError as exc:  # a rule above made a value the loader refuses: a bug here
        raise RuntimeError(f"generated config does not load: {exc}") from exc
    if out is None:
        return gen
    dbc_text = frameset_for_config(cfg)
    out.with_suffix(".dbc").write_text(dbc_text)
    out.write_text(gen.yaml_text)
    load_config(out)  # the pair as the daemon will read it
    return Generated(gen.yaml_text, dbc_text, gen.joint_names)
