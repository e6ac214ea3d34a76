"""check-config's bus budget of the cia402 cycle (rtdaemon.fieldbus.budget.cia402_bus_budget)."""

from __future__ import annotations

import dataclasses

from drivers import frame_bits_worst_case
from rtdaemon.config import replace
from rtdaemon.fieldbus.budget import MAX_BUS_LOAD, bus_budget


def _on_can0(cfg, period_s):
    bus = dataclasses.replace(cfg.bus, interface="socketcan", channel="can0")
    return replace(cfg, bus=bus, cycle=dataclasses.replace(cfg.cycle, period_s=period_s))


def _srdo(cfg, on):
    return replace(cfg, cia402=dataclasses.replace(cfg.cia402, srdo=on))


def test_the_cia402_cycle_is_budgeted_frame_by_frame(cfg):
    b = bus_budget(_srdo(cfg, False))
    names = [f.name for f in b.frames]
    assert names[0] == "SYNC" and b.frames[0].dlc_bytes == 0
    by = {f.name: f for f in b.frames}
    assert by["TPDO1 drives (sensor)"].dlc_bytes == 8 and by["TPDO1 drives (sensor)"].per_cycle == 7
    assert by["TPDO2 drives (sensor)"].dlc_bytes == 4
    assert [by["TPDO1 DAQ (sensor)"].dlc_bytes, by["TPDO2 DAQ (sensor)"].dlc_bytes] == [8, 7]
    assert by["RPDO1 quick stop"].per_cycle == 7
    # the total is the sum of the frames' worst-case bits at 1 Mbit/s
    bits = sum(frame_bits_worst_case(f.dlc_bytes, fd=False)[0] * f.per_cycle for f in b.frames)
    assert abs(b.total_s - bits / 1e6) < 1e-9


def test_which_rates_fit_classical_can_at_1_mbit(cfg):
    b = bus_budget(cfg)
    assert b.rates_fit_hz == (250, 200, 100)
    assert "cycle rates that fit at this bitrate" in b.describe()
    on_can0 = bus_budget(_on_can0(cfg, 0.001))
    assert on_can0.applies and not on_can0.fits  # `rtdaemon run` refuses it on a real bus
    slow = bus_budget(_on_can0(cfg, 0.0025))  # 400 Hz: over the load bound
    assert not slow.fits and slow.load > MAX_BUS_LOAD


def test_srdo_pairs_are_budgeted_too(cfg):
    plain, safe = bus_budget(_srdo(cfg, False)), bus_budget(_srdo(cfg, True))
    names = {f.name for f in safe.frames}
    assert {"SRDO1 DAQ pair (sensor)", "SRDO2 DAQ pair (sensor)", "SRDO stop pair"} <= names
    assert safe.total_s > plain.total_s and safe.sensor_s > plain.sensor_s
    assert safe.rates_fit_hz == (250, 200, 100)  # the inverted frames still fit 250 Hz
