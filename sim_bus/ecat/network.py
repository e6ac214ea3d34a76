"""The simulated EtherCAT line: 7 CiA 402 drives and a strain-gauge DAQ over the simulated arm.

:class:`Line` passes each received frame through its subdevices (:class:`~sim_bus.ecat.esc.Esc`)
in order, as the frame travels a real line, with the addressing and working-counter rules of
ETG.1000.4:

* auto-increment (APRD/APWR/APRW, ARMW): every subdevice increments ``adp``; the one that sees
  0 is addressed; ARMW: the addressed one reads, every other one writes;
* configured address (FPRD/FPWR/FPRW, FRMW): the station address 0x0010 (or the alias 0x0012
  when DL control enables it);
* broadcast (BRD/BWR/BRW): every subdevice, reads ORed; ``adp`` incremented by each;
* logical (LRD/LWR/LRW): through each subdevice's FMMUs;
* WKC: +1 per subdevice that read or wrote, +3 for a read-write (APRW/FPRW/BRW); LRW +1 for
  inputs read, +2 for outputs written.

A process-data frame (a logical datagram that reached the subdevices in OP) is one cycle of the
robot (:class:`Robot`): the drives take their controlword (CiA 402 state machine, quick stop
option 0x605A; the stop category it asks, ``drivers.cia402.STOP_CATEGORY_CONTROLWORD``:
disable voltage 0, quick stop 1, halt 2) and their clamp release byte (manufacturer object
0x2101, RxPDO 0x1601: back off or float, begun by the arm once it holds, asked by a drive
stopped and still powered, over the distance and time in 0x2102 / 0x2103), both performed
by :meth:`sim_bus.node.SimNode.stop_reaction` /
:meth:`~sim_bus.node.SimNode.ask_release`, the CAN drives' own; the arm behind them
(:class:`sim_bus.node.SimNode` without a bus: the same
flexible-joint plant, controller, contacts, sensors and ground truth as on CAN) is sampled and
advanced one period, and every subdevice's inputs are latched for the next frame (a subdevice
answers a frame with the inputs it latched before it, as an ESC does; the daemon sees cycle
k-1's sample in cycle k). The arm holds (plant time does not run) until every drive is in
Operation Enabled, as a robot does with its brakes closed.

Fault injection (:class:`Faults`, ``--fault`` of :func:`main`) for the daemon's fault matrix,
counted in process-data cycles since the first one: ``wkc@N:s`` (subdevice s ignores the
logical datagrams of cycle N: a wrong WKC), ``safeop@N:s`` (subdevice s drops to SAFE-OP with
AL status code 0x001B, SM watchdog), ``lose@N`` (frame N is not answered), ``emcy@N:s`` (drive
s sends EMCY 0x7305 and goes to Fault), ``noquickstop`` (the drives ignore quick stop).

:func:`serve` answers frames on a raw ``AF_PACKET`` socket bound to the simulator's end of the
veth pair until SIGTERM/SIGINT.
"""

from __future__ import annotations

import math
import select
import signal
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers import DaqStatus
from drivers.cia402 import (
    BACK_OFF_DISTANCE_OBJECT,
    CLAMP_RELEASE_OBJECT,
    RELEASE_TIME_OBJECT,
    STATUSWORD_OF_STATE,
    Command,
    Controlword,
    DriveState,
    HaltOption,
    QuickStopOption,
    decode_command,
)
from drivers.tables import StopRelease
from sim_bus.ecat.datagram import ETH_HEADER_SIZE, ETHERTYPE, HEADER, WKC, Cmd, DatagramError, walk
from sim_bus.ecat.esc import (
    AL_SM_WATCHDOG,
    AlState,
    Esc,
    Identity,
    ObjectDictionary,
    build_sii,
)

__all__ = ["DAQ_PRODUCT", "DRIVE_PRODUCT", "Faults", "Line", "Robot", "VENDOR_ID", "serve"]

#: the simulated subdevices' identity (a vendor id of this project's own; no ETG member id)
VENDOR_ID = 0x00000E7C
DRIVE_PRODUCT = 0x00402007
DAQ_PRODUCT = 0x0000DA07
REVISION = 0x00010000

#: CiA 402 device type (0x1000): servo drive
DEVICE_TYPE_SERVO = 0x00020192
#: the DAQ's objects: 0x6000:1..n joint torque (mN m, INTEGER32), 0x6010:0 status
DAQ_TORQUE = 0x6000
DAQ_STATUS = 0x6010
DAQ_OK, DAQ_OVERRANGE = int(DaqStatus.OK), int(DaqStatus.OVERRANGE)
EMCY_FAULT_CODE = 0x7305  # incremental sensor 1 fault
#: SM watchdog of the process data (the ESC's default 100 ms): no process data this long in OP
#: and the subdevices drop to SAFE-OP with AL status code 0x001B
WATCHDOG_S = 0.1

_ADDRESSED = {Cmd.APRD, Cmd.APWR, Cmd.APRW, Cmd.ARMW}
_CONFIGURED = {Cmd.FPRD, Cmd.FPWR, Cmd.FPRW, Cmd.FRMW}
_BROADCAST = {Cmd.BRD, Cmd.BWR, Cmd.BRW}
_LOGICAL = {Cmd.LRD, Cmd.LWR, Cmd.LRW}


@dataclass
class Faults:
    """Injected faults, by process-data cycle (see the module docstring)."""

    wkc: dict[int, int] = field(default_factory=dict)
    safeop: dict[int, int] = field(default_factory=dict)
    lose: set[int] = field(default_factory=set)
    emcy: dict[int, int] = field(default_factory=dict)
    no_quick_stop: bool = False

    @classmethod
    def parse(cls, specs: list[str]) -> Faults:
        """From ``KIND@CYCLE[:SUBDEVICE]`` strings (subdevices 1-based)."""
        f = cls()
        for spec in specs:
            if spec == "noquickstop":
                f.no_quick_stop = True
                continue
            try:
                kind, rest = spec.split("@", 1)
                cyc_s, _, sub_s = rest.partition(":")
                cyc, sub = int(cyc_s), int(sub_s or "1")
            except ValueError:
                raise ValueError(f"fault {spec!r}: KIND@CYCLE[:SUBDEVICE]") from None
            if kind == "wkc":
                f.wkc[cyc] = sub
            elif kind == "safeop":
                f.safeop[cyc] = sub
            elif kind == "lose":
                f.lose.add(cyc)
            elif kind == "emcy":
                f.emcy[cyc] = sub
            else:
                raise ValueError(f"fault {spec!r}: unknown kind {kind!r}")
        return f


def drive_od(ident: Identity, counts_per_rev: int, rated_torque_mnm: int) -> ObjectDictionary:
    """A CiA 402 servo drive's object dictionary (the objects the daemon maps and reads)."""
    od = ObjectDictionary()
    od.add(0x1000, 0, "I", DEVICE_TYPE_SERVO)
    od.add(0x1001, 0, "B", 0)
    od.add(0x1008, 0, "s", ident.name.encode("ascii"))
    od.add_array(0x1018, "I", [ident.vendor_id, ident.product_code, ident.revision, ident.serial])
    od.add_array(0x1600, "I", [0x60400010], writable=True, capacity=8)
    # the clamp release's RxPDO: not in the default assignment (0x1C12), the daemon assigns it
    od.add_array(0x1601, "I", [(CLAMP_RELEASE_OBJECT << 16) | 0x08], writable=True, capacity=8)
    od.add_array(
        0x1A00, "I", [0x60410010, 0x60640020, 0x606C0020, 0x60770010], writable=True, capacity=8
    )
    od.add_array(0x1C00, "B", [1, 2, 3, 4])
    od.add_array(0x1C12, "H", [0x1600], writable=True, capacity=2)
    od.add_array(0x1C13, "H", [0x1A00], writable=True, capacity=2)
    od.add(0x603F, 0, "H", 0)
    od.add(0x6040, 0, "H", 0, writable=True)
    od.add(0x6041, 0, "H", STATUSWORD_OF_STATE[DriveState.SWITCH_ON_DISABLED])
    od.add(0x605A, 0, "h", int(QuickStopOption.SLOW_DOWN_ON_QUICK_STOP_RAMP_STAY), writable=True)
    od.add(0x605D, 0, "h", int(HaltOption.SLOW_DOWN_ON_SLOW_DOWN_RAMP), writable=True)
    od.add(CLAMP_RELEASE_OBJECT, 0, "B", 0, writable=True)  # 0 hold, 1 back off, 2 float
    od.add(BACK_OFF_DISTANCE_OBJECT, 0, "H", 50, writable=True)  # mm
    od.add(RELEASE_TIME_OBJECT, 0, "H", 200, writable=True)  # ms
    od.add(0x6060, 0, "b", 8, writable=True)  # cyclic synchronous position
    od.add(0x6061, 0, "b", 8)
    od.add(0x6064, 0, "i", 0)
    od.add(0x606C, 0, "i", 0)
    od.add(0x6076, 0, "I", rated_torque_mnm)
    od.add(0x6077, 0, "h", 0)
    od.add_array(0x608F, "I", [counts_per_rev, 1])
    return od


def daq_od(ident: Identity, n: int) -> ObjectDictionary:
    """The strain-gauge DAQ: n joint torques (mN m) and a status word, inputs only."""
    od = ObjectDictionary()
    od.add(0x1000, 0, "I", 0x00000000)
    od.add(0x1001, 0, "B", 0)
    od.add(0x1008, 0, "s", ident.name.encode("ascii"))
    od.add_array(0x1018, "I", [ident.vendor_id, ident.product_code, ident.revision, ident.serial])
    od.add_array(
        0x1A00,
        "I",
        [(DAQ_STATUS << 16) | 0x10] + [(DAQ_TORQUE << 16) | (k + 1) << 8 | 0x20 for k in range(n)],
        writable=True,
        capacity=n + 1,
    )
    od.add_array(0x1C00, "B", [1, 2, 3, 4])
    od.add_array(0x1C12, "H", [], writable=True, capacity=2)
    od.add_array(0x1C13, "H", [0x1A00], writable=True, capacity=2)
    od.add_array(DAQ_TORQUE, "i", [0] * n)
    od.add(DAQ_STATUS, 0, "H", DAQ_OK)
    return od


def _sii_pdos(
    od: ObjectDictionary, assign: int
) -> list[tuple[int, list[tuple[int, int, int, int]]]]:
    out = []
    for k in range(1, int(od.get(assign, 0)) + 1):
        pdo = int(od.get(assign, k))
        entries = []
        for m in range(1, int(od.get(pdo, 0)) + 1):
            word = int(od.get(pdo, m))
            e = od.entry(word >> 16, (word >> 8) & 0xFF)
            assert not isinstance(e, int)
            entries.append((word >> 16, (word >> 8) & 0xFF, e.dtype, word & 0xFF))
        out.append((pdo, entries))
    return out


def make_subdevice(ident: Identity, od: ObjectDictionary, last: bool) -> Esc:
    sii = build_sii(ident, _sii_pdos(od, 0x1C13), _sii_pdos(od, 0x1C12))
    return Esc(ident, od, sii, last=last)


class Drive:
    """The CiA 402 state machine of one drive (its application behind the ESC)."""

    def __init__(self, esc: Esc) -> None:
        self.esc = esc
        self.state = DriveState.SWITCH_ON_DISABLED
        self.ignore_quick_stop = False
        self.quick_stops = 0
        #: stopped by disable voltage while running (category 0), halted (category 2)
        self.disabled_running = False
        self.halted = False

    def command(self, robot_braking: bool) -> int | None:
        """Apply the controlword; the stop category it commands this cycle (None: none)."""
        od = self.esc.od
        word = int(od.get(0x6040, 0))
        cmd = decode_command(word)
        s, qs = self.state, None
        if s == DriveState.FAULT:
            if cmd == Command.FAULT_RESET:
                s = DriveState.SWITCH_ON_DISABLED
                od.set(0x603F, 0, 0)
                od.set(0x1001, 0, 0)
        elif cmd == Command.DISABLE_VOLTAGE:
            if self.ignore_quick_stop and s == DriveState.OPERATION_ENABLED:
                pass
            else:
                if s == DriveState.OPERATION_ENABLED:
                    self.disabled_running = True  # power off while running: category 0
                if self.disabled_running:
                    qs = 0
                s = DriveState.SWITCH_ON_DISABLED
        elif cmd == Command.QUICK_STOP:
            if s in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE):
                qs = 1
                if not self.ignore_quick_stop:
                    s = DriveState.QUICK_STOP_ACTIVE
            elif s in (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON):
                s = DriveState.SWITCH_ON_DISABLED
        elif (
            cmd == Command.ENABLE_OPERATION
            and word & Controlword.HALT
            and s == DriveState.OPERATION_ENABLED
        ):
            qs = 2  # halt: ramp to standstill, stay powered in Operation Enabled
            if not self.ignore_quick_stop:
                self.halted = True
        elif cmd == Command.SHUTDOWN and s in (
            DriveState.SWITCH_ON_DISABLED,
            DriveState.SWITCHED_ON,
            DriveState.OPERATION_ENABLED,
        ):
            s = DriveState.READY_TO_SWITCH_ON
        elif cmd == Command.SWITCH_ON and s == DriveState.READY_TO_SWITCH_ON:
            s = DriveState.SWITCHED_ON
        elif cmd == Command.SWITCH_ON and s == DriveState.OPERATION_ENABLED:
            s = DriveState.SWITCHED_ON  # disable operation
        elif cmd == Command.ENABLE_OPERATION and s == DriveState.SWITCHED_ON:
            s = DriveState.OPERATION_ENABLED
        if (
            robot_braking
            and s == DriveState.OPERATION_ENABLED
            and not self.ignore_quick_stop
            and not self.halted
        ):
            s = DriveState.QUICK_STOP_ACTIVE  # the drive's own stop reaction (watchdog)
        self.state = s
        if qs is not None:
            self.quick_stops += 1
            if self.ignore_quick_stop:
                return None
        return qs

    def release_asked(self) -> StopRelease | None:
        """The release its 0x2101 asks, when the drive is stopped and still powered (Quick Stop
        Active, or halted in Operation Enabled); None otherwise (or for hold)."""
        powered = self.state == DriveState.QUICK_STOP_ACTIVE or (
            self.halted and self.state == DriveState.OPERATION_ENABLED
        )
        code = int(self.esc.od.get(CLAMP_RELEASE_OBJECT, 0))
        return StopRelease(code) if powered and code in (1, 2) else None

    def fault(self, code: int) -> None:
        """A drive fault: EMCY, then the Fault state (its brake closes)."""
        self.state = DriveState.FAULT
        self.esc.od.set(0x603F, 0, code)
        self.esc.od.set(0x1001, 0, 0x01)
        self.esc.emergency(code, 0x01)

    @property
    def statusword(self) -> int:
        return STATUSWORD_OF_STATE[self.state]


class Robot:
    """The arm behind the line: :class:`sim_bus.node.SimNode` (no bus) sampled and advanced
    once per process-data cycle, its sample published through the drives and the DAQ."""

    def __init__(self, cfg: Any, scenario: Any) -> None:
        from sim_bus.node import SimNode

        self.node = SimNode(cfg, scenario, None, heartbeat_consumer_s=None)
        self.n = self.node.n
        self.counts_per_rad = cfg.sim.encoder_counts_per_rev / (2.0 * math.pi)
        #: each drive's rated torque (0x6076) is its joint's peak torque (the config's): the
        #: torque actual value 0x6077 is per mille of it
        self.rated_nm = np.asarray(self.node.controller.peak_torque_nm, dtype=float).copy()
        self.running = False  #: plant time runs (every drive was enabled)
        self._abs = np.zeros(self.n)
        self._clip = np.zeros(self.n, dtype=bool)

    def sample(self) -> Any:
        return self.node.sample_sensors()

    def braking(self) -> bool:
        return self.node.brake_applied_s is not None

    def overrange(self, gauge: np.ndarray) -> bool:
        np.abs(gauge, out=self._abs)
        np.greater_equal(self._abs, self.node._range, out=self._clip)
        return bool(self._clip.any())


class Line:
    """The subdevices in line order and the robot behind them (see the module docstring)."""

    def __init__(
        self,
        cfg: Any,
        scenario: Any,
        faults: Faults | None = None,
        *,
        watchdog_s: float | None = WATCHDOG_S,
        hold: bool = False,
    ) -> None:
        self.robot = Robot(cfg, scenario)
        #: hold: the arm stands still at the scenario's start pose, sampled once (no plant
        #: integration per frame: what a benchmark of the master's own timing needs)
        self.hold = hold
        self._sampled = False
        #: the SM watchdog's time (None: off, for lockstep runs, where a host pause of the
        #: daemon is not the line's business)
        self.watchdog_s = watchdog_s
        n = self.robot.n
        self.faults = faults or Faults()
        cpr = int(cfg.sim.encoder_counts_per_rev)
        self.escs: list[Esc] = []
        self.drives: list[Drive] = []
        for j in range(n):
            ident = Identity(
                VENDOR_ID, DRIVE_PRODUCT, REVISION, 0x1000 + j + 1, f"DCRA7 drive J{j + 1}"
            )
            esc = make_subdevice(
                ident, drive_od(ident, cpr, int(self.robot.rated_nm[j] * 1000)), False
            )
            self.escs.append(esc)
            d = Drive(esc)
            d.ignore_quick_stop = self.faults.no_quick_stop
            self.drives.append(d)
        ident = Identity(VENDOR_ID, DAQ_PRODUCT, REVISION, 0x2001, "DCRA7 strain-gauge DAQ")
        self.daq = make_subdevice(ident, daq_od(ident, n), True)
        self.escs.append(self.daq)
        self.cycles = 0  #: process-data frames answered
        self.frames = 0
        self.bad_frames = 0
        self.socket_errors = 0
        self.t_last_pd = 0.0
        self._latch()

    # ------------------------------------------------------------------ frames

    def process(self, buf: bytearray, start: int = ETH_HEADER_SIZE) -> bool:
        """Pass one frame (``buf[start:]`` the EtherCAT payload) through the line in place;
        False: not answered (malformed or a lost frame injected)."""
        try:
            dgrams = list(walk(buf, start))
        except DatagramError:
            self.bad_frames += 1
            return False
        self.frames += 1
        pd = False
        escs = self.escs
        count = len(escs)
        faults = self.faults
        if any(buf[off] in _LOGICAL for off, _, _ in dgrams):
            pd = True
            k = self.cycles
            drop = faults.wkc.get(k)
            for i, esc in enumerate(escs):
                esc.drop_logical = drop == i + 1
            if k in faults.safeop:
                escs[faults.safeop[k] - 1].fail(AlState.SAFE_OP, AL_SM_WATCHDOG)
            if k in faults.emcy:
                self.drives[faults.emcy[k] - 1].fault(0x7305)
        for off, data, n in dgrams:
            cmd, _idx, adp, ado, _flags, _irq = HEADER.unpack_from(buf, off)
            (wkc,) = WKC.unpack_from(buf, data + n)
            if cmd in _LOGICAL:
                laddr = adp | (ado << 16)
                for esc in escs:
                    wkc += esc.logical(cmd, laddr, buf, data, n)
            elif cmd in _CONFIGURED:
                for esc in escs:
                    st = esc.mem[0x0010] | (esc.mem[0x0011] << 8)
                    alias = esc.mem[0x0012] | (esc.mem[0x0013] << 8)
                    if st == adp or (esc.mem[0x0103] & 1 and alias == adp):
                        wkc += self._physical(esc, cmd, ado, buf, data, n, True)
                    elif cmd == Cmd.FRMW:
                        wkc += esc.write(ado, bytes(buf[data : data + n]))
            elif cmd in _ADDRESSED:
                for esc in escs:
                    if adp == 0:
                        wkc += self._physical(esc, cmd, ado, buf, data, n, True)
                    elif cmd == Cmd.ARMW:
                        wkc += esc.write(ado, bytes(buf[data : data + n]))
                    adp = (adp + 1) & 0xFFFF
                struct.pack_into("<H", buf, off + 2, adp)
            elif cmd in _BROADCAST:
                for esc in escs:
                    if cmd == Cmd.BRD:
                        wkc += esc.read_or(ado, buf, data, n)
                    elif cmd == Cmd.BWR:
                        wkc += esc.write(ado, bytes(buf[data : data + n]))
                    else:
                        src = bytes(buf[data : data + n])
                        r = esc.read_or(ado, buf, data, n)
                        w = esc.write(ado, src)
                        wkc += (1 if r else 0) + (2 if w else 0)
                adp = (adp + count) & 0xFFFF
                struct.pack_into("<H", buf, off + 2, adp)
            WKC.pack_into(buf, data + n, wkc & 0xFFFF)
        for esc in escs:
            esc.end_of_frame()
        if pd:
            lost = self.cycles in faults.lose
            self._cycle()
            if lost:
                return False
        return True

    @staticmethod
    def _physical(
        esc: Esc, cmd: int, ado: int, buf: bytearray, data: int, n: int, addressed: bool
    ) -> int:
        if cmd in (Cmd.APRD, Cmd.FPRD, Cmd.ARMW, Cmd.FRMW):
            return 1 if esc.read(ado, buf, data, n) else 0
        if cmd in (Cmd.APWR, Cmd.FPWR):
            return 1 if esc.write(ado, bytes(buf[data : data + n])) else 0
        src = bytes(buf[data : data + n])  # APRW/FPRW: read the old value, write the new
        r = esc.read(ado, buf, data, n)
        w = esc.write(ado, src)
        return (1 if r else 0) + (2 if w else 0)

    # ------------------------------------------------------------------ the robot's cycle

    def _cycle(self) -> None:
        self.cycles += 1
        self.t_last_pd = time.monotonic()
        robot = self.robot
        node = robot.node
        # the plant runs from the frame after the one that enabled the last drive: the first
        # sample after enabling is the arm at rest at t = 0 (as the CAN arm's first SYNC)
        was_running = robot.running
        in_op = [esc.al_state == AlState.OP for esc in self.escs]
        quick_stop = False
        category: int | None = None
        release: StopRelease | None = None
        for d, op in zip(self.drives, in_op, strict=False):
            if op and d.esc.outputs_fresh:
                d.esc.outputs_to_od()
            d.esc.outputs_fresh = False
            if not op and d.state == DriveState.OPERATION_ENABLED:
                d.state = DriveState.QUICK_STOP_ACTIVE  # outputs invalid: the drive stops
                quick_stop = True
            cat = d.command(robot.braking())
            if cat is not None:
                quick_stop = True
                category = cat if category is None else category
            asked = d.release_asked()
            release = asked if release is None else release
        if release is not None and node.release_asked_s is None:
            # the back-off's parameters as the daemon wrote them (the arm's, one for all)
            od = self.drives[0].esc.od
            node.back_off_m = int(od.get(BACK_OFF_DISTANCE_OBJECT, 0)) * 1e-3
            node.release_time_s = int(od.get(RELEASE_TIME_OBJECT, 0)) * 1e-3
        if quick_stop:
            node.stop_reaction(category, release)  # the first stop's category wins
        elif release is not None:
            node.ask_release(release)
        if not robot.running and all(d.state == DriveState.OPERATION_ENABLED for d in self.drives):
            robot.running = True
        if any(d.state == DriveState.FAULT for d in self.drives) and not robot.braking():
            node._lose_daemon("drive_fault")
        self._latch(step=was_running)

    def _latch(self, step: bool = False) -> None:
        """Sample the arm, publish it in every subdevice's inputs, advance one period."""
        if self.hold and self._sampled:
            for d in self.drives:
                d.esc.od.set(0x6041, 0, d.statusword)
                d.esc.od_to_inputs()
            # the DAQ too: its first sample may be latched before the master mapped its
            # inputs (start-up exchanges), and the image would keep reading zero torques
            self.daq.od_to_inputs()
            return
        self._sampled = True
        robot = self.robot
        r = robot.sample()
        pos = r.motor_position_rad * robot.counts_per_rad
        vel = r.motor_velocity_rad_s * robot.counts_per_rad
        # the motor torque the controller commanded last (its own buffer; zeros before). A
        # held arm is sampled once, before the controller ever ran: at rest its drives hold
        # the spring torque K (theta - q), the gravity load, not zero
        tau_m = robot.node._tau_gauge if self.hold else robot.node.controller._tau_m
        for j, d in enumerate(self.drives):
            od = d.esc.od
            od.set(0x6041, 0, d.statusword)
            od.set(0x6064, 0, int(max(-(2**31), min(2**31 - 1, round(float(pos[j]))))))
            od.set(0x606C, 0, int(max(-(2**31), min(2**31 - 1, round(float(vel[j]))))))
            t = float(tau_m[j])
            od.set(0x6077, 0, int(max(-32768, min(32767, round(1000.0 * t / robot.rated_nm[j])))))
            d.esc.od_to_inputs()
        gauge = r.joint_torque_nm
        od = self.daq.od
        for j in range(robot.n):
            od.set(
                DAQ_TORQUE,
                j + 1,
                int(max(-(2**31), min(2**31 - 1, round(1000.0 * float(gauge[j]))))),
            )
        od.set(DAQ_STATUS, 0, DAQ_OVERRANGE if robot.overrange(gauge) else DAQ_OK)
        self.daq.od_to_inputs()
        if step and not self.hold:
            robot.node.step(r.theta_rad, r.thetad_rad_s)

    def totals(self) -> dict[str, Any]:
        """What the line did (the simulator's summary, ``ethercat``)."""
        return {
            "frames": self.frames,
            "cycles": self.cycles,
            "bad_frames": self.bad_frames,
            "socket_errors": self.socket_errors,
            "quick_stops": [d.quick_stops for d in self.drives],
            "drive_states": [d.state.name for d in self.drives],
            "al_states": [e.al_state.name for e in self.escs],
            "emcy_sent": [e.emcy_sent for e in self.escs],
        }

    def watchdog(self, now: float) -> None:
        """No process data for :data:`WATCHDOG_S` in OP: every subdevice in OP drops to SAFE-OP
        (AL status code 0x001B), the drives stop."""
        if self.watchdog_s is not None and self.cycles and now - self.t_last_pd > self.watchdog_s:
            hit = False
            for esc in self.escs:
                if esc.al_state == AlState.OP:
                    esc.fail(AlState.SAFE_OP, AL_SM_WATCHDOG)
                    hit = True
            if hit and not self.robot.braking():
                self.robot.node._lose_daemon("ethercat_watchdog")


ETH_P_ALL = 0x0003
PACKET_OUTGOING = 4


def serve(
    line: Line,
    ifname: str,
    stop: threading.Event | None = None,
    ready: threading.Event | None = None,
    *,
    control: Any = None,
    on_ready: Any = None,
) -> dict[str, Any]:
    """Answer EtherCAT frames on ``ifname`` (raw AF_PACKET) until ``stop`` or SIGTERM/SIGINT
    (in the main thread); ``ready`` is set (``on_ready()`` called) once the socket is bound;
    ``control()`` is called between frames (a parent's requests)."""
    stop = stop or threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    sock = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(ETHERTYPE))
    sock.bind((ifname, 0))
    sock.setblocking(False)
    if ready is not None:
        ready.set()
    if on_ready is not None:
        on_ready()
    buf = bytearray(2048)
    errors = 0
    try:
        while not stop.is_set():
            readable, _, _ = select.select([sock], [], [], 0.05)
            if control is not None:
                control()
            if not readable:
                line.watchdog(time.monotonic())
                continue
            try:
                n, addr = sock.recvfrom_into(buf)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:  # the link went down: keep serving
                errors += 1
                print(f"sim_bus ethercat: recv: {exc}", file=sys.stderr)
                time.sleep(0.05)
                continue
            if addr[2] == PACKET_OUTGOING or n < ETH_HEADER_SIZE + 2:
                continue
            if buf[12] != ETHERTYPE >> 8 or buf[13] != ETHERTYPE & 0xFF:
                continue
            frame = bytearray(buf[:n])
            if not line.process(frame):
                continue
            frame[6] |= 0x02  # the first subdevice marks the source MAC as passed (U/L bit)
            try:
                sock.send(frame)
            except OSError as exc:
                errors += 1
                print(f"sim_bus ethercat: send: {exc}", file=sys.stderr)
            line.watchdog(time.monotonic())
    finally:
        sock.close()
        for sig, h in previous.items():
            signal.signal(sig, h)
    line.socket_errors += errors
    return line.totals()


class LineProcess:
    """The line served by a child process (forked from this one), for in-process runs of the
    daemon (``rtdaemon demo``/``simulate`` on an ethercat config, inside a namespace with the
    veth pair): what :class:`rtdaemon.tools.rig.Rig` calls its drives. A process, not a
    thread: pysoem keeps the GIL in some blocking calls (``read_state``, ``state_check``), and
    a line that must wait for the master's GIL could not answer it. The ground truth comes
    back over a pipe when asked (:meth:`truth_summary`, :meth:`truth_arrays`)."""

    def __init__(
        self, cfg: Any, scenario: Any, faults: Faults | None = None, *, hold: bool = False
    ) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_line_child,
            args=(cfg, scenario, faults, child, hold),
            name="sim-ethercat",
            daemon=True,
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(30.0):
            self.close()
            raise OSError(f"{cfg.ethercat.sim_channel}: the simulated line did not start")
        status = self._conn.recv()
        if status != "ready":
            self.close()
            raise OSError(f"{cfg.ethercat.sim_channel}: {status}")

    def service(self) -> bool:
        """Nothing to do in the caller's process: the line answers frames as they come."""
        return False

    def _ask(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        self._conn.send("truth")
        summary, arrays = self._conn.recv()
        return summary, arrays

    def truth_summary(self) -> dict[str, Any]:
        return self._ask()[0]

    def truth_arrays(self) -> dict[str, np.ndarray]:
        return self._ask()[1]

    def close(self) -> None:
        if self._proc.is_alive():
            try:
                self._conn.send("stop")
            except OSError:
                pass
            self._proc.join(10.0)
            if self._proc.is_alive():
                self._proc.terminate()
                self._proc.join(5.0)
        self._conn.close()


def _line_child(
    cfg: Any, scenario: Any, faults: Faults | None, conn: Any, hold: bool = False
) -> None:
    try:
        # lockstep runs assert no timing: a pause of the daemon's process is not a fault
        lockstep = cfg.cycle.clock == "lockstep"
        line = Line(cfg, scenario, faults, watchdog_s=None if lockstep else WATCHDOG_S, hold=hold)
    except Exception as exc:  # noqa: BLE001 - said to the parent
        conn.send(f"{type(exc).__name__}: {exc}")
        return
    stop = threading.Event()

    def control() -> None:
        if not conn.poll():
            return
        try:
            what = conn.recv()
        except EOFError:
            stop.set()
            return
        if what == "truth":
            node = line.robot.node
            summary = node.truth_summary()
            summary["ethercat"] = line.totals()
            conn.send((summary, node.truth_arrays()))
        else:
            stop.set()

    try:
        serve(
            line,
            cfg.ethercat.sim_channel,
            stop,
            control=control,
            on_ready=lambda: conn.send("ready"),
        )
    except OSError as exc:
        conn.send(f"{type(exc).__name__}: {exc}")


def main(cfg: Any, scenario: Any, args: Any) -> int:
    """``python -m sim_bus`` for a config whose ``bus.profile`` is ``ethercat``: serve the line
    on ``bus.sim_channel`` until SIGTERM/SIGINT, then write the ground truth like the CAN
    simulator (``--out``)."""
    import json
    from pathlib import Path

    try:
        faults = Faults.parse(list(getattr(args, "fault", None) or []))
    except ValueError as exc:
        print(f"sim_bus: --fault: {exc}", file=sys.stderr)
        return 2
    ifname = cfg.ethercat.sim_channel
    line = Line(cfg, scenario, faults)
    try:
        totals = serve(line, ifname)
    except OSError as exc:
        print(f"sim_bus: {ifname}: {exc}", file=sys.stderr)
        return 2
    node = line.robot.node
    print(f"sim_bus ethercat: {totals}", file=sys.stderr)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        arrays: dict[str, Any] = node.truth_arrays()
        np.savez_compressed(out / "sim_truth.npz", **arrays)
        summary = node.truth_summary()
        summary["ethercat"] = totals
        (out / "sim_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return 0
