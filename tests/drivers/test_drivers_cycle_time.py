"""The DBC states each cyclic frame's period (``GenMsgCycleTime``, ms) so CAN tools show it and
flag a frame that stops: the shipped files and the generator, read back by cantools."""

from __future__ import annotations

from pathlib import Path

import cantools
import pytest

from drivers.frameset_gen import (
    DAEMON_HEARTBEAT_MS,
    NODE_HEARTBEAT_MS,
    PAYLOAD_CYCLE_MS,
    generate_dbc,
)

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def _cycle_times(db: cantools.database.can.Database) -> dict[str, int | None]:
    return {m.name: m.cycle_time for m in db.messages}


def _expected(n: int, cycle_ms: int | None) -> dict[str, int | None]:
    cyc: dict[str, int | None] = {
        "STOP": None,
        "SPEED_REQUEST": None,
        "SYNC": cycle_ms,
        "TORQUE_FD": cycle_ms,
        "PAYLOAD": PAYLOAD_CYCLE_MS,
        "HEARTBEAT_DAQ": NODE_HEARTBEAT_MS,
        "HEARTBEAT_DAEMON": DAEMON_HEARTBEAT_MS,
    }
    for j in range(1, n + 1):
        cyc[f"ENCODER_J{j}"] = cycle_ms
        cyc[f"HEARTBEAT_J{j}"] = NODE_HEARTBEAT_MS
    for k in range((n + 2) // 3):
        cyc[f"TORQUE_{chr(ord('A') + k)}"] = cycle_ms
    return cyc


@pytest.mark.parametrize(("name", "n"), [("dcra7", 7), ("planar2", 2)])
def test_shipped_dbcs_carry_cycle_times(name, n):
    db = cantools.database.load_file(CONFIG_DIR / f"{name}.dbc")
    assert _cycle_times(db) == _expected(n, 1)  # both configs run at 1 kHz
    assert db.dbc.attribute_definitions["GenMsgCycleTime"].type_name == "INT"


class _J:
    torque_sensor_range_nm = 100.0
    gear_ratio = 100.0
    max_velocity_rad_s = 2.0
    position_min_rad = -3.0
    position_max_rad = 3.0


@pytest.mark.parametrize(("period_s", "cycle_ms"), [(0.001, 1), (0.004, 4), (0.00025, None)])
def test_generated_cycle_times_follow_the_period(period_s, cycle_ms):
    text = generate_dbc("arm", [_J()] * 10, cycle_period_s=period_s)
    db = cantools.database.load_string(text, database_format="dbc")
    # a 250 us period cannot be written in whole ms: left out rather than rounded to a lie
    assert _cycle_times(db) == _expected(10, cycle_ms)


def test_the_daemon_heartbeat_and_payload_periods_are_the_codes():
    from rtdaemon.cycle.loop import HEARTBEAT_PERIOD_S
    from sim_bus.node import HEARTBEAT_PERIOD_CYCLES, PAYLOAD_PERIOD_S

    assert DAEMON_HEARTBEAT_MS == round(HEARTBEAT_PERIOD_S * 1e3)
    assert PAYLOAD_CYCLE_MS == round(PAYLOAD_PERIOD_S * 1e3)
    assert NODE_HEARTBEAT_MS == HEARTBEAT_PERIOD_CYCLES  # the simulated nodes at 1 kHz
