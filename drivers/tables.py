"""Wire-value tables, each named after the standard it comes from (like ``canopen``'s tables).

The DBC's ``VAL_`` tables carry the same names; ``tests/drivers`` checks the two agree.
"""

from enum import IntEnum

__all__ = [
    "CANOPEN_COB_ID_BASE",
    "DaqStatus",
    "DriveStatus",
    "NmtState",
    "SpeedRequestLevel",
    "StopCategory",
    "StopReason",
    "StopRelease",
    "decode_reaction",
    "encode_reaction",
]

#: CiA 301 pre-defined connection set: function code base + node id = COB-ID.
CANOPEN_COB_ID_BASE: dict[str, int] = {
    "NMT": 0x000,
    "SYNC": 0x080,
    "EMCY": 0x080,  # + node id 1..127
    "TPDO1": 0x180,
    "RPDO1": 0x200,
    "TPDO2": 0x280,
    "HEARTBEAT": 0x700,
}

#: Highest CANopen node id; the daemon (master) heartbeats as this node.
CANOPEN_MAX_NODE_ID = 127


class NmtState(IntEnum):
    """CiA 301 NMT state as carried in a heartbeat (the ``state`` signal)."""

    BOOT_UP = 0
    STOPPED = 4
    OPERATIONAL = 5
    PRE_OPERATIONAL = 127


class DriveStatus(IntEnum):
    """Drive state in 4 bits, condensed from the CiA 402 power drive state machine.

    CiA 402 encodes its states in statusword bit patterns and carries warnings in bit 7;
    this table numbers the states, folds "warning" into its own code, and adds STO.
    """

    #: CiA 402 "Operation enabled": torque on, following the controller.
    OPERATION_ENABLED = 0
    #: Operation enabled with statusword bit 7 (warning) set.
    OPERATION_ENABLED_WARNING = 1
    #: CiA 402 "Quick stop active" (e.g. after our STOP).
    QUICK_STOP_ACTIVE = 2
    #: CiA 402 "Fault reaction active".
    FAULT_REACTION_ACTIVE = 3
    #: CiA 402 "Fault".
    FAULT = 4
    #: CiA 402 "Switched on".
    SWITCHED_ON = 5
    #: CiA 402 "Ready to switch on".
    READY_TO_SWITCH_ON = 6
    #: CiA 402 "Switch on disabled".
    SWITCH_ON_DISABLED = 7
    #: CiA 402 "Not ready to switch on".
    NOT_READY_TO_SWITCH_ON = 8
    #: Safe torque off active (IEC 61800-5-2 STO), outside the CiA 402 machine.
    SAFE_TORQUE_OFF = 9


class DaqStatus(IntEnum):
    """Strain-gauge DAQ status nibble of the torque frames (this project's table)."""

    OK = 0
    WARNING = 1
    #: At least one channel saturated; its torque is clipped.
    OVERRANGE = 2
    #: At least one channel broken (bridge open/short); do not trust the frame.
    SENSOR_FAULT = 3
    NOT_CALIBRATED = 4


class StopReason(IntEnum):
    """``reason_code`` of the STOP frame (this project's table; audit reason codes)."""

    NONE = 0
    COLLISION = 1
    CLAMPING = 2
    FRAME_TIMEOUT = 3
    E2E_FAULT = 4
    DRIVE_FAULT = 5
    DEADLINE_MISS = 6
    OPERATOR = 7
    SHUTDOWN = 8
    INTERNAL_ERROR = 9


class StopCategory(IntEnum):
    """Low nibble of the STOP frame's ``reaction``: the stop category asked (IEC 60204-1).

    0 means *not said*: the drive applies its own configured stop (category 1 on the simulated
    drives), so a STOP from a sender that knows no reaction means what it always meant.
    """

    DEFAULT = 0
    CATEGORY_0 = 1  # uncontrolled: power removed at once (brakes)
    CATEGORY_1 = 2  # controlled stop, then power removed
    CATEGORY_2 = 3  # controlled stop, power kept (servo holds)


class StopRelease(IntEnum):
    """High nibble of the STOP frame's ``reaction``: what follows the stop (a clamp's release)."""

    NONE = 0  # hold where stopped
    BACK_OFF = 1  # retract along the external torque the drives measure, a configured distance
    FLOAT = 2  # gravity-compensated, torque-free: the body pushes the arm away


def encode_reaction(category: int | None, release: int = 0) -> int:
    """The ``reaction`` byte: ``category`` 0/1/2 (None: not said) and a :class:`StopRelease`."""
    cat = StopCategory.DEFAULT if category is None else StopCategory(int(category) + 1)
    return int(cat) | (int(StopRelease(release)) << 4)


def decode_reaction(value: int) -> tuple[int | None, StopRelease]:
    """(stop category 0/1/2 or None when not said, release) of a ``reaction`` byte; unknown
    codes read as not said / no release (the drive's own stop: the safe side)."""
    low, high = value & 0x0F, (value >> 4) & 0x0F
    category = low - 1 if 1 <= low <= 3 else None
    release = StopRelease(high) if high in (0, 1, 2) else StopRelease.NONE
    return category, release


class SpeedRequestLevel(IntEnum):
    """``level`` of the SPEED_REQUEST frame (this project's table)."""

    #: No request: the robot controller returns to the programmed speed.
    NONE = 0
    #: A residual reached its contact level (below the stop threshold): slow down.
    CONTACT = 1
