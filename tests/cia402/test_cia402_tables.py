"""drivers.cia402: the CiA 402 state machine tables agree with themselves and the standard."""

import pytest

from drivers.cia402 import (
    STATUSWORD_OF_STATE,
    Command,
    DriveState,
    decode_command,
    drive_state,
    emcy_error_name,
    next_command,
    sdo_abort_name,
)


@pytest.mark.parametrize("state", list(STATUSWORD_OF_STATE))
def test_every_canonical_statusword_reads_back_as_its_state(state):
    assert drive_state(STATUSWORD_OF_STATE[state]) is state


def test_quick_stop_active_is_told_from_operation_enabled_by_bit_5():
    # CiA 402 Table 30: the quick stop bit is low-active
    assert drive_state(0x0237) is DriveState.OPERATION_ENABLED
    assert drive_state(0x0237 & ~0x20) is DriveState.QUICK_STOP_ACTIVE


@pytest.mark.parametrize(
    "cmd",
    [
        Command.SHUTDOWN,
        Command.SWITCH_ON,
        Command.ENABLE_OPERATION,
        Command.QUICK_STOP,
        Command.DISABLE_VOLTAGE,
        Command.FAULT_RESET,
    ],
)
def test_every_command_decodes_as_itself(cmd):
    assert decode_command(int(cmd)) is cmd


def test_the_commands_walk_a_drive_to_operation_enabled():
    walk = [
        next_command(s)
        for s in (
            DriveState.SWITCH_ON_DISABLED,
            DriveState.READY_TO_SWITCH_ON,
            DriveState.SWITCHED_ON,
        )
    ]
    assert walk == [Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION]
    assert next_command(DriveState.OPERATION_ENABLED) is None
    assert next_command(DriveState.FAULT) is Command.FAULT_RESET


def test_names_of_emcy_codes_and_sdo_aborts():
    assert emcy_error_name(0x8130) == "Life guard error or heartbeat error"
    assert emcy_error_name(0x2311).startswith("Continuous over current")  # its class
    assert emcy_error_name(0x0123).startswith("unknown")
    assert sdo_abort_name(0x06020000) == "Object does not exist in the object dictionary"
    assert sdo_abort_name(0x12345678) == "unknown abort code"
