"""The DBC compiles into the documented layout table; bad DBCs are refused by name."""

from pathlib import Path

import pytest

from drivers.errors import FrameSetError
from drivers.frameset import DEFAULT_DBC_PATH, FrameKind, load_frame_set
from drivers.tables import DaqStatus, DriveStatus, NmtState, StopReason

#: name: (id, length, is_fd, struct format) -- the frame set at a glance
LAYOUTS = {
    "STOP": (0x010, 8, False, "<BBHBBBB"),
    "SPEED_REQUEST": (0x020, 8, False, "<BBBHBBB"),
    "SYNC": (0x080, 4, False, "<HBB"),
    **{f"ENCODER_J{j}": (0x180 + j, 8, False, "<ihBB") for j in range(1, 8)},
    "TORQUE_A": (0x191, 8, False, "<hhhBB"),
    "TORQUE_B": (0x192, 8, False, "<hhhBB"),
    "TORQUE_C": (0x193, 4, False, "<hBB"),
    "TORQUE_FD": (0x198, 16, True, "<hhhhhhhBB"),
    **{f"HEARTBEAT_J{j}": (0x700 + j, 3, False, "<BBB") for j in range(1, 8)},
    "PAYLOAD": (0x289, 12, True, "<HhhhHBB"),
    "HEARTBEAT_DAQ": (0x708, 3, False, "<BBB"),
    "HEARTBEAT_DAEMON": (0x77F, 3, False, "<BBB"),
}


def test_layout_table():
    fs = load_frame_set()
    got = {m.name: (m.frame_id, m.length, m.is_fd, m.struct.format) for m in fs.messages}
    assert got == LAYOUTS
    assert fs.n_joints == 7


def test_priority_order_stop_sync_sensors_heartbeats():
    fs = load_frame_set()
    stop, sync = fs.by_name("STOP").frame_id, fs.by_name("SYNC").frame_id
    sensors = [
        m.frame_id
        for m in fs.messages
        if m.kind in (FrameKind.ENCODER, FrameKind.TORQUE, FrameKind.TORQUE_FD)
    ]
    beats = [m.frame_id for m in fs.of_kind(FrameKind.HEARTBEAT)]
    assert stop < sync < min(sensors) and max(sensors) < min(beats)


def test_robot_controller_frames_sit_in_the_priority_plan():
    """SPEED_REQUEST right below STOP (a stop still wins, a slow-down is not held behind the
    cycle's traffic); PAYLOAD (10 Hz, not per cycle) below every sensor frame, so it never
    delays the observers' inputs, and above the supervised heartbeats only by one frame."""
    fs = load_frame_set()
    stop, sync = fs.by_name("STOP").frame_id, fs.by_name("SYNC").frame_id
    speed, payload = fs.by_name("SPEED_REQUEST").frame_id, fs.by_name("PAYLOAD").frame_id
    sensors = [
        m.frame_id
        for m in fs.messages
        if m.kind in (FrameKind.ENCODER, FrameKind.TORQUE, FrameKind.TORQUE_FD)
    ]
    beats = [m.frame_id for m in fs.of_kind(FrameKind.HEARTBEAT)]
    assert stop < speed < sync < min(sensors)
    assert max(sensors) < payload < min(beats)
    # CANopen TPDO2 of the robot controller as node 9, after the DAQ's node 8
    assert payload == 0x280 + 9 and fs.by_name("HEARTBEAT_DAQ").index == 8
    p = fs.by_name("PAYLOAD")
    assert [(v.name, v.scale) for v in p.values] == [
        ("mass_kg", 0.001),
        ("com_x_m", 0.0001),
        ("com_y_m", 0.0001),
        ("com_z_m", 0.0001),
    ]
    assert fs.by_name("SPEED_REQUEST").values[0].raw_max == 255


def test_speed_request_level_table_matches_the_dbc():
    from drivers.tables import SpeedRequestLevel

    choices = (
        load_frame_set()
        .database.get_message_by_name("SPEED_REQUEST")
        .get_signal_by_name("level")
        .choices
    )
    assert {int(k): str(v) for k, v in choices.items()} == {
        int(m): m.name for m in SpeedRequestLevel
    }


def test_default_is_cached_and_path_accepted():
    assert load_frame_set() is load_frame_set()
    assert DEFAULT_DBC_PATH.is_file()
    explicit = load_frame_set(str(DEFAULT_DBC_PATH))
    assert [m.name for m in explicit.messages] == [m.name for m in load_frame_set().messages]


def test_scaling_from_dbc():
    enc = load_frame_set().by_name("ENCODER_J1")
    pos, vel = enc.values
    assert (pos.name, pos.scale, pos.raw_min, pos.raw_max) == (
        "motor_position_rad",
        1e-6,
        -(2**31),
        2**31 - 1,
    )
    assert (vel.name, vel.scale, vel.raw_min, vel.raw_max) == (
        "motor_velocity_rad_s",
        0.02,
        -(2**15),
        2**15 - 1,
    )
    assert enc.status_signal == "drive_status" and enc.alive_max == 14
    assert load_frame_set().by_name("STOP").reserved_slots == (3,)


@pytest.mark.parametrize(
    ("table", "message", "signal"),
    [
        (StopReason, "STOP", "reason_code"),
        (DriveStatus, "ENCODER_J4", "drive_status"),
        (DaqStatus, "TORQUE_FD", "daq_status"),
        (NmtState, "HEARTBEAT_DAEMON", "state"),
    ],
)
def test_value_tables_match_dbc(table, message, signal):
    choices = (
        load_frame_set().database.get_message_by_name(message).get_signal_by_name(signal).choices
    )
    assert {int(k): str(v) for k, v in choices.items()} == {m.value: m.name for m in table}


def _mutated(tmp_path: Path, old: str, new: str) -> Path:
    text = DEFAULT_DBC_PATH.read_text()
    assert old in text
    path = tmp_path / "bad.dbc"
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize(
    ("old", "new", "error"),
    [
        (
            "SG_ motor_velocity_rad_s : 32|16@1-",
            "SG_ motor_velocity_rad_s : 33|15@1-",
            "ENCODER_J1.motor_velocity_rad_s",
        ),
        ("SG_ cycle : 0|16@1+", "SG_ cycle : 7|16@0+", "SYNC.cycle: big-endian"),
        (
            'SG_ crc8 : 24|8@1+ (1,0) [0|255] "" DRIVE_J1,DRIVE_J2,DRIVE_J3,DRIVE_J4,DRIVE_J5,'
            "DRIVE_J6,DRIVE_J7,DAQ",
            "",
            "SYNC: no crc8",
        ),
        ("BO_ 128 SYNC: 4 DAEMON", "BO_ 128 SYNCHRO: 4 DAEMON", "SYNCHRO: not a message"),
        ("SG_ reserved_nibble : 52|4@1+", "SG_ spare_nibble : 52|4@1+", "STOP: high trailer"),
        (
            'SG_ alive_counter : 48|4@1+ (1,0) [0|14] "" DAEMON\n SG_ drive_status',
            'SG_ alive_counter : 44|4@1+ (1,0) [0|14] "" DAEMON\n SG_ drive_status',
            "overlapping in message ENCODER_J1",
        ),  # cantools' own check comes first
        (
            'SG_ state : 0|8@1+ (1,0) [0|127] "" DAEMON',
            'SG_ state : 0|4@1+ (1,0) [0|15] "" DAEMON',
            "HEARTBEAT_J1.state: 4-bit signals only in the trailer",
        ),
    ],
)
def test_bad_layout_refused_naming_message_and_signal(tmp_path, old, new, error):
    with pytest.raises(FrameSetError, match=error):
        load_frame_set(_mutated(tmp_path, old, new))


def test_missing_file_refused(tmp_path):
    with pytest.raises(FrameSetError, match="cannot load DBC"):
        load_frame_set(tmp_path / "nope.dbc")
