"""Fast encoders and the non-raising decoder, built from a compiled :class:`FrameSet`.

Per received frame the decoder does one dict lookup, a length check, one CRC loop over the
payload (the data-id part of the CRC is precomputed per id), one ``struct.unpack`` and a
C-level ``map`` for the scaling; it never raises and reports rejections as a
:class:`~drivers.status.FrameStatus` in the returned :class:`Decoded`. Rejections reuse
preallocated results, so a flood of bad frames allocates nothing.

Encoders are strict like cantools: a value outside its signal's range (after rounding to the
raw integer), or NaN, raises :class:`~drivers.errors.FrameValueError`; ``allow_clipping=True``
saturates physical values instead (never the counter or status nibbles). Rounding is Python's
``round`` of ``(value - offset) / scale``, as cantools does, so both encode the same bytes.
"""

from __future__ import annotations

import hashlib
import struct
from collections.abc import Sequence
from functools import lru_cache
from operator import add, itemgetter, mul
from pathlib import Path
from typing import NamedTuple

import can

from drivers.bus import make_message
from drivers.crc8 import RESIDUE_REGISTER, TABLE
from drivers.errors import FrameRejectedError, FrameSetError, FrameValueError
from drivers.frameset import (
    FrameKind,
    FrameSet,
    MessageLayout,
    compile_dbc_bytes,
    load_frame_set,
)
from drivers.status import FrameStatus

__all__ = ["Decoded", "FrameCodec", "codec_for_dbc", "default_codec"]

_XOROUT = 0xFF


class Decoded(NamedTuple):
    """One decoded frame. On rejection ``values`` is ``()`` and the nibbles are -1."""

    status: FrameStatus
    #: None only for UNKNOWN_ID / NOT_BYTES
    kind: FrameKind | None
    can_id: int
    #: joint index (0-based) for ENCODER, first joint for TORQUE/TORQUE_FD, node id for HEARTBEAT
    #: (the field shadows tuple.index, which no caller uses on a Decoded; mypy refuses the name)
    index: int  # type: ignore[assignment]
    #: physical values of the value signals in DBC order, e.g. (motor_position_rad,
    #: motor_velocity_rad_s); STOP: (reason_code, joint_mask, cycle); SYNC: (cycle,);
    #: HEARTBEAT: (state,); torque frames: torques in Nm, one per joint from ``index``
    values: tuple
    #: drive_status / daq_status (raw 0..15); 0 where the nibble is reserved
    status_nibble: int
    alive_counter: int

    def raise_for_status(self) -> Decoded:
        """Return self if OK, else raise :class:`FrameRejectedError` (for non-hot-path callers)."""
        if self.status is FrameStatus.OK:
            return self
        name = self.kind.name if self.kind is not None else f"0x{self.can_id:03X}"
        raise FrameRejectedError(name, self.can_id, self.status)


_new_tuple = tuple.__new__
_STATUS_OK = FrameStatus.OK


class _Compiled:
    """Hot-path view of one MessageLayout: plain attributes, bound methods, rejections."""

    __slots__ = (
        "layout",
        "length",
        "seed",
        "unpack",
        "pick",
        "pair",
        "scales",
        "offsets",
        "trailer_slot",
        "kind",
        "index",
        "can_id",
        "wrong_length",
        "bad_crc",
        "bad_counter",
    )

    def __init__(self, layout: MessageLayout) -> None:
        self.layout = layout
        self.length = layout.length
        self.seed = layout.crc_seed
        self.unpack = layout.struct.unpack
        slots = [v.slot for v in layout.values]
        # itemgetter with one index returns a scalar; keep values a tuple either way
        self.pick = itemgetter(*slots) if len(slots) > 1 else _single(slots[0])
        scales = tuple(v.scale for v in layout.values)
        offsets = tuple(v.offset for v in layout.values)
        # skip the multiply/add where the DBC has identity scaling: ints stay ints (as cantools)
        self.scales = None if all(s == 1 for s in scales) else scales
        self.offsets = None if all(o == 0 for o in offsets) else offsets
        # two scaled values without offsets (every encoder frame): (slot, scale, slot, scale),
        # the two products written out instead of itemgetter and map (~0.2 µs a frame)
        self.pair = (
            (slots[0], scales[0], slots[1], scales[1])
            if len(slots) == 2 and self.scales is not None and self.offsets is None
            else None
        )
        self.trailer_slot = layout.trailer_slot
        self.kind = layout.kind
        self.index = layout.index
        self.can_id = layout.frame_id
        self.wrong_length = self._rejected(FrameStatus.WRONG_LENGTH)
        self.bad_crc = self._rejected(FrameStatus.BAD_CRC)
        self.bad_counter = self._rejected(FrameStatus.BAD_COUNTER)

    def _rejected(self, status: FrameStatus) -> Decoded:
        return Decoded(status, self.kind, self.can_id, self.index, (), -1, -1)


def _single(slot: int):  # noqa: ANN202
    def pick(raw: tuple) -> tuple:
        return (raw[slot],)

    return pick


class FrameCodec:
    """Encoders and decoder for one frame set. Build once; methods allocate little.

    :ivar frame_set: the compiled frame set.
    :ivar n_joints: joints in the frame set (7 for the DCRA).
    :ivar stop_id, sync_id, torque_fd_id: arbitration ids.
    :ivar encoder_ids: id of ENCODER_J1.. by joint index.
    :ivar torque_ids: ids of the classical torque frames, in joint order.
    :ivar heartbeat_ids: heartbeat id by node id.
    :ivar daq_node_id, daemon_node_id: node ids of HEARTBEAT_DAQ and HEARTBEAT_DAEMON.
    :ivar payload_id, speed_request_id: ids of PAYLOAD and SPEED_REQUEST; None when the frame
        set has no such message (their encoders then raise :class:`FrameValueError`).
    """

    def __init__(self, frame_set: FrameSet) -> None:
        self.frame_set = frame_set
        self._by_id: dict[int, _Compiled] = {m.frame_id: _Compiled(m) for m in frame_set.messages}
        self.n_joints = frame_set.n_joints
        self._stop = frame_set.of_kind(FrameKind.STOP)[0]
        self._sync = frame_set.of_kind(FrameKind.SYNC)[0]
        self._encoders = frame_set.of_kind(FrameKind.ENCODER)
        self._torques = frame_set.of_kind(FrameKind.TORQUE)
        self._torque_fd = frame_set.of_kind(FrameKind.TORQUE_FD)[0]
        self._heartbeats = {m.index: m for m in frame_set.of_kind(FrameKind.HEARTBEAT)}
        self.stop_id = self._stop.frame_id
        #: the STOP carries the reaction byte (drivers.tables.encode_reaction)
        self.stop_has_reaction = len(self._stop.values) == 4
        self.sync_id = self._sync.frame_id
        self._sync_fast = _IntegerFrame.of(self._sync)
        self.encoder_ids = tuple(m.frame_id for m in self._encoders)
        self.torque_ids = tuple(m.frame_id for m in self._torques)
        self.torque_fd_id = self._torque_fd.frame_id
        self.heartbeat_ids = {node: m.frame_id for node, m in self._heartbeats.items()}
        self.daq_node_id = frame_set.by_name("HEARTBEAT_DAQ").index
        self.daemon_node_id = frame_set.by_name("HEARTBEAT_DAEMON").index
        payload = frame_set.of_kind(FrameKind.PAYLOAD)
        speed = frame_set.of_kind(FrameKind.SPEED_REQUEST)
        self._payload = payload[0] if payload else None
        self._speed_request = speed[0] if speed else None
        self.payload_id = self._payload.frame_id if self._payload else None
        self.speed_request_id = self._speed_request.frame_id if self._speed_request else None

    # ------------------------------------------------------------------ decode (hot path)

    def decode(self, can_id: int, data: bytes | bytearray | memoryview) -> Decoded:
        """Check and decode one received frame; never raises.

        Strict: the length must equal the DBC length, the E2E CRC must match, and the alive
        counter must be a Profile 1 value (0..14). Frame format (classical/FD) is not checked:
        a bus configured ``fd`` may carry every frame as FD.
        """
        compiled = self._by_id.get(can_id)
        if compiled is None:
            return Decoded(FrameStatus.UNKNOWN_ID, None, can_id, -1, (), -1, -1)
        try:
            if len(data) != compiled.length:
                return compiled.wrong_length
            reg = compiled.seed
            table = TABLE  # a local in the loop: the loop runs once per byte
            for byte in data:  # includes the CRC byte: a valid frame ends on the residue
                reg = table[reg ^ byte]
            if reg != RESIDUE_REGISTER:
                return compiled.bad_crc
            raw = compiled.unpack(data)
        except (TypeError, ValueError, IndexError, struct.error):
            return Decoded(FrameStatus.NOT_BYTES, compiled.kind, can_id, compiled.index, (), -1, -1)
        trailer = raw[compiled.trailer_slot]
        alive = trailer & 0x0F
        if alive == 0x0F:
            return compiled.bad_counter
        pair = compiled.pair
        if pair is not None:
            i, scale_i, j, scale_j = pair
            values: tuple = (raw[i] * scale_i, raw[j] * scale_j)
        else:
            values = compiled.pick(raw)
            if compiled.scales is not None:
                values = tuple(map(mul, values, compiled.scales))
            if compiled.offsets is not None:
                values = tuple(map(add, values, compiled.offsets))
        # tuple.__new__ on the fields in order is Decoded(...) without its Python-level
        # __new__ (~0.3 µs a frame)
        return _new_tuple(
            Decoded,
            (_STATUS_OK, compiled.kind, can_id, compiled.index, values, trailer >> 4, alive),
        )

    def layout_of(self, can_id: int) -> MessageLayout | None:
        compiled = self._by_id.get(can_id)
        return None if compiled is None else compiled.layout

    def encoder_resolution(self) -> tuple[float, float]:
        """One LSB of the encoder frame's position (motor rad) and velocity (motor rad/s)."""
        layout = self.layout_of(self.encoder_ids[0])
        if layout is None:  # the frame set always has encoder frames; a broken DBC does not
            raise FrameSetError("the frame set has no encoder frame layout")
        return abs(layout.values[0].scale), abs(layout.values[1].scale)

    # ------------------------------------------------------------------ encode

    def encode_stop(
        self,
        reason_code: int,
        joint_mask: int,
        cycle: int,
        alive_counter: int,
        *,
        allow_clipping: bool = False,
        reaction: int = 0,
    ) -> bytes:
        """STOP: ``joint_mask`` bit i = joint i+1; ``cycle`` the SYNC cycle modulo 2^16;
        ``reaction`` the byte of :func:`drivers.tables.encode_reaction` (0: not said). A frame
        set without the reaction signal takes only 0 (:attr:`stop_has_reaction`)."""
        if self.stop_has_reaction:
            return _encode(
                self._stop,
                (reason_code, joint_mask, cycle, reaction),
                0,
                alive_counter,
                allow_clipping,
            )
        if reaction:
            raise FrameValueError("STOP", "reaction", "this frame set's STOP has no reaction byte")
        return _encode(
            self._stop, (reason_code, joint_mask, cycle), 0, alive_counter, allow_clipping
        )

    def encode_sync(self, cycle: int, alive_counter: int) -> bytes:
        """SYNC: ``cycle`` modulo 2^16 (the caller wraps; strict encoding refuses 65536)."""
        fast = self._sync_fast
        if fast is not None:
            data = fast.encode(cycle, alive_counter)
            if data is not None:
                return data
        return _encode(self._sync, (cycle,), 0, alive_counter, False)

    def encode_encoder(
        self,
        joint_index: int,
        motor_position_rad: float,
        motor_velocity_rad_s: float,
        drive_status: int,
        alive_counter: int,
        *,
        allow_clipping: bool = False,
    ) -> bytes:
        """ENCODER_J<joint_index+1>: motor-side position and velocity (before the gear)."""
        layout = _pick(self._encoders, joint_index, "ENCODER", "joint_index")
        return _encode(
            layout,
            (motor_position_rad, motor_velocity_rad_s),
            drive_status,
            alive_counter,
            allow_clipping,
        )

    def encode_torque(
        self,
        frame_index: int,
        torques_nm: Sequence[float],
        daq_status: int,
        alive_counter: int,
        *,
        allow_clipping: bool = False,
    ) -> bytes:
        """Classical torque frame ``frame_index`` (0 = TORQUE_A) with its joints' torques."""
        layout = _pick(self._torques, frame_index, "TORQUE", "frame_index")
        return _encode(layout, torques_nm, daq_status, alive_counter, allow_clipping)

    def encode_torque_fd(
        self,
        torques_nm: Sequence[float],
        daq_status: int,
        alive_counter: int,
        *,
        allow_clipping: bool = False,
    ) -> bytes:
        """TORQUE_FD: all joints' torques in one CAN FD frame."""
        return _encode(self._torque_fd, torques_nm, daq_status, alive_counter, allow_clipping)

    def encode_torques(
        self,
        torques_nm: Sequence[float],
        daq_status: int,
        alive_counter: int,
        *,
        fd: bool,
        allow_clipping: bool = False,
    ) -> tuple[tuple[int, bytes], ...]:
        """All joints' torques as (can_id, payload) pairs: one FD frame, or the classical set.

        The classical frames share ``alive_counter``: each id has its own E2E counter, and all
        of them advance once per cycle.
        """
        if len(torques_nm) != self.n_joints:
            raise FrameValueError(
                "TORQUE", "torques_nm", f"has {len(torques_nm)} values, expected {self.n_joints}"
            )
        if fd:
            return (
                (
                    self.torque_fd_id,
                    self.encode_torque_fd(
                        torques_nm, daq_status, alive_counter, allow_clipping=allow_clipping
                    ),
                ),
            )
        frames = []
        for layout in self._torques:
            chunk = torques_nm[layout.index : layout.index + len(layout.values)]
            frames.append(
                (layout.frame_id, _encode(layout, chunk, daq_status, alive_counter, allow_clipping))
            )
        return tuple(frames)

    def encode_heartbeat(self, node_id: int, state: int, alive_counter: int) -> bytes:
        """Heartbeat of ``node_id`` (drives 1..n, ``daq_node_id``, ``daemon_node_id``)."""
        layout = self._heartbeats.get(node_id)
        if layout is None:
            raise FrameValueError(
                "HEARTBEAT",
                "node_id",
                f"{node_id} has no heartbeat (nodes {sorted(self._heartbeats)})",
            )
        return _encode(layout, (state,), 0, alive_counter, False)

    def encode_payload(
        self, mass_kg: float, com_m: Sequence[float], counter: int, *, allow_clipping: bool = False
    ) -> can.Message:
        """PAYLOAD (robot controller -> daemon) as a ready frame: mass (1 g), CoM in the flange
        frame (0.1 mm, signed). Always an FD frame: its 12 bytes need CAN FD."""
        layout = _require(self._payload, "PAYLOAD")
        if len(com_m) != 3:
            raise FrameValueError("PAYLOAD", "com_m", f"has {len(com_m)} values, expected 3")
        data = _encode(layout, (mass_kg, *com_m), 0, counter, allow_clipping)
        return make_message(layout.frame_id, data, fd=True)

    def decode_payload(self, data: bytes | bytearray | memoryview) -> Decoded:
        """PAYLOAD checked and decoded; ``values`` = (mass_kg, com_x_m, com_y_m, com_z_m)."""
        return self.decode(_require(self._payload, "PAYLOAD").frame_id, data)

    def encode_speed_request(
        self,
        speed_scale: float,
        joint_mask: int,
        level: int,
        cycle: int,
        alive_counter: int,
        *,
        allow_clipping: bool = False,
    ) -> bytes:
        """SPEED_REQUEST (daemon -> robot controller): ``speed_scale`` 0..1 in 1/255 steps,
        ``joint_mask`` bit i = joint i+1, ``level`` a SpeedRequestLevel, ``cycle`` mod 2^16."""
        layout = _require(self._speed_request, "SPEED_REQUEST")
        return _encode(
            layout, (speed_scale, joint_mask, level, cycle), 0, alive_counter, allow_clipping
        )

    def decode_speed_request(self, data: bytes | bytearray | memoryview) -> Decoded:
        """SPEED_REQUEST checked and decoded; ``values`` = (speed_scale, joint_mask, level,
        cycle)."""
        return self.decode(_require(self._speed_request, "SPEED_REQUEST").frame_id, data)


class _IntegerFrame:
    """:func:`_encode` of a frame with one integer value and no status nibble (SYNC), for the
    common case only: ``value`` and ``alive_counter`` Python ints within their ranges give
    :func:`_encode`'s bytes (``tests/drivers/test_drivers_codec.py`` compares them); anything
    else returns None and the caller takes :func:`_encode`, with its errors. The daemon sends
    a SYNC every cycle: this is ~1.4 µs against _encode's ~5 µs (its per-field checks, rounding
    and the bytearray round trip)."""

    __slots__ = (
        "pack",
        "seed",
        "n_slots",
        "slot",
        "trailer_slot",
        "raw_min",
        "raw_max",
        "alive_max",
    )

    def __init__(self, layout: MessageLayout) -> None:
        (field,) = layout.values
        self.pack = layout.struct.pack
        self.seed = layout.crc_seed
        self.n_slots = layout.trailer_slot + 2
        self.slot = field.slot
        self.trailer_slot = layout.trailer_slot
        self.raw_min = field.raw_min
        self.raw_max = field.raw_max
        self.alive_max = layout.alive_max

    @classmethod
    def of(cls, layout: MessageLayout) -> _IntegerFrame | None:
        """The fast encoder of ``layout``, or None when it is not such a frame (more values,
        a scaled value, a status nibble, a CRC slot other than the last byte)."""
        if len(layout.values) != 1 or layout.status_max != 0:
            return None
        field = layout.values[0]
        if field.scale != 1 or field.offset != 0 or layout.struct.format[-1:] != "B":
            return None
        return cls(layout)

    def encode(self, value: int, alive_counter: int) -> bytes | None:
        if (
            type(value) is not int
            or type(alive_counter) is not int
            or not self.raw_min <= value <= self.raw_max
            or not 0 <= alive_counter <= self.alive_max
        ):
            return None
        raw = [0] * self.n_slots
        raw[self.slot] = value
        raw[self.trailer_slot] = alive_counter  # the status nibble is 0
        head = self.pack(*raw)[:-1]
        reg = self.seed
        for byte in head:
            reg = TABLE[reg ^ byte]
        return head + bytes((reg ^ _XOROUT,))


def _require(layout: MessageLayout | None, name: str) -> MessageLayout:
    if layout is None:
        raise FrameValueError(name, "frame set", "has no such message")
    return layout


def _pick(layouts: tuple[MessageLayout, ...], i: int, what: str, arg: str) -> MessageLayout:
    if not 0 <= i < len(layouts):
        raise FrameValueError(what, arg, f"{i} not in 0..{len(layouts) - 1}")
    return layouts[i]


def _encode(
    layout: MessageLayout,
    values: Sequence[float],
    status_nibble: int,
    alive_counter: int,
    allow_clipping: bool,
) -> bytes:
    fields = layout.values
    if len(values) != len(fields):
        raise FrameValueError(
            layout.name, "values", f"has {len(values)} values, expected {len(fields)}"
        )
    raw = [0] * (layout.trailer_slot + 2)
    for field, value in zip(fields, values, strict=True):
        scaled = (
            value
            if field.scale == 1 and field.offset == 0
            else ((value - field.offset) / field.scale)
        )
        if scaled != scaled:
            raise FrameValueError(layout.name, field.name, "is NaN")
        if allow_clipping:
            scaled = min(max(scaled, field.raw_min), field.raw_max)
        elif not field.raw_min - 0.5 <= scaled <= field.raw_max + 0.5:  # also catches inf
            raise FrameValueError(
                layout.name, field.name, f"= {value!r} outside [{field.minimum}, {field.maximum}]"
            )
        as_int = round(scaled)
        if not field.raw_min <= as_int <= field.raw_max:  # the half-way case rounding up
            raise FrameValueError(
                layout.name, field.name, f"= {value!r} outside [{field.minimum}, {field.maximum}]"
            )
        raw[field.slot] = as_int
    if not 0 <= alive_counter <= layout.alive_max:
        raise FrameValueError(
            layout.name, "alive_counter", f"= {alive_counter!r} not in 0..{layout.alive_max}"
        )
    if not 0 <= status_nibble <= layout.status_max:
        raise FrameValueError(
            layout.name,
            layout.status_signal or "reserved_nibble",
            f"= {status_nibble!r} not in 0..{layout.status_max}",
        )
    raw[layout.trailer_slot] = (int(status_nibble) << 4) | int(alive_counter)
    buffer = bytearray(layout.struct.pack(*raw))
    reg = layout.crc_seed
    for byte in memoryview(buffer)[:-1]:
        reg = TABLE[reg ^ byte]
    buffer[-1] = reg ^ _XOROUT
    return bytes(buffer)


@lru_cache(maxsize=1)
def default_codec() -> FrameCodec:
    """The codec of the shipped ``dcra7.dbc``, built once (tests and tools without a config;
    a configured daemon takes its ``bus.dbc`` through :func:`codec_for_dbc`)."""
    return FrameCodec(load_frame_set())


#: (resolved path, sha256 of the bytes) -> codec; a few robots per process at most
_CODECS: dict[tuple[str, str], FrameCodec] = {}


def codec_for_dbc(path: str | Path) -> FrameCodec:
    """The codec of the DBC at ``path``, compiled once per file content.

    Cached by the resolved path and the sha256 of the bytes read: the same file gives the same
    codec object (the loop, the simulator, replay and the budget share one compilation), and an
    edited file is compiled again, never served stale. The bytes hashed are the bytes compiled
    (:attr:`FrameSet.sha256`), so the audit's hash names exactly the frame set that ran.

    :raises FrameSetError: unreadable, not a DBC, or a layout the fast codecs cannot honour.
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as error:
        raise FrameSetError(f"cannot load DBC {p}: {error.strerror or error}") from error
    key = (str(p.resolve()), hashlib.sha256(raw).hexdigest())
    codec = _CODECS.get(key)
    if codec is None:
        codec = _CODECS[key] = FrameCodec(compile_dbc_bytes(raw, p))
    return codec
