"""Worst-case time on the wire of one cycle's frames, for the config check's bus budget.

Classical CAN (ISO 11898-1), bits of one data frame with n data bytes, worst-case stuffing
(Davis, Burns, Bril, Lukkien, "Controller Area Network (CAN) schedulability analysis: Refuted,
revisited and revised", Real-Time Systems 35, 2007, eq. (1)):

    C = g + 8n + 13 + floor((g + 8n - 1) / 4),   g = 34 (11-bit id), 54 (29-bit id)

g + 8n bits (SOF through CRC) are subject to stuffing, one stuff bit per 4 bits after the
first 5 in the worst pattern; 13 = CRC delimiter, ACK slot, ACK delimiter, 7-bit EOF and the
3-bit intermission. An 8-byte 11-bit frame: 135 bits, 135 us at 1 Mbit/s.

CAN FD (ISO 11898-1:2015), following the same counting rules:

* arbitration phase, nominal rate: SOF, id (11 or 11+1+18), RRS, IDE, FDF, res, BRS: 17 bits
  (11-bit id) or 36 (29-bit id: SRR, IDE then 18 more id bits), plus the end of the frame
  after the bit-rate switch back: CRC delimiter, ACK, ACK delimiter, EOF 7, intermission 3
  (13 bits);
* data phase, data rate: ESI, DLC (4), 8n data bits, the stuff count (4) and the CRC
  (17 bits up to 16 data bytes, 21 above) with fixed stuff bits, one before the stuff count
  and one after every 4 bits: ceil((4 + crc) / 4) = 6 (CRC-17) or 7 (CRC-21)
  (Vector e-learning "CAN FD: bit stuffing"; ISO 11898-1:2015 10.4.2.2);
* dynamic stuffing covers SOF through the data field: at most floor((L - 1) / 4) bits over
  its L bits; the first floor((A - 1) / 4) of them fall in the A arbitration bits (the costly
  ones at the slower rate), the rest in the data phase.

Without BRS the whole FD frame runs at the nominal rate. The FD payload is padded to the
next valid FD length (12, 16, 20, 24, 32, 48, 64), as the controller does.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

from drivers.frameset import FrameKind, FrameSet, load_frame_set

__all__ = [
    "CAN_FD_LENGTHS",
    "FrameLoad",
    "PAYLOAD_PERIOD_S",
    "SPEED_REQUEST_MIN_INTERVAL_CYCLES",
    "cycle_bus_time_s",
    "cycle_frames",
    "fd_padded_length",
    "frame_bits_worst_case",
]

#: Valid CAN FD payload lengths (DLC 0..15).
CAN_FD_LENGTHS: tuple[int, ...] = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

_CLASSICAL_STUFFED_11 = 34  # SOF, 11 id, RTR, IDE, r0, 4 DLC, 15 CRC
_CLASSICAL_STUFFED_29 = 54
_END_OF_FRAME = 13  # CRC delimiter, ACK slot, ACK delimiter, EOF 7, intermission 3
_FD_ARBITRATION_11 = 17  # SOF, 11 id, RRS, IDE, FDF, res, BRS
_FD_ARBITRATION_29 = 36  # SOF, 11 id, SRR, IDE, 18 id, RRS, FDF, res, BRS
_FD_CONTROL_DATA = 5  # ESI, 4 DLC
_FD_STUFF_COUNT = 4  # 3-bit gray-coded count + parity


def fd_padded_length(n_bytes: int) -> int:
    """The CAN FD payload length that carries ``n_bytes`` (next valid FD length)."""
    for length in CAN_FD_LENGTHS:
        if length >= n_bytes:
            return length
    raise ValueError(f"{n_bytes} bytes exceed the CAN FD maximum of 64")


def frame_bits_worst_case(
    dlc_bytes: int, *, fd: bool, extended_id: bool = False, brs: bool = True
) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one frame, worst-case stuffing.

    ``dlc_bytes`` is the payload length in bytes. Classical frames and FD frames without BRS
    return ``(all bits, 0)``.
    """
    if dlc_bytes < 0:
        raise ValueError(f"negative payload length {dlc_bytes}")
    if not fd:
        if dlc_bytes > 8:
            raise ValueError(f"classical CAN carries at most 8 bytes, got {dlc_bytes}")
        g = _CLASSICAL_STUFFED_29 if extended_id else _CLASSICAL_STUFFED_11
        return g + 8 * dlc_bytes + _END_OF_FRAME + (g + 8 * dlc_bytes - 1) // 4, 0
    n = fd_padded_length(dlc_bytes)
    arbitration = _FD_ARBITRATION_29 if extended_id else _FD_ARBITRATION_11
    dynamic_region = arbitration + _FD_CONTROL_DATA + 8 * n
    stuff_total = (dynamic_region - 1) // 4
    stuff_arbitration = (arbitration - 1) // 4
    crc_bits = 17 if n <= 16 else 21
    fixed_stuff = -(-(_FD_STUFF_COUNT + crc_bits) // 4)  # ceil
    nominal = arbitration + stuff_arbitration + _END_OF_FRAME
    data = (
        _FD_CONTROL_DATA
        + 8 * n
        + (stuff_total - stuff_arbitration)
        + _FD_STUFF_COUNT
        + crc_bits
        + fixed_stuff
    )
    if not brs:
        return nominal + data, 0
    return nominal, data


def cycle_bus_time_s(
    frames: Iterable[tuple[int, bool] | tuple[int, bool, float]],
    bitrate: int,
    data_bitrate: int | None = None,
    *,
    brs: bool = True,
) -> float:
    """Worst-case seconds on the wire of ``frames``: (dlc_bytes, is_fd[, count per cycle]).

    FD frames use ``data_bitrate`` in their data phase (``bitrate`` if None, i.e. no switch).
    """
    if bitrate <= 0 or (data_bitrate is not None and data_bitrate <= 0):
        raise ValueError("bitrates must be positive")
    data_rate = data_bitrate or bitrate
    total_s = 0.0
    for frame in frames:
        dlc, is_fd = frame[0], frame[1]
        count = frame[2] if len(frame) > 2 else 1.0
        nominal, data = frame_bits_worst_case(dlc, fd=is_fd, brs=brs)
        total_s += count * (nominal / bitrate + data / data_rate)
    return total_s


#: The daemon sends at most one SPEED_REQUEST per this many cycles (``NativeFieldbus``): a
#: slow-down request is a soft measure (STOP is the safety one), the robot controller holds
#: the last one, and 10 cycles (10 ms at 1 kHz) are within a controller's interpolation
#: period; sent every cycle it would take a frame per cycle from the budget.
SPEED_REQUEST_MIN_INTERVAL_CYCLES = 10

#: The robot controller sends PAYLOAD at 10 Hz (config/dcra7.dbc says so): a payload changes
#: with a tool change or a grip, never within a cycle.
PAYLOAD_PERIOD_S = 0.1


class FrameLoad(NamedTuple):
    """One frame of the cycle budget, usable directly as ``cycle_bus_time_s`` input.

    ``per_cycle`` < 1 for amortised periodic frames (heartbeats).
    """

    dlc_bytes: int
    is_fd: bool
    per_cycle: float
    name: str


def cycle_frames(
    n_joints: int,
    *,
    fd: bool,
    cycle_period_s: float,
    heartbeat_period_s: float,
    frame_set: FrameSet | None = None,
    payload_period_s: float = PAYLOAD_PERIOD_S,
) -> tuple[FrameLoad, ...]:
    """The frames of one cycle: SYNC, n encoders, the torque set, STOP, heartbeats, and the
    robot controller's frames when the frame set has them.

    STOP is counted every cycle (the budget must hold in the cycle that stops); SPEED_REQUEST
    once per :data:`SPEED_REQUEST_MIN_INTERVAL_CYCLES` (the daemon's rate limit). PAYLOAD is
    amortised at ``payload_period_s`` and counted on an FD bus only: its 12 bytes need CAN FD,
    a classical bus does not carry it. Heartbeats
    (n drives, DAQ, daemon) are amortised: ``cycle_period_s / heartbeat_period_s`` each per
    cycle; pass ``heartbeat_period_s=cycle_period_s`` for the cycle in which all of them fall
    together. With ``fd`` every frame is sent as an FD frame (with BRS) and the torques travel
    in TORQUE_FD; lengths come from the DBC.
    """
    fs = frame_set or load_frame_set()
    if not 1 <= n_joints <= fs.n_joints:
        raise ValueError(f"n_joints {n_joints} not in 1..{fs.n_joints}")
    if cycle_period_s <= 0 or heartbeat_period_s <= 0:
        raise ValueError("periods must be positive")
    heartbeat_share = min(1.0, cycle_period_s / heartbeat_period_s)
    loads = [FrameLoad(fs.of_kind(FrameKind.SYNC)[0].length, fd, 1.0, "SYNC")]
    encoders = fs.of_kind(FrameKind.ENCODER)[:n_joints]
    loads += [FrameLoad(m.length, fd, 1.0, m.name) for m in encoders]
    if fd:
        torque = fs.of_kind(FrameKind.TORQUE_FD)[0]
        loads.append(FrameLoad(torque.length, True, 1.0, torque.name))
    else:
        loads += [
            FrameLoad(m.length, False, 1.0, m.name)
            for m in fs.of_kind(FrameKind.TORQUE)
            if m.index < n_joints
        ]
    loads.append(FrameLoad(fs.of_kind(FrameKind.STOP)[0].length, fd, 1.0, "STOP"))
    loads += [
        FrameLoad(m.length, fd, 1.0 / SPEED_REQUEST_MIN_INTERVAL_CYCLES, m.name)
        for m in fs.of_kind(FrameKind.SPEED_REQUEST)
    ]
    if fd:
        if payload_period_s <= 0:
            raise ValueError("periods must be positive")
        share = min(1.0, cycle_period_s / payload_period_s)
        loads += [FrameLoad(m.length, True, share, m.name) for m in fs.of_kind(FrameKind.PAYLOAD)]
    heartbeats = fs.of_kind(FrameKind.HEARTBEAT)
    drives = [m for m in heartbeats if 1 <= m.index <= n_joints]
    others = [m for m in heartbeats if m.name in ("HEARTBEAT_DAQ", "HEARTBEAT_DAEMON")]
    loads += [FrameLoad(m.length, fd, heartbeat_share, m.name) for m in drives + others]
    return tuple(loads)
