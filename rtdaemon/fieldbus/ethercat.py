"""The ethercat profile: the daemon as EtherCAT master (pysoem, SOEM 1.4), CiA 402 over CoE.

:class:`EthercatFieldbus` is the :class:`rtdaemon.fieldbus.interface.Fieldbus` of an EtherCAT
line of n CiA 402 drives followed by one strain-gauge DAQ, on the network interface
``bus.channel`` (a NIC of its own on a robot PC; raw frames, ``CAP_NET_RAW``).

Start-up (:meth:`EthercatFieldbus.start`, every failure a :class:`StartReport` that names it):

1. ``config_init``: the line is scanned (SII); n + 1 subdevices, each with the vendor id,
   product code and revision of ``ethercat.drive_identity`` / ``daq_identity``;
2. PRE-OP; the identity again over CoE (0x1018:1-3), the PDO mapping written over CoE (SDO
   downloads, the mapping objects emptied, filled, then assigned): each drive RxPDO 0x1600 =
   controlword 0x6040 and RxPDO 0x1601 = clamp release 0x2101 (manufacturer object, 8 bits),
   TxPDO 0x1A00 = statusword 0x6041, position 0x6064, velocity 0x606C, torque actual 0x6077;
   the DAQ TxPDO 0x1A00 = status 0x6010 and the joint torques 0x6000:1..n (mN m); the quick
   stop option code 0x605A, the halt option code 0x605D and the back-off's distance and
   duration (manufacturer objects 0x2102 mm, 0x2103 ms, from ``reaction``) on every drive;
3. ``config_map`` (SOEM reads the mapping back over CoE, complete access): the image sizes and
   the expected working counter (3 per drive: outputs written and inputs read; 1 for the
   DAQ) are checked against what this mapping makes;
4. SAFE-OP, OP (process data exchanged meanwhile, as SOEM needs), then each drive through the
   CiA 402 state machine to Operation Enabled (:func:`drivers.cia402.next_command`).

Per cycle, one process-data exchange, in :meth:`~EthercatFieldbus.read`: the output image out
(``send_processdata``, one LRW frame) and back (``receive_processdata``,
``ethercat.receive_timeout_us``; in lockstep a long timeout, lockstep asserts no timing; the
time is :attr:`last_wait_s`, waiting, not work); then each subdevice's inputs are copied into
one preallocated image, decoded in one NumPy structured-dtype view (:func:`image_dtypes`; the
field views are built once). Integrity, every cycle:

* the working counter: a frame back with another WKC than expected is a ``BUS_ERROR``
  profile fault with ``expected`` and ``actual``, and the AL states are read at once: a
  subdevice no longer in OP is named with its AL state and AL status code (SOEM's text);
* a frame not back in time (WKC -1) is a lost frame: every source is missing this cycle (the
  judge's missing-frame bound decides), counted in :meth:`counters`;
* emergencies: one subdevice's mailbox is polled per cycle (round robin, one FPRD when empty);
  an EMCY is a ``DRIVE_FAULT`` with the error code and its CiA 301 name;
* the drives' statuswords, condensed into :class:`drivers.DriveStatus`.

STOP (:meth:`~EthercatFieldbus.write_stop`): quick stop (controlword 0x0002) in every drive's
controlword of the output image in the cycle that decides it; the next exchange carries it (one
period later at most, as a CAN STOP reaches the drives before the next SYNC). Every drive must
report Quick Stop Active within ``ethercat.quick_stop_confirm_cycles`` cycles, else a
``DRIVE_FAULT`` "quick stop not confirmed" naming the drives and their statuswords.
The reaction (:meth:`~EthercatFieldbus.set_stop_reaction`) rides in the same image: the stop
category as the controlword's command (``drivers.cia402.STOP_CATEGORY_CONTROLWORD``: disable
voltage, quick stop, halt; confirmed as on CANopen,
:func:`drivers.cia402.stop_confirmed`), the release in each drive's 0x2101 byte. A reaction 0
(not said) writes the quick stop of before and a release byte 0 (hold: what a drive never
asked does).
:meth:`~EthercatFieldbus.write_heartbeat` sends nothing: on EtherCAT the process data itself is
the master's life sign (the subdevices' SM watchdog drops them to SAFE-OP when it stops).

The audit trail: every cycle's output and input images are logged as CAN FD frames of the
pseudo identifiers :data:`AUDIT_OUTPUT_ID` / :data:`AUDIT_INPUT_ID` (64-byte chunks), so the
raw bus log (frames.bin, frames.blf) holds the wire images byte for byte; see README,
"EtherCAT".
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers import DriveStatus
from drivers.cia402 import (
    BACK_OFF_DISTANCE_OBJECT,
    CLAMP_RELEASE_OBJECT,
    RELEASE_TIME_OBJECT,
    STATE_MASKS,
    STOP_CATEGORY_CONTROLWORD,
    Command,
    DriveState,
    HaltOption,
    QuickStopOption,
    drive_state,
    emcy_error_name,
    next_command,
    release_parameters,
    stop_confirmed,
)
from drivers.tables import decode_reaction
from rtdaemon.config import Config
from rtdaemon.core.plausibility import PlausibilityBounds, Quantity
from rtdaemon.fieldbus.collect import Rejection
from rtdaemon.fieldbus.interface import ReadEvidence, ReadWindow, StartReport

__all__ = [
    "AUDIT_INPUT_ID",
    "AUDIT_OUTPUT_ID",
    "EthercatBook",
    "EthercatFieldbus",
    "drive_status_table",
    "image_dtypes",
    "images_from_log",
]

#: CAN FD pseudo identifiers (29-bit, outside every frame set) of the image records
AUDIT_OUTPUT_ID = 0x1EC0_0000
AUDIT_INPUT_ID = 0x1EC0_0001
#: receive timeout in lockstep runs: no timing is asserted there, a frame is waited for
LOCKSTEP_RECEIVE_TIMEOUT_US = 1_000_000
#: SDO transfers at start-up are tried this often when no answer comes
SDO_ATTEMPTS = 3
#: SDO response timeout at start-up, µs (SOEM's default is 700 ms)
SDO_TIMEOUT_US = 2_000_000
#: the DAQ's objects (its manufacturer area): 0x6000:1..n joint torque, mN m; 0x6010 status
DAQ_TORQUE = 0x6000
DAQ_STATUS = 0x6010
DAQ_TORQUE_SCALE_NM = 1e-3
#: the drive objects the profile maps (CiA 402)
DRIVE_RXPDO = (0x60400010,)
#: the second RxPDO: the clamp release (manufacturer object 0x2101, UNSIGNED8)
DRIVE_RELEASE_RXPDO = ((CLAMP_RELEASE_OBJECT << 16) | 0x08,)
#: 0x605D written at start-up: a halt (category 2) ramps as a quick stop does, stays powered
HALT_OPTION = HaltOption.SLOW_DOWN_ON_QUICK_STOP_RAMP
DRIVE_TXPDO = (0x60410010, 0x60640020, 0x606C0020, 0x60770010)

_DRIVE_STATUS = {
    DriveState.NOT_READY_TO_SWITCH_ON: DriveStatus.NOT_READY_TO_SWITCH_ON,
    DriveState.SWITCH_ON_DISABLED: DriveStatus.SWITCH_ON_DISABLED,
    DriveState.READY_TO_SWITCH_ON: DriveStatus.READY_TO_SWITCH_ON,
    DriveState.SWITCHED_ON: DriveStatus.SWITCHED_ON,
    DriveState.OPERATION_ENABLED: DriveStatus.OPERATION_ENABLED,
    DriveState.QUICK_STOP_ACTIVE: DriveStatus.QUICK_STOP_ACTIVE,
    DriveState.FAULT_REACTION_ACTIVE: DriveStatus.FAULT_REACTION_ACTIVE,
    DriveState.FAULT: DriveStatus.FAULT,
    DriveState.UNKNOWN: DriveStatus.FAULT,
}


def drive_status_table() -> np.ndarray:
    """statusword low byte → :class:`drivers.DriveStatus` (CiA 402 Table 30, the warning bit
    7 folded in), one lookup per drive instead of the mask search of :data:`STATE_MASKS`."""
    out = np.zeros(256, dtype=np.int16)
    for low in range(256):
        code = _DRIVE_STATUS[drive_state(low & 0x7F)]
        if code is DriveStatus.OPERATION_ENABLED and low & 0x80:
            code = DriveStatus.OPERATION_ENABLED_WARNING
        out[low] = int(code)
    return out


_ = STATE_MASKS  # drive_status_table expands Table 30 (drivers.cia402.STATE_MASKS)


def image_dtypes(n: int) -> tuple[np.dtype, np.dtype]:
    """The process image as NumPy structured dtypes (outputs, inputs), packed little-endian in
    line order: n drives (outputs: controlword, then the release byte), then the DAQ (inputs
    only)."""
    out = np.dtype([("drive", np.dtype([("controlword", "<u2"), ("release", "u1")]), (n,))])
    drive = np.dtype(
        [("statusword", "<u2"), ("position", "<i4"), ("velocity", "<i4"), ("torque", "<i2")]
    )
    inp = np.dtype([("drive", drive, (n,)), ("daq_status", "<u2"), ("daq_torque", "<i4", (n,))])
    return out, inp


def images_from_log(messages: Any, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The process images a run's raw bus log holds (frames of :data:`AUDIT_OUTPUT_ID` and
    :data:`AUDIT_INPUT_ID`, 64-byte chunks in order): ``(outputs, inputs)`` as arrays of
    :func:`image_dtypes`, one row per exchange. For reading a run, not for the cycle."""
    out_dt, in_dt = image_dtypes(n)
    rows: dict[int, list[bytes]] = {AUDIT_OUTPUT_ID: [], AUDIT_INPUT_ID: []}
    sizes = {AUDIT_OUTPUT_ID: out_dt.itemsize, AUDIT_INPUT_ID: in_dt.itemsize}
    partial: dict[int, bytes] = {AUDIT_OUTPUT_ID: b"", AUDIT_INPUT_ID: b""}
    for msg in messages:
        ident = msg.arbitration_id
        if ident not in rows:
            continue
        size = sizes[ident]
        have = partial[ident]
        have += bytes(msg.data)[: min(64, size - len(have))]
        if len(have) == size:
            rows[ident].append(have)
            have = b""
        partial[ident] = have
    outs = np.frombuffer(b"".join(rows[AUDIT_OUTPUT_ID]), dtype=out_dt)
    ins = np.frombuffer(b"".join(rows[AUDIT_INPUT_ID]), dtype=in_dt)
    return outs, ins


class EthercatRejection:
    """Rejection reasons only EtherCAT has (beside :class:`Rejection`)."""

    #: a process-data frame back with another working counter than expected
    WRONG_WKC = "wrong_wkc"


class EthercatBook:
    """The cycle's inputs and evidence on EtherCAT (a :class:`~rtdaemon.fieldbus.interface.
    SourceBook`). Sources: each drive's inputs (0..n-1), then the DAQ's (n)."""

    def __init__(
        self,
        n: int,
        *,
        motor_position_rad: np.ndarray,
        motor_velocity_rad_s: np.ndarray,
        torque_nm: np.ndarray,
        plausibility: PlausibilityBounds | None,
    ) -> None:
        self.n = n
        self.n_sources = n + 1
        self.source_names = [f"ecat_drive_j{j + 1}" for j in range(n)] + ["ecat_daq"]
        self.motor_position_rad = motor_position_rad
        self.motor_velocity_rad_s = motor_velocity_rad_s
        self.torque_nm = torque_nm
        self.drive_status = np.full(n, int(DriveStatus.SWITCH_ON_DISABLED), dtype=np.int16)
        self.daq_status = np.zeros(1, dtype=np.int16)
        self.payload_announced: Any = None
        self._got = np.zeros(n + 1, dtype=bool)
        self._t_rx = np.full(n + 1, math.nan)
        self.n_got = 0
        self.ever_got = np.zeros(n + 1, dtype=bool)
        self.all_ever_got = False
        self.status_alarm = False
        self.rejected: Counter[str] = Counter()
        self.rejected_this_cycle = 0
        self.last_rejection: tuple[str, int] | None = None
        self.accepted = 0
        self.heartbeat_state: dict[int, int] = {}
        self.heartbeat_t_rx_s: dict[int, float] = {}
        self.heartbeat_news = False
        self.heartbeat_alarm: tuple[int, int] | None = None
        self.bus_error: Any = None
        self.error_frames = 0
        self.error_classes: Counter[str] = Counter()
        self.own_echoes = 0
        self.implausible: tuple[int, str, float] | None = None
        self.plausibility = plausibility
        self.profile_fault: tuple[str, dict[str, Any]] | None = None
        self.have_previous = False

    @property
    def complete(self) -> bool:
        return self.n_got == self.n_sources

    @property
    def got(self) -> np.ndarray:
        return self._got

    @property
    def t_rx_s(self) -> np.ndarray:
        return self._t_rx

    def begin_cycle(self) -> None:
        self._got[:] = False
        self.n_got = 0
        self.rejected_this_cycle = 0
        self.status_alarm = False
        self.implausible = None
        # profile_fault is cleared by the fieldbus's begin_cycle (it may set one there)

    def end_cycle(self) -> None:
        if self.n_got != self.n_sources:
            self.have_previous = False

    def forget_previous(self) -> None:
        self.have_previous = False

    def reject(self, reason: str, ident: int) -> None:
        self.rejected[reason] += 1
        self.rejected_this_cycle += 1
        self.last_rejection = (reason, ident)

    def fault(self, code_name: str, detail: dict[str, Any]) -> None:
        """The first profile fault of the cycle is kept (the judge reads one)."""
        if self.profile_fault is None:
            self.profile_fault = (code_name, detail)

    def all_fresh(self, t_rx_s: float) -> None:
        self._got[:] = True
        self._t_rx[:] = t_rx_s
        self.n_got = self.n_sources
        self.accepted += self.n_sources
        if not self.all_ever_got:
            self.ever_got[:] = True
            self.all_ever_got = True


def _hex(v: int) -> str:
    return f"0x{v:08X}"


class _StartError(Exception):
    def __init__(self, why: str, fault_code: str = "DRIVE_FAULT", **fields: Any) -> None:
        super().__init__(why)
        self.why = why
        self.fault_code = fault_code
        self.fields = fields


def _pack_u(value: int, size: int) -> bytes:
    return int(value).to_bytes(size, "little", signed=False)


class EthercatFieldbus:
    """The EtherCAT master side of the cycle (see the module docstring); never raises."""

    profile = "ethercat"

    def __init__(
        self,
        cfg: Config,
        *,
        log_frame: Callable[[Any], None] | None = None,
        motor_position_rad: np.ndarray | None = None,
        motor_velocity_rad_s: np.ndarray | None = None,
        torque_nm: np.ndarray | None = None,
        plausibility: PlausibilityBounds | None = None,
        master_factory: Callable[[], Any] | None = None,
        bus: Any = None,
    ) -> None:
        n = cfg.n_joints
        #: the CAN bus the caller opened for the loop (not used on EtherCAT; closed with us)
        self.bus = bus
        self.n = n
        self.cfg = cfg
        self.c = cfg.ethercat
        self.channel = cfg.bus.channel
        self.period_s = cfg.cycle.period_s
        self.lockstep = cfg.cycle.clock == "lockstep"
        self.book = EthercatBook(
            n,
            motor_position_rad=np.zeros(n) if motor_position_rad is None else motor_position_rad,
            motor_velocity_rad_s=np.zeros(n)
            if motor_velocity_rad_s is None
            else motor_velocity_rad_s,
            torque_nm=np.zeros(n) if torque_nm is None else torque_nm,
            plausibility=plausibility,
        )
        #: EtherCAT life signs are judged by the WKC and the AL states, not heartbeats
        self.node_ids: tuple[int, ...] = ()
        self.last_send_error: tuple[int, str] | None = None
        self.last_wait_s = 0.0
        #: the exchange blocks in receive_processdata: its wait costs no CPU (interface)
        self.wait_spins = False
        self.t_last_fresh = float("nan")
        self._log_frame = log_frame
        self._master_factory = master_factory
        self.master: Any = None
        self.slaves: list[Any] = []
        self.expected_wkc = 3 * n + 1
        self.wkc = -1
        self._timeout_us = (
            LOCKSTEP_RECEIVE_TIMEOUT_US if self.lockstep else self.c.receive_timeout_us
        )
        self.qs_option = int(self.c.quick_stop_option_code)
        self._status_of = drive_status_table()
        # the images, built once: a byte buffer each and NumPy views of their fields
        out_dt, in_dt = image_dtypes(n)
        self._out_raw = bytearray(out_dt.itemsize)
        self._in_raw = bytearray(in_dt.itemsize)
        self._out = np.frombuffer(self._out_raw, dtype=out_dt)
        self._in = np.frombuffer(self._in_raw, dtype=in_dt)
        self._controlword = self._out["drive"][0]["controlword"]
        self._release = self._out["drive"][0]["release"]
        #: per drive output bytes (controlword, release)
        self._out_per_drive = out_dt["drive"].base.itemsize
        #: what the STOP writes: the controlword of the category asked, the release byte
        self._stop_word = int(Command.QUICK_STOP)
        self._stop_category: int | None = None
        self._stop_release = 0
        self.stop_reaction = 0
        #: the back-off's parameters the start-up writes to the drives (0x2102 mm, 0x2103 ms)
        self._release_params = release_parameters(
            cfg.reaction.back_off_m, cfg.reaction.release_time_s
        )
        drive = self._in["drive"][0]
        self._statusword = drive["statusword"]
        self._position = drive["position"]
        self._velocity = drive["velocity"]
        self._daq_status = self._in["daq_status"]
        self._daq_torque = self._in["daq_torque"][0]
        self._out_bytes = bytes(self._out_raw)
        self._out_dirty = True
        self._in_slices: list[tuple[int, int]] = []
        scale = 2.0 * math.pi / float(self.c.position_increments_per_rev)
        self._rad_per_inc = scale
        self._prev_pos = np.zeros(n)
        self._tmp = np.zeros(n)
        self._tmp2 = np.zeros(n)
        self._low = np.zeros(n, dtype=np.int64)
        self._step = np.zeros(n)
        self._off = np.zeros(n)
        self._abs = np.zeros(n)
        self._torque = np.zeros(n)
        self._bad = np.zeros(n, dtype=bool)
        self._bad2 = np.zeros(n, dtype=bool)
        pb = plausibility
        self._jump = None if pb is None else np.asarray(pb.jump_motor_rad, dtype=float)
        self._vtol = None if pb is None else np.asarray(pb.velocity_motor_rad_s, dtype=float)
        self._trange = None if pb is None else np.asarray(pb.torque_nm, dtype=float)
        self._cycle = 0
        self._stop_cycle: int | None = None
        self._stop_confirmed = False
        self._mbx_next = 0
        self._emcy: list[tuple[int, int, int]] = []  # (subdevice 1-based, code, register)
        self.start_report: StartReport | None = None
        self.started = False
        # totals
        self.frames_lost = 0
        self.wrong_wkc = 0
        self.emcy_received = 0
        self.receive_errors = 0
        self.send_failures = 0
        self.al_not_op = 0
        self._lost_this_cycle = False

    # ------------------------------------------------------------------ start

    def self_test(self) -> tuple[bool, str]:
        """Nothing to test before the scan: the scan itself (:meth:`start`) is the test."""
        return True, "ethercat: the line is checked by the scan at start"

    def start(self) -> StartReport:
        try:
            fields = self._start_up()
        except _StartError as exc:
            rep = StartReport(False, exc.why, exc.fields, fault_code=exc.fault_code)
        except Exception as exc:  # noqa: BLE001 - pysoem's errors: said, never raised
            rep = StartReport(False, f"{type(exc).__name__}: {exc}"[:300], fault_code="BUS_ERROR")
        else:
            rep = StartReport(True, "", fields)
            self.started = True
        self.start_report = rep
        return rep

    def _start_up(self) -> dict[str, Any]:
        import pysoem

        c, n = self.c, self.n
        m = self._master_factory() if self._master_factory is not None else pysoem.Master()
        self.master = m
        try:
            m.open(self.channel)
        except Exception as exc:  # noqa: BLE001
            raise _StartError(
                f"cannot open {self.channel!r} for EtherCAT: {exc} (needs CAP_NET_RAW)",
                "BUS_ERROR",
            ) from None
        # pysoem releases the GIL in its blocking calls (an in-process peer, the audit
        # writer, run meanwhile)
        m.always_release_gil = True
        m.sdo_read_timeout = SDO_TIMEOUT_US
        m.sdo_write_timeout = SDO_TIMEOUT_US
        # the scan is repeated until the start-up timeout: a line powering up (or a frame
        # lost in the scan's short timeouts) answers a later scan
        deadline = time.monotonic() + c.start_timeout_s
        found = m.config_init()
        while found != n + 1 and time.monotonic() < deadline:
            time.sleep(0.05)
            found = m.config_init()
        if found != n + 1:
            raise _StartError(
                f"{found} EtherCAT subdevices found on {self.channel}, expected {n + 1} "
                f"({n} drives, 1 DAQ)",
                "BUS_ERROR",
                found=found,
            )
        self.slaves = list(m.slaves)
        for k, s in enumerate(self.slaves):
            # SOEM hands a CoE emergency to these when a mailbox read finds one
            s.add_emergency_callback(
                lambda e, k=k: self._emcy.append((k + 1, int(e.error_code), int(e.error_reg)))
            )
        want = [tuple(c.drive_identity)] * n + [tuple(c.daq_identity)]
        for k, (s, w) in enumerate(zip(self.slaves, want, strict=True)):
            got = (s.man, s.id, s.rev)
            if got != w:
                raise _StartError(
                    f"subdevice {k + 1} ({s.name}) identity (SII) vendor/product/revision "
                    f"{[_hex(v) for v in got]}, the config says {[_hex(v) for v in w]}",
                    subdevice=k + 1,
                )
        self._wait_state(pysoem.PREOP_STATE, "PRE-OP")
        for k, w in enumerate(want):
            coe = tuple(int.from_bytes(self._sdo_read(k, 0x1018, i), "little") for i in (1, 2, 3))
            if coe != w:
                raise _StartError(
                    f"subdevice {k + 1} identity over CoE (0x1018) {[_hex(v) for v in coe]}, "
                    f"the config says {[_hex(v) for v in w]}",
                    subdevice=k + 1,
                )
        for j in range(n):
            self._map(j, 0x1C12, ((0x1600, DRIVE_RXPDO), (0x1601, DRIVE_RELEASE_RXPDO)))
            self._map(j, 0x1C13, ((0x1A00, DRIVE_TXPDO),))
            self._sdo_write(j, 0x605A, 0, int(self.qs_option).to_bytes(2, "little", signed=True))
            self._sdo_write(j, 0x605D, 0, int(HALT_OPTION).to_bytes(2, "little", signed=True))
            params = (BACK_OFF_DISTANCE_OBJECT, RELEASE_TIME_OBJECT)
            for index, value in zip(params, self._release_params, strict=True):
                self._sdo_write(j, index, 0, _pack_u(value, 2))
        daq = (DAQ_STATUS << 16 | 0x10,) + tuple(
            (DAQ_TORQUE << 16) | ((k + 1) << 8) | 0x20 for k in range(n)
        )
        self._map(n, 0x1C13, ((0x1A00, daq),))
        size = m.config_map()
        self.expected_wkc = int(m.expected_wkc)
        out_dt, in_dt = image_dtypes(n)
        want_sizes = [(self._out_per_drive, 12)] * n + [(0, in_dt.itemsize - 12 * n)]
        sizes = [(len(s.output), len(s.input)) for s in self.slaves]
        if sizes != want_sizes or self.expected_wkc != 3 * n + 1:
            raise _StartError(
                f"process image after config_map: sizes {sizes} (outputs, inputs per "
                f"subdevice), expected WKC {self.expected_wkc}; the mapping makes {want_sizes} "
                f"and WKC {3 * n + 1}",
                image_bytes=size,
            )
        off = 0
        for _, ibytes in sizes:
            self._in_slices.append((off, off + ibytes))
            off += ibytes
        self._wait_state(pysoem.SAFEOP_STATE, "SAFE-OP")
        m.state = pysoem.OP_STATE
        m.write_state()
        self._wait_state(pysoem.OP_STATE, "OP", exchange=True)
        deadline = time.monotonic() + c.start_timeout_s
        # CiA 402: every drive to Operation Enabled, one step per exchange
        self._controlword[:] = 0
        self._out_dirty = True
        while True:
            self._exchange()
            self._take_inputs()
            states = [drive_state(int(w)) for w in self._statusword]
            if all(s is DriveState.OPERATION_ENABLED for s in states):
                break
            for j, s in enumerate(states):
                cmd = next_command(s)
                if s is DriveState.QUICK_STOP_ACTIVE:
                    cmd = Command.DISABLE_VOLTAGE
                self._controlword[j] = int(cmd) if cmd is not None else self._controlword[j]
            self._out_dirty = True
            if time.monotonic() > deadline:
                raise _StartError(
                    "drives not in Operation Enabled: "
                    + ", ".join(f"j{j + 1} {s.name}" for j, s in enumerate(states)),
                    states=[s.name for s in states],
                )
        self._controlword[:] = int(Command.ENABLE_OPERATION)
        self._out_dirty = True
        return {
            "subdevices": [s.name for s in self.slaves],
            "image_bytes": size,
            "expected_wkc": self.expected_wkc,
        }

    def _wait_state(self, state: int, name: str, exchange: bool = False) -> None:
        """Poll the AL states (``read_state``) until every subdevice is in ``state``; with
        ``exchange``, a process-data exchange between polls (SAFE-OP → OP needs valid
        outputs). Not ``state_check``: pysoem keeps the GIL in it, an in-process line (the
        demo's) could not answer."""
        m = self.master
        deadline = time.monotonic() + self.c.start_timeout_s
        while True:
            if exchange:
                self._exchange()
            m.read_state()
            if all(s.state == state for s in self.slaves):
                return
            if time.monotonic() > deadline:
                raise _StartError(self._not_op_text(name), "BUS_ERROR")
            time.sleep(0.001)

    def _not_op_text(self, name: str) -> str:
        import pysoem

        m = self.master
        m.read_state()
        bad = [
            f"subdevice {k + 1} ({s.name}) in AL state 0x{s.state:02X}, AL status code "
            f"0x{s.al_status:04X} ({pysoem.al_status_code_to_string(s.al_status)})"
            for k, s in enumerate(self.slaves)
            if s.state & 0x0F != _AL_NAMES[name]
        ]
        return f"not every subdevice reached {name}: " + "; ".join(bad)

    def _sdo_read(self, k: int, index: int, sub: int) -> bytes:
        try:
            return bytes(self._sdo_retry(lambda: self.slaves[k].sdo_read(index, sub)))
        except Exception as exc:  # noqa: BLE001 - SdoError names the abort code
            raise _StartError(
                f"SDO upload 0x{index:04X}:{sub} from subdevice {k + 1} failed: {_sdo_text(exc)}",
                subdevice=k + 1,
                index=f"0x{index:04X}",
                subindex=sub,
            ) from None

    @staticmethod
    def _sdo_retry(fn: Callable[[], Any]) -> Any:
        """An SDO transfer, tried again when no answer came (pysoem's WkcError: the mailbox
        exchange timed out, e.g. a frame lost); an abort (SdoError) is an answer, not
        retried."""
        import pysoem

        for attempt in range(SDO_ATTEMPTS):
            try:
                return fn()
            except pysoem.WkcError:
                if attempt + 1 == SDO_ATTEMPTS:
                    raise
        raise AssertionError("unreachable")

    def _sdo_write(self, k: int, index: int, sub: int, data: bytes) -> None:
        try:
            self._sdo_retry(lambda: self.slaves[k].sdo_write(index, sub, data))
        except Exception as exc:  # noqa: BLE001
            raise _StartError(
                f"SDO download 0x{index:04X}:{sub} to subdevice {k + 1} failed: {_sdo_text(exc)}",
                subdevice=k + 1,
                index=f"0x{index:04X}",
                subindex=sub,
            ) from None

    def _map(self, k: int, assign: int, pdos: tuple[tuple[int, tuple[int, ...]], ...]) -> None:
        """PDOs mapped over CoE and assigned in order: assignment and mappings emptied,
        entries, counts back."""
        self._sdo_write(k, assign, 0, b"\x00")
        for pdo, entries in pdos:
            self._sdo_write(k, pdo, 0, b"\x00")
            for i, e in enumerate(entries):
                self._sdo_write(k, pdo, i + 1, _pack_u(e, 4))
            self._sdo_write(k, pdo, 0, bytes([len(entries)]))
        for i, (pdo, _) in enumerate(pdos):
            self._sdo_write(k, assign, i + 1, _pack_u(pdo, 2))
        self._sdo_write(k, assign, 0, bytes([len(pdos)]))

    # ------------------------------------------------------------------ the exchange

    def _exchange(self) -> int:
        m = self.master
        if self._out_dirty:
            self._out_bytes = bytes(self._out_raw)
            w = self._out_per_drive
            for j, s in enumerate(self.slaves[: self.n]):
                s.output = self._out_bytes[w * j : w * j + w]
            self._out_dirty = False
        m.send_processdata()
        self.wkc = int(m.receive_processdata(self._timeout_us))
        return self.wkc

    def _take_inputs(self) -> None:
        raw = self._in_raw
        for s, (a, b) in zip(self.slaves, self._in_slices, strict=True):
            raw[a:b] = s.input

    def begin_cycle(self, cycle: int) -> bool:
        """Nothing goes out here: the cycle's one exchange is :meth:`read`'s (its time is
        waiting for the frame, not work)."""
        self._cycle = cycle
        self.book.profile_fault = None
        return True

    def _log_image(self, ident: int, raw: bytearray) -> None:
        import can

        log = self._log_frame
        assert log is not None
        t = time.time()
        for a in range(0, len(raw), 64):
            chunk = bytes(raw[a : a + 64])
            msg = can.Message(
                arbitration_id=ident,
                is_extended_id=True,
                is_fd=True,
                data=chunk.ljust(_fd_len(len(chunk)), b"\x00"),
                timestamp=t,
                is_rx=ident == AUDIT_INPUT_ID,
            )
            log(msg)

    def read(self, ev: ReadEvidence, window: ReadWindow) -> None:
        """The cycle's process-data exchange (the outputs decided last cycle out, the inputs
        back), then the inputs into the book."""
        book = self.book
        book.begin_cycle()
        self.last_wait_s = 0.0
        if not self.started:
            book.end_cycle()
            return
        t0 = time.perf_counter()
        try:
            self._exchange()
        except Exception as exc:  # noqa: BLE001 - the transport's failure is evidence
            self.receive_errors += 1
            self.wkc = -1
            ev.receive_errors.append(f"{type(exc).__name__}: {exc}"[:300])
        # the exchange is one frame out and back: its time is the wait for the line
        self.last_wait_s = time.perf_counter() - t0
        if self._log_frame is not None:
            self._log_image(AUDIT_OUTPUT_ID, self._out_raw)
        wkc = self.wkc
        if wkc < 0:
            # not back within the timeout: a lost frame; every source is missing this cycle
            self.frames_lost += 1
            book.end_cycle()
            return
        t_rx = time.perf_counter()
        self._take_inputs()
        if self._log_frame is not None:
            self._log_image(AUDIT_INPUT_ID, self._in_raw)
        if wkc != self.expected_wkc:
            self.wrong_wkc += 1
            book.reject(EthercatRejection.WRONG_WKC, wkc)
            detail: dict[str, Any] = {
                "why": "wrong working counter",
                "expected": self.expected_wkc,
                "actual": wkc,
            }
            not_op = self._not_in_op()
            if not_op:
                detail["subdevices_not_op"] = not_op
                self.al_not_op += 1
            book.fault("BUS_ERROR", detail)
            book.end_cycle()
            return
        self._poll_mailbox()
        self._decode(book, t_rx)
        book.end_cycle()
        self.t_last_fresh = t_rx
        if self._stop_cycle is not None and not self._stop_confirmed:
            self._judge_quick_stop()

    def _decode(self, book: EthercatBook, t_rx: float) -> None:
        """The input image into the book: one structured view, whole-array operations."""
        pos = book.motor_position_rad
        vel = book.motor_velocity_rad_s
        tmp, tmp2 = self._tmp, self._tmp2
        np.multiply(self._position, self._rad_per_inc, out=tmp)
        np.multiply(self._velocity, self._rad_per_inc, out=tmp2)
        step, off, bad = self._step, self._off, self._bad
        if self._jump is not None and book.have_previous and self._vtol is not None:
            np.subtract(tmp, self._prev_pos, out=step)
            np.multiply(step, 1.0 / self.period_s, out=off)
            np.subtract(tmp2, off, out=off)
            np.abs(step, out=self._abs)
            np.greater(self._abs, self._jump, out=bad)
            np.abs(off, out=self._abs)
            np.greater(self._abs, self._vtol, out=self._bad2)
            if bad.any() or self._bad2.any():
                if bad.any():
                    j = int(np.flatnonzero(bad)[0])
                    book.implausible = (j, Quantity.POSITION_JUMP, float(step[j]))
                else:
                    j = int(np.flatnonzero(self._bad2)[0])
                    book.implausible = (j, Quantity.VELOCITY, float(off[j]))
                book.reject(Rejection.IMPLAUSIBLE, j)
                book.have_previous = False
                return
        torque = self._torque
        np.multiply(self._daq_torque, DAQ_TORQUE_SCALE_NM, out=torque)
        if self._trange is not None:
            np.abs(torque, out=self._abs)
            np.greater(self._abs, self._trange, out=bad)
            if bad.any():
                j = int(np.flatnonzero(bad)[0])
                book.implausible = (j, Quantity.TORQUE, float(torque[j]))
                book.reject(Rejection.IMPLAUSIBLE, self.n)
                return
        pos[:] = tmp
        vel[:] = tmp2
        self._prev_pos[:] = tmp
        book.have_previous = True
        book.torque_nm[:] = torque
        np.bitwise_and(self._statusword, 0xFF, out=self._low)
        ds = book.drive_status
        ds[:] = self._status_of[self._low]
        book.daq_status[0] = int(self._daq_status[0])
        if ds.any() or book.daq_status[0]:
            book.status_alarm = True
            for jj in np.flatnonzero(np.isin(ds, _EMCY_STATES)):
                # a drive in fault (or warning) says why in its EMCY: fetch it now
                self._poll_mailbox(int(jj))
        book.all_fresh(t_rx)

    def _not_in_op(self) -> list[dict[str, Any]]:
        import pysoem

        try:
            self.master.read_state()
        except Exception:  # noqa: BLE001
            return []
        return [
            {
                "subdevice": k + 1,
                "name": s.name,
                "al_state": f"0x{s.state:02X}",
                "al_status_code": f"0x{s.al_status:04X}",
                "al_status": pysoem.al_status_code_to_string(s.al_status),
            }
            for k, s in enumerate(self.slaves)
            if s.state != pysoem.OP_STATE
        ]

    def _poll_mailbox(self, k: int | None = None) -> None:
        """Subdevice k's mailbox (default: the next one, round robin, one per cycle):
        emergencies arrive there."""
        if k is None:
            k = self._mbx_next
            self._mbx_next = (k + 1) % len(self.slaves)
        s = self.slaves[k]
        emcy = self._emcy
        try:
            s.mbx_receive()
        except Exception as exc:  # noqa: BLE001 - a mailbox error is evidence
            self.receive_errors += 1
            text = f"{type(exc).__name__}: {exc}"[:300]
            self.book.fault(
                "BUS_ERROR", {"why": "mailbox error", "subdevice": k + 1, "error": text}
            )
        if emcy:
            sub, code, reg = emcy.pop(0)
            self.emcy_received += 1
            self.book.fault(
                "DRIVE_FAULT",
                {
                    "why": "emergency (CoE EMCY)",
                    "subdevice": sub,
                    "joint": sub if sub <= self.n else None,
                    "error_code": f"0x{code:04X}",
                    "error_name": emcy_error_name(code),
                    "error_register": f"0x{reg:02X}",
                },
            )

    def _judge_quick_stop(self) -> None:
        stat = self._statusword
        opt, cat = self.qs_option, self._stop_category
        late = [j + 1 for j in range(self.n) if not stop_confirmed(int(stat[j]), opt, cat)]
        if not late:
            self._stop_confirmed = True
            return
        assert self._stop_cycle is not None
        cycles = self._cycle - self._stop_cycle
        if cycles > self.c.quick_stop_confirm_cycles:
            self.book.fault(
                "DRIVE_FAULT",
                {
                    "why": "quick stop not confirmed",
                    "drives": late,
                    "statuswords": [f"0x{int(stat[j - 1]):04X}" for j in late],
                    "waited_cycles": cycles,
                    "bound_cycles": self.c.quick_stop_confirm_cycles,
                },
            )

    # ------------------------------------------------------------------ send

    def set_stop_reaction(self, reaction: int) -> None:
        """The reaction every following STOP carries (``drivers.tables.encode_reaction``): the
        category as the controlword's command, the release in the 0x2101 byte (module
        docstring). 0, not said: quick stop, release byte 0."""
        category, release = decode_reaction(int(reaction))
        self.stop_reaction = int(reaction)
        self._stop_category = category
        self._stop_word = STOP_CATEGORY_CONTROLWORD[1 if category is None else category]
        self._stop_release = int(release)
        if self._stop_cycle is not None:
            self._put_stop()

    def _put_stop(self) -> None:
        self._controlword[:] = self._stop_word
        self._release[:] = self._stop_release
        self._out_dirty = True

    def write_stop(self, reason_code: int, joint_mask: int, trip_cycle: int) -> bool:
        """The STOP in every drive's outputs (the whole line stops: a collision anywhere
        stops the arm): the controlword of the category asked (quick stop when none is) and
        the release byte; the next exchange carries it."""
        if self._stop_cycle is None:
            self._stop_cycle = self._cycle
            self._put_stop()
        return self.started

    def write_heartbeat(self, nmt_state: int) -> bool:
        """Nothing to send: the cyclic process data is the master's life sign on EtherCAT."""
        return True

    def is_stop(self, ident: int) -> bool:
        return ident == AUDIT_OUTPUT_ID

    def drives_quick_stopped(self) -> bool:
        opt, cat = self.qs_option, self._stop_category
        return self.started and all(stop_confirmed(int(w), opt, cat) for w in self._statusword)

    def describe(self) -> dict[str, Any]:
        rep = self.start_report
        return {
            "profile": self.profile,
            "channel": self.channel,
            "subdevices": [s.name for s in self.slaves],
            "expected_wkc": self.expected_wkc,
            "quick_stop_option_code": self.qs_option,
            "quick_stop_option": QuickStopOption(self.qs_option).name,
            "audit_image_ids": [_hex(AUDIT_OUTPUT_ID), _hex(AUDIT_INPUT_ID)],
            "start": None if rep is None else {"ok": rep.ok, "why": rep.why},
        }

    def counters(self) -> dict[str, int]:
        return {
            "frames_lost": self.frames_lost,
            "wrong_wkc": self.wrong_wkc,
            "subdevice_not_op": self.al_not_op,
            "emcy_received": self.emcy_received,
            "receive_errors": self.receive_errors,
            "send_failures": self.send_failures,
        }

    def shutdown(self) -> str | None:
        """Every subdevice back to INIT, the socket closed; an error said, not raised."""
        m = self.master
        if self.bus is not None:
            try:
                self.bus.shutdown()
            except Exception as exc:  # noqa: BLE001
                return f"{type(exc).__name__}: {exc}"[:300]
        if m is None:
            return None
        try:
            import pysoem

            if self.started:
                m.state = pysoem.INIT_STATE
                m.write_state()
            m.close()
        except Exception as exc:  # noqa: BLE001
            return f"{type(exc).__name__}: {exc}"[:300]
        return None


_AL_NAMES = {"INIT": 1, "PRE-OP": 2, "SAFE-OP": 4, "OP": 8}
#: drive states whose cause an EMCY names (their mailbox is read in the same cycle)
_EMCY_STATES = np.array(
    [
        int(DriveStatus.FAULT),
        int(DriveStatus.FAULT_REACTION_ACTIVE),
        int(DriveStatus.OPERATION_ENABLED_WARNING),
    ]
)


def _sdo_text(exc: BaseException) -> str:
    code = getattr(exc, "abort_code", None)
    if isinstance(code, int):
        from drivers.cia402 import sdo_abort_name

        return f"abort 0x{code:08X} ({sdo_abort_name(code)})"
    return f"{type(exc).__name__}: {exc}"[:300]


def _fd_len(n: int) -> int:
    """The CAN FD data length that holds n bytes."""
    for size in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64):
        if size >= n:
            return size
    return 64
