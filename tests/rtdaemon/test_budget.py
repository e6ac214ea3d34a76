"""The bus budget of check-config: a bus without a configured bitrate is described, not a crash."""

from __future__ import annotations

import dataclasses

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config, replace
from rtdaemon.fieldbus.budget import ASSUMED_BITRATE, bus_budget


def test_no_bitrate_is_budgeted_at_the_assumed_rate_and_says_so():
    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
    # `bus.bitrate: null` is valid ("none on virtual/vcan"); the describe() of such a budget
    # divided None by 1e6 (found by mypy)
    none = replace(cfg, bus=dataclasses.replace(cfg.bus, bitrate=None))
    given = replace(cfg, bus=dataclasses.replace(cfg.bus, bitrate=ASSUMED_BITRATE))
    b_none, b_given = bus_budget(none), bus_budget(given)
    assert b_none.total_s == b_given.total_s and b_none.sensor_s == b_given.sensor_s
    text = b_none.describe()
    assert f"{ASSUMED_BITRATE / 1e6:g} Mbit/s (assumed: the config names no bitrate)" in text
    assert "assumed" not in b_given.describe()
