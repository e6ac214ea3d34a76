"""Worst-case bus time against published numbers."""

import pytest

from drivers.bustime import (
    cycle_bus_time_s,
    cycle_frames,
    fd_padded_length,
    frame_bits_worst_case,
)


@pytest.mark.parametrize(
    ("n", "bits"),
    [
        # Davis et al. 2007, 11-bit ids: 47 + 8n + floor((34 + 8n - 1) / 4)
        (0, 55),
        (1, 65),
        (2, 75),
        (4, 95),
        (8, 135),
    ],
)
def test_classical_standard_id(n, bits):
    assert frame_bits_worst_case(n, fd=False) == (bits, 0)


def test_classical_extended_id_8_bytes_is_160_bits():
    assert frame_bits_worst_case(8, fd=False, extended_id=True) == (160, 0)


def test_8_bytes_at_1_mbit_is_135_us():
    assert cycle_bus_time_s([(8, False)], 1_000_000) == pytest.approx(135e-6)


def test_fd_split_and_crc_switch():
    nominal, data = frame_bits_worst_case(8, fd=True)
    # 17 arbitration bits + 4 stuff + 13 end; data: 5 + 64 + 17 stuff + 4 SC + 17 CRC + 6 FSB
    assert (nominal, data) == (34, 113)
    assert frame_bits_worst_case(16, fd=True)[1] - frame_bits_worst_case(12, fd=True)[1] == 32 + 8
    # above 16 bytes CRC-21 with 7 fixed stuff bits
    assert frame_bits_worst_case(20, fd=True)[1] - frame_bits_worst_case(16, fd=True)[1] == (
        32 + 8 + 4 + 1
    )


def test_fd_64_bytes_against_published_673():
    # Published max of the data phase of a 64-byte frame without the ISO stuff count:
    # 673 bits = ESI, DLC, 512 data + 128 stuff, CRC-21 + 6 fixed stuff, CRC delimiter.
    # ISO 11898-1:2015 adds the 4-bit stuff count and one more fixed stuff bit (7), and we
    # count the CRC delimiter at the nominal rate and one dynamic stuff bit carried over from
    # the arbitration phase: 673 + 4 + 1 - 1 + 1 = 678.
    assert frame_bits_worst_case(64, fd=True)[1] == 678


def test_fd_without_brs_all_nominal():
    nominal, data = frame_bits_worst_case(8, fd=True, brs=False)
    assert (nominal, data) == (147, 0)


def test_padding_and_limits():
    assert fd_padded_length(13) == 16
    assert frame_bits_worst_case(13, fd=True) == frame_bits_worst_case(16, fd=True)
    with pytest.raises(ValueError):
        frame_bits_worst_case(9, fd=False)
    with pytest.raises(ValueError):
        fd_padded_length(65)


def test_cycle_budget_classical_does_not_fit_1_ms_fd_does():
    classical = cycle_frames(7, fd=False, cycle_period_s=1e-3, heartbeat_period_s=0.1)
    names = [f.name for f in classical]
    assert names[:1] == ["SYNC"] and "STOP" in names and "TORQUE_C" in names
    assert sum(1 for f in classical if f.per_cycle == 1.0) == 1 + 7 + 3 + 1
    # SPEED_REQUEST at its rate limit; no PAYLOAD (12 bytes: FD only)
    assert [f.per_cycle for f in classical if f.name == "SPEED_REQUEST"] == [0.1]
    assert "PAYLOAD" not in names
    t_classical = cycle_bus_time_s(classical, 1_000_000)
    # ~8 eight-byte frames per ms: docs/decisions.md, "CAN FD for the 7-joint arm at 1 kHz"
    assert t_classical > 1e-3
    fd = cycle_frames(7, fd=True, cycle_period_s=1e-3, heartbeat_period_s=0.1)
    assert "TORQUE_FD" in [f.name for f in fd] and all(f.is_fd for f in fd)
    assert cycle_bus_time_s(fd, 1_000_000, 5_000_000) < 0.6e-3


def test_heartbeats_amortised_or_peak():
    avg = cycle_frames(7, fd=False, cycle_period_s=1e-3, heartbeat_period_s=0.1)
    peak = cycle_frames(7, fd=False, cycle_period_s=1e-3, heartbeat_period_s=1e-3)
    beats = [f for f in avg if f.name.startswith("HEARTBEAT")]
    assert len(beats) == 9 and all(f.per_cycle == pytest.approx(0.01) for f in beats)
    extra = cycle_bus_time_s(peak, 1_000_000) - cycle_bus_time_s(avg, 1_000_000)
    # a 3-byte classical frame: 47 + 24 + floor(57 / 4) = 85 bits
    assert extra == pytest.approx(9 * 0.99 * 85e-6)


def test_payload_is_amortised_at_10_hz_on_fd():
    fd = cycle_frames(7, fd=True, cycle_period_s=1e-3, heartbeat_period_s=0.1)
    (payload,) = [f for f in fd if f.name == "PAYLOAD"]
    assert (payload.dlc_bytes, payload.is_fd, payload.per_cycle) == (12, True, pytest.approx(0.01))
    slow = cycle_frames(
        7, fd=True, cycle_period_s=1e-3, heartbeat_period_s=0.1, payload_period_s=1e-3
    )
    extra = cycle_bus_time_s(slow, 1_000_000, 5_000_000) - cycle_bus_time_s(
        fd, 1_000_000, 5_000_000
    )
    nominal, data = frame_bits_worst_case(12, fd=True)
    assert extra == pytest.approx(0.99 * (nominal / 1e6 + data / 5e6))
