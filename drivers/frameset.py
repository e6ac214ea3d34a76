"""Load a DBC (the shipped ``config/dcra7.dbc``, or a robot's from ``rtdaemon frameset``) once
with cantools and compile each message into a fixed layout.

"Compiling" a message means turning its cantools signals into what the fast codecs need and
nothing else: one precompiled little-endian :class:`struct.Struct` for the whole payload (a slot
per byte-aligned signal, ``x`` for unused bytes), a (scale, offset, raw range) per value signal,
and the position of the E2E trailer. A DBC the fast path cannot honour is refused with a
:class:`~drivers.errors.FrameSetError` naming message and signal, so the DBC stays the single
source and never silently disagrees with the codec.

Layout rules (the DBC's file comment states them for DBC readers):

* every signal little-endian (Intel), integer (no float signals), no multiplexing;
* every signal byte-aligned with 8, 16, 32 or 64 bits, except the two nibbles of the trailer;
* the last two bytes are the E2E trailer: ``alive_counter`` in the low nibble of byte N-2, an
  optional status nibble (``drive_status``, ``daq_status``; ``reserved*`` = always zero) in its
  high nibble, ``crc8`` in byte N-1;
* signals named ``reserved*`` are sent as zero and not returned by the decoder.

Messages are recognised by name (``STOP``, ``SYNC``, ``ENCODER_J<n>``, ``TORQUE_<A..>``,
``TORQUE_FD``, ``HEARTBEAT_*``, ``PAYLOAD``, ``SPEED_REQUEST``), and each kind must carry the
signals its fast encoder takes. PAYLOAD and SPEED_REQUEST (the robot controller's frames) are
optional: a frame set without them runs, without a run-time payload or slow-down request.
"""

from __future__ import annotations

import hashlib
import re
import struct
from dataclasses import dataclass
from enum import IntEnum
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cantools

from drivers.e2e import crc_seed_register
from drivers.errors import FrameSetError
from drivers.tables import CANOPEN_COB_ID_BASE

__all__ = [
    "DEFAULT_DBC_PATH",
    "FrameKind",
    "FrameSet",
    "MessageLayout",
    "ValueField",
    "compile_dbc_bytes",
    "load_frame_set",
]

#: The shipped DBC: ``config/dcra7.dbc`` of the repository, installed as the package data of
#: ``rtdaemon_config`` (found through importlib.resources, so a wheel works from any directory).
DEFAULT_DBC_PATH: Path = Path(str(resources.files("rtdaemon_config").joinpath("dcra7.dbc")))

#: struct format letter by (bit length, signed).
_STRUCT_CODE = {
    (8, False): "B",
    (8, True): "b",
    (16, False): "H",
    (16, True): "h",
    (32, False): "I",
    (32, True): "i",
    (64, False): "Q",
    (64, True): "q",
}

ALIVE_COUNTER_SIGNAL = "alive_counter"
CRC_SIGNAL = "crc8"
_RESERVED_PREFIX = "reserved"


class FrameKind(IntEnum):
    """What a message is for; decides which fast encoder builds it."""

    STOP = 0
    SYNC = 1
    ENCODER = 2
    TORQUE = 3  # classical set, several frames
    TORQUE_FD = 4  # one CAN FD frame
    HEARTBEAT = 5
    PAYLOAD = 6  # robot controller -> daemon, not per cycle
    SPEED_REQUEST = 7  # daemon -> robot controller


#: Value signals each kind must carry, in payload order (torque frames: see _torque_joints).
_EXPECTED_VALUES: dict[FrameKind, tuple[str, ...]] = {
    FrameKind.STOP: ("reason_code", "joint_mask", "cycle"),
    FrameKind.SYNC: ("cycle",),
    FrameKind.ENCODER: ("motor_position_rad", "motor_velocity_rad_s"),
    FrameKind.HEARTBEAT: ("state",),
    FrameKind.PAYLOAD: ("mass_kg", "com_x_m", "com_y_m", "com_z_m"),
    FrameKind.SPEED_REQUEST: ("speed_scale", "joint_mask", "level", "cycle"),
}
#: STOP may carry the reaction asked of the drives after its three values (drivers.tables).
_STOP_REACTION = ("reaction",)
_EXPECTED_STATUS: dict[FrameKind, str | None] = {
    FrameKind.STOP: None,
    FrameKind.SYNC: None,
    FrameKind.ENCODER: "drive_status",
    FrameKind.TORQUE: "daq_status",
    FrameKind.TORQUE_FD: "daq_status",
    FrameKind.HEARTBEAT: None,
    FrameKind.PAYLOAD: None,
    FrameKind.SPEED_REQUEST: None,
}
_TORQUE_SIGNAL = re.compile(r"torque_j(\d+)_nm")


@dataclass(frozen=True, slots=True)
class ValueField:
    """One byte-aligned value signal: where it sits in the struct tuple and how to scale it."""

    name: str
    slot: int
    scale: float
    offset: float
    raw_min: int
    raw_max: int
    minimum: float
    maximum: float


@dataclass(frozen=True, slots=True)
class MessageLayout:
    """One compiled DBC message."""

    name: str
    frame_id: int
    length: int
    is_fd: bool
    kind: FrameKind
    #: joint index (0-based) for encoders, first joint for torque frames, node id for heartbeats
    index: int
    struct: struct.Struct
    values: tuple[ValueField, ...]
    #: struct slots of ``reserved*`` signals, always encoded as zero
    reserved_slots: tuple[int, ...]
    trailer_slot: int
    #: name of the high-nibble status signal; None if that nibble is reserved
    status_signal: str | None
    status_max: int
    alive_max: int
    #: CRC register after the data id (the frame id); see drivers.e2e
    crc_seed: int


@dataclass(frozen=True, slots=True)
class FrameSet:
    """The compiled frame set: every message layout, looked up by name and by id.

    :ivar path: the DBC it was compiled from.
    :ivar database: the cantools database (for tests and tools; never on the hot path).
    :ivar sha256: the sha256 of the DBC's bytes that were compiled.
    """

    path: Path
    database: cantools.database.can.Database
    messages: tuple[MessageLayout, ...]
    #: sha256 of the bytes compiled (the file is read once: the hash is of what was compiled)
    sha256: str = ""

    def by_name(self, name: str) -> MessageLayout:
        for message in self.messages:
            if message.name == name:
                return message
        raise KeyError(name)

    def by_id(self, frame_id: int) -> MessageLayout:
        for message in self.messages:
            if message.frame_id == frame_id:
                return message
        raise KeyError(frame_id)

    def of_kind(self, kind: FrameKind) -> tuple[MessageLayout, ...]:
        """Messages of ``kind`` ordered by ``index`` (joint, first joint, or node id)."""
        return tuple(sorted((m for m in self.messages if m.kind == kind), key=lambda m: m.index))

    @property
    def n_joints(self) -> int:
        return len(self.of_kind(FrameKind.ENCODER))


def load_frame_set(path: str | Path | None = None) -> FrameSet:
    """Parse and compile a DBC (default: the shipped ``dcra7.dbc``, :data:`DEFAULT_DBC_PATH`).

    The default is compiled once and cached; an explicit path is compiled on every call.

    :raises FrameSetError: the file is unreadable, or a message breaks a layout rule.
    """
    if path is None:
        return _load_default()
    return _compile(Path(path))


@lru_cache(maxsize=1)
def _load_default() -> FrameSet:
    return _compile(DEFAULT_DBC_PATH)


def _compile(path: Path) -> FrameSet:
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise FrameSetError(f"cannot load DBC {path}: {error.strerror or error}") from error
    return compile_dbc_bytes(raw, path)


def compile_dbc_bytes(raw: bytes, path: Path) -> FrameSet:
    """Compile a DBC's bytes (``path`` only names it in messages and in :attr:`FrameSet.path`).

    :raises FrameSetError: the text is not a DBC, or a message breaks a layout rule.
    """
    try:
        # cp1252: cantools' default encoding for DBC files (load_file reads them so)
        database = cantools.database.load_string(
            raw.decode("cp1252"), database_format="dbc", strict=True
        )
    except Exception as error:  # cantools raises many types (ParseError, ValueError, ...)
        raise FrameSetError(f"cannot load DBC {path}: {error}") from error
    if not isinstance(database, cantools.database.can.Database):  # a DBC is always a CAN one
        raise FrameSetError(f"cannot load DBC {path}: not a CAN database")
    messages = tuple(_compile_message(message) for message in database.messages)
    frame_set = FrameSet(
        path=path, database=database, messages=messages, sha256=hashlib.sha256(raw).hexdigest()
    )
    _check_complete(frame_set)
    return frame_set


def _classify(message: cantools.database.can.Message) -> tuple[FrameKind, int]:
    name = message.name
    if name == "STOP":
        return FrameKind.STOP, 0
    if name == "SYNC":
        return FrameKind.SYNC, 0
    if name == "PAYLOAD":
        return FrameKind.PAYLOAD, 0
    if name == "SPEED_REQUEST":
        return FrameKind.SPEED_REQUEST, 0
    if name == "TORQUE_FD":
        return FrameKind.TORQUE_FD, _torque_joints(message)[0]
    if match := re.fullmatch(r"ENCODER_J(\d+)", name):
        return FrameKind.ENCODER, int(match.group(1)) - 1
    if re.fullmatch(r"TORQUE_[A-Z]", name):
        return FrameKind.TORQUE, _torque_joints(message)[0]
    if name.startswith("HEARTBEAT_"):
        node_id = message.frame_id - CANOPEN_COB_ID_BASE["HEARTBEAT"]
        if not 1 <= node_id <= 127:
            raise FrameSetError(f"{name}: id 0x{message.frame_id:03X} is not 0x700 + node id")
        return FrameKind.HEARTBEAT, node_id
    raise FrameSetError(f"{name}: not a message of this frame set (no fast codec for it)")


def _torque_joints(message: cantools.database.can.Message) -> list[int]:
    """0-based joint indices of a torque frame, from its ``torque_j<n>_nm`` signal names."""
    joints = []
    for signal in message.signals:
        if match := _TORQUE_SIGNAL.fullmatch(signal.name):
            joints.append(int(match.group(1)) - 1)
    if not joints or joints != list(range(joints[0], joints[0] + len(joints))):
        raise FrameSetError(f"{message.name}: torque signals must be torque_j<n>_nm, consecutive")
    return joints


def _raw_range(signal: cantools.database.can.Signal) -> tuple[int, int]:
    """Raw range allowed on encode: the integer type's range narrowed by the DBC min/max."""
    lo, hi = (
        (-(1 << (signal.length - 1)), (1 << (signal.length - 1)) - 1)
        if signal.is_signed
        else (0, (1 << signal.length) - 1)
    )
    if signal.minimum is not None:
        lo = max(lo, round((signal.minimum - signal.offset) / signal.scale))
    if signal.maximum is not None:
        hi = min(hi, round((signal.maximum - signal.offset) / signal.scale))
    if signal.scale < 0:
        lo, hi = hi, lo
    return lo, hi


def _compile_message(message: cantools.database.can.Message) -> MessageLayout:
    name = message.name
    if message.is_extended_frame:
        raise FrameSetError(f"{name}: extended (29-bit) ids are not part of this frame set")
    if message.is_multiplexed():
        raise FrameSetError(f"{name}: multiplexed messages are not supported")
    kind, index = _classify(message)
    length = message.length
    if length < 3:
        raise FrameSetError(f"{name}: {length} bytes leave no room for a value and the trailer")
    trailer_byte = length - 2

    # first byte -> (struct code, signal)
    by_byte: dict[int, tuple[str, cantools.database.can.Signal]] = {}
    alive = crc = status = None
    for signal in message.signals:
        where = f"{name}.{signal.name}"
        if signal.byte_order != "little_endian":
            raise FrameSetError(f"{where}: big-endian (Motorola) signals are not supported")
        if signal.is_float:
            raise FrameSetError(f"{where}: float signals are not supported")
        if signal.scale == 0:
            raise FrameSetError(f"{where}: scale 0")
        if signal.length == 4 and signal.start == 8 * trailer_byte:
            if signal.name != ALIVE_COUNTER_SIGNAL:
                raise FrameSetError(f"{where}: low trailer nibble must be {ALIVE_COUNTER_SIGNAL}")
            alive = signal
            continue
        if signal.length == 4 and signal.start == 8 * trailer_byte + 4:
            status = signal
            continue
        if signal.name in (ALIVE_COUNTER_SIGNAL,) or signal.length == 4:
            raise FrameSetError(
                f"{where}: 4-bit signals only in the trailer byte {trailer_byte} "
                f"(start bit {8 * trailer_byte} or {8 * trailer_byte + 4}), got start bit "
                f"{signal.start}"
            )
        if signal.start % 8:
            raise FrameSetError(f"{where}: start bit {signal.start} is not byte-aligned")
        code = _STRUCT_CODE.get((signal.length, signal.is_signed))
        if code is None:
            raise FrameSetError(f"{where}: {signal.length} bits is not 8, 16, 32 or 64")
        if signal.name == CRC_SIGNAL:
            if signal.start != 8 * (length - 1) or signal.length != 8 or signal.is_signed:
                raise FrameSetError(f"{where}: crc8 must be the unsigned last byte {length - 1}")
            crc = signal
            continue
        if signal.start // 8 + signal.length // 8 > trailer_byte:
            raise FrameSetError(f"{where}: overlaps the E2E trailer (bytes {trailer_byte}..)")
        by_byte[signal.start // 8] = (code, signal)
    if alive is None:
        raise FrameSetError(
            f"{name}: no {ALIVE_COUNTER_SIGNAL} in the low nibble of byte {trailer_byte}"
        )
    if crc is None:
        raise FrameSetError(f"{name}: no {CRC_SIGNAL} in byte {length - 1}")

    fmt = ["<"]
    values: list[ValueField] = []
    reserved_slots: list[int] = []
    slot = 0
    byte = 0
    while byte < trailer_byte:
        if byte not in by_byte:
            fmt.append("x")  # unused byte: zero on encode, ignored on decode
            byte += 1
            continue
        code, signal = by_byte[byte]
        fmt.append(code)
        if signal.name.startswith(_RESERVED_PREFIX):
            reserved_slots.append(slot)
        else:
            raw_min, raw_max = _raw_range(signal)
            values.append(
                ValueField(
                    name=signal.name,
                    slot=slot,
                    scale=signal.scale,
                    offset=signal.offset,
                    raw_min=raw_min,
                    raw_max=raw_max,
                    minimum=raw_min * signal.scale + signal.offset,
                    maximum=raw_max * signal.scale + signal.offset,
                )
            )
        slot += 1
        byte += signal.length // 8
    fmt.append("BB")  # trailer byte, crc8
    layout_struct = struct.Struct("".join(fmt))
    assert layout_struct.size == length, (name, fmt)

    status_signal = None
    status_max = 0
    if status is not None and not status.name.startswith(_RESERVED_PREFIX):
        status_signal = status.name
        status_max = _raw_range(status)[1]
    expected_status = _EXPECTED_STATUS[kind]
    if status_signal != expected_status:
        raise FrameSetError(
            f"{name}: high trailer nibble is {status_signal!r}, expected {expected_status!r}"
        )
    names = tuple(v.name for v in values)
    expected = _EXPECTED_VALUES.get(kind)
    if kind is FrameKind.STOP and expected is not None and names == expected + _STOP_REACTION:
        expected = names  # the optional reaction byte (a frame set from before it has none)
    if expected is None:  # torque frames
        expected = tuple(f"torque_j{j + 1}_nm" for j in _torque_joints(message))
    if names != expected:
        raise FrameSetError(f"{name}: value signals {names}, expected {expected}")

    return MessageLayout(
        name=name,
        frame_id=message.frame_id,
        length=length,
        is_fd=message.is_fd,
        kind=kind,
        index=index,
        struct=layout_struct,
        values=tuple(values),
        reserved_slots=tuple(reserved_slots),
        trailer_slot=slot,
        status_signal=status_signal,
        status_max=status_max,
        alive_max=_raw_range(alive)[1],
        crc_seed=crc_seed_register(message.frame_id),
    )


def _check_complete(frame_set: FrameSet) -> None:
    """Refuse a frame set the daemon cannot run a cycle with."""
    for kind in (FrameKind.STOP, FrameKind.SYNC):
        if len(frame_set.of_kind(kind)) != 1:
            raise FrameSetError(f"{frame_set.path}: needs exactly one {kind.name} message")
    for kind in (FrameKind.PAYLOAD, FrameKind.SPEED_REQUEST):
        if len(frame_set.of_kind(kind)) > 1:
            raise FrameSetError(f"{frame_set.path}: more than one {kind.name} message")
    encoders = frame_set.of_kind(FrameKind.ENCODER)
    n_joints = len(encoders)
    if n_joints == 0 or [m.index for m in encoders] != list(range(n_joints)):
        raise FrameSetError(f"{frame_set.path}: ENCODER_J1..J<n> must be numbered without gaps")
    covered = [
        j
        for m in frame_set.of_kind(FrameKind.TORQUE)
        for j in range(m.index, m.index + len(m.values))
    ]
    if covered != list(range(n_joints)):
        raise FrameSetError(f"{frame_set.path}: classical torque frames cover joints {covered}")
    fd = frame_set.of_kind(FrameKind.TORQUE_FD)
    if len(fd) != 1 or len(fd[0].values) != n_joints or fd[0].index != 0:
        raise FrameSetError(f"{frame_set.path}: TORQUE_FD must carry all {n_joints} joints")
    nodes = {m.index for m in frame_set.of_kind(FrameKind.HEARTBEAT)}
    missing = set(range(1, n_joints + 1)) - nodes
    if missing:
        raise FrameSetError(f"{frame_set.path}: no heartbeat for drive nodes {sorted(missing)}")
    if len(nodes) < n_joints + 2:
        raise FrameSetError(f"{frame_set.path}: needs heartbeats for drives, DAQ and daemon")
