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

__all__ = [
    "MAX_BUS_LOAD",
    "ASSUMED_BITRATE",
    "BusBudget",
    "EthercatBudget",
    "bus_budget",
    "cia402_bus_budget",
    "ethercat_bus_budget",
]

#: the share of a period the whole cycle's traffic may use
MAX_BUS_LOAD = 0.75
#: the nominal bitrate budgeted when the config names none (``bus.bitrate: null``)
ASSUMED_BITRATE = 1_000_000

_SENSOR_PREFIXES = ("SYNC", "ENCODER", "TORQUE")


class _CycleTime:
    """What a budget of either bus judges: the cycle's traffic (``total_s``) against
    :data:`MAX_BUS_LOAD` of the period, the sensor part (``sensor_s``) against the deadline."""

    period_s: float
    total_s: float
    sensor_s: float
    deadline_s: float

    @property
    def load(self) -> float:
        return self.total_s / self.period_s

    @property
    def fits(self) -> bool:
        return self.total_s <= MAX_BUS_LOAD * self.period_s and self.sensor_s <= self.deadline_s


@dataclass(frozen=True)
class BusBudget(_CycleTime):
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


def bus_budget(cfg: Config, heartbeat_period_s: float = 0.010) -> BusBudget | EthercatBudget:
    """The budget of the config's profile: CAN frames (native, cia402) or EtherCAT frames."""
    if cfg.bus.profile == "cia402":
        return cia402_bus_budget(cfg, heartbeat_period_s)
    if cfg.bus.profile == "ethercat":
        return ethercat_bus_budget(cfg)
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
    STOP is while STOPPED; with SRDOs the stop SRDO pair too) and the release RPDO2 all drives
    consume (1 byte), the daemon's heartbeat and every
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
    # the release RPDO2 (0x2101, one COB-ID every drive consumes): in every STOP that asks one
    frames.append(FrameLoad(1, False, 1.0, "RPDO2 release"))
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


# --------------------------------------------------------------------------- EtherCAT

#: EtherCAT runs on 100BASE-TX: 10 ns a bit on the wire
ETHERCAT_BIT_S = 1e-8
#: bytes of an Ethernet frame around its EtherCAT datagrams: preamble and SFD 8, header 14,
#: FCS 4, inter-frame gap 12 (the gap counts: it is line time no other frame can use)
ETHERNET_OVERHEAD_BYTES = 8 + 14 + 4 + 12
#: the EtherCAT frame header (length, type) before the first datagram
ECAT_HEADER_BYTES = 2
#: a datagram's header (10) and working counter (2) around its data
DATAGRAM_OVERHEAD_BYTES = 12
#: the smallest Ethernet payload (a shorter frame is padded to it)
ETHERNET_MIN_PAYLOAD_BYTES = 46
#: the most datagram data one frame carries (1500-byte payload less the headers)
ETHERNET_MAX_DATA_BYTES = 1500 - ECAT_HEADER_BYTES - DATAGRAM_OVERHEAD_BYTES
#: assumed: a subdevice's processing and forwarding delay, out and back, per frame. ESCs
#: forward on the fly (well under a microsecond a port pair); 1 us is a conservative round
#: figure, since the config cannot know the line's cables and PHYs (SOEM's distributed-clock
#: set-up measures the real propagation delay on a line)
ASSUMED_FORWARD_DELAY_S = 1e-6
#: assumed: the mailbox size (SyncManager 0/1 length) of every subdevice, 128 bytes, the
#: common default (the simulated line's too); the real one is read from each SII at start-up
ASSUMED_MAILBOX_BYTES = 128


def ethercat_frame_s(data_bytes: int) -> float:
    """Line time of one frame with one datagram of ``data_bytes``."""
    payload = max(
        ECAT_HEADER_BYTES + DATAGRAM_OVERHEAD_BYTES + data_bytes, ETHERNET_MIN_PAYLOAD_BYTES
    )
    return (ETHERNET_OVERHEAD_BYTES + payload) * 8 * ETHERCAT_BIT_S


@dataclass(frozen=True)
class EthercatFrame:
    name: str
    data_bytes: int
    round_trip_s: float


@dataclass(frozen=True)
class EthercatBudget(_CycleTime):
    """One ethercat cycle on the line (rtdaemon.fieldbus.ethercat): every frame the master
    sends and waits for, in order, each a round trip through all subdevices."""

    period_s: float
    subdevices: int
    image_out_bytes: int
    image_in_bytes: int
    frames: tuple[EthercatFrame, ...]
    total_s: float
    sensor_s: float
    deadline_s: float
    rates_fit_hz: tuple[int, ...]
    #: the line's figures hold on any NIC (100BASE-TX is the standard's only rate), so the
    #: check always applies; on a veth they are what the real line would need
    applies: bool = True

    def describe(self) -> str:
        lines = [
            f"EtherCAT line: {self.subdevices} subdevices at 100 Mbit/s; process image "
            f"{self.image_out_bytes} bytes out, {self.image_in_bytes} bytes in (one LRW)",
        ]
        for f in self.frames:
            lines.append(f"  {f.name}: {f.data_bytes} data bytes, {f.round_trip_s * 1e6:.1f} us")
        lines += [
            f"worst-case line time of one cycle: {self.total_s * 1e6:.1f} us of "
            f"{self.period_s * 1e6:.0f} us ({100 * self.load:.1f} %, limit "
            f"{100 * MAX_BUS_LOAD:.0f} %)",
            f"process data round trip: {self.sensor_s * 1e6:.1f} us, collection deadline "
            f"{self.deadline_s * 1e6:.0f} us",
            f"assumed: {ASSUMED_FORWARD_DELAY_S * 1e6:g} us forwarding per subdevice, "
            f"{ASSUMED_MAILBOX_BYTES}-byte mailboxes (the line's own are read at start-up)",
        ]
        fit = ", ".join(f"{r:g} Hz" for r in self.rates_fit_hz) or "none of them"
        tried = ", ".join(f"{r:g}" for r in ETHERCAT_CANDIDATE_RATES_HZ)
        lines.append(f"cycle rates that fit the line (of {tried} Hz): {fit}")
        lines.append(
            "fits" if self.fits else "DOES NOT FIT: lengthen the period or shrink the image"
        )
        return "\n".join(lines)


#: the cycle rates :func:`ethercat_bus_budget` tries (the paper's arm runs 4 kHz)
ETHERCAT_CANDIDATE_RATES_HZ = (8000, 4000, 2000, 1000, 500)


def ethercat_bus_budget(cfg: Config) -> EthercatBudget:
    """The line time of one ethercat cycle: the process data exchange (one LRW of the whole
    image, split into frames of at most a full Ethernet payload), then the mailbox poll of
    one subdevice a cycle, round robin (an FPRD of its SyncManager 1 status, and in the
    worst case an FPRD of the full mailbox: an emergency waiting). The frames go one after
    the other: the master waits for each."""
    from rtdaemon.fieldbus.ethercat import image_dtypes

    n = cfg.n_joints
    subdevices = n + 1  # n drives and the DAQ
    out_dt, in_dt = image_dtypes(n)
    image = out_dt.itemsize + in_dt.itemsize
    line_delay = subdevices * ASSUMED_FORWARD_DELAY_S
    frames: list[EthercatFrame] = []
    left, part = image, 1
    while left > 0:
        chunk = min(left, ETHERNET_MAX_DATA_BYTES)
        name = "LRW process data" + (f" (frame {part})" if image > ETHERNET_MAX_DATA_BYTES else "")
        frames.append(EthercatFrame(name, chunk, ethercat_frame_s(chunk) + line_delay))
        left -= chunk
        part += 1
    sensor = sum(f.round_trip_s for f in frames)
    frames.append(EthercatFrame("FPRD mailbox status", 1, ethercat_frame_s(1) + line_delay))
    frames.append(
        EthercatFrame(
            "FPRD mailbox (worst case)",
            ASSUMED_MAILBOX_BYTES,
            ethercat_frame_s(ASSUMED_MAILBOX_BYTES) + line_delay,
        )
    )
    total = sum(f.round_trip_s for f in frames)
    frac = cfg.cycle.collect_deadline_fraction
    fit = tuple(
        r for r in ETHERCAT_CANDIDATE_RATES_HZ if total <= MAX_BUS_LOAD / r and sensor <= frac / r
    )
    period = cfg.cycle.period_s
    return EthercatBudget(
        period,
        subdevices,
        out_dt.itemsize,
        in_dt.itemsize,
        tuple(frames),
        total,
        sensor,
        frac * period,
        fit,
    )
