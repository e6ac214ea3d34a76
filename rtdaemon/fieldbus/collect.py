"""One cycle's sensor frames: decode, check, and keep the newest values per source.

A protocol service in the canopen style: :meth:`FrameCollector.accept` takes
``(can_id, data, t_rx_s)`` and never sees the bus, so it is tested without one and the replay
of a recorded log goes through exactly this code.

Sources are what must answer every SYNC: one encoder frame per drive, and the torque DAQ's
frame(s) (three classical frames or one CAN FD frame). Each source has its own AUTOSAR E2E
Profile 1 receiver for the alive counter; the codec checks length and CRC. A rejected frame
never updates a value: its source simply has not answered this cycle, and the fault monitor
decides what that means. Every rejection is counted by reason.

Three kinds of input are judged here before any value is used:

* **Error frames** (:mod:`rtdaemon.fieldbus.bus_errors`): decoded and counted by class; bus-off,
  error-passive and no-ACK set :attr:`FrameCollector.bus_error` (the fault monitor trips at
  once), every error frame counts as a rejection toward the bad-frame rate.
* **Own frames**: a frame this host sent (:meth:`FrameCollector.accept_own_frame`) is dropped
  before decoding, whatever id it claims. Echoes of the daemon's own SYNC, STOP and heartbeat
  are only counted (``own_echoes``); anything else (a frame claiming to be a sensor frame) is a
  rejection, ``own_frame``. See :class:`rtdaemon.cycle.loop.CycleLoop` for how a frame
  is known to be local on each interface.
* **Implausible values** (:mod:`rtdaemon.core.plausibility`): a torque beyond the sensor range, a
  position jump, a velocity that disagrees with the position change. The frame is rejected
  (``implausible``) and :attr:`FrameCollector.implausible` names the first violation.

The robot controller's PAYLOAD frame (10 Hz) is not a source: nothing waits for it and a
cycle without one is complete. It is checked like every frame (length, CRC, its own alive
counter, rejections counted under the same reasons) and the newest valid one of the cycle is
:attr:`FrameCollector.payload_announced`, ``(mass_kg, (x, y, z) m)``, cleared each cycle; whether
the payload is plausible is the loop's question (``check_payload``), not the collector's. Two in
one cycle (a backlog) are not duplicates of a source: the later one wins if its counter is the
next. A SPEED_REQUEST is the daemon's own frame: an echo is counted, anyone else's is a
foreign master.
"""

from __future__ import annotations

from collections import Counter
from typing import Any, NamedTuple

import numpy as np

from drivers import (
    Decoded,
    E2EP01Receiver,
    E2EP01Status,
    FrameCodec,
    FrameKind,
    FrameStatus,
    NmtState,
)
from drivers.e2e import delta_counter
from rtdaemon.core.plausibility import PlausibilityBounds, Quantity, compile_range_check
from rtdaemon.fieldbus.bus_errors import ErrorFrame, decode_error_frame

__all__ = ["AnnouncedPayload", "FrameCollector", "SourceKind", "Rejection"]

#: E2E results whose values are used
_FRESH = (E2EP01Status.OK, E2EP01Status.OKSOMELOST, E2EP01Status.INITIAL)
_E2E_OK = E2EP01Status.OK
_OK = FrameStatus.OK
_OPERATIONAL = int(NmtState.OPERATIONAL)


class AnnouncedPayload(NamedTuple):
    """A PAYLOAD frame's content: ``(mass_kg, com_m)``, the CoM in the flange frame."""

    mass_kg: float
    com_m: tuple[float, float, float]

    @property
    def inertia_kgm2(self) -> tuple[float, float, float]:
        """The frame carries no inertia: a point mass at the CoM (at 7 kg and a few cm of
        gripper, the rotational inertia is a few 1e-3 kg m^2, small beside the lever's)."""
        return (0.0, 0.0, 0.0)


class SourceKind:
    ENCODER = "encoder"
    TORQUE = "torque"


class Rejection:
    """Reason names for the rejection counters (audit and fault table use the same words)."""

    UNKNOWN_ID = "unknown_id"
    WRONG_LENGTH = "wrong_length"
    BAD_CRC = "bad_crc"
    BAD_COUNTER = "bad_counter"
    NOT_BYTES = "not_bytes"
    REPEATED = "counter_repeated"
    WRONG_SEQUENCE = "counter_jump"
    DUPLICATE = "duplicate_in_cycle"
    FOREIGN_MASTER = "foreign_master_frame"
    ERROR_FRAME = "error_frame"
    OWN_FRAME = "own_frame"
    IMPLAUSIBLE = "implausible"


_STATUS_REASON = {
    FrameStatus.UNKNOWN_ID: Rejection.UNKNOWN_ID,
    FrameStatus.WRONG_LENGTH: Rejection.WRONG_LENGTH,
    FrameStatus.BAD_CRC: Rejection.BAD_CRC,
    FrameStatus.BAD_COUNTER: Rejection.BAD_COUNTER,
    FrameStatus.NOT_BYTES: Rejection.NOT_BYTES,
}


class FrameCollector:
    """Per-source bookkeeping of the frames of one cycle, for ``n_joints`` drives."""

    def __init__(
        self,
        codec: FrameCodec,
        n_joints: int,
        *,
        fd: bool,
        motor_position_rad: np.ndarray | None = None,
        motor_velocity_rad_s: np.ndarray | None = None,
        torque_nm: np.ndarray | None = None,
        plausibility: PlausibilityBounds | None = None,
    ) -> None:
        """The value arrays may be given (views of the θ→q estimator's input buffer), so
        decoded values land where they are used without a copy. Without ``plausibility`` no
        value is judged (the codec fuzzer, a bare collector)."""
        self.codec = codec
        self._decode = codec.decode
        self.n = n_joints
        self.fd = fd
        # source index: 0..n-1 encoders, then the torque frame(s)
        self._source_of_id: dict[int, int] = {}
        for j, can_id in enumerate(codec.encoder_ids[:n_joints]):
            self._source_of_id[can_id] = j
        torque_ids = (codec.torque_fd_id,) if fd else tuple(codec.torque_ids)
        for k, can_id in enumerate(torque_ids):
            self._source_of_id[can_id] = n_joints + k
        self.n_sources = n_joints + len(torque_ids)
        self.source_names = [f"encoder_j{j + 1}" for j in range(n_joints)] + [
            f"torque_{'fd' if fd else chr(ord('a') + k)}" for k in range(len(torque_ids))
        ]
        self.source_ids = tuple(codec.encoder_ids[:n_joints]) + torque_ids
        self._receivers = [E2EP01Receiver() for _ in range(self.n_sources)]
        # newest accepted values
        self.motor_position_rad = (
            np.zeros(n_joints) if motor_position_rad is None else motor_position_rad
        )
        self.motor_velocity_rad_s = (
            np.zeros(n_joints) if motor_velocity_rad_s is None else motor_velocity_rad_s
        )
        self.drive_status = np.zeros(n_joints, dtype=np.int16)
        self.torque_nm = np.zeros(n_joints) if torque_nm is None else torque_nm
        self.daq_status = np.zeros(len(torque_ids), dtype=np.int16)
        # Per-source bookkeeping of the hot path in plain lists: a numpy scalar read or write
        # costs ~0.1 µs, a list item ~0.03 µs, and accept() does several per frame.
        self._t_rx: list[float] = [float("nan")] * self.n_sources
        self._got: list[bool] = [False] * self.n_sources
        self._none_got = [False] * self.n_sources
        self.n_got = 0
        self.ever_got = np.zeros(self.n_sources, dtype=bool)
        #: every source has delivered at least one fresh frame (kept as a plain bool: the
        #: fault monitor reads it every cycle)
        self.all_ever_got = False
        #: a status nibble other than OK was seen this cycle (the fault monitor looks closer)
        self.status_alarm = False
        self.rejected: Counter[str] = Counter()
        self.rejected_per_source = np.zeros(self.n_sources, dtype=np.int64)
        self.rejected_this_cycle = 0
        self.accepted = 0
        #: frames that superseded their source's earlier frame in the same cycle (a backlog
        #: caught up), accepted
        self.superseded = 0
        self.heartbeat_state: dict[int, int] = {}
        self.heartbeat_t_rx_s: dict[int, float] = {}
        #: a heartbeat arrived since the fault judge last looked (it clears this)
        self.heartbeat_news = False
        #: the first heartbeat this cycle whose NMT state is not OPERATIONAL: (node, state)
        self.heartbeat_alarm: tuple[int, int] | None = None
        self._daemon_node = codec.daemon_node_id
        self.last_rejection: tuple[str, int] | None = None
        # --- error frames and own frames
        #: a trip-class error frame this cycle (bus-off, error-passive, no ACK), else None
        self.bus_error: ErrorFrame | None = None
        self.error_frames = 0
        self.error_classes: Counter[str] = Counter()
        self.own_echoes = 0
        self._daemon_ids = frozenset(
            {
                codec.sync_id,
                codec.stop_id,
                codec.heartbeat_ids[codec.daemon_node_id],
                *((codec.speed_request_id,) if codec.speed_request_id is not None else ()),
            }
        )
        # --- the robot controller's PAYLOAD: its own counter; up to 2 frames lost in a row
        # (0.2 s at 10 Hz) still pass as OKSOMELOST, the values being CRC-protected anyway
        self._payload_receiver = E2EP01Receiver(max_delta_counter_init=3)
        #: the newest valid PAYLOAD of this cycle: (mass_kg, (x, y, z) m), else None
        self.payload_announced: AnnouncedPayload | None = None
        #: valid PAYLOAD frames so far
        self.payload_frames = 0
        # --- plausibility: bounds as plain lists (hot path); infinite when not judged
        self.plausibility = plausibility
        inf = float("inf")
        if plausibility is None:
            self._jump_sq = [inf] * n_joints
            self._vtol_sq = [inf] * n_joints
            trange: tuple[float, ...] = (inf,) * n_joints
            self._inv_period = 0.0
        else:
            self._jump_sq = [b * b for b in plausibility.jump_motor_rad]
            self._vtol_sq = [b * b for b in plausibility.velocity_motor_rad_s]
            trange = plausibility.torque_nm
            self._inv_period = 1.0 / plausibility.period_s
        # per torque source: the sensor ranges of its joints
        self._trange: list[tuple[float, ...]] = []
        for can_id in torque_ids:
            layout = codec.layout_of(can_id)
            first = layout.index if layout is not None else 0
            width = len(layout.values) if layout is not None else n_joints
            self._trange.append(trange[first : first + width])
        self._torque_over = [compile_range_check(r) for r in self._trange]
        #: previous cycle's motor position per drive; NaN when there is none (first frame, a
        #: gap): NaN compares False, so the rate checks skip themselves without a branch
        self._nan_list = [float("nan")] * n_joints
        self._prev_pos: list[float] = list(self._nan_list)
        #: the first implausible value this cycle: (0-based joint, Quantity, value), else None
        self.implausible: tuple[int, str, float] | None = None
        #: the native frame set's faults are all judged from the counters above
        self.profile_fault: tuple[str, dict[str, Any]] | None = None

    @property
    def complete(self) -> bool:
        return self.n_got == self.n_sources

    @property
    def got(self) -> np.ndarray:
        """Fresh frame this cycle, per source (a copy; the hot path keeps a list)."""
        return np.array(self._got, dtype=bool)

    @property
    def t_rx_s(self) -> np.ndarray:
        """Receive time of each source's newest fresh frame (NaN before the first)."""
        return np.array(self._t_rx, dtype=float)

    def begin_cycle(self) -> None:
        self._got[:] = self._none_got
        self.n_got = 0
        self.rejected_this_cycle = 0
        self.status_alarm = False
        self.bus_error = None
        self.implausible = None
        self.heartbeat_alarm = None
        self.payload_announced = None

    def end_cycle(self) -> None:
        """Tell the E2E receivers of silent sources that this cycle brought nothing."""
        if self.n_got != self.n_sources:
            n = self.n
            for s, got in enumerate(self._got):
                if not got:
                    self._receivers[s].no_new_data()
                    if s < n:
                        # the next position is two cycles from the last: no rate check
                        self._prev_pos[s] = float("nan")

    def forget_previous(self) -> None:
        """Cycles were skipped (realtime clock): the next positions have no previous cycle."""
        self._prev_pos[:] = self._nan_list

    def _reject(self, reason: str, can_id: int, source: int | None) -> None:
        self.rejected[reason] += 1
        self.rejected_this_cycle += 1
        self.last_rejection = (reason, can_id)
        if source is not None:
            self.rejected_per_source[source] += 1

    def accept_error_frame(self, can_id: int, data: bytes | bytearray = b"") -> ErrorFrame:
        """Count one error frame by class; a trip class sets :attr:`bus_error`."""
        ef = decode_error_frame(can_id, data)
        self.error_frames += 1
        self.error_classes.update(ef.classes)
        if ef.trip is not None and self.bus_error is None:
            self.bus_error = ef
        self._reject(Rejection.ERROR_FRAME, can_id, None)
        return ef

    def accept_own_frame(self, can_id: int) -> None:
        """A frame this host sent came back: never decoded. Echoes of the daemon's own frames
        are counted; anything else claims to be someone else's data and is a rejection."""
        if can_id in self._daemon_ids:
            self.own_echoes += 1
            return
        self._reject(Rejection.OWN_FRAME, can_id, self._source_of_id.get(can_id))

    def _implausible(
        self, can_id: int, source: int, joint: int, quantity: str, value: float
    ) -> bool:
        if self.implausible is None:
            self.implausible = (joint, quantity, value)
        self._reject(Rejection.IMPLAUSIBLE, can_id, source)
        return False

    def _encoder_implausible(self, can_id: int, source: int, step: float, off: float) -> bool:
        if step * step > self._jump_sq[source]:
            return self._implausible(can_id, source, source, Quantity.POSITION_JUMP, step)
        return self._implausible(can_id, source, source, Quantity.VELOCITY, off)

    def _torque_implausible(self, can_id: int, source: int, first: int, values: tuple) -> bool:
        ranges = self._trange[source - self.n]
        i = next(i for i, (v, r) in enumerate(zip(values, ranges, strict=True)) if v > r or v < -r)
        return self._implausible(can_id, source, first + i, Quantity.TORQUE, values[i])

    def _accept_payload(self, can_id: int, d: Decoded) -> bool:
        e2e = self._payload_receiver.check(d.alive_counter)
        if e2e not in _FRESH:
            self._reject(
                Rejection.REPEATED if e2e is E2EP01Status.REPEATED else Rejection.WRONG_SEQUENCE,
                can_id,
                None,
            )
            return False
        v = d.values
        self.payload_announced = AnnouncedPayload(v[0], (v[1], v[2], v[3]))
        self.payload_frames += 1
        self.accepted += 1  # every frame is accepted or counted under a rejection reason
        return False  # not a source: the cycle's completeness does not depend on it

    def accept(self, can_id: int, data: bytes | bytearray, t_rx_s: float) -> bool:
        """Take one received frame; True when it brought fresh values for a source."""
        d: Decoded = self._decode(can_id, data)
        # the fields once, as locals: a Decoded field read is a descriptor call (~40 ns)
        status, _, _, _, values, nibble, alive = d
        source = self._source_of_id.get(can_id)
        if status is not _OK:
            if source is not None and status is FrameStatus.BAD_CRC:
                self._receivers[source].wrong_crc()
            self._reject(_STATUS_REASON[status], can_id, source)
            return False
        if source is None:
            kind = d.kind
            if kind is FrameKind.HEARTBEAT:
                if d.index == self._daemon_node:
                    # a second producer of the daemon's own heartbeat: two masters
                    self._reject(Rejection.FOREIGN_MASTER, can_id, None)
                    return False
                state = d.values[0]
                self.heartbeat_state[d.index] = state
                self.heartbeat_t_rx_s[d.index] = t_rx_s
                self.heartbeat_news = True
                if state != _OPERATIONAL and self.heartbeat_alarm is None:
                    # kept for the cycle: a later OPERATIONAL heartbeat read in the same
                    # collection (a backlog) must not hide a BOOT_UP
                    self.heartbeat_alarm = (d.index, state)
                return False
            if kind is FrameKind.PAYLOAD:
                return self._accept_payload(can_id, d)
            if kind is FrameKind.SYNC or kind is FrameKind.STOP or kind is FrameKind.SPEED_REQUEST:
                # another node is acting as master: never ignore that silently
                self._reject(Rejection.FOREIGN_MASTER, can_id, None)
                return False
            # a valid frame of the other frame set (classical torque on an FD config, ...)
            self._reject(Rejection.UNKNOWN_ID, can_id, None)
            return False
        got = self._got
        receiver = self._receivers[source]
        if got[source]:
            # A second frame from one source in one cycle. The source's next frame (alive
            # counter +1) is a backlog being caught up (the first was the previous cycle's,
            # read late): it supersedes the first. Anything else (the same counter again, a
            # jump) is a babbling node or a second sender: kept out and counted. A second
            # sender cannot hide behind this: the real sender's next frame then repeats a
            # counter and is rejected.
            if delta_counter(receiver.last_valid_counter, alive) != 1:
                self._reject(Rejection.DUPLICATE, can_id, source)
                return False
            self.superseded += 1
            self.n_got -= 1  # counted again below
            got[source] = False
        e2e = receiver.check(alive)
        if e2e is not _E2E_OK and e2e not in _FRESH:
            self._reject(
                Rejection.REPEATED if e2e is E2EP01Status.REPEATED else Rejection.WRONG_SEQUENCE,
                can_id,
                source,
            )
            return False
        if source < self.n:
            pos, vel = values
            # plausibility as float comparisons (see rtdaemon.core.plausibility): a jump beyond
            # what the joint can do in one cycle, a velocity that is not the position change;
            # squared, so one comparison each (and NaN, no previous cycle, passes)
            step = pos - self._prev_pos[source]
            off = vel - step * self._inv_period
            if step * step > self._jump_sq[source] or off * off > self._vtol_sq[source]:
                return self._encoder_implausible(can_id, source, step, off)
            self._prev_pos[source] = pos
            self.motor_position_rad[source] = pos
            self.motor_velocity_rad_s[source] = vel
            self.drive_status[source] = nibble
        else:
            first = d.index
            k = source - self.n
            if self._torque_over[k](values):
                return self._torque_implausible(can_id, source, first, values)
            self.torque_nm[first : first + len(values)] = values
            self.daq_status[k] = nibble
        if nibble:
            self.status_alarm = True
        self._t_rx[source] = t_rx_s
        got[source] = True
        if not self.all_ever_got and not self.ever_got[source]:
            self.ever_got[source] = True
            self.all_ever_got = bool(self.ever_got.all())
        self.n_got += 1
        self.accepted += 1
        return True
