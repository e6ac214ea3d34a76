"""CiA 301 / CiA 402 wire tables, each named after the standard it comes from.

Shared by every profile that speaks the CiA 402 drive profile (CANopen: :mod:`rtdaemon.fieldbus.
cia402`, the simulated drives :mod:`sim_bus.cia402`; EtherCAT CoE) so the statusword, the
controlword, the state machine and the error code names exist once:

* :class:`Statusword` bits and :func:`drive_state` (CiA 402-2 §8.1.1, the state from the
  statusword's masked bits, :data:`STATE_MASKS`);
* :class:`Controlword` commands (:class:`Command`, the masked bit patterns of CiA 402 Table 4)
  and :func:`next_command`, the command that moves a drive one transition toward Operation
  Enabled;
* :class:`QuickStopOption` (object 0x605A) and :class:`HaltOption` (0x605D);
* the stop reaction a CiA 402 drive can take without an SDO at trip time
  (:data:`STOP_CATEGORY_CONTROLWORD`, :func:`controlword_stop_category`: IEC 60204-1 stop
  categories onto controlword commands) and the clamp release CiA 402 does not define, in the
  manufacturer object :data:`CLAMP_RELEASE_OBJECT` (:class:`ClampRelease`);
* the object indices the daemon reads and writes (:class:`Od`);
* :data:`EMCY_ERROR_CODES` (CiA 301 Table 21 classes and the CiA 402 codes a servo drive sends)
  and :func:`emcy_error_name`;
* :data:`SDO_ABORT_CODES` (CiA 301 Table 22) and :func:`sdo_abort_name`;
* :class:`NmtCommand` (CiA 301 NMT command specifiers).

Pure tables: this module imports nothing but the standard library.
"""

from __future__ import annotations

from enum import IntEnum

__all__ = [
    "BACK_OFF_DISTANCE_OBJECT",
    "CLAMP_RELEASE_OBJECT",
    "RELEASE_TIME_OBJECT",
    "release_parameters",
    "ClampRelease",
    "Command",
    "Controlword",
    "DriveState",
    "EMCY_ERROR_CODES",
    "HaltOption",
    "NmtCommand",
    "Od",
    "QuickStopOption",
    "SDO_ABORT_CODES",
    "STATE_MASKS",
    "STOP_CATEGORY_CONTROLWORD",
    "Statusword",
    "controlword_stop_category",
    "drive_state",
    "emcy_error_name",
    "next_command",
    "sdo_abort_name",
    "stop_confirmed",
]


class Od(IntEnum):
    """Object dictionary indices (CiA 301 communication area, CiA 402 drive profile area)."""

    DEVICE_TYPE = 0x1000
    ERROR_REGISTER = 0x1001
    COMMUNICATION_CYCLE_PERIOD = 0x1006  # µs, UNSIGNED32
    CONSUMER_HEARTBEAT_TIME = 0x1016  # sub n: node id << 16 | time ms
    PRODUCER_HEARTBEAT_TIME = 0x1017  # ms, UNSIGNED16
    IDENTITY = 0x1018  # 1 vendor id, 2 product code, 3 revision, 4 serial
    SYNC_COUNTER_OVERFLOW = 0x1019  # 0: no counter; 2..240: the SYNC carries one byte
    RPDO1_COMMUNICATION = 0x1400
    RPDO1_MAPPING = 0x1600
    TPDO1_COMMUNICATION = 0x1800
    TPDO1_MAPPING = 0x1A00
    #: manufacturer area: the strain-gauge joint torque (mN m, INTEGER32) on the DAQ node
    MANUFACTURER_JOINT_TORQUE = 0x2000
    CONTROLWORD = 0x6040
    STATUSWORD = 0x6041
    QUICK_STOP_OPTION_CODE = 0x605A
    HALT_OPTION_CODE = 0x605D
    #: manufacturer area: the clamp release after a stop (UNSIGNED8, :class:`ClampRelease`)
    MANUFACTURER_CLAMP_RELEASE = 0x2101
    #: manufacturer area: the back-off's distance (UNSIGNED16, mm) and duration (UNSIGNED16, ms)
    MANUFACTURER_BACK_OFF_DISTANCE = 0x2102
    MANUFACTURER_RELEASE_TIME = 0x2103
    MODES_OF_OPERATION = 0x6060
    MODES_OF_OPERATION_DISPLAY = 0x6061
    POSITION_ACTUAL_VALUE = 0x6064  # inc, INTEGER32
    VELOCITY_ACTUAL_VALUE = 0x606C  # inc/s, INTEGER32
    TORQUE_ACTUAL_VALUE = 0x6077  # per mille of rated torque, INTEGER16
    RATED_TORQUE = 0x6076  # mN m, UNSIGNED32


class Statusword(IntEnum):
    """Bits of the statusword 0x6041 (CiA 402-2 Table 30)."""

    READY_TO_SWITCH_ON = 1 << 0
    SWITCHED_ON = 1 << 1
    OPERATION_ENABLED = 1 << 2
    FAULT = 1 << 3
    VOLTAGE_ENABLED = 1 << 4
    QUICK_STOP = 1 << 5  # 0 = quick stop active (low-active)
    SWITCH_ON_DISABLED = 1 << 6
    WARNING = 1 << 7
    REMOTE = 1 << 9
    TARGET_REACHED = 1 << 10
    INTERNAL_LIMIT_ACTIVE = 1 << 11


class DriveState(IntEnum):
    """The CiA 402 power drive system states (CiA 402-2 Figure 5)."""

    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7
    #: a statusword matching no row of Table 30 (a broken device)
    UNKNOWN = 8


#: (mask, value) of the statusword per state, CiA 402-2 Table 30; the first match wins
STATE_MASKS: tuple[tuple[int, int, DriveState], ...] = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

#: the canonical statusword of each state (what a simulated drive reports; bit 4 voltage
#: enabled and bit 9 remote set where the drive is powered and under bus control)
STATUSWORD_OF_STATE: dict[DriveState, int] = {
    DriveState.NOT_READY_TO_SWITCH_ON: 0x0000,
    DriveState.SWITCH_ON_DISABLED: 0x0240,
    DriveState.READY_TO_SWITCH_ON: 0x0231,
    DriveState.SWITCHED_ON: 0x0233,
    DriveState.OPERATION_ENABLED: 0x0237,
    DriveState.QUICK_STOP_ACTIVE: 0x0217,
    DriveState.FAULT_REACTION_ACTIVE: 0x021F,
    DriveState.FAULT: 0x0218,
}


def drive_state(statusword: int) -> DriveState:
    """The CiA 402 state a statusword says (Table 30), :attr:`DriveState.UNKNOWN` if none."""
    for mask, value, state in STATE_MASKS:
        if statusword & mask == value:
            return state
    return DriveState.UNKNOWN


class Controlword(IntEnum):
    """Bits of the controlword 0x6040 (CiA 402-2 Table 27)."""

    SWITCH_ON = 1 << 0
    ENABLE_VOLTAGE = 1 << 1
    QUICK_STOP = 1 << 2  # 0 = quick stop (low-active)
    ENABLE_OPERATION = 1 << 3
    FAULT_RESET = 1 << 7
    HALT = 1 << 8


class Command(IntEnum):
    """Controlword commands (CiA 402-2 Table 28): the value the master writes."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


#: (mask, value) that decodes a controlword into the command a drive obeys (Table 28; the
#: first match wins: quick stop and disable voltage before the others, fault reset by its edge)
COMMAND_MASKS: tuple[tuple[int, int, Command], ...] = (
    (0x0082, 0x0000, Command.DISABLE_VOLTAGE),  # xxxx xx0x (bit 7 0)
    (0x0086, 0x0002, Command.QUICK_STOP),  # xxxx x01x
    (0x0087, 0x0006, Command.SHUTDOWN),  # xxxx x110
    (0x008F, 0x0007, Command.SWITCH_ON),  # 0xxx 0111 (also DISABLE_OPERATION)
    (0x008F, 0x000F, Command.ENABLE_OPERATION),  # 0xxx 1111
)


def decode_command(controlword: int) -> Command | None:
    """The command a controlword carries (fault reset is judged on its rising edge by the
    drive; here bit 7 set is FAULT_RESET), None for a pattern of no row."""
    if controlword & Controlword.FAULT_RESET:
        return Command.FAULT_RESET
    for mask, value, cmd in COMMAND_MASKS:
        if controlword & mask == value:
            return cmd
    return None


def next_command(state: DriveState) -> Command | None:
    """The controlword that moves a drive in ``state`` one step toward Operation Enabled
    (None: it is there, or only a power cycle helps)."""
    return {
        DriveState.SWITCH_ON_DISABLED: Command.SHUTDOWN,
        DriveState.READY_TO_SWITCH_ON: Command.SWITCH_ON,
        DriveState.SWITCHED_ON: Command.ENABLE_OPERATION,
        DriveState.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
        DriveState.FAULT: Command.FAULT_RESET,
    }.get(state)


class QuickStopOption(IntEnum):
    """Quick stop option code 0x605A (CiA 402-2 Table 60): what the drive does on quick stop."""

    DISABLE_DRIVE = 0  # coast (free wheel)
    SLOW_DOWN_ON_SLOW_DOWN_RAMP = 1  # then Switch On Disabled
    SLOW_DOWN_ON_QUICK_STOP_RAMP = 2  # then Switch On Disabled
    SLOW_DOWN_ON_CURRENT_LIMIT = 3
    SLOW_DOWN_ON_VOLTAGE_LIMIT = 4
    SLOW_DOWN_ON_SLOW_DOWN_RAMP_STAY = 5  # and stay in Quick Stop Active
    SLOW_DOWN_ON_QUICK_STOP_RAMP_STAY = 6  # and stay in Quick Stop Active
    SLOW_DOWN_ON_CURRENT_LIMIT_STAY = 7
    SLOW_DOWN_ON_VOLTAGE_LIMIT_STAY = 8


#: options that stay in Quick Stop Active (the statusword keeps confirming the stop)
QUICK_STOP_STAYS = frozenset(
    {
        QuickStopOption.SLOW_DOWN_ON_SLOW_DOWN_RAMP_STAY,
        QuickStopOption.SLOW_DOWN_ON_QUICK_STOP_RAMP_STAY,
        QuickStopOption.SLOW_DOWN_ON_CURRENT_LIMIT_STAY,
        QuickStopOption.SLOW_DOWN_ON_VOLTAGE_LIMIT_STAY,
    }
)


class HaltOption(IntEnum):
    """Halt option code 0x605D (CiA 402-2): what the drive does on controlword bit 8 (halt);
    it stays in Operation Enabled, powered, either way."""

    SLOW_DOWN_ON_SLOW_DOWN_RAMP = 1
    SLOW_DOWN_ON_QUICK_STOP_RAMP = 2
    SLOW_DOWN_ON_CURRENT_LIMIT = 3
    SLOW_DOWN_ON_VOLTAGE_LIMIT = 4


#: IEC 60204-1 stop category -> the controlword a CiA 402 drive takes it from, in the cycle of
#: the STOP (no SDO: 0x605A and 0x605D are parameters, not PDO-mappable in CiA 402-2):
#:
#: * 0, uncontrolled stop by immediate removal of power: *disable voltage* (transitions 7, 9,
#:   10, 12 to Switch On Disabled: the power stage off at once, the motor brake closes where
#:   the drive has one). Exact.
#: * 1, controlled stop, then power removed: *quick stop*, with 0x605A (written at start-up)
#:   1 or 2 (ramp, then Switch On Disabled). Exact for those options; with a "stay" option
#:   (5-8: ramp, then stay powered in Quick Stop Active, the shipped 6, which a release needs)
#:   the ramp is category 1's and the end is category 2's: approximate.
#: * 2, controlled stop, power kept: *halt* (bit 8) on Enable Operation, with 0x605D (written
#:   at start-up) 2, ramp on the quick stop deceleration; the drive stays in Operation
#:   Enabled, powered. Exact; CiA 402 gives halt no statusword acknowledgement but bit 10 once
#:   stopped.
STOP_CATEGORY_CONTROLWORD: dict[int, int] = {
    0: int(Command.DISABLE_VOLTAGE),
    1: int(Command.QUICK_STOP),
    2: int(Command.ENABLE_OPERATION) | int(Controlword.HALT),
}


def controlword_stop_category(controlword: int) -> int | None:
    """The IEC 60204-1 stop category a controlword asks (:data:`STOP_CATEGORY_CONTROLWORD`
    read back), None for one that asks no stop."""
    cmd = decode_command(controlword)
    if cmd is Command.DISABLE_VOLTAGE:
        return 0
    if cmd is Command.QUICK_STOP:
        return 1
    if cmd is Command.ENABLE_OPERATION and controlword & Controlword.HALT:
        return 2
    return None


def stop_confirmed(statusword: int, option: int, category: int | None = None) -> bool:
    """Whether a drive's statusword confirms the STOP of stop ``category`` (None: not said, the
    quick stop) under 0x605A ``option``: Quick Stop Active; for options that leave it (0–4:
    coast, or ramp then Switch On Disabled) Switch On Disabled too. Category 0 (disable
    voltage): Switch On Disabled. Category 2 (halt): Operation Enabled, the drive still
    powered and not faulted (CiA 402 has no other acknowledgement of a halt), or Quick Stop
    Active (a safety stop, the stop SRDO, took over)."""
    state = drive_state(statusword)
    if category == 0:
        return state is DriveState.SWITCH_ON_DISABLED
    if category == 2:
        return state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE)
    if state is DriveState.QUICK_STOP_ACTIVE:
        return True
    return option <= int(QuickStopOption.SLOW_DOWN_ON_VOLTAGE_LIMIT) and (
        state is DriveState.SWITCH_ON_DISABLED
    )


#: the manufacturer-specific object (0x2000-0x5FFF) that carries the release after a stop,
#: which CiA 402 does not define: mapped into an RPDO / RxPDO beside the controlword's
CLAMP_RELEASE_OBJECT = 0x2101
#: the back-off's parameters, manufacturer-specific too, written at start-up (not at the trip):
#: the farthest any point of the arm moves (UNSIGNED16, mm) and over how long (UNSIGNED16, ms)
BACK_OFF_DISTANCE_OBJECT = 0x2102
RELEASE_TIME_OBJECT = 0x2103


def release_parameters(back_off_m: float, release_time_s: float) -> tuple[int, int]:
    """(0x2102 in mm, 0x2103 in ms) for a back-off of ``back_off_m`` over ``release_time_s``
    (rounded, at least 1: the objects are UNSIGNED16)."""
    return max(1, round(back_off_m * 1e3)), max(1, round(release_time_s * 1e3))


class ClampRelease(IntEnum):
    """Values of :data:`CLAMP_RELEASE_OBJECT` (UNSIGNED8; ``drivers.tables.StopRelease``'s):
    what a drive stopped and still powered does next, after a clamp."""

    HOLD = 0  # hold where stopped (the object's default: a drive never asked holds)
    BACK_OFF = 1  # retract along the external torque measured, the configured distance
    FLOAT = 2  # gravity-compensated, torque-free


class NmtCommand(IntEnum):
    """CiA 301 NMT command specifiers (byte 0 of COB-ID 0x000)."""

    START_REMOTE_NODE = 0x01
    STOP_REMOTE_NODE = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


#: EMCY error codes (CiA 301 Table 21 classes; CiA 402-2 Table 4 codes of a servo drive).
#: A code not listed is named by its class (the high byte), :func:`emcy_error_name`.
EMCY_ERROR_CODES: dict[int, str] = {
    0x0000: "Error reset or no error",
    0x1000: "Generic error",
    0x2000: "Current",
    0x2100: "Current, device input side",
    0x2200: "Current inside the device",
    0x2300: "Current, device output side",
    0x2310: "Continuous over current",
    0x2320: "Short circuit/earth leakage",
    0x2330: "Earth leakage",
    0x2340: "Short circuit",
    0x3000: "Voltage",
    0x3100: "Mains voltage",
    0x3200: "Voltage inside the device",
    0x3210: "DC link over-voltage",
    0x3220: "DC link under-voltage",
    0x3300: "Output voltage",
    0x4000: "Temperature",
    0x4100: "Ambient temperature",
    0x4200: "Device temperature",
    0x4210: "Excess temperature device",
    0x4300: "Drive temperature",
    0x4310: "Excess temperature drive",
    0x5000: "Device hardware",
    0x5100: "Supply",
    0x5500: "Storage",
    0x6000: "Device software",
    0x6100: "Internal software",
    0x6200: "User software",
    0x6300: "Data set",
    0x7000: "Additional modules",
    0x7100: "Power",
    0x7120: "Motor blocked",
    0x7300: "Sensor",
    0x7305: "Incremental sensor 1 fault",
    0x7310: "Speed",
    0x7320: "Position",
    0x7500: "Communication",
    0x8000: "Monitoring",
    0x8100: "Communication",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "Life guard error or heartbeat error",
    0x8140: "Recovered from bus off",
    0x8150: "CAN-ID collision",
    0x8200: "Protocol error",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8240: "Unexpected SYNC data length",
    0x8250: "RPDO timeout",
    0x8300: "Torque control",
    0x8311: "Excess torque",
    0x8400: "Velocity speed controller",
    0x8500: "Position controller",
    0x8611: "Following error",
    0x8612: "Reference limit",
    0x9000: "External error",
    0xF000: "Additional functions",
    0xFF00: "Device specific",
}


def emcy_error_name(code: int) -> str:
    """The name of an EMCY error code: its own row, else its class's (high byte), else
    "unknown"."""
    name = EMCY_ERROR_CODES.get(code)
    if name is not None:
        return name
    for mask in (0xFFF0, 0xFF00, 0xF000):
        if not code & mask:
            break  # 0x0000 is "no error", never the class of a code
        name = EMCY_ERROR_CODES.get(code & mask)
        if name is not None:
            return f"{name} (0x{code:04X})"
    return f"unknown (0x{code:04X})"


#: SDO abort codes, CiA 301 Table 22.
SDO_ABORT_CODES: dict[int, str] = {
    0x05030000: "Toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "Client/server command specifier not valid or unknown",
    0x05040002: "Invalid block size",
    0x05040003: "Invalid sequence number",
    0x05040004: "CRC error",
    0x05040005: "Out of memory",
    0x06010000: "Unsupported access to an object",
    0x06010001: "Attempt to read a write only object",
    0x06010002: "Attempt to write a read only object",
    0x06020000: "Object does not exist in the object dictionary",
    0x06040041: "Object cannot be mapped to the PDO",
    0x06040042: "The number and length of the objects to be mapped would exceed PDO length",
    0x06040043: "General parameter incompatibility reason",
    0x06040047: "General internal incompatibility in the device",
    0x06060000: "Access failed due to a hardware error",
    0x06070010: "Data type does not match, length of service parameter does not match",
    0x06070012: "Data type does not match, length of service parameter too high",
    0x06070013: "Data type does not match, length of service parameter too low",
    0x06090011: "Sub-index does not exist",
    0x06090030: "Invalid value for parameter (download only)",
    0x06090031: "Value of parameter written too high (download only)",
    0x06090032: "Value of parameter written too low (download only)",
    0x06090036: "Maximum value is less than minimum value",
    0x060A0023: "Resource not available: SDO connection",
    0x08000000: "General error",
    0x08000020: "Data cannot be transferred or stored to the application",
    0x08000021: "Data cannot be transferred or stored to the application because of local control",
    0x08000022: "Data cannot be transferred or stored to the application because of the "
    "present device state",
    0x08000023: "Object dictionary dynamic generation fails or no object dictionary is present",
    0x08000024: "No data available",
}


def sdo_abort_name(code: int) -> str:
    """The CiA 301 name of an SDO abort code, or "unknown abort code"."""
    return SDO_ABORT_CODES.get(code, "unknown abort code")
