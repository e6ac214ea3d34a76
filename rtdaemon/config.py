"""Strict loading of a robot/daemon configuration file into one frozen object.

A configuration is a YAML file (read strictly by :func:`read_yaml_file`) whose every section
maps onto a frozen dataclass below. The loader is declarative: each field's type, range and unit
come from the dataclass and its ``metadata``, so adding a key is one line, and every key is
checked the same way. What is rejected, always with a :class:`ConfigError` naming the file, the
key path and what was wrong (never a traceback from deep inside):

* keys the schema does not know (a typo must not silently fall back to a default);
* wrong types (a string where a number belongs, a bool where an int belongs);
* numbers out of their documented range, NaN and infinities;
* per-joint lists of the wrong length;
* cross-field inconsistencies (see :func:`_cross_check`);
* a key named twice in one mapping (YAML's "last wins" would hide a pasted second section);
* a file named by a key (``robot.urdf``, ``bus.dbc``) that does not exist;
* a config that does not fit its URDF (:func:`check_against_urdf`): joints that are not the
  URDF's movable ones (each driven, or fixed in ``robot.locked_joints``), a limit, velocity
  or effort wider than the URDF's.

Numbers follow YAML 1.2: ``6e4`` and ``1e-3`` are floats (PyYAML's YAML 1.1 resolver would
read them as strings).

The ``faults`` section is the exception to "one key per field": it takes one key, ``profile``
(:data:`FAULT_PROFILES`), and the loader resolves it into a frozen :class:`FaultSection` carrying
every bound. Timing bounds may be widened only through a named profile; integrity bounds are
fixed (:data:`INTEGRITY_VALUES`). Either named on its own in a file is a :class:`ConfigError`.

A per-joint field accepts a scalar, broadcast to every joint, or a list with one value per
joint. SI units throughout; the unit is in every key's name.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import hashlib
import math
import re
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import yaml

if TYPE_CHECKING:  # drivers (and cantools) are imported only where a codec is made
    from drivers.codec import FrameCodec
    from drivers.frameset import FrameSet

__all__ = [
    "ConfigError",
    "Config",
    "SHIPPED_CONFIG_DIR",
    "merge_mappings",
    "StrictLoader",
    "RobotSection",
    "PayloadSection",
    "JointConfig",
    "ObserverSection",
    "DetectionSection",
    "CompensationSection",
    "FrictionSection",
    "CycleSection",
    "BusSection",
    "AuditSection",
    "FaultSection",
    "FAULT_PROFILES",
    "INTEGRITY_BOUNDS",
    "INTEGRITY_VALUES",
    "TIMING_BOUNDS",
    "SimSection",
    "load_config",
    "config_from_mapping",
    "read_yaml_file",
    "check_named_files",
    "check_frame_set",
    "frame_codec",
    "check_against_urdf",
    "SchemaBuilder",
    "describe_kind",
    "num",
    "opt",
]


#: The shipped configs, URDFs, DBC and scenarios: the repository's top-level ``config/``,
#: installed as the package ``rtdaemon_config`` (a checkout, an editable install, a wheel).
SHIPPED_CONFIG_DIR: Path = Path(str(resources.files("rtdaemon_config")))


class ConfigError(ValueError):
    """A configuration file is unreadable, malformed or inconsistent.

    ``str(err)`` reads ``<file>: <key.path>: <what was wrong>``; the parts are also kept as
    attributes so a caller (the CLI) can print them without parsing.

    Example::

        >>> load_config("config/dcra7.yaml")  # with observer.omega_o_rad_s: -3
        ConfigError: config/dcra7.yaml: observer.omega_o_rad_s: must be > 0, got -3
    """

    def __init__(self, file: str, key: str, message: str) -> None:
        self.file = file
        self.key = key
        self.message = message
        where = f"{file}: {key}: " if key else f"{file}: "
        super().__init__(where + message)


# --------------------------------------------------------------------------- field helpers


def num(
    lo: float | None = None,
    hi: float | None = None,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
    default: Any = dataclasses.MISSING,
    per_joint: bool = False,
    doc: str = "",
) -> Any:
    """A numeric field with an inclusive (or open) range, optionally per joint."""
    meta = {
        "lo": lo,
        "hi": hi,
        "lo_open": lo_open,
        "hi_open": hi_open,
        "per_joint": per_joint,
        "doc": doc,
    }
    if default is dataclasses.MISSING:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def opt(default: Any = dataclasses.MISSING, doc: str = "") -> Any:
    """A non-numeric field (string, bool, section, literal) with documentation."""
    if default is dataclasses.MISSING:
        return field(metadata={"doc": doc})
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default")
    return field(default=default, metadata={"doc": doc})


def section(cls: type) -> Any:
    """A nested section that may be omitted entirely (all its fields have defaults)."""
    return field(default_factory=cls, metadata={"doc": cls.__doc__ or ""})


# --------------------------------------------------------------------------- the schema


@dataclass(frozen=True, kw_only=True)
class PayloadSection:
    """A rigid body at the flange (the URDF's last body frame), principal axes along its axes."""

    mass_kg: float = num(0.0, 50.0, doc="payload mass")
    com_m: tuple[float, ...] = num(
        -1.0, 1.0, default=(0.0, 0.0, 0.0), doc="centre of mass in the flange frame, 3 values"
    )
    inertia_kgm2: tuple[float, ...] = num(
        0.0, 10.0, default=(0.0, 0.0, 0.0), doc="3 principal moments about the centre of mass"
    )


@dataclass(frozen=True, kw_only=True)
class RobotSection:
    """The rigid-body model: where the URDF is, which way gravity points, what it carries."""

    name: str = opt(doc="robot name, used in events and reports")
    urdf: str = opt(doc="URDF path, relative to the config file")
    # Joints the URDF moves that no drive does (a gripper's fingers): fixed at a position
    # through Pinocchio's reduced model (rtdaemon.core.dynamics.build_model), URDF untouched.
    locked_joints: typing.Mapping[str, float] = field(
        default_factory=lambda: types.MappingProxyType({}),
        metadata={
            "doc": "URDF joint name -> its fixed position (rad, or m for a prismatic "
            "joint); not in `joints`"
        },
    )
    gravity_m_s2: tuple[float, ...] = num(
        -20.0, 20.0, default=(0.0, 0.0, -9.81), doc="gravity in the URDF base frame, 3 values"
    )
    payload_kg: float = num(
        0.0, 50.0, default=0.0, doc="point mass at the flange origin (or robot.payload, not both)"
    )
    payload: PayloadSection | None = opt(
        None,
        doc="the payload at start-up (a run-time PAYLOAD frame or `rtdaemon payload` replaces it)",
    )
    rated_payload_kg: float = num(
        0.0, 50.0, lo_open=True, doc="the arm's rated payload: the heaviest one accepted"
    )
    payload_max_com_m: float = num(
        0.0,
        2.0,
        lo_open=True,
        default=0.3,
        doc="farthest payload CoM from the flange origin accepted",
    )


@dataclass(frozen=True, kw_only=True)
class JointConfig:
    """One elastic joint: actuator (eq. 2), sensors and limits; link-side units."""

    name: str = opt(doc="URDF joint name, in chain order")
    gear_ratio: float = num(1.0, 1000.0, doc="motor revolutions per link revolution")
    motor_inertia_kgm2: float = num(0.0, 100.0, lo_open=True, doc="B, reflected to the link")
    motor_damping_nms_rad: float = num(0.0, 100.0, doc="D, reflected to the link")
    stiffness_nm_rad: float = num(10.0, 1e7, doc="K of tau = K (theta - q)")
    coulomb_friction_nm: float = num(0.0, 100.0, default=0.0, doc="motor-side Coulomb friction")
    viscous_friction_nms_rad: float = num(
        0.0, 100.0, default=0.0, doc="motor-side viscous friction"
    )
    peak_torque_nm: float = num(0.0, 5000.0, lo_open=True, doc="drive's peak joint torque")
    torque_sensor_range_nm: float = num(
        0.0, 5000.0, lo_open=True, doc="strain gauge full scale, +/-"
    )
    max_velocity_rad_s: float = num(0.0, 20.0, lo_open=True, doc="link velocity limit")
    position_min_rad: float = num(-10.0, 10.0, doc="lower joint limit")
    position_max_rad: float = num(-10.0, 10.0, doc="upper joint limit")


ObserverKind = Literal["GM", "ESO", "RESO", "MESO"]


@dataclass(frozen=True, kw_only=True)
class ObserverSection:
    """Which observers run and their gains (eq. 9 and eq. 29)."""

    primary: ObserverKind = opt("MESO", doc="observer whose residual trips the stop")
    shadow: ObserverKind | None = opt("GM", doc="second observer run alongside, for the audit")
    omega_o_rad_s: tuple[float, ...] = num(
        0.0, 1e5, lo_open=True, default=(200.0,), per_joint=True, doc="ESO bandwidth per joint"
    )
    gm_gain_1_s: tuple[float, ...] = num(
        0.0, 1e5, lo_open=True, default=(45.0,), per_joint=True, doc="GM observer gain K per joint"
    )
    discretization: Literal["exact", "euler"] = opt(
        "exact", doc="'exact' zero-order-hold of the linear part, or forward Euler"
    )


@dataclass(frozen=True, kw_only=True)
class DetectionSection:
    """Thresholds and isolation (eq. 31)."""

    # Required: a robot's thresholds are chosen for it (calibrated, README), never defaulted.
    thresholds_nm: tuple[float, ...] = num(
        0.0, 5000.0, lo_open=True, per_joint=True, doc="|residual| above this trips (static part)"
    )
    isolation_fraction: float = num(
        0.0,
        1.0,
        lo_open=True,
        default=0.5,
        doc="a joint counts for isolation when its |residual| "
        "exceeds this fraction of its threshold",
    )
    # The collision level follows the state: model error grows with speed and acceleration
    # (rtdaemon/core/thresholds.py). All zero: the fixed thresholds above.
    velocity_gain_nms_rad: tuple[float, ...] = num(
        0.0, 1e4, default=(0.0,), per_joint=True, doc="collision level added per rad/s of |qd|"
    )
    acceleration_gain_nms2_rad: tuple[float, ...] = num(
        0.0,
        1e4,
        default=(0.0,),
        per_joint=True,
        doc="collision level added per rad/s^2 of the filtered |qdd|",
    )
    acceleration_filter_hz: float = num(
        0.0, 1e4, lo_open=True, default=20.0, doc="cutoff of the low-pass on the differenced qd"
    )
    acceleration_term_max_nm: tuple[float, ...] = num(
        0.0, 5000.0, default=(0.0,), per_joint=True, doc="cap of the acceleration term"
    )
    contact_fraction: float = num(
        0.0,
        1.0,
        lo_open=True,
        default=1.0,
        doc="contact (reduced-speed) level as a fraction of the "
        "collision level; 1: no separate contact level",
    )


@dataclass(frozen=True, kw_only=True)
class LinkRegions:
    """The ISO/TS 15066 body regions one link's surface may meet (rtdaemon.core.body_regions)."""

    link: int = num(1, 64, doc="link number, 1-based (the body joint <link> moves)")
    regions: tuple[str, ...] = opt(doc="body region names of rtdaemon.core.body_regions")


@dataclass(frozen=True, kw_only=True)
class KindRulesSection:
    """Thresholds of the contact kind's rules (rtdaemon.core.contact_kind)."""

    persist_ratio: float = num(
        0.0, 1.0, lo_open=True, default=0.2, doc="force at the end / peak above this persists"
    )
    rest_speed_rad_s: float = num(
        0.0, 10.0, lo_open=True, default=0.05, doc="arm at rest: every |qd| below this"
    )
    push_rise_max_n_s: float = num(
        0.0, 1e7, lo_open=True, default=1000.0, doc="a push rises no faster than this"
    )
    push_point_speed_min_m_s: float = num(
        -10.0, 10.0, default=-0.02, doc="a push: the point not driven into the force faster"
    )


@dataclass(frozen=True, kw_only=True)
class IdentificationSection:
    """Isolation over a window after the trip, the contact estimate and its kind
    (rtdaemon.core.isolation)."""

    window_s: float = num(
        0.0, 0.5, default=0.010, doc="link, point, force decided this long after the trip"
    )
    kind_window_s: float = num(0.0, 2.0, default=0.060, doc="kind decided no earlier than this")
    kind_window_max_s: float = num(
        0.0, 5.0, default=0.300, doc="kind decided at the latest (the arm not yet at rest)"
    )
    friction_coefficient: float = num(
        0.0,
        2.0,
        lo_open=True,
        default=0.3,
        doc="Coulomb mu: a contact force lies within atan(mu) of the surface's normal",
    )
    kind: KindRulesSection = section(KindRulesSection)
    body_regions: tuple[LinkRegions, ...] = opt(
        (), doc="per link: the ISO/TS 15066 body regions it may meet"
    )


ReleaseKind = Literal["none", "back_off", "float"]


@dataclass(frozen=True, kw_only=True)
class ReleaseSection:
    """What follows the stop, by the contact's kind (decided after the stop: the release)."""

    impact: ReleaseKind = opt("none", doc="none, back_off or float")
    clamp: ReleaseKind = opt("back_off", doc="none, back_off or float")
    push: ReleaseKind = opt("none", doc="none, back_off or float")


@dataclass(frozen=True, kw_only=True)
class ReactionSection:
    """The reaction the STOP asks of the drives (drivers.tables.StopReaction), by contact kind."""

    category: int = num(0, 2, default=1, doc="IEC 60204-1 stop category the STOP asks at the trip")
    release: ReleaseSection = section(ReleaseSection)
    back_off_m: float = num(
        0.0, 0.5, lo_open=True, default=0.05, doc="back_off: no point of the arm moves farther"
    )
    release_time_s: float = num(
        0.0, 5.0, lo_open=True, default=0.2, doc="back_off: the move's duration"
    )
    release_limit_s: float = num(
        0.0,
        10.0,
        lo_open=True,
        default=0.5,
        doc="the clamp force must be under the quasi-static limit this long after the stop",
    )


@dataclass(frozen=True, kw_only=True)
class FrictionSection:
    """Link-side friction, subtracted from the model's torque (rtdaemon/core/friction.py)."""

    coulomb_nm: tuple[float, ...] = num(
        0.0, 5000.0, default=(0.0,), per_joint=True, doc="Coulomb friction Fc"
    )
    stribeck_nm: tuple[float, ...] = num(
        0.0, 5000.0, default=(0.0,), per_joint=True, doc="Stribeck excess Fs over Coulomb at rest"
    )
    stribeck_velocity_rad_s: tuple[float, ...] = num(
        0.0, 100.0, lo_open=True, default=(0.1,), per_joint=True, doc="Stribeck velocity vs"
    )
    viscous_nms_rad: tuple[float, ...] = num(
        0.0, 1e4, default=(0.0,), per_joint=True, doc="viscous coefficient Fv"
    )
    smoothing_velocity_rad_s: float = num(
        0.0, 10.0, lo_open=True, default=0.01, doc="eps of tanh(qd/eps) in place of sign(qd)"
    )


@dataclass(frozen=True, kw_only=True)
class CompensationSection:
    """What the pipeline subtracts from the model's torque before the observers."""

    friction: FrictionSection = section(FrictionSection)


#: ``cycle.kernels``: which implementation of the hot path's steps runs (rtdaemon.kernels)
KernelChoice = Literal["auto", "compiled", "python"]


@dataclass(frozen=True, kw_only=True)
class CycleSection:
    """The fixed-rate cycle."""

    period_s: float = num(5e-5, 0.1, default=0.001, doc="cycle period")
    clock: Literal["lockstep", "realtime"] = opt("lockstep", doc="simulated or monotonic time")
    collect_deadline_fraction: float = num(
        0.05, 0.95, default=0.6, doc="frames must be in by this fraction of the period"
    )
    spin_s: float = num(
        0.0,
        0.01,
        default=0.0002,
        doc="realtime clock: sleep until this long before the deadline, then spin",
    )
    rt_priority: int = num(0, 99, default=80, doc="SCHED_FIFO priority asked for (0: don't ask)")
    kernels: KernelChoice = opt(
        "auto",
        doc="the hot path's compiled kernels (rtdaemon.kernels): auto, where built; compiled, "
        "required (start-up fails where not built); python, the reference code",
    )


#: ``bus.profile``: the fieldbus profiles (rtdaemon.fieldbus.open_fieldbus builds each)
FieldbusProfile = Literal["native", "cia402", "ethercat"]


@dataclass(frozen=True, kw_only=True)
class BusSection:
    """How the fieldbus is opened; from this file only, never from ~/.canrc or the environment."""

    profile: FieldbusProfile = opt(
        "native",
        doc="what is spoken on the wire (rtdaemon.fieldbus.interface): native (this project's "
        "DBC frame set on CAN)",
    )
    interface: Literal["virtual", "socketcan", "udp_multicast"] = opt("virtual")
    channel: str = opt("rtdaemon0")
    fd: bool = opt(False, doc="CAN FD frame set (one torque frame) instead of classical")
    bitrate: int | None = num(
        10_000, 1_000_000, default=1_000_000, doc="nominal bitrate, bit/s (none on virtual/vcan)"
    )
    data_bitrate: int | None = num(10_000, 12_000_000, default=None, doc="CAN FD data bitrate")
    receive_own_messages: bool = opt(False, doc="must stay false in production")
    dbc: str | None = opt(
        None, doc="frame set (DBC), relative to the config file; unset: the shipped dcra7.dbc"
    )


@dataclass(frozen=True, kw_only=True)
class Cia402Section:
    """The ``cia402`` profile (rtdaemon.fieldbus.cia402): CANopen drives on node ids 1..n and a
    torque DAQ, configured at start-up by SDO from this section and the EDS files."""

    eds_drive: str = opt("cia402_drive.eds", doc="the drives' EDS, relative to the config file")
    eds_daq: str = opt("cia402_daq.eds", doc="the torque DAQ's EDS, relative to the config file")
    daq_node_id: int = num(1, 127, default=8, doc="the DAQ's node id (drives: 1..n)")
    daemon_node_id: int = num(1, 127, default=127, doc="the daemon's heartbeat node id")
    drive_identity: tuple[int, ...] = num(
        0,
        2**32 - 1,
        default=(0x3A9, 0x00402001, 0x00010000),
        doc="0x1018 vendor id, product code, revision every drive must report",
    )
    daq_identity: tuple[int, ...] = num(
        0,
        2**32 - 1,
        default=(0x3A9, 0x00402002, 0x00010000),
        doc="0x1018 vendor id, product code, revision the DAQ must report",
    )
    position_increments_per_rev: int = num(
        2, 2**31 - 1, default=2**22, doc="0x6064/0x606C increments per motor revolution"
    )
    sync_counter_overflow: int = num(
        0, 240, default=0, doc="0x1019: 0 a 0-byte SYNC, 2..240 a SYNC counter to this value"
    )
    heartbeat_ms: int = num(1, 65535, default=100, doc="0x1017 producer heartbeat of every node")
    drive_consumer_ms: int = num(
        1, 65535, default=30, doc="0x1016: the nodes' consumer time for the daemon's heartbeat"
    )
    quick_stop_option_code: int = num(
        0, 8, default=6, doc="0x605A written to every drive (6: quick stop ramp, stay)"
    )
    quick_stop_confirm_s: float = num(
        0.0, 1.0, lo_open=True, default=0.005, doc="Quick Stop Active confirmed within this"
    )
    sdo_timeout_s: float = num(0.0, 10.0, lo_open=True, default=0.5, doc="SDO response timeout")
    bootup_timeout_s: float = num(
        0.0, 60.0, lo_open=True, default=2.0, doc="every BOOT_UP after NMT reset within this"
    )
    enable_timeout_s: float = num(
        0.0, 60.0, lo_open=True, default=2.0, doc="a drive reaches Operation Enabled within this"
    )
    srdo: bool = opt(
        False,
        doc="CANopen Safety (EN 50325-5): the STOP and the joint torques as SRDOs (a frame and "
        "its bitwise inverse); the EDS files must have the SRDO objects (the shipped ones do)",
    )
    srdo_stop_sct_ms: int = num(
        1, 65535, default=30, doc="the drives' SCT: a valid stop SRDO at least this often"
    )
    srdo_srvt_ms: int = num(
        1, 255, default=2, doc="SRVT: the inverted frame within this of the normal one"
    )


@dataclass(frozen=True, kw_only=True)
class EthercatSection:
    """The ``ethercat`` profile (rtdaemon.fieldbus.ethercat): the daemon as EtherCAT master
    (pysoem) on ``bus.channel``, n CiA 402 drives then a strain-gauge DAQ in line order."""

    sim_channel: str = opt(
        "ecat1", doc="the simulator's end of the veth pair (python -m sim_bus); never the robot's"
    )
    drive_identity: tuple[int, ...] = num(
        0,
        2**32 - 1,
        default=(0xE7C, 0x00402007, 0x00010000),
        doc="SII/0x1018 vendor id, product code, revision every drive must report",
    )
    daq_identity: tuple[int, ...] = num(
        0,
        2**32 - 1,
        default=(0xE7C, 0x0000DA07, 0x00010000),
        doc="SII/0x1018 vendor id, product code, revision the DAQ must report",
    )
    position_increments_per_rev: int = num(
        2, 2**31 - 1, default=524288, doc="0x6064/0x606C increments per motor revolution"
    )
    quick_stop_option_code: int = num(
        5, 8, default=6, doc="0x605A written to every drive (5-8: the drive stays in Quick Stop)"
    )
    quick_stop_confirm_cycles: int = num(
        1, 10_000, default=5, doc="every drive reports Quick Stop Active within this many cycles"
    )
    receive_timeout_us: int = num(
        10, 1_000_000, default=2000, doc="receive_processdata timeout (a frame not back: lost)"
    )
    start_timeout_s: float = num(
        0.0, 60.0, lo_open=True, default=5.0, doc="every state and Operation Enabled within this"
    )


@dataclass(frozen=True, kw_only=True)
class AuditSection:
    """Where the audit trail goes and how much the flight recorder keeps."""

    directory: str = opt("runs", doc="parent of the per-run directories, relative to the cwd")
    flight_recorder_cycles: int = num(
        10, 1_000_000, default=2000, doc="cycles of frames and residuals kept for a fault dump"
    )
    trace_flush_s: float = num(
        0.01, 10.0, default=0.2, doc="the trace writer flushes at least this often"
    )
    raw_bus_log: bool = opt(True, doc="record every frame to a BLF file")
    writer: Literal["auto", "thread", "process"] = opt(
        "auto",
        doc="the audit writer: a thread of the daemon, or a process of its own "
        "(rtdaemon.audit.proctrail: shared-memory rings, no second thread at the loop's GIL); "
        "auto: a process under the realtime clock, a thread in lockstep",
    )
    # Segments and retention (rtdaemon.audit.segments): at 1 kHz a run writes ~1 MB/s.
    segment_max_bytes: int = num(
        1 << 16,
        1 << 40,
        default=64 << 20,
        doc="a segment is closed once its files hold this many bytes",
    )
    segment_max_s: float = num(
        1.0, 86_400.0, default=600.0, doc="a segment is closed once it is this old, s"
    )
    retention_max_bytes: int = num(
        1 << 20,
        1 << 50,
        default=20 << 30,
        doc="all runs under audit.directory together, bytes: the "
        "oldest segments beyond are deleted",
    )
    retention_max_age_s: float = num(
        3600.0, 1e10, default=30 * 86_400.0, doc="segments older than this are deleted, s"
    )
    retention_trip_margin_s: float = num(
        0.0,
        86_400.0,
        default=600.0,
        doc="segments within this time of a trip (before or after) are kept with the trip's own, s",
    )
    state_directory: str = opt(
        "state",
        doc="where the two safety facts (running, latched) persist across restarts and "
        "power loss; systemd's $STATE_DIRECTORY wins; never a tmpfs",
    )


#: The TIMING bounds of :class:`FaultSection`: how late a wake-up, how long a silence before
#: doubt becomes a STOP. A host's scheduling noise moves these, so they have named profiles
#: (:data:`FAULT_PROFILES`); nothing else may widen them.
TIMING_BOUNDS: tuple[str, ...] = (
    "lateness_max_s",
    "deadline_misses_max",
    "missing_frame_cycles",
    "stale_s",
    "startup_frame_timeout_s",
    "heartbeat_consumer_s",
)
#: The INTEGRITY bounds of :class:`FaultSection`: how many rejected frames (a duplicate in a
#: cycle, a second sender on an id, a bad CRC, a bad alive counter, a wrong length) before a
#: STOP. No host makes a frame corrupt or a second sender appear, so no host needs them wider:
#: they are the shipped values in every configuration and cannot be set from a file.
INTEGRITY_BOUNDS: tuple[str, ...] = (
    "bad_frame_consecutive",
    "bad_frame_window_cycles",
    "bad_frame_max_in_window",
)

FaultProfileName = Literal["standard", "noisy_host", "emulated"]

#: The one place timing bounds are chosen: ``faults.profile`` names a row, the loader copies
#: its values into the frozen :class:`FaultSection`. Each value is ``(value, reason)``.
FAULT_PROFILES: dict[str, dict[str, tuple[float, str]]] = {
    # The production bounds, for a host with a real-time kernel and isolated CPUs.
    "standard": {
        "lateness_max_s": (
            0.002,
            "two periods at 1 kHz: a wake-up later than that has lost a cycle's frames",
        ),
        "deadline_misses_max": (
            5,
            "five late cycles in a row (5 ms at 1 kHz): one or two late "
            "wake-ups are noise, five are a host that cannot keep the "
            "cycle",
        ),
        "missing_frame_cycles": (
            3,
            "three cycles (3 ms) without a joint's frame: at 0.9 m/s "
            "the TCP moves 2.7 mm unobserved",
        ),
        "stale_s": (
            0.005,
            "the newest frame older than 5 ms (monotonic receive time): the "
            "observer would run on a state 5 periods old",
        ),
        "startup_frame_timeout_s": (
            0.5,
            "every source must have sent within 0.5 s of the "
            "start: drives answer the first SYNC in one period",
        ),
        "heartbeat_consumer_s": (
            0.3,
            "three of a drive's or the DAQ's 100 ms heartbeat periods (CiA 301 consumer time)",
        ),
    },
    # Test rigs and CI only, NOT FOR A ROBOT: a shared 2-CPU VM without a real-time kernel,
    # where the simulator and the daemon are two processes and the hypervisor (and whatever
    # else runs) pauses them for tens of ms at times. Figures from
    # `python benchmarks/two_process_impact.py --runs 10` on the CI VM: worst wake-up lateness
    # 44-90 ms per 10-run set at load ~2.5, 380 ms with other test suites running (load ~5);
    # longest streak of late-or-skipped cycles 50 (load 2.5) to 381 (load 5).
    "noisy_host": {
        "lateness_max_s": (
            0.2,
            "a wake-up up to 200 ms late is a host pause, not a lost loop: "
            "the measured pauses reach 90 ms at load 2.5 (380 ms at load 5 "
            "count as misses and fall to deadline_misses_max)",
        ),
        "deadline_misses_max": (
            1000,
            "the realtime clock skips the periods a pause swallowed "
            "and counts each as a miss: the longest measured streak "
            "was 381 (a 380 ms pause); 1000 (1 s without a cycle) "
            "leaves room, and the drives' own heartbeat watch still "
            "brakes a hung daemon",
        ),
        "missing_frame_cycles": (
            200,
            "the simulator, paused while the daemon (at a higher "
            "SCHED_FIFO priority) cycles on, leaves the cycles of its "
            "pause without frames: 200 is twice a 100 ms pause (the "
            "measured streaks were 2-10 cycles)",
        ),
        "stale_s": (
            0.5,
            "frames received before a pause are that old when the loop resumes: "
            "0.5 s is above the longest pause measured (380 ms)",
        ),
        "startup_frame_timeout_s": (
            5.0,
            "the simulator's first answers wait for its Python "
            "start-up and page faults on a loaded VM (1-3 s)",
        ),
        "heartbeat_consumer_s": (
            1.0,
            "the simulated drives' 100 ms heartbeats come late by a "
            "pause too: ten periods, above the 380 ms pause",
        ),
    },
    # A CPU under emulation (qemu TCG, tests/guest/run.sh): the SocketCAN tests there assert
    # behaviour, never timing. Measured in the guest at host load 8-10 (the held pair at a
    # 20 ms period, tests/two_process/test_hold_pair.py): the daemon's work per cycle 26 ms to
    # 1.2 s, the drives' first answers 1.2 s after the first SYNC, 2-8 of 8 frames per cycle.
    "emulated": {
        "lateness_max_s": (
            0.5,
            "wake-ups in the guest came up to 20 ms late; it is the cycle's "
            "work that is slow, which the deadline misses count",
        ),
        "deadline_misses_max": (
            100_000,
            "every cycle overruns under emulation (work up to 1.2 s per "
            "cycle): the misses are the emulator's, not a hung loop; the "
            "drives' heartbeat watch still brakes a hung daemon",
        ),
        "missing_frame_cycles": (
            1000,
            "the emulated drives answer late, their frames land in later "
            "cycles (2-8 of 8 per cycle measured)",
        ),
        "stale_s": (
            5.0,
            "a daemon cycle took 1.2 s in the guest: frames from before it "
            "are that old when it ends",
        ),
        "startup_frame_timeout_s": (
            30.0,
            "the drives' first answers came 1.2 s after the first SYNC, "
            "their Python start-up alone takes 30-65 s under emulation",
        ),
        "heartbeat_consumer_s": (
            10.0,
            "heartbeats are as late as the frames: twice the stale bound",
        ),
    },
}


def _shipped(name: str) -> Any:
    return FAULT_PROFILES["standard"][name][0]


#: The integrity bounds' values, everywhere: ``(value, reason)``.
INTEGRITY_VALUES: dict[str, tuple[int, str]] = {
    "bad_frame_consecutive": (
        3,
        "three rejected frames in a row: one is line noise, three are "
        "a broken sender or a second one",
    ),
    "bad_frame_window_cycles": (1000, "the rate is judged over one second at 1 kHz"),
    "bad_frame_max_in_window": (
        10,
        "more than 10 rejected frames in that second: far above a "
        "healthy bus's error rate (< 1 in 10^6 frames)",
    ),
}


@dataclass(frozen=True, kw_only=True)
class FaultSection:
    """Bounds past which doubt becomes a latched STOP.

    In YAML the section has one key, ``profile`` (:data:`FAULT_PROFILES`); the loader resolves
    it, so every bound is an attribute here with its value from the profile. The integrity
    bounds (:data:`INTEGRITY_BOUNDS`) are the same in every profile and cannot be changed at
    all: constructing a section with other values raises ``ValueError``.
    """

    profile: FaultProfileName = opt(
        "standard",
        doc="named timing profile: standard (a robot), noisy_host (test rigs on a shared VM) "
        "or emulated (an emulated CPU: the qemu guest)",
    )
    missing_frame_cycles: int = num(
        1,
        1000,
        default=_shipped("missing_frame_cycles"),
        doc="consecutive cycles without a joint's frame",
    )
    startup_frame_timeout_s: float = num(
        0.001,
        60.0,
        default=_shipped("startup_frame_timeout_s"),
        doc="every source must have sent by then",
    )
    bad_frame_consecutive: int = num(
        1,
        1000,
        default=INTEGRITY_VALUES["bad_frame_consecutive"][0],
        doc="consecutive rejected frames",
    )
    bad_frame_window_cycles: int = num(
        10,
        1_000_000,
        default=INTEGRITY_VALUES["bad_frame_window_cycles"][0],
        doc="window for the rate",
    )
    bad_frame_max_in_window: int = num(
        1,
        1_000_000,
        default=INTEGRITY_VALUES["bad_frame_max_in_window"][0],
        doc="rejected frames per window",
    )
    stale_s: float = num(
        0.0,
        10.0,
        lo_open=True,
        default=_shipped("stale_s"),
        doc="newest frame older than this (monotonic receive time)",
    )
    deadline_misses_max: int = num(
        1,
        1_000_000,
        default=_shipped("deadline_misses_max"),
        doc="consecutive deadline misses that trip",
    )
    lateness_max_s: float = num(
        0.0,
        1.0,
        lo_open=True,
        default=_shipped("lateness_max_s"),
        doc="wake-up lateness that counts as a miss",
    )
    heartbeat_consumer_s: float = num(
        0.0,
        60.0,
        lo_open=True,
        default=_shipped("heartbeat_consumer_s"),
        doc="a drive's or the DAQ's heartbeat silent this long "
        "(3 of its 100 ms periods) is a DRIVE_FAULT",
    )

    def __post_init__(self) -> None:
        for name in INTEGRITY_BOUNDS:
            fixed = INTEGRITY_VALUES[name][0]
            if getattr(self, name) != fixed:
                raise ValueError(
                    f"faults.{name} is an integrity bound, fixed at {fixed}: "
                    f"{INTEGRITY_VALUES[name][1]}"
                )

    @classmethod
    def from_profile(cls, profile: str) -> FaultSection:
        """The section of a named profile (:data:`FAULT_PROFILES`)."""
        if profile not in FAULT_PROFILES:
            raise ValueError(
                f"unknown fault profile {profile!r} (profiles: {', '.join(FAULT_PROFILES)})"
            )
        # the profiles' numbers are ints (counts) and floats (times), the name one of the
        # profiles (checked above): one dict of Any holds them all
        values: dict[str, Any] = {k: v for k, (v, _) in FAULT_PROFILES[profile].items()}
        values["profile"] = profile
        return cls(**values)


@dataclass(frozen=True, kw_only=True)
class SimSection:
    """The simulated plant and drives (sim_bus only; the daemon ignores it)."""

    substep_s: float = num(1e-6, 1e-3, default=1e-4, doc="integrator fixed sub-step")
    encoder_noise_rad: float = num(
        0.0, 1e-2, default=2.75e-5, doc="uniform motor-position noise bound, link side"
    )
    encoder_counts_per_rev: int = num(
        0, 2**31, default=0, doc="motor encoder resolution (0: no quantization)"
    )
    torque_noise_nm: float = num(0.0, 10.0, default=0.0, doc="uniform strain-gauge noise bound")
    kp_nm_rad: tuple[float, ...] = num(
        0.0, 1e7, default=(2000.0,), per_joint=True, doc="motor-side PID: proportional gain"
    )
    ki_nm_rad_s: tuple[float, ...] = num(
        0.0, 1e8, default=(0.0,), per_joint=True, doc="motor-side PID: integral gain"
    )
    kd_nms_rad: tuple[float, ...] = num(
        0.0, 1e6, default=(100.0,), per_joint=True, doc="motor-side PID: derivative gain"
    )
    seed: int = num(0, 2**32 - 1, default=1, doc="noise seed; runs are reproducible")


@dataclass(frozen=True, kw_only=True)
class Config:
    """The whole configuration, frozen. ``sha256`` is the hash of the file's bytes."""

    robot: RobotSection = opt()
    joints: tuple[JointConfig, ...] = opt()
    observer: ObserverSection = section(ObserverSection)
    detection: DetectionSection = section(DetectionSection)
    compensation: CompensationSection = section(CompensationSection)
    cycle: CycleSection = section(CycleSection)
    bus: BusSection = section(BusSection)
    cia402: Cia402Section = section(Cia402Section)
    ethercat: EthercatSection = section(EthercatSection)
    audit: AuditSection = section(AuditSection)
    faults: FaultSection = section(FaultSection)
    sim: SimSection = section(SimSection)
    identification: IdentificationSection = section(IdentificationSection)
    reaction: ReactionSection = section(ReactionSection)
    # Not YAML keys: filled in by the loader.
    source_path: str = field(default="<memory>", metadata={"internal": True})
    sha256: str = field(default="", metadata={"internal": True})

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def base_dir(self) -> Path:
        return Path(self.source_path).resolve().parent

    def resolve(self, relative: str) -> Path:
        """A path named in the config, relative to the config file's directory."""
        p = Path(relative)
        return p if p.is_absolute() else self.base_dir / p

    @property
    def urdf_path(self) -> Path:
        return self.resolve(self.robot.urdf)

    @property
    def dbc_path(self) -> Path:
        """``bus.dbc`` resolved; unset: the shipped ``dcra7.dbc``."""
        if self.bus.dbc is None:
            return SHIPPED_CONFIG_DIR / "dcra7.dbc"
        return self.resolve(self.bus.dbc)

    def joint_array(self, attr: str) -> Any:
        """A per-joint attribute of ``joints`` as a float numpy array."""
        import numpy as np

        return np.array([getattr(j, attr) for j in self.joints], dtype=float)


# --------------------------------------------------------------------------- the loader


def load_config(path: str | Path) -> Config:
    """Load and validate a config file; raises :class:`ConfigError` only.

    The files the config names (``robot.urdf``, ``bus.dbc``, relative to the config file) must
    exist: a missing one is a :class:`ConfigError` naming the key, before anything reads it.
    """
    data, raw = read_yaml_file(path)
    cfg = config_from_mapping(data, source_path=str(path), sha256=hashlib.sha256(raw).hexdigest())
    check_named_files(cfg)
    frame_codec(cfg)  # bus.dbc compiles and carries these joints (ConfigError otherwise)
    return cfg


def check_named_files(cfg: Config) -> None:
    """Every file a key names exists: ``robot.urdf`` and ``bus.dbc``, else :class:`ConfigError`;
    then the config fits its URDF (:func:`check_against_urdf`)."""
    for key, p in (("robot.urdf", cfg.urdf_path), ("bus.dbc", cfg.dbc_path)):
        if not p.is_file():
            what = "is a directory, not a file" if p.is_dir() else "not found"
            raise ConfigError(cfg.source_path, key, f"{p}: {what}")
    check_against_urdf(cfg)


def check_against_urdf(cfg: Config) -> None:
    """The config fits its URDF, else :class:`ConfigError` naming the key and both values.

    * every joint of ``joints`` is a movable joint of the URDF, and every movable joint of the
      URDF is either in ``joints`` or in ``robot.locked_joints`` (never both);
    * a locked joint exists, moves, and its position is inside its URDF range;
    * no limit is wider than the URDF's: ``peak_torque_nm`` <= ``effort``,
      ``max_velocity_rad_s`` <= ``velocity``, ``position_min_rad`` >= ``lower`` and
      ``position_max_rad`` <= ``upper``. A quantity the URDF does not limit (absent or 0, or
      the range of a continuous joint; :mod:`rtdaemon.core.urdf`) is not checked: there is nothing
      to be wider than. Narrower is fine: a cell may use less than the arm can.

    The order of ``joints`` (the model's) is checked where the model is built
    (:func:`rtdaemon.core.dynamics.model_from_config`).
    """
    from rtdaemon.core.urdf import UrdfError, read_urdf_joints

    f = cfg.source_path
    try:
        urdf = read_urdf_joints(cfg.urdf_path)
    except UrdfError as exc:
        raise ConfigError(f, "robot.urdf", str(exc)) from None
    where = cfg.urdf_path.name
    movable = [j.name for j in urdf.values() if j.movable]
    names = [j.name for j in cfg.joints]
    for name, position in cfg.robot.locked_joints.items():
        key = f"robot.locked_joints.{name}"
        uj = urdf.get(name)
        if uj is None or not uj.movable:
            what = "no joint of that name" if uj is None else f"a {uj.type} joint, nothing to lock"
            raise ConfigError(f, key, f"{what} in {where} (movable joints: {', '.join(movable)})")
        if name in names:
            raise ConfigError(
                f,
                key,
                f"also listed in joints (joints[{names.index(name)}]): a "
                "joint is either driven or locked",
            )
        if uj.lower is not None and uj.upper is not None and not (uj.lower <= position <= uj.upper):
            raise ConfigError(
                f,
                key,
                f"{position:g} {uj.unit} is outside the joint's range in "
                f"{where} [{uj.lower:g}, {uj.upper:g}] {uj.unit}",
            )
    for i, j in enumerate(cfg.joints):
        key = f"joints[{i}]"
        uj = urdf.get(j.name)
        if uj is None or not uj.movable:
            what = "no joint of that name" if uj is None else f"a {uj.type} joint"
            raise ConfigError(
                f,
                f"{key}.name",
                f"{j.name!r}: {what} in {where} (movable joints: {', '.join(movable)})",
            )
        torque = "N" if uj.type == "prismatic" else "Nm"
        for attr, value, limit, wider, what, unit in (
            (
                "peak_torque_nm",
                j.peak_torque_nm,
                uj.effort,
                j.peak_torque_nm > (uj.effort or 0),
                "effort limit",
                torque,
            ),
            (
                "max_velocity_rad_s",
                j.max_velocity_rad_s,
                uj.velocity,
                j.max_velocity_rad_s > (uj.velocity or 0),
                "velocity limit",
                f"{uj.unit}/s",
            ),
            (
                "position_min_rad",
                j.position_min_rad,
                uj.lower,
                j.position_min_rad < (uj.lower or 0),
                "lower limit",
                uj.unit,
            ),
            (
                "position_max_rad",
                j.position_max_rad,
                uj.upper,
                j.position_max_rad > (uj.upper or 0),
                "upper limit",
                uj.unit,
            ),
        ):
            if limit is not None and wider:
                raise ConfigError(
                    f,
                    f"{key}.{attr}",
                    f"{value:g} {unit} is wider than the {what} of joint "
                    f"{j.name!r} in {where} ({limit:g} {unit}): a config may not "
                    "exceed its URDF",
                )
    missing = [n for n in movable if n not in names and n not in cfg.robot.locked_joints]
    if missing:
        raise ConfigError(
            f,
            "joints",
            f"{where} moves {', '.join(missing)} too: list each in "
            "joints, or fix it in robot.locked_joints",
        )


class StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` plus YAML 1.2 floats: ``6e4``, ``1e-3``, ``+2.5E3`` are numbers.

    YAML 1.1 (PyYAML's resolver) needs a dot in a float, so ``6e4`` would be the string
    ``"6e4"``. Integers keep PyYAML's resolver (it is tried first). Duplicate keys are found
    by :func:`read_yaml_file` on the composed node tree, where both line numbers are known.
    """


StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _reject_duplicate_keys(node: yaml.Node, path: str, file: str, seen: set[int]) -> None:
    """Walk the composed YAML: a key twice in one mapping is a :class:`ConfigError`."""
    if id(node) in seen:  # an alias: already walked
        return
    seen.add(id(node))
    if isinstance(node, yaml.MappingNode):
        first: dict[str, int] = {}
        for key_node, value_node in node.value:
            if isinstance(key_node, yaml.ScalarNode):
                key = str(key_node.value)
                line = key_node.start_mark.line + 1
                if key in first and key_node.tag != "tag:yaml.org,2002:merge":
                    raise ConfigError(
                        file,
                        _join(path, key),
                        f"duplicate key: first at line {first[key]}, again at "
                        f"line {line} (YAML would silently keep the last)",
                    )
                first.setdefault(key, line)
            else:
                key = "?"
            _reject_duplicate_keys(value_node, _join(path, key), file, seen)
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _reject_duplicate_keys(item, f"{path}[{i}]", file, seen)


def _strict_load(text: str, file: str) -> Any:
    loader = StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _reject_duplicate_keys(node, "", file, set())
        return loader.construct_document(node)
    finally:
        loader.dispose()


def merge_mappings(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``over`` merged in: mappings recursively, everything else replaced (a
    config fragment over a config, a scenario's plant keys over a shipped plant file)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_mappings(out[k], v)
        else:
            out[k] = v
    return out


def read_yaml_file(path: str | Path) -> tuple[Any, bytes]:
    """A file read strictly (:class:`StrictLoader`, duplicate keys refused), and its bytes.

    Every failure is a :class:`ConfigError`: unreadable, not UTF-8, not YAML, a duplicate key
    (naming its key path and both lines).
    """
    path = Path(path)
    name = str(path)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(name, "", "cannot read: not found") from None
    except OSError as exc:
        raise ConfigError(name, "", f"cannot read: {exc.strerror or exc}") from None
    try:
        data = _strict_load(raw.decode("utf-8"), name)
    except UnicodeDecodeError as exc:
        raise ConfigError(name, "", f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(name, "", f"not valid YAML{where}: {problem}") from None
    return data, raw


def config_from_mapping(data: Any, *, source_path: str = "<memory>", sha256: str = "") -> Config:
    """Validate an already-parsed mapping (tests, generated configs)."""
    if not isinstance(data, dict):
        raise ConfigError(
            source_path, "", f"top level must be a mapping, got {describe_kind(data)}"
        )
    if "joints" not in data:
        raise ConfigError(source_path, "joints", "missing required section")
    builder = SchemaBuilder(source_path)
    joints_raw = data["joints"]
    if not isinstance(joints_raw, list) or not joints_raw:
        raise ConfigError(source_path, "joints", "must be a non-empty list of joint mappings")
    builder.n_joints = len(joints_raw)
    values = dict(data)
    extra: dict[str, Any] = {"source_path": source_path, "sha256": sha256}
    if "faults" in values:
        extra["faults"] = _fault_section(builder, values.pop("faults"))
    cfg = builder.build(Config, values, "", extra=extra)
    _cross_check(cfg)
    return cfg


class SchemaBuilder:
    """Builds frozen dataclasses from parsed YAML by their type hints and field metadata.

    Shared by every strict file of the project (the config here, the scenarios in
    ``sim_bus.scenario``), so each is checked the same way and fails with the same
    :class:`ConfigError`. ``n_joints`` sizes per-joint fields.
    """

    def __init__(self, file: str) -> None:
        self.file = file
        self.n_joints: int = 0

    def fail(self, key: str, message: str) -> typing.NoReturn:
        raise ConfigError(self.file, key, message)

    def build(self, cls: type, data: Any, prefix: str, extra: dict | None = None) -> Any:
        if not isinstance(data, dict):
            self.fail(prefix or cls.__name__, f"must be a mapping, got {describe_kind(data)}")
        hints = typing.get_type_hints(cls)
        fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
        unknown = sorted(set(map(str, data)) - set(fields))
        if unknown:
            known = ", ".join(sorted(fields))
            self.fail(_join(prefix, unknown[0]), f"unknown key (known keys: {known})")
        kwargs: dict[str, Any] = dict(extra or {})
        for name, f in fields.items():
            key = _join(prefix, name)
            if name in kwargs:  # built by the caller (the faults section from its profile)
                continue
            if name not in data:
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                    self.fail(key, "missing required key")
                # An omitted section or per-joint value still has to fit the robot: built from
                # its defaults like a written one (a 1-value default becomes one per joint).
                tp = hints[name]
                if (
                    isinstance(tp, type)
                    and dataclasses.is_dataclass(tp)
                    and f.default_factory is not dataclasses.MISSING
                ):
                    kwargs[name] = self.build(tp, {}, key)
                elif (
                    f.metadata.get("per_joint")
                    and isinstance(f.default, tuple)
                    and len(f.default) == 1
                ):
                    kwargs[name] = self.value(tp, f.default[0], key, f.metadata)
                continue
            kwargs[name] = self.value(hints[name], data[name], key, f.metadata)
        return cls(**kwargs)

    def value(self, tp: Any, v: Any, key: str, meta: typing.Mapping[str, Any]) -> Any:
        origin = typing.get_origin(tp)
        args = typing.get_args(tp)
        if origin in (typing.Union, types.UnionType):
            non_none = [a for a in args if a is not type(None)]
            if v is None and len(non_none) < len(args):
                return None
            return self.value(non_none[0], v, key, meta)
        if origin is Literal:
            if v not in args:
                self.fail(key, f"must be one of {', '.join(map(repr, args))}, got {v!r}")
            return v
        if isinstance(tp, type) and dataclasses.is_dataclass(tp):  # a section's class
            return self.build(tp, v, key)
        if origin is collections.abc.Mapping:  # name -> number (robot.locked_joints)
            if not isinstance(v, dict):
                self.fail(key, f"must be a mapping of name: value, got {describe_kind(v)}")
            out = {}
            for name, item in v.items():
                if not isinstance(name, str) or not name:
                    self.fail(
                        key, f"keys must be non-empty names, got {describe_kind(name)} {name!r}"
                    )
                out[name] = self.scalar(args[1], item, f"{key}.{name}", meta)
            return types.MappingProxyType(out)  # read-only: the config is frozen
        if origin is tuple:
            item_tp = args[0]
            if isinstance(item_tp, type) and dataclasses.is_dataclass(item_tp):
                if not isinstance(v, list):
                    self.fail(key, f"must be a list, got {describe_kind(v)}")
                return tuple(self.build(item_tp, item, f"{key}[{i}]") for i, item in enumerate(v))
            if meta.get("per_joint"):
                if not isinstance(v, list):
                    v = [v] * self.n_joints
                elif len(v) != self.n_joints:
                    self.fail(key, f"needs one value per joint ({self.n_joints}), got {len(v)}")
            elif not isinstance(v, list):
                self.fail(key, f"must be a list, got {describe_kind(v)}")
            return tuple(
                self.scalar(item_tp, item, f"{key}[{i}]", meta) for i, item in enumerate(v)
            )
        return self.scalar(tp, v, key, meta)

    def scalar(self, tp: Any, v: Any, key: str, meta: typing.Mapping[str, Any]) -> Any:
        if tp is bool:
            if not isinstance(v, bool):
                self.fail(key, f"must be true or false, got {describe_kind(v)} {v!r}")
            return v
        if tp is str:
            if not isinstance(v, str) or not v:
                self.fail(key, f"must be a non-empty string, got {describe_kind(v)} {v!r}")
            return v
        if tp is int:
            if isinstance(v, bool) or not isinstance(v, int):
                self.fail(key, f"must be an integer, got {describe_kind(v)} {v!r}")
            self.check_range(v, key, meta)
            return v
        if tp is float:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                self.fail(key, f"must be a number, got {describe_kind(v)} {v!r}")
            v = float(v)
            if not math.isfinite(v):
                self.fail(key, f"must be finite, got {v}")
            self.check_range(v, key, meta)
            return v
        raise TypeError(f"schema type {tp!r} at {key} not supported")  # a bug in the schema

    def check_range(self, v: float, key: str, meta: typing.Mapping[str, Any]) -> None:
        lo, hi = meta.get("lo"), meta.get("hi")
        if lo is not None and (v <= lo if meta.get("lo_open") else v < lo):
            self.fail(key, f"must be {'>' if meta.get('lo_open') else '>='} {lo:g}, got {v:g}")
        if hi is not None and (v >= hi if meta.get("hi_open") else v > hi):
            self.fail(key, f"must be {'<' if meta.get('hi_open') else '<='} {hi:g}, got {v:g}")


def _fault_section(builder: SchemaBuilder, data: Any) -> FaultSection:
    """``faults:`` in YAML: only ``profile``; every bound comes from the profile.

    A timing bound named on its own is refused (it may be widened only through a named,
    documented profile); an integrity bound is refused (it is fixed everywhere).
    """
    if not isinstance(data, dict):
        builder.fail("faults", f"must be a mapping, got {describe_kind(data)}")
    for key in sorted(map(str, data)):
        if key == "profile":
            continue
        if key in INTEGRITY_BOUNDS:
            fixed, why = INTEGRITY_VALUES[key]
            builder.fail(
                f"faults.{key}",
                f"is an integrity bound, fixed at {fixed} in every configuration and "
                f"not settable from a file: {why}. Duplicate frames in a cycle, a "
                "second sender, CRC, counter and length faults are never the host's "
                "timing, so no profile widens them",
            )
        if key in TIMING_BOUNDS:
            builder.fail(
                f"faults.{key}",
                "is a timing bound, set only through the named profile: use "
                f"faults.profile ({' | '.join(FAULT_PROFILES)}; values and reasons in "
                "rtdaemon/config.py FAULT_PROFILES)",
            )
        builder.fail(f"faults.{key}", "unknown key (known keys: profile)")
    profile = builder.value(FaultProfileName, data.get("profile", "standard"), "faults.profile", {})
    return FaultSection.from_profile(profile)


def _check_robot_payload(cfg: Config) -> None:
    """The start-up payload passes the same plausibility check a run-time request does."""
    f, r = cfg.source_path, cfg.robot
    if r.payload is not None and r.payload_kg > 0.0:
        raise ConfigError(
            f,
            "robot.payload",
            "robot.payload_kg is set too: one payload only "
            "(payload_kg is a point mass at the flange origin)",
        )
    for key in ("com_m", "inertia_kgm2"):
        if r.payload is not None and len(getattr(r.payload, key)) != 3:
            raise ConfigError(
                f, f"robot.payload.{key}", f"needs 3 values, got {len(getattr(r.payload, key))}"
            )
    from rtdaemon.core.payload import check_payload  # core imports config: import when used

    p = r.payload
    mass, com, inertia = (
        (p.mass_kg, p.com_m, p.inertia_kgm2)
        if p is not None
        else (r.payload_kg, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    )
    why = check_payload(
        mass, com, inertia, rated_kg=r.rated_payload_kg, max_com_m=r.payload_max_com_m
    )
    if why is not None:
        raise ConfigError(f, "robot.payload" if p is not None else "robot.payload_kg", why)


def _check_body_regions(cfg: Config) -> None:
    """identification.body_regions: links of this robot, once each, known region names."""
    from rtdaemon.core.body_regions import BODY_REGIONS  # a table without imports of its own

    seen: set[int] = set()
    for i, item in enumerate(cfg.identification.body_regions):
        key = f"identification.body_regions[{i}]"
        if item.link > cfg.n_joints:
            raise ConfigError(
                cfg.source_path, f"{key}.link", f"must be in 1..{cfg.n_joints}, got {item.link}"
            )
        if item.link in seen:
            raise ConfigError(cfg.source_path, f"{key}.link", f"link {item.link} given twice")
        seen.add(item.link)
        for j, name in enumerate(item.regions):
            if name not in BODY_REGIONS:
                raise ConfigError(
                    cfg.source_path,
                    f"{key}.regions[{j}]",
                    f"unknown body region {name!r} (known: {', '.join(BODY_REGIONS)})",
                )


def _cross_check(cfg: Config) -> None:
    """Checks that need more than one key."""
    f = cfg.source_path
    if len(cfg.robot.gravity_m_s2) != 3:
        raise ConfigError(
            f, "robot.gravity_m_s2", f"needs 3 values, got {len(cfg.robot.gravity_m_s2)}"
        )
    _check_robot_payload(cfg)
    _check_body_regions(cfg)
    names = [j.name for j in cfg.joints]
    for i, j in enumerate(cfg.joints):
        key = f"joints[{i}]"
        if names.index(j.name) != i:
            raise ConfigError(f, f"{key}.name", f"duplicate joint name {j.name!r}")
        if j.position_min_rad >= j.position_max_rad:
            raise ConfigError(
                f,
                f"{key}.position_min_rad",
                f"must be below position_max_rad ({j.position_max_rad:g}), "
                f"got {j.position_min_rad:g}",
            )
        if j.peak_torque_nm > j.torque_sensor_range_nm:
            raise ConfigError(
                f,
                f"{key}.torque_sensor_range_nm",
                f"below the joint's peak torque ({j.peak_torque_nm:g} Nm): the "
                "sensor would saturate in normal use",
            )
        thr = cfg.detection.thresholds_nm[i]
        if thr >= j.torque_sensor_range_nm:
            raise ConfigError(
                f,
                f"detection.thresholds_nm[{i}]",
                f"{thr:g} Nm is not below the torque sensor range "
                f"({j.torque_sensor_range_nm:g} Nm) of joint {j.name!r}: it could "
                "never trip",
            )
    if cfg.audit.retention_max_bytes < 4 * cfg.audit.segment_max_bytes:
        # Below that a run's own segments would be deleted as soon as they close.
        raise ConfigError(
            f,
            "audit.retention_max_bytes",
            f"{cfg.audit.retention_max_bytes} bytes is under 4 x "
            f"audit.segment_max_bytes ({cfg.audit.segment_max_bytes})",
        )
    nyquist = math.pi / cfg.cycle.period_s
    for i, w in enumerate(cfg.observer.omega_o_rad_s):
        # The discrete observer's poles exp(-w T) stay meaningful only well below Nyquist;
        # at w T > 1 forward Euler is near instability and the exact form aliases noise.
        if w * cfg.cycle.period_s > 0.5:
            raise ConfigError(
                f,
                f"observer.omega_o_rad_s[{i}]",
                f"{w:g} rad/s is too high for period {cfg.cycle.period_s:g} s "
                f"(need omega_o * period <= 0.5, i.e. <= "
                f"{0.5 / cfg.cycle.period_s:g} rad/s; Nyquist {nyquist:g} rad/s)",
            )
    for i, k in enumerate(cfg.observer.gm_gain_1_s):
        if k * cfg.cycle.period_s > 0.5:
            raise ConfigError(
                f,
                f"observer.gm_gain_1_s[{i}]",
                f"{k:g} 1/s is too high for period {cfg.cycle.period_s:g} s "
                f"(need gain * period <= 0.5)",
            )
    if cfg.observer.shadow == cfg.observer.primary:
        raise ConfigError(f, "observer.shadow", "must differ from observer.primary (or be null)")
    if cfg.bus.data_bitrate and not cfg.bus.fd:
        raise ConfigError(f, "bus.data_bitrate", "set but bus.fd is false")
    if cfg.bus.fd and cfg.bus.interface == "socketcan" and cfg.bus.data_bitrate is None:
        raise ConfigError(f, "bus.data_bitrate", "CAN FD on socketcan needs a data bitrate")
    if cfg.sim.substep_s > cfg.cycle.period_s:
        raise ConfigError(
            f, "sim.substep_s", f"must not exceed cycle.period_s ({cfg.cycle.period_s:g} s)"
        )
    ratio = cfg.cycle.period_s / cfg.sim.substep_s
    if abs(ratio - round(ratio)) > 1e-6:
        raise ConfigError(
            f,
            "sim.substep_s",
            f"must divide cycle.period_s ({cfg.cycle.period_s:g} s) into whole sub-steps",
        )


def _join(prefix: str, name: str) -> str:
    return f"{prefix}.{name}" if prefix else name


def describe_kind(v: Any) -> str:
    """'a mapping', 'a list', ... for error messages."""
    return {
        dict: "a mapping",
        list: "a list",
        str: "a string",
        bool: "a bool",
        int: "an integer",
        float: "a number",
        type(None): "nothing (null)",
    }.get(type(v), type(v).__name__)


def replace(cfg: Config, **sections: Any) -> Config:
    """A copy of ``cfg`` with whole sections replaced (tests, CLI overrides), re-checked."""
    new = dataclasses.replace(cfg, **sections)
    _cross_check(new)
    return new


# --------------------------------------------------------------------------- the frame set


def frame_codec(cfg: Config) -> FrameCodec:
    """The codec of the config's frame set (``bus.dbc``), checked against its joints.

    The one way a configured daemon, simulator, replay, calibration or bus budget gets its
    codec: compiled once per file content (:func:`drivers.codec.codec_for_dbc`, cached by
    path and sha256), checked by :func:`check_frame_set` on every call (a few comparisons).

    :raises ConfigError: on ``bus.dbc`` when the file is missing or does not compile; see
        :func:`check_frame_set` for the rest.
    """
    from drivers.codec import codec_for_dbc  # drivers pulls in cantools: import when used
    from drivers.errors import FrameSetError

    path = cfg.dbc_path
    if not path.is_file():
        what = "is a directory, not a file" if path.is_dir() else "not found"
        raise ConfigError(cfg.source_path, "bus.dbc", f"{path}: {what}")
    try:
        codec = codec_for_dbc(path)
    except FrameSetError as exc:
        raise ConfigError(
            cfg.source_path, "bus.dbc", f"{path}: not a frame set rtdaemon can run: {exc}"
        ) from None
    check_frame_set(cfg, codec.frame_set)
    return codec


def check_frame_set(cfg: Config, frame_set: FrameSet) -> None:
    """The frame set carries this config's joints, else :class:`ConfigError`.

    * one encoder frame and one torque signal (classical set and TORQUE_FD) per joint;
    * every joint's ``torque_sensor_range_nm`` inside its torque signal's range (a reading the
      sensor can give must not be clipped on the wire);
    * the STOP and SPEED_REQUEST joint masks hold a bit for every joint.
    """
    from drivers.frameset import FrameKind

    f, n, path = cfg.source_path, cfg.n_joints, frame_set.path
    fix = f"write this robot's with `rtdaemon frameset {f} --out FILE.dbc` and name it in bus.dbc"
    unset = " (bus.dbc unset: the shipped dcra7.dbc)" if cfg.bus.dbc is None else ""
    n_dbc = len(frame_set.of_kind(FrameKind.ENCODER))
    if n_dbc != n:
        raise ConfigError(
            f,
            "bus.dbc",
            f"{path}{unset} carries {n_dbc} joints (ENCODER_J1..J{n_dbc}), the config {n}: {fix}",
        )
    for kind in (FrameKind.TORQUE, FrameKind.TORQUE_FD):
        fields = [v for m in frame_set.of_kind(kind) for v in m.values]
        if len(fields) != n:
            raise ConfigError(
                f,
                "bus.dbc",
                f"{path}{unset}: {kind.name} carries {len(fields)} "
                f"joint torques, the config {n} joints: {fix}",
            )
        for i, (j, v) in enumerate(zip(cfg.joints, fields, strict=True)):
            r = j.torque_sensor_range_nm
            if v.minimum > -r or v.maximum < r:
                raise ConfigError(
                    f,
                    f"joints[{i}].torque_sensor_range_nm",
                    f"{r:g} Nm does not fit {v.name} of {kind.name} in {path}"
                    f"{unset} ([{v.minimum:g}, {v.maximum:g}] Nm): {fix}",
                )
    for m in (*frame_set.of_kind(FrameKind.STOP), *frame_set.of_kind(FrameKind.SPEED_REQUEST)):
        mask = next(v for v in m.values if v.name == "joint_mask")
        if mask.raw_max < (1 << n) - 1:
            raise ConfigError(
                f,
                "bus.dbc",
                f"{path}{unset}: {m.name}.joint_mask holds up to "
                f"{mask.raw_max}, {n} joints need {(1 << n) - 1}: "
                f"{fix}",
            )
