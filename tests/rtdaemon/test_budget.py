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


def test_an_ethercat_config_gets_the_line_time_of_its_frames_not_a_can_budget():
    """check-config on an ethercat config printed a CAN FD budget (11 frames, 161 % of 1 ms)
    for a bus that carries one Ethernet frame a cycle. Hand-computed: the LRW of the whole
    image (outputs + inputs) in one frame, 38 bytes of Ethernet around 2 + 12 + data, 80 ns a
    byte, plus the assumed forwarding of every subdevice."""
    from rtdaemon.fieldbus.budget import (
        ASSUMED_FORWARD_DELAY_S,
        EthercatBudget,
        ethercat_frame_s,
    )
    from rtdaemon.fieldbus.ethercat import image_dtypes

    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7-ethercat.yaml")
    b = bus_budget(cfg)
    assert isinstance(b, EthercatBudget)
    out_dt, in_dt = image_dtypes(7)
    image = out_dt.itemsize + in_dt.itemsize
    lrw = b.frames[0]
    assert lrw.data_bytes == image
    assert abs(lrw.round_trip_s - ((38 + 14 + image) * 80e-9 + 8 * ASSUMED_FORWARD_DELAY_S)) < 1e-12
    assert b.sensor_s == lrw.round_trip_s
    # a 1-byte datagram is padded to the 46-byte minimum payload: 84 bytes on the line
    assert abs(ethercat_frame_s(1) - 84 * 80e-9) < 1e-12
    assert b.fits and 4000 in b.rates_fit_hz  # the paper's 250 us cycle fits the line
    text = b.describe()
    assert "EtherCAT line: 8 subdevices" in text and "CAN" not in text
    # 8 kHz: 75 % of 125 us is 93.75 us, more than the cycle's worst case; 50 us is not
    assert 8000 in b.rates_fit_hz and b.total_s > 0.75 * 50e-6
    assert not dataclasses.replace(b, period_s=50e-6, deadline_s=30e-6).fits


def test_a_large_ethercat_image_is_split_into_full_frames(monkeypatch):
    import numpy as np

    import rtdaemon.fieldbus.ethercat as ecat
    from rtdaemon.fieldbus.budget import ETHERNET_MAX_DATA_BYTES, ethercat_bus_budget

    # an image of 3000 bytes (a long line with big PDOs): three LRW frames
    big = (np.dtype([("o", "u1", (1000,))]), np.dtype([("i", "u1", (2000,))]))
    monkeypatch.setattr(ecat, "image_dtypes", lambda n: big)
    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7-ethercat.yaml")
    b = ethercat_bus_budget(cfg)
    assert [f.name for f in b.frames][:3] == [f"LRW process data (frame {k})" for k in (1, 2, 3)]
    image = b.image_out_bytes + b.image_in_bytes
    assert sum(f.data_bytes for f in b.frames if f.name.startswith("LRW")) == image
    assert all(f.data_bytes <= ETHERNET_MAX_DATA_BYTES for f in b.frames)
