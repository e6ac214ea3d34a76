"""Does one cycle's traffic fit the bus? Worst-case bus time against the period.

Classical CAN at 1 Mbit/s carries only about 8 eight-byte frames per millisecond, so this is not
a formality: on the DCRA's 7 joints, 7 encoder frames, 3 torque frames, SYNC, STOP and the
amortized heartbeats take up to 1.6 ms with worst-case bit stuffing, more than a 1 ms cycle. The
frames and their lengths are the config's frame set (``bus.dbc``). The check uses the worst case
(:mod:`drivers.bustime`), and wants

* the frames that must arrive before the collection deadline (SYNC + sensor frames) to fit in
  ``collect_deadline_fraction`` of the period, and
* all frames of a cycle to fit in :data:`MAX_BUS_LOAD` of the period, leaving room for
  retransmissions after an error frame and for other traffic.

On ``virtual`` and ``udp_multicast`` there is no bitrate (and on ``vcan`` none either): the
check reports what the configured bitrate would need on a real bus, and says it cannot apply.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers import FrameLoad, cycle_bus_time_s, cycle_frames
from rtdaemon.config import Config, frame_codec

__all__ = ["MAX_BUS_LOAD", "ASSUMED_BITRATE", "BusBudget", "bus_budget", "cia402_bus_budget"]

#: the share of a period the whole cycle's traffic may use
MAX_BUS_LOAD = 0.75
#: the nominal bitrate budgeted when the config names none (``bus.bitrate: null``)
ASSUMED_BITRATE = 1_000_000

_SENSOR_PREFIXES = ("SYNC", "ENCODER", "TORQUE")


@dataclass(frozen=True)
class BusBudget:
    period_s: float
    bitrate: int | None
    data_bitrate: int | None
    fd: bool
    frames: tuple[FrameLoad, ...]
    total_s: float
    sensor_s: float
    deadline_s: float
    applies: bool  # False on buses without a bitrate
    interface: str
    #: cycle rates (Hz) whose traffic fits this bitrate, from :data:`CANDIDATE_RATES_HZ`
    #: (None: not computed)
    rates_fit_hz: tuple[int, ...] | None = None

    @property
    def load(self) -> float:
        return self.total_s / self.period_s

    @property
    def fits(self) -> bool:
        return self.total_s <= MAX_BUS_LOAD * self.period_s and self.sensor_s <= self.deadline_s

    def describe(self) -> str:
        nominal = (
            f"{self.bitrate / 1e6:g} Mbit/s"
            if self.bitrate
            else f"{ASSUMED_BITRATE / 1e6:g} Mbit/s (assumed: the config names no bitrate)"
        )
        rate = nominal + (
            f" / {self.data_bitrate / 1e6:g} Mbit/s data" if self.fd and self.data_bitrate else ""
        )
        per_cycle = sum(f.per_cycle for f in self.frames)
        lines = [
            f"frame set: {'CAN FD' if self.fd else 'classical CAN'} at {rate}, "
            f"{per_cycle:.1f} frames per cycle (heartbeats amortized)",
            f"worst-case bus time of one cycle: {self.total_s * 1e6:.0f} us of "
            f"{self.period_s * 1e6:.0f} us ({100 * self.load:.0f} %, limit "
            f"{100 * MAX_BUS_LOAD:.0f} %)",
            f"SYNC + sensor frames: {self.sensor_s * 1e6:.0f} us, collection deadline "
            f"{self.deadline_s * 1e6:.0f} us",
        ]
        if self.rates_fit_hz is not None:
            fit = ", ".join(f"{r:g} Hz" for r in self.rates_fit_hz) or "none of them"
            tried = ", ".join(f"{r:g}" for r in CANDIDATE_RATES_HZ)
            lines.append(f"cycle rates that fit at this bitrate (of {tried} Hz): {fit}")
        if not self.applies:
            lines.append(
                f"interface {self.interface!r} has no bitrate: the figures are what "
                "the configured bitrate needs on a real bus; the check does not apply"
            )
        else:
            lines.append(
                "fits"
                if self.fits
                else "DOES NOT FIT: lower the rate, use CAN FD, or lengthen the period"
            )
        return "\n".join(lines)


def bus_budget(cfg: Config, heartbeat_period_s: float = 0.010) -> BusBudget:
    if cfg.bus.profile == "cia402":
        return cia402_bus_budget(cfg, heartbeat_period_s)
    b = cfg.bus
    period = cfg.cycle.period_s
    frames = cycle_frames(
        cfg.n_joints,
        fd=b.fd,
        cycle_period_s=period,
        heartbeat_period_s=heartbeat_period_s,
        frame_set=frame_codec(cfg).frame_set,
    )
    bitrate = b.bitrate or ASSUMED_BITRATE
    data_bitrate = b.data_bitrate if b.fd else None
    rows = [(f.dlc_bytes, f.is_fd, f.per_cycle) for f in frames]
    total = cycle_bus_time_s(rows, bitrate, data_bitrate)
    sensor = cycle_bus_time_s(
        [
            (f.dlc_bytes, f.is_fd, f.per_cycle)
            for f in frames
            if f.name.startswith(_SENSOR_PREFIXES)
        ],
        bitrate,
        data_bitrate,
    )
    applies = b.interface == "socketcan" and not b.channel.startswith("vcan")
    return BusBudget(
        period,
        b.bitrate,
        data_bitrate,
        b.fd,
        tuple(frames),
        total,
        sensor,
        cfg.cycle.collect_deadline_fraction * period,
        applies,
        b.interface,
    )


#: the cycle rates :func:`cia402_bus_budget` tries (the common ones of CANopen masters)
CANDIDATE_RATES_HZ = (1000, 500, 400, 250, 200, 100)


def cia402_frames(cfg: Config, period_s: float, heartbeat_period_s: float) -> list[FrameLoad]:
    """One cycle of the cia402 profile (rtdaemon.fieldbus.cia402), classical CAN: SYNC (0 or 1
    byte), per drive the position TPDO (8 bytes) and the status TPDO (4), the DAQ's TPDOs
    (8 bytes per four joints, the last with the status byte; with ``cia402.srdo`` SRDO pairs,
    twice the frames), the quick-stop RPDO to every drive (2 bytes: counted every cycle, as the
    STOP is while STOPPED; with SRDOs the stop SRDO pair too), the daemon's heartbeat and every
    node's (1 byte each, amortized over their periods)."""
    from rtdaemon.fieldbus.cia402 import DRIVE_TPDOS, daq_tpdos

    c = cfg.cia402
    n = cfg.n_joints
    sizes = {0x6064: 4, 0x606C: 4, 0x6041: 2, 0x6077: 2, 0x2000: 2, 0x2001: 1}
    frames = [FrameLoad(1 if c.sync_counter_overflow else 0, False, 1.0, "SYNC")]
    for k, objs in enumerate(DRIVE_TPDOS):
        length = sum(sizes[int(i)] for i, _ in objs)
        frames.append(FrameLoad(length, False, float(n), f"TPDO{k + 1} drives (sensor)"))
    for k, objs in enumerate(daq_tpdos(n)):
        length = sum(sizes[int(i)] for i, _ in objs)
        if c.srdo:  # CANopen Safety: the frame and its inverse
            frames.append(FrameLoad(length, False, 2.0, f"SRDO{k + 1} DAQ pair (sensor)"))
        else:
            frames.append(FrameLoad(length, False, 1.0, f"TPDO{k + 1} DAQ (sensor)"))
    frames.append(FrameLoad(2, False, float(n), "RPDO1 quick stop"))
    if c.srdo:  # the stop SRDO pair: every cycle while STOPPED (its refresh is rarer)
        frames.append(FrameLoad(2, False, 2.0, "SRDO stop pair"))
    frames.append(FrameLoad(1, False, period_s / heartbeat_period_s, "HEARTBEAT daemon"))
    frames.append(FrameLoad(1, False, (n + 1) * period_s / (c.heartbeat_ms * 1e-3), "HEARTBEAT"))
    return frames


def cia402_bus_budget(cfg: Config, heartbeat_period_s: float = 0.010) -> BusBudget:
    """The worst-case bus time of one cia402 cycle, and which :data:`CANDIDATE_RATES_HZ` fit."""
    b = cfg.bus
    period = cfg.cycle.period_s
    bitrate = b.bitrate or ASSUMED_BITRATE

    def times(p: float) -> tuple[list[FrameLoad], float, float]:
        frames = cia402_frames(cfg, p, heartbeat_period_s)
        rows = [(f.dlc_bytes, f.is_fd, f.per_cycle) for f in frames]
        total = cycle_bus_time_s(rows, bitrate, None)
        sensor = cycle_bus_time_s(
            [
                r
                for f, r in zip(frames, rows, strict=True)
                if f.name.startswith(("SYNC", "TPDO")) or "(sensor)" in f.name
            ],
            bitrate,
            None,
        )
        return frames, total, sensor

    frac = cfg.cycle.collect_deadline_fraction
    fit = []
    for rate in CANDIDATE_RATES_HZ:
        p = 1.0 / rate
        _, total, sensor = times(p)
        if total <= MAX_BUS_LOAD * p and sensor <= frac * p:
            fit.append(rate)
    frames, total, sensor = times(period)
    applies = b.interface == "socketcan" and not b.channel.startswith("vcan")
    return BusBudget(
        period,
        b.bitrate,
        None,
        False,
        tuple(frames),
        total,
        sensor,
        frac * period,
        applies,
        b.interface,
        tuple(fit),
    )
