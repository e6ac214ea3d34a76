"""Write a robot's DBC from its joints: the frame set :mod:`drivers.frameset` compiles.

``generate_dbc(name, joints)`` returns DBC text that follows every layout rule of
:mod:`drivers.frameset` (little-endian, byte-aligned, the E2E trailer last) with the shipped
``config/dcra7.dbc``'s messages, for any joint count from 1 to :data:`MAX_JOINTS`. For the
DCRA's seven joints it compiles to the same layouts as the shipped file: same identifiers,
lengths, signals, scales and ranges, so the same values encode to the same bytes.

The rules, each with the reason:

* **Identifiers** follow the CANopen pre-defined connection set (:data:`drivers.tables.
  CANOPEN_COB_ID_BASE`): drive ``j`` is node ``j`` (ENCODER_J<j> = TPDO1 0x180 + j, heartbeat
  0x700 + j); the torque DAQ is node n + 1 for its heartbeat and sends its classical frames as
  TPDO1 of sub-nodes 0x11, 0x12, ... (0x191 ...) and TORQUE_FD as sub-node 0x18 (0x198); the
  robot controller is node n + 2 and sends PAYLOAD as its TPDO2 (0x280 + n + 2); the daemon is
  node 127 (0x77F). STOP 0x010, SPEED_REQUEST 0x020, SYNC 0x080 as in the shipped file.
* **At most 16 joints** (:data:`MAX_JOINTS`): the encoders 0x181 .. 0x180 + n must stay below
  the first torque frame 0x191, and a 16-bit joint mask then holds every joint.
* **Joint masks** (STOP, SPEED_REQUEST): bit i = joint i + 1, range 0 .. 2^n - 1, so a bit
  beyond the last joint cannot be encoded. 8 bits up to 8 joints (the shipped layout); 9 to 16
  joints take a 16-bit mask, and the following signals move one byte (STOP gives up its
  reserved byte, its ``reaction`` stays in byte 5 in both layouts; SPEED_REQUEST gives up
  its reserved byte): both frames stay 8 bytes, so the bus
  budget does not change. A mask wider than its joints would be a silent truncation; a
  :class:`~drivers.errors.FrameSetError` was the other choice, and would refuse real arms
  (a 7-axis arm on a linear track has 8, a dual-arm cell more).
* **Torque signals**: 16 bits signed per joint, step 0.01 Nm (±327.67 Nm) unless the joint's
  ``torque_sensor_range_nm`` does not fit; then the smallest step of the 1-2-5 series (0.02,
  0.05, 0.1, 0.2, ... Nm) whose range ``32767 × step`` holds the sensor range. Per joint: a
  wrist keeps its resolution beside a coarser shoulder. The classical set packs three joints per
  8-byte frame (TORQUE_A, TORQUE_B, ...), the last frame as long as its joints need (4 bytes for
  one, 6 for two: no padding on the wire); TORQUE_FD carries all of them in the smallest CAN
  FD length that holds ``2 n + 2`` bytes (unused bytes before the trailer are zero).
* **Encoder signals**: position 32 bits at 1e-6 motor rad, velocity 16 bits at 0.02 motor
  rad/s (the shipped steps), coarsened along the same 1-2-5 series when a joint's motor-side
  range does not fit: ``max(|position_min_rad|, |position_max_rad|) × gear_ratio`` for the
  position (the end stops bound it), ``2 × max_velocity_rad_s × gear_ratio`` for the velocity
  (an overspeed must be measured, not clipped to look rated). One step for all encoder frames:
  the plausibility bounds take one encoder resolution per frame set
  (:meth:`drivers.codec.FrameCodec.encoder_resolution`).

* **Cycle times** (``BA_ "GenMsgCycleTime"``, ms, so CAN tools show the period and flag a
  frame that stops): SYNC, the encoders and the torque frames at the daemon's cycle period
  (``cycle_period_s``; a period that is not a whole number of ms cannot be written in this
  integer attribute and is left out), the drives' and the DAQ's heartbeats at
  :data:`NODE_HEARTBEAT_MS`, the daemon's at :data:`DAEMON_HEARTBEAT_MS`, PAYLOAD at
  :data:`PAYLOAD_CYCLE_MS`. STOP and SPEED_REQUEST are sent on events, not cyclically: none.

The joints are anything with the attributes of :class:`JointWire` (an
``rtdaemon.config.JointConfig`` is one); this module imports no configuration code.
"""

from __future__ import annotations

from collections.abc import Sequence
from decimal import Decimal
from enum import IntEnum
from typing import Protocol

from drivers.errors import FrameSetError
from drivers.tables import (
    CANOPEN_COB_ID_BASE,
    CANOPEN_MAX_NODE_ID,
    DaqStatus,
    DriveStatus,
    NmtState,
    SpeedRequestLevel,
    StopReason,
)

__all__ = ["MAX_JOINTS", "FrameSetGenError", "JointWire", "generate_dbc", "torque_step_nm"]

#: Most joints a generated frame set carries (see the module docstring).
MAX_JOINTS = 16
#: Joints per classical torque frame: 3 × 16 bits + the 2-byte trailer = 8 bytes.
TORQUES_PER_CLASSICAL_FRAME = 3
#: The shipped steps, the finest a generated frame set uses.
TORQUE_STEP_NM = Decimal("0.01")
POSITION_STEP_RAD = Decimal("0.000001")
VELOCITY_STEP_RAD_S = Decimal("0.02")
#: Headroom of the encoder velocity signal over the rated motor velocity (see docstring).
VELOCITY_HEADROOM = 2
STOP_ID = 0x010
SPEED_REQUEST_ID = 0x020
#: CANopen sub-nodes of the torque DAQ's classical frames (0x11, 0x12, ...) and FD frame.
DAQ_CLASSICAL_SUBNODE = 0x11
DAQ_FD_SUBNODE = 0x18
#: CAN FD data lengths above 8 bytes.
_FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)


class JointWire(Protocol):
    """What the frame set needs of a joint (the names of ``rtdaemon.config.JointConfig``)."""

    @property
    def torque_sensor_range_nm(self) -> float: ...
    @property
    def gear_ratio(self) -> float: ...
    @property
    def max_velocity_rad_s(self) -> float: ...
    @property
    def position_min_rad(self) -> float: ...
    @property
    def position_max_rad(self) -> float: ...


class FrameSetGenError(FrameSetError):
    """The joints cannot be carried by a generated frame set.

    :ivar key: the configuration key concerned (``joints``, ``joints[3].gear_ratio``).
    """

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"{key}: {message}")


def _series_step(base: Decimal, needed: float, raw_max: int) -> Decimal:
    """The smallest step of the 1-2-5 series from ``base`` with ``raw_max × step >= needed``."""
    step = base.normalize()
    while raw_max * step < Decimal(repr(float(needed))):
        lead = step.as_tuple().digits[0]
        # 1 -> 2 -> 5 -> 10: x2, x2.5, x2
        step = (step * (Decimal("2.5") if lead == 2 else 2)).normalize()
    return step


def torque_step_nm(torque_sensor_range_nm: float) -> Decimal:
    """The torque signal's step for a sensor range: 0.01 Nm or the next 1-2-5 step that fits."""
    return _series_step(TORQUE_STEP_NM, torque_sensor_range_nm, 2**15 - 1)


def _num(x: Decimal) -> str:
    """A DBC number: plain decimal, no exponent, no trailing zeros (``327.67``, ``-655.36``)."""
    return format(x.normalize(), "f")


def _scale(step: Decimal) -> str:
    """The factor as the shipped file writes it (Python's float repr: ``1e-06``, ``0.02``)."""
    return repr(float(step))


def _signed(step: Decimal, bits: int) -> tuple[str, str]:
    return _num(-(2 ** (bits - 1)) * step), _num((2 ** (bits - 1) - 1) * step)


def _fd_length(n_bytes: int) -> int:
    if n_bytes <= 8:
        return n_bytes
    return next(length for length in _FD_LENGTHS if length >= n_bytes)


def _check(joints: Sequence[JointWire]) -> int:
    n = len(joints)
    if not 1 <= n <= MAX_JOINTS:
        raise FrameSetGenError(
            "joints",
            f"{n} joints: a generated frame set carries 1..{MAX_JOINTS} (encoder ids "
            f"0x181..0x{0x180 + MAX_JOINTS:03X} stay below the torque frames at 0x191, and a "
            "16-bit joint mask holds them all)",
        )
    for i, j in enumerate(joints):
        for key in ("torque_sensor_range_nm", "gear_ratio", "max_velocity_rad_s"):
            v = float(getattr(j, key))
            if not v > 0 or v != v or v == float("inf"):
                raise FrameSetGenError(
                    f"joints[{i}].{key}", f"must be a finite number > 0, got {v!r}"
                )
    return n


#: the drives' and the DAQ's CANopen producer heartbeat time (the simulated nodes' too)
NODE_HEARTBEAT_MS = 100
#: the daemon's heartbeat (rtdaemon.cycle.loop.HEARTBEAT_PERIOD_S; a test holds them equal)
DAEMON_HEARTBEAT_MS = 10
#: the robot controller publishes PAYLOAD cyclically while announced (sim_bus PAYLOAD_PERIOD_S)
PAYLOAD_CYCLE_MS = 100


def _cycle_ms(period_s: float) -> int | None:
    ms = period_s * 1e3
    return round(ms) if ms >= 1 and abs(ms - round(ms)) < 1e-9 else None


def generate_dbc(
    name: str,
    joints: Sequence[JointWire],
    *,
    source: str | None = None,
    cycle_period_s: float = 0.001,
) -> str:
    """The DBC text of ``name``'s frame set for ``joints`` (rules: the module docstring).

    ``cycle_period_s``: the daemon's cycle (the config's ``cycle.period_s``), the cycle time
    stated for SYNC, the encoders and the torque frames.

    ``source`` (the config file) is named in the file comment, so a reader knows where the
    file came from and how to write it again.

    :raises FrameSetGenError: no joints, more than :data:`MAX_JOINTS`, or a joint whose range
        is not a positive finite number.
    """
    n = _check(joints)
    drives = [f"DRIVE_J{j}" for j in range(1, n + 1)]
    drives_csv = ",".join(drives)
    daq_node = n + 1
    robot_ctrl_node = n + 2
    hb = CANOPEN_COB_ID_BASE["HEARTBEAT"]
    tpdo1 = CANOPEN_COB_ID_BASE["TPDO1"]
    tpdo2 = CANOPEN_COB_ID_BASE["TPDO2"]
    daemon_node = CANOPEN_MAX_NODE_ID
    mask_max = str(2**n - 1)
    wide_mask = n > 8

    pos_needed = max(
        max(abs(j.position_min_rad), abs(j.position_max_rad)) * j.gear_ratio for j in joints
    )
    vel_needed = max(VELOCITY_HEADROOM * j.max_velocity_rad_s * j.gear_ratio for j in joints)
    pos_step = _series_step(POSITION_STEP_RAD, pos_needed, 2**31 - 1)
    vel_step = _series_step(VELOCITY_STEP_RAD_S, vel_needed, 2**15 - 1)
    torque_steps = [torque_step_nm(j.torque_sensor_range_nm) for j in joints]

    out: list[str] = [f'VERSION "{name} 1.0"', "", "", "NS_ :"]
    out += [f"\t{s}" for s in ("NS_DESC_", "CM_", "BA_DEF_", "BA_", "VAL_", "BA_DEF_DEF_")]
    out += ["", "BS_:", "", f"BU_: DAEMON {' '.join(drives)} DAQ ROBOT_CTRL", "", ""]

    def sg(
        sig: str,
        start: int,
        bits: int,
        signed: bool,
        scale: str,
        lo: str,
        hi: str,
        unit: str,
        receivers: str,
    ) -> str:
        return (
            f" SG_ {sig} : {start}|{bits}@1{'-' if signed else '+'} ({scale},0) "
            f'[{lo}|{hi}] "{unit}" {receivers}'
        )

    def trailer(start: int, status: str | None, receivers: str) -> list[str]:
        nibble = (
            sg(status, start + 4, 4, False, "1", "0", "15", "", receivers)
            if status
            else sg("reserved_nibble", start + 4, 4, False, "1", "0", "0", "", receivers)
        )
        return [
            sg("alive_counter", start, 4, False, "1", "0", "14", "", receivers),
            nibble,
            sg("crc8", start + 8, 8, False, "1", "0", "255", "", receivers),
        ]

    # STOP
    out.append(f"BO_ {STOP_ID} STOP: 8 DAEMON")
    out.append(sg("reason_code", 0, 8, False, "1", "0", "255", "", drives_csv))
    if wide_mask:
        out.append(sg("joint_mask", 8, 16, False, "1", "0", mask_max, "", drives_csv))
        out.append(sg("cycle", 24, 16, False, "1", "0", "65535", "", drives_csv))
    else:
        out.append(sg("joint_mask", 8, 8, False, "1", "0", mask_max, "", drives_csv))
        out.append(sg("cycle", 16, 16, False, "1", "0", "65535", "", drives_csv))
        out.append(sg("reserved", 32, 8, False, "1", "0", "0", "", drives_csv))
    # byte 5 in both layouts: the reaction asked of the drives (drivers.tables.encode_reaction)
    out.append(sg("reaction", 40, 8, False, "1", "0", "255", "", drives_csv))
    out += trailer(48, None, drives_csv) + [""]

    # SPEED_REQUEST
    rc = "ROBOT_CTRL"
    out.append(f"BO_ {SPEED_REQUEST_ID} SPEED_REQUEST: 8 DAEMON")
    out.append(sg("speed_scale", 0, 8, False, repr(1 / 255), "0", "1", "", rc))
    if wide_mask:
        out.append(sg("joint_mask", 8, 16, False, "1", "0", mask_max, "", rc))
        out.append(sg("level", 24, 8, False, "1", "0", str(max(SpeedRequestLevel)), "", rc))
        out.append(sg("cycle", 32, 16, False, "1", "0", "65535", "", rc))
    else:
        out.append(sg("joint_mask", 8, 8, False, "1", "0", mask_max, "", rc))
        out.append(sg("level", 16, 8, False, "1", "0", str(max(SpeedRequestLevel)), "", rc))
        out.append(sg("cycle", 24, 16, False, "1", "0", "65535", "", rc))
        out.append(sg("reserved", 40, 8, False, "1", "0", "0", "", rc))
    out += trailer(48, None, rc) + [""]

    # SYNC
    sync_rx = f"{drives_csv},DAQ"
    out.append(f"BO_ {CANOPEN_COB_ID_BASE['SYNC']} SYNC: 4 DAEMON")
    out.append(sg("cycle", 0, 16, False, "1", "0", "65535", "", sync_rx))
    out += trailer(16, None, sync_rx) + [""]

    # encoders
    plo, phi = _signed(pos_step, 32)
    vlo, vhi = _signed(vel_step, 16)
    for j in range(1, n + 1):
        out.append(f"BO_ {tpdo1 + j} ENCODER_J{j}: 8 DRIVE_J{j}")
        out.append(
            sg("motor_position_rad", 0, 32, True, _scale(pos_step), plo, phi, "rad", "DAEMON")
        )
        out.append(
            sg("motor_velocity_rad_s", 32, 16, True, _scale(vel_step), vlo, vhi, "rad/s", "DAEMON")
        )
        out += trailer(48, "drive_status", "DAEMON") + [""]

    def torque_signals(first: int, count: int) -> list[str]:
        lines = []
        for k in range(count):
            j = first + k
            lo, hi = _signed(torque_steps[j], 16)
            lines.append(
                sg(
                    f"torque_j{j + 1}_nm",
                    16 * k,
                    16,
                    True,
                    _scale(torque_steps[j]),
                    lo,
                    hi,
                    "Nm",
                    "DAEMON",
                )
            )
        return lines

    # classical torque frames
    classical: list[tuple[int, int, int, int]] = []  # (id, first joint, count, length)
    for k, first in enumerate(range(0, n, TORQUES_PER_CLASSICAL_FRAME)):
        count = min(TORQUES_PER_CLASSICAL_FRAME, n - first)
        frame_id = tpdo1 + DAQ_CLASSICAL_SUBNODE + k
        length = 2 * count + 2
        classical.append((frame_id, first, count, length))
        out.append(f"BO_ {frame_id} TORQUE_{chr(ord('A') + k)}: {length} DAQ")
        out += torque_signals(first, count)
        out += trailer(8 * (length - 2), "daq_status", "DAEMON") + [""]

    # TORQUE_FD
    fd_id = tpdo1 + DAQ_FD_SUBNODE
    fd_length = _fd_length(2 * n + 2)
    out.append(f"BO_ {fd_id} TORQUE_FD: {fd_length} DAQ")
    out += torque_signals(0, n)
    out += trailer(8 * (fd_length - 2), "daq_status", "DAEMON") + [""]

    # PAYLOAD
    payload_id = tpdo2 + robot_ctrl_node
    out.append(f"BO_ {payload_id} PAYLOAD: 12 ROBOT_CTRL")
    out.append(sg("mass_kg", 0, 16, False, "0.001", "0", "65.535", "kg", "DAEMON"))
    for k, axis in enumerate("xyz"):
        out.append(
            sg(f"com_{axis}_m", 16 + 16 * k, 16, True, "0.0001", "-3.2768", "3.2767", "m", "DAEMON")
        )
    out.append(sg("reserved", 64, 16, False, "1", "0", "0", "", "DAEMON"))
    out += trailer(80, None, "DAEMON") + [""]

    # heartbeats
    heartbeats = [(j, f"HEARTBEAT_J{j}", f"DRIVE_J{j}") for j in range(1, n + 1)]
    heartbeats += [(daq_node, "HEARTBEAT_DAQ", "DAQ"), (daemon_node, "HEARTBEAT_DAEMON", "DAEMON")]
    for node, msg, sender in heartbeats:
        rx = f"{drives_csv},DAQ" if sender == "DAEMON" else "DAEMON"
        out.append(f"BO_ {hb + node} {msg}: 3 {sender}")
        out.append(sg("state", 0, 8, False, "1", "0", str(max(NmtState)), "", rx))
        out += trailer(8, None, rx) + [""]
    out.append("")

    first_classical = classical[0][0]
    enc_first, enc_last = tpdo1 + 1, tpdo1 + n
    ids_text = (
        f"encoders 0x{enc_first:03X}..0x{enc_last:03X}" if n > 1 else f"encoder 0x{enc_first:03X}"
    )
    generated = (
        f" Generated by rtdaemon frameset from {source}; write it again with "
        "rtdaemon frameset rather than by hand."
        if source
        else ""
    )
    cm = [
        f'CM_ "{name} {n}-joint arm frame set for rtdaemon: the single source of the wire '
        "layout. 11-bit identifiers, priority by identifier: STOP, then SPEED_REQUEST, then "
        "SYNC, then sensor frames, then PAYLOAD, then heartbeats. Identifiers follow the CANopen "
        f"pre-defined connection set where one exists: SYNC 0x080, TPDO1 0x180+node ({ids_text}, "
        f"torque DAQ frames as TPDO1 of DAQ sub-nodes 0x{DAQ_CLASSICAL_SUBNODE:02X}.."
        f"0x{DAQ_CLASSICAL_SUBNODE + len(classical) - 1:02X} and 0x{DAQ_FD_SUBNODE:02X}), "
        f"heartbeat 0x700+node (drives 1..{n}, DAQ {daq_node}, daemon 127 = 0x77F, the highest "
        "CANopen node id, kept out of the slave range). STOP is 0x010, not 0x000, which CANopen "
        "reserves for NMT commands. Every multi-byte signal is little-endian (Intel) and "
        "byte-aligned so drivers.frameset can precompile a struct.Struct per message. Every "
        "frame ends with the same two-byte E2E trailer: byte N-2 low nibble = alive_counter, "
        "high nibble = status (or reserved), byte N-1 = crc8. Protection as in AUTOSAR E2E "
        "Profile 1: alive counter 0..14 wrapping to 0 (15 is never sent), CRC-8-SAE-J1850 "
        "(poly 0x1D, init 0xFF, xor-out 0xFF) over the data id (the CAN identifier, low byte "
        "then high byte, i.e. E2E_P01_DATAID_BOTH) followed by bytes 0..N-2 of the payload."
        f'{generated}";',
        f'CM_ BO_ {STOP_ID} "Emergency stop request from the daemon to the drives; highest '
        "priority on the bus. cycle echoes the SYNC cycle in which the decision was taken "
        '(audit).";',
        f'CM_ SG_ {STOP_ID} reason_code "Why the daemon stops: see the value table '
        '(drivers.tables.StopReason).";',
        f'CM_ SG_ {STOP_ID} joint_mask "Bit i set = joint i+1 concerned; bits {n} and above '
        'are not joints (zero).";',
        *(
            []
            if wide_mask
            else [
                f'CM_ SG_ {STOP_ID} reserved "Zero; kept so STOP stays 8 bytes and can grow '
                'without a new identifier.";'
            ]
        ),
        f'CM_ SG_ {STOP_ID} reaction "The reaction asked of the drives '
        "(drivers.tables.encode_reaction): low nibble the stop category, 0 not said (the "
        "drive's own stop), 1/2/3 = IEC 60204-1 category 0/1/2; high nibble the release after "
        "the stop, 0 hold, 1 back off, 2 float (gravity-compensated, torque-free). It was the "
        "second reserved byte: a sender that knows no reaction sends 0, which means what STOP "
        'always meant.";',
        f'CM_ BO_ {SPEED_REQUEST_ID} "Slow-down request from the daemon to the robot controller '
        "when a residual reaches the contact level but not the stop threshold. Id 0x020: below "
        "STOP (a stop always wins arbitration), above SYNC and every sensor frame, so a queued "
        "request is not held behind a cycle's sensor traffic; the daemon sends it at most once "
        "per cycle, after the collection, so it never delays that cycle's SYNC. cycle echoes "
        "the SYNC cycle of the decision, as STOP's does.\";",
        f'CM_ SG_ {SPEED_REQUEST_ID} speed_scale "Requested speed override, 0 (hold) .. 1 '
        '(programmed speed), in 1/255 steps.";',
        f'CM_ SG_ {SPEED_REQUEST_ID} joint_mask "Bit i set = joint i+1 over its contact level; '
        f'bits {n} and above are not joints (zero).";',
        f'CM_ SG_ {SPEED_REQUEST_ID} level "Why: see the value table '
        "(drivers.tables.SpeedRequestLevel); 0 = none (the request is withdrawn, speed back to "
        '1).";',
        f'CM_ BO_ {payload_id} "The payload the robot controller has mounted (tool change, part '
        f"gripped), robot controller to daemon, 10 Hz and not per cycle. Id 0x{payload_id:03X} = "
        f"CANopen TPDO2 of the robot controller as node {robot_ctrl_node} (after the DAQ's node "
        f"{daq_node}): below every per-cycle sensor frame, so it never delays the observers' "
        "inputs, and above the heartbeats, whose consumer times (30 ms and more) one frame's "
        "delay cannot endanger. 12 bytes, an FD length: on a classical bus it is not sent and "
        'the payload comes from rtdaemon payload only.";',
        f'CM_ SG_ {payload_id} mass_kg "Payload mass, 1 g resolution.";',
        f"CM_ SG_ {payload_id} com_x_m \"Payload centre of mass in the flange frame (the URDF's "
        'last body frame), 0.1 mm resolution, signed.";',
        f'CM_ BO_ {CANOPEN_COB_ID_BASE["SYNC"]} "Cycle start, daemon to all nodes; CANopen SYNC '
        "identifier but 4 bytes instead of CANopen's 0..1 so the cycle counter spans 65536 "
        'cycles and the frame carries the E2E trailer.";',
        f'CM_ SG_ {CANOPEN_COB_ID_BASE["SYNC"]} cycle "Daemon cycle counter modulo 2^16; '
        'answers carry no cycle, they belong to the last SYNC.";',
        f'CM_ BO_ {enc_first} "Drive 1 motor-side encoder (CANopen TPDO1 of node 1).";',
        f'CM_ SG_ {enc_first} motor_position_rad "Motor side, before the gear; step '
        f"{_num(pos_step)} rad, range +-{_num((2**31 - 1) * pos_step)} rad (the largest end "
        'stop x gear ratio fits).";',
        f'CM_ SG_ {enc_first} motor_velocity_rad_s "Motor side, drive-differenced encoder; step '
        f"{_num(vel_step)} rad/s, range +-{_num((2**15 - 1) * vel_step)} rad/s (twice the "
        'largest rated velocity x gear ratio fits).";',
        f'CM_ SG_ {enc_first} drive_status "Condensed CiA 402 state, see '
        'drivers.tables.DriveStatus.";',
    ]
    for frame_id, first, count, length in classical:
        joints_text = (
            f"Joint torques {first + 1}..{first + count}"
            if count > 1
            else f"Joint torque {first + 1}"
        )
        tail = "" if length == 8 else f"; {length} bytes (no padding on the wire)"
        cm.append(
            f'CM_ BO_ {frame_id} "{joints_text} from the strain-gauge DAQ, classical CAN '
            f'set{tail}.";'
        )
    names = ",".join(f"TORQUE_{chr(ord('A') + k)}" for k in range(len(classical)))
    cm.append(
        f'CM_ BO_ {fd_id} "All {n} joint torques in one CAN FD frame ({fd_length} bytes, '
        f'a valid FD length); used instead of {names} when the bus is configured fd.";'
    )
    cm.append(f'CM_ SG_ {first_classical} daq_status "DAQ status, see drivers.tables.DaqStatus.";')
    cm.append(
        f'CM_ BO_ {hb + 1} "Drive 1 heartbeat (CANopen heartbeat 0x700+node) with the E2E '
        'trailer.";'
    )
    cm.append(
        f'CM_ SG_ {hb + 1} state "CANopen NMT state (CiA 301): 0 boot-up, 4 stopped, 5 '
        'operational, 127 pre-operational.";'
    )
    cm.append(f'CM_ BO_ {hb + daq_node} "Torque DAQ heartbeat (node {daq_node}).";')
    cm.append(
        f"CM_ BO_ {hb + daemon_node} \"Daemon (master) heartbeat, node 127; the drives' "
        'heartbeat-loss reaction is the rated safe state.";'
    )
    out += cm
    out += [
        'BA_DEF_ BO_  "VFrameFormat" ENUM  "StandardCAN","ExtendedCAN","reserved","J1939PG",'
        '"reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
        '"reserved","reserved","reserved","StandardCAN_FD","ExtendedCAN_FD";',
        'BA_DEF_ BO_  "CANFD_BRS" ENUM  "0","1";',
        'BA_DEF_  "BusType" STRING ;',
        'BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;',
        'BA_DEF_DEF_  "VFrameFormat" "StandardCAN";',
        'BA_DEF_DEF_  "CANFD_BRS" "1";',
        'BA_DEF_DEF_  "BusType" "CAN FD";',
        'BA_DEF_DEF_  "GenMsgCycleTime" 0;',
        'BA_ "BusType" "CAN FD";',
        f'BA_ "VFrameFormat" BO_ {fd_id} 14;',
        f'BA_ "VFrameFormat" BO_ {payload_id} 14;',
    ]
    cycle_ms = _cycle_ms(cycle_period_s)
    cyclic = (
        [(CANOPEN_COB_ID_BASE["SYNC"], cycle_ms)]
        + [(tpdo1 + j, cycle_ms) for j in range(1, n + 1)]
        + [(frame_id, cycle_ms) for frame_id, *_ in classical]
        + [(fd_id, cycle_ms)]
        + [(payload_id, PAYLOAD_CYCLE_MS)]
        + [
            (hb + node, DAEMON_HEARTBEAT_MS if node == daemon_node else NODE_HEARTBEAT_MS)
            for node, *_ in heartbeats
        ]
    )
    out += [
        f'BA_ "GenMsgCycleTime" BO_ {frame_id} {ms};' for frame_id, ms in cyclic if ms is not None
    ]

    def val(frame_id: int, sig: str, table: type[IntEnum]) -> str:
        pairs = " ".join(f'{int(v)} "{v.name}"' for v in table)
        return f"VAL_ {frame_id} {sig} {pairs} ;"

    out.append(val(STOP_ID, "reason_code", StopReason))
    out.append(val(SPEED_REQUEST_ID, "level", SpeedRequestLevel))
    out += [val(tpdo1 + j, "drive_status", DriveStatus) for j in range(1, n + 1)]
    out += [val(frame_id, "daq_status", DaqStatus) for frame_id, *_ in classical]
    out.append(val(fd_id, "daq_status", DaqStatus))
    out += [val(hb + node, "state", NmtState) for node, *_ in heartbeats]
    return "\n".join(out) + "\n"
