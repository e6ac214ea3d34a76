"""The ``cia402`` profile: CANopen CiA 402 servo drives and a torque DAQ, through ``canopen``.

Drives on node ids 1..n (one per joint), the strain-gauge DAQ on ``cia402.daq_node_id``, the
daemon the NMT master and SYNC producer, heartbeating as node ``cia402.daemon_node_id``.

**Start-up** (:meth:`Cia402Fieldbus.start`, with ``canopen``'s SDO client and NMT master on a
``can.Notifier`` that runs only during start-up):

1. NMT *reset communication* to all nodes; every node's BOOT_UP (0x700 + id, one byte 0) is
   awaited (``cia402.bootup_timeout_s``);
2. identity 0x1018 sub 1–3 (vendor id, product code, revision) read by SDO and checked against
   the config (``cia402.drive_identity`` / ``daq_identity``);
3. written by SDO: communication cycle period 0x1006 (µs, the cycle's period), SYNC counter
   overflow 0x1019, producer heartbeat time 0x1017, consumer heartbeat time 0x1016 sub 1 (the
   daemon's node and ``cia402.drive_consumer_ms``), quick stop option code 0x605A and halt
   option code 0x605D and the back-off's distance and duration 0x2102 / 0x2103 (drives,
   manufacturer objects, from ``reaction``), and the PDO mapping (:data:`DRIVE_TPDOS`,
   :data:`DAQ_TPDOS`, :data:`DRIVE_RPDOS`, :data:`DRIVE_RELEASE_RPDO`: synchronous TPDOs,
   asynchronous RPDOs for the controlword and the clamp release so a STOP acts on receipt),
   through
   ``canopen``'s ``PdoMap.save``; the DAQ's torque resolution 0x2002 read back;
4. the PDO codecs compiled from ``canopen``'s maps (:mod:`drivers.cia402_codec`);
5. NMT *start* to every node, then each drive walked through the CiA 402 state machine to
   Operation Enabled by controlword RPDOs, the statusword read back by SDO after each step.

Any SDO abort ends the start-up with its code and CiA 301 name (:func:`drivers.cia402.
sdo_abort_name`) in the :class:`StartReport`; the daemon then runs STOPPED and says why.

**Per cycle** no ``canopen`` object is touched: :meth:`begin_cycle` sends SYNC (0 bytes, or 1
byte with the counter 1..0x1019's overflow value when it is set); :meth:`read` drains the
receive queue and routes each frame by COB-ID through a dict built at start-up:

* synchronous TPDOs: decoded by the compiled struct codecs into the θ→q estimator's buffers
  (position, velocity in increments → motor rad; the DAQ's torques in its resolution → Nm);
  a PDO of the wrong length is rejected (``wrong_length``); a second PDO of one COB-ID after
  one SYNC is a second producer (CANopen has no counter or CRC in a PDO: one producer per
  COB-ID is all there is) and a fault, unless it is a backlog caught up (the previous
  cycle's PDO read late: the newer supersedes, :meth:`Cia402Fieldbus._backlog` says how it
  is told without a counter);
* EMCY (0x80 + node): ``DRIVE_FAULT`` with the error code, its CiA 301/402 name
  (:func:`drivers.cia402.emcy_error_name`), the error register; an error reset (code 0) only
  noted;
* heartbeats (0x700 + node, 1 byte CiA 301): the NMT state per node for the judge's consumer
  time; a BOOT_UP or any state other than OPERATIONAL is the judge's ``heartbeat_alarm``;
* a SYNC, NMT command, RPDO or the daemon's heartbeat from another node: ``foreign_master``;
  SDO traffic (a stock tool reading objects) is counted, not judged.

**STOP**: :meth:`write_stop` sends the controlword *quick stop* (0x0002) by RPDO to every drive
in the cycle it is called (the mask is the daemon's; on CANopen every drive stops); the
drives' statusword must show Quick Stop Active (or, for 0x605A options 1–4, Switch On Disabled
after it) within ``cia402.quick_stop_confirm_s``, else ``DRIVE_FAULT`` "quick stop not
confirmed" names the drives.

**The stop reaction** (:meth:`set_stop_reaction`, ``drivers.tables.encode_reaction``), in the
frames of the STOP itself, no SDO at trip time: the stop category is the controlword's command
(:data:`drivers.cia402.STOP_CATEGORY_CONTROLWORD`: 0 disable voltage, 1 quick stop, 2 halt on
Enable Operation; confirmed by Switch On Disabled, Quick Stop Active, Operation Enabled or Quick
Stop Active); the release after a clamp (back off, float), which CiA 402 does not define, is
the manufacturer object 0x2101 "clamp release" (:data:`drivers.cia402.CLAMP_RELEASE_OBJECT`),
mapped into every drive's RPDO2 (:data:`DRIVE_RELEASE_RPDO`) on one COB-ID all drives consume
(:func:`release_cob_id`: 0x300 + the daemon's node id, a slot no device has), sent just before
the controlwords in every STOP that asks a release. A reaction 0 (not said), or one that asks
category 1 and no release, sends the STOP of before byte for byte.
"""

from __future__ import annotations

import math
import struct
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from drivers import DaqStatus, DriveStatus, make_message
from drivers.cia402 import (
    BACK_OFF_DISTANCE_OBJECT,
    RELEASE_TIME_OBJECT,
    STATE_MASKS,
    STOP_CATEGORY_CONTROLWORD,
    Command,
    DriveState,
    HaltOption,
    NmtCommand,
    Od,
    QuickStopOption,
    drive_state,
    emcy_error_name,
    next_command,
    release_parameters,
    sdo_abort_name,
    stop_confirmed,
)
from drivers.cia402_codec import PdoCodec, PdoLayoutError, compile_layout, compile_pdo
from drivers.socketcan_batch import receive_many_function
from drivers.tables import NmtState, StopRelease, decode_reaction
from rtdaemon.config import Config
from rtdaemon.core.plausibility import PlausibilityBounds, Quantity
from rtdaemon.fieldbus.bus_errors import ErrorFrame, decode_error_frame
from rtdaemon.fieldbus.collect import Rejection
from rtdaemon.fieldbus.drain import DrainResult, drain, error_text
from rtdaemon.fieldbus.interface import ReadEvidence, ReadWindow, StartReport

__all__ = [
    "own_frame_ids",
    "stop_frame_ids",
    "DAQ_TPDOS",
    "DRIVE_RELEASE_RPDO",
    "DRIVE_RPDOS",
    "HALT_OPTION",
    "release_cob_id",
    "DRIVE_TPDOS",
    "Cia402Book",
    "Cia402Fieldbus",
    "Cia402Rejection",
    "quick_stop_confirmed",
]

#: the drives' TPDOs (synchronous, every SYNC): the encoder's position and velocity in one,
#: the statusword and torque actual value in the other
DRIVE_TPDOS: tuple[tuple[tuple[int, int], ...], ...] = (
    ((Od.POSITION_ACTUAL_VALUE, 0), (Od.VELOCITY_ACTUAL_VALUE, 0)),
    ((Od.STATUSWORD, 0), (Od.TORQUE_ACTUAL_VALUE, 0)),
)
#: the drives' RPDO: the controlword alone (asynchronous: acted on when received)
DRIVE_RPDOS: tuple[tuple[tuple[int, int], ...], ...] = (((Od.CONTROLWORD, 0),),)
#: the drives' RPDO2: the clamp release (manufacturer object 0x2101), asynchronous, on one
#: COB-ID every drive consumes (:func:`release_cob_id`): one frame per STOP, not n
DRIVE_RELEASE_RPDO: tuple[tuple[int, int], ...] = ((Od.MANUFACTURER_CLAMP_RELEASE, 0),)
#: 0x605D written at start-up: a halt (category 2) ramps on the quick stop deceleration, as a
#: quick stop does, and stays powered in Operation Enabled
HALT_OPTION = HaltOption.SLOW_DOWN_ON_QUICK_STOP_RAMP
#: the DAQ's TPDOs: joint torques 1–4, then 5–7 and the DAQ status (dcra7; n joints: ceil
#: (n / 4) PDOs, the status in the last)
DAQ_TORQUE_OBJECT = int(Od.MANUFACTURER_JOINT_TORQUE)
DAQ_STATUS_OBJECT = 0x2001
DAQ_RESOLUTION_OBJECT = 0x2002
#: RPDO transmission type: asynchronous (manufacturer/event), acted on receipt
RPDO_ASYNC = 255
#: TPDO transmission type: synchronous, every SYNC
TPDO_SYNC_EVERY = 1


def daq_tpdos(n_joints: int) -> tuple[tuple[tuple[int, int], ...], ...]:
    """The DAQ's TPDO mapping for ``n_joints`` (four INTEGER16 torques per PDO)."""
    rows: list[list[tuple[int, int]]] = []
    for j in range(n_joints):
        if j % 4 == 0:
            rows.append([])
        rows[-1].append((DAQ_TORQUE_OBJECT, j + 1))
    if len(rows[-1]) == 4:
        rows.append([])
    rows[-1].append((DAQ_STATUS_OBJECT, 0))
    return tuple(tuple(r) for r in rows)


DAQ_TPDOS = daq_tpdos(7)

_OPERATIONAL = int(NmtState.OPERATIONAL)
_QS_ACTIVE = int(DriveState.QUICK_STOP_ACTIVE)

#: CiA 402 state -> the DriveStatus code the judge reads (warning folded in below)
_DRIVE_STATUS: dict[DriveState, DriveStatus] = {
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


def _status_table() -> list[int]:
    """statusword (its low 7 bits and the warning bit) -> DriveStatus, as one 256-entry list:
    one index per frame on the hot path instead of the mask search."""
    out = []
    for low in range(256):
        state = drive_state(low & 0x7F)
        code = _DRIVE_STATUS[state]
        if code is DriveStatus.OPERATION_ENABLED and low & 0x80:
            code = DriveStatus.OPERATION_ENABLED_WARNING
        out.append(int(code))
    return out


_STATUS_OF_LOW_BYTE = _status_table()
_ = STATE_MASKS  # the table above is Table 30 (drivers.cia402.STATE_MASKS), expanded


def release_cob_id(daemon_node_id: int) -> int:
    """The COB-ID of the drives' release RPDO2: 0x300 + the daemon's node id (RPDO2 of a node
    no device has, in CiA 301's predefined set), one producer (the daemon), every drive a
    consumer."""
    return 0x300 + daemon_node_id


def own_frame_ids(cfg: Config) -> frozenset[int]:
    """The COB-IDs only the daemon sends on a cia402 bus: NMT, SYNC, its heartbeat and the
    drives' RPDOs (what a replay of its log takes as the daemon's own frames)."""
    c = cfg.cia402
    srdo = set(SRDO_STOP_COB_IDS) if c.srdo else set()
    rpdos = {
        0x200 + 0x100 * k + j for k in range(len(DRIVE_RPDOS)) for j in range(1, cfg.n_joints + 1)
    }
    release = release_cob_id(c.daemon_node_id)
    return frozenset({0x000, 0x080, 0x700 + c.daemon_node_id, *rpdos, release, *srdo})


def stop_frame_ids(cfg: Config) -> frozenset[int]:
    """The COB-IDs the STOP goes out on (the drives' controlword RPDOs, the release RPDO)."""
    ids = {0x200 + j for j in range(1, cfg.n_joints + 1)}
    return frozenset({*ids, release_cob_id(cfg.cia402.daemon_node_id)})


class Cia402Rejection:
    """Rejection reasons only CANopen has (beside :class:`~rtdaemon.fieldbus.collect.Rejection`)."""

    #: a second PDO of one COB-ID after one SYNC: two producers (or a babbling node)
    SECOND_PRODUCER = "second_producer"
    #: an SRDO pair whose inverted frame is missing, late (SRVT) or not the inverse
    SRDO_INVALID = "srdo_invalid"


def quick_stop_confirmed(statusword: int, option: int, category: int | None = None) -> bool:
    """:func:`drivers.cia402.stop_confirmed` (kept here by its old name)."""
    return stop_confirmed(statusword, option, category)


class Cia402Book:
    """The cycle's inputs and evidence on CANopen (a :class:`~rtdaemon.fieldbus.interface.
    SourceBook`). Sources: the drives' position/velocity TPDOs (0..n-1), the DAQ's TPDOs
    (n..n+d-1, so ``daq_status[k]`` is source n+k as the judge reads it), then the drives'
    status TPDOs."""

    def __init__(
        self,
        n_joints: int,
        n_daq_pdos: int,
        *,
        motor_position_rad: np.ndarray,
        motor_velocity_rad_s: np.ndarray,
        torque_nm: np.ndarray,
        plausibility: PlausibilityBounds | None,
    ) -> None:
        n = n_joints
        self.n = n
        self.n_sources = 2 * n + n_daq_pdos
        self.source_names = (
            [f"tpdo_position_j{j + 1}" for j in range(n)]
            + [f"tpdo_torque_daq_{k + 1}" for k in range(n_daq_pdos)]
            + [f"tpdo_status_j{j + 1}" for j in range(n)]
        )
        self.motor_position_rad = motor_position_rad
        self.motor_velocity_rad_s = motor_velocity_rad_s
        self.torque_nm = torque_nm
        self.drive_status = np.full(n, int(DriveStatus.SWITCH_ON_DISABLED), dtype=np.int16)
        self.daq_status = np.zeros(n_daq_pdos, dtype=np.int16)
        self.payload_announced: Any = None
        self._got: list[bool] = [False] * self.n_sources
        self._none_got = [False] * self.n_sources
        #: per source: superseded in this read (Cia402Fieldbus._backlog)
        self._superseded: list[bool] = [False] * self.n_sources
        #: PDOs that replaced their source's earlier one in the same read (a backlog)
        self.superseded = 0
        self._t_rx: list[float] = [math.nan] * self.n_sources
        self.n_got = 0
        self.ever_got = np.zeros(self.n_sources, dtype=bool)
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
        self.bus_error: ErrorFrame | None = None
        self.error_frames = 0
        self.error_classes: Counter[str] = Counter()
        self.own_echoes = 0
        self.implausible: tuple[int, str, float] | None = None
        self.plausibility = plausibility
        self.profile_fault: tuple[str, dict[str, Any]] | None = None
        #: the newest statusword per drive (raw, for the quick-stop confirmation)
        self.statusword = [0] * n
        inf = math.inf
        if plausibility is None:
            self._jump_sq = [inf] * n
            self._vtol_sq = [inf] * n
            self._inv_period = 0.0
            self._trange: tuple[float, ...] = (inf,) * n
        else:
            self._jump_sq = [b * b for b in plausibility.jump_motor_rad]
            self._vtol_sq = [b * b for b in plausibility.velocity_motor_rad_s]
            self._inv_period = 1.0 / plausibility.period_s
            self._trange = tuple(plausibility.torque_nm)
        self._nan_list = [math.nan] * n
        self._prev_pos = list(self._nan_list)

    @property
    def complete(self) -> bool:
        return self.n_got == self.n_sources

    @property
    def got(self) -> np.ndarray:
        return np.array(self._got, dtype=bool)

    @property
    def t_rx_s(self) -> np.ndarray:
        return np.array(self._t_rx, dtype=float)

    def begin_cycle(self) -> None:
        self._got[:] = self._none_got
        self._superseded[:] = self._none_got
        self.n_got = 0
        self.rejected_this_cycle = 0
        self.status_alarm = False
        self.bus_error = None
        self.implausible = None
        self.heartbeat_alarm = None
        self.profile_fault = None

    def supersede(self, source: int) -> None:
        """The source's PDO already taken in this read was the previous cycle's (a backlog):
        the one now read replaces it (counted in :attr:`superseded`)."""
        self._got[source] = False
        self.n_got -= 1
        self.accepted -= 1
        self.superseded += 1
        self._superseded[source] = True

    def end_cycle(self) -> None:
        if self.n_got != self.n_sources:
            for j in range(self.n):
                if not self._got[j]:
                    self._prev_pos[j] = math.nan

    def forget_previous(self) -> None:
        self._prev_pos[:] = self._nan_list

    # --------------------------------------------------------------- evidence

    def reject(self, reason: str, can_id: int) -> None:
        self.rejected[reason] += 1
        self.rejected_this_cycle += 1
        self.last_rejection = (reason, can_id)

    def fault(self, code_name: str, detail: dict[str, Any]) -> None:
        """The first profile fault of the cycle is kept (the judge reads one)."""
        if self.profile_fault is None:
            self.profile_fault = (code_name, detail)

    def accept_error_frame(self, can_id: int, data: bytes | bytearray) -> None:
        ef = decode_error_frame(can_id, data)
        self.error_frames += 1
        self.error_classes.update(ef.classes)
        if ef.trip is not None and self.bus_error is None:
            self.bus_error = ef
        self.reject(Rejection.ERROR_FRAME, can_id)

    def fresh(self, source: int, t_rx_s: float) -> None:
        self._t_rx[source] = t_rx_s
        self._got[source] = True
        if not self.all_ever_got and not self.ever_got[source]:
            self.ever_got[source] = True
            self.all_ever_got = bool(self.ever_got.all())
        self.n_got += 1
        self.accepted += 1

    def position(self, j: int, pos: float, vel: float, can_id: int) -> bool:
        """A drive's position/velocity, checked for plausibility (as the native collector)."""
        step = pos - self._prev_pos[j]
        off = vel - step * self._inv_period
        if step * step > self._jump_sq[j] or off * off > self._vtol_sq[j]:
            if self.implausible is None:
                if step * step > self._jump_sq[j]:
                    self.implausible = (j, Quantity.POSITION_JUMP, step)
                else:
                    self.implausible = (j, Quantity.VELOCITY, off)
            self.reject(Rejection.IMPLAUSIBLE, can_id)
            return False
        self._prev_pos[j] = pos
        self.motor_position_rad[j] = pos
        self.motor_velocity_rad_s[j] = vel
        return True

    def torque_implausible(self, first: int, values: list[float], can_id: int) -> bool:
        for i, v in enumerate(values):
            r = self._trange[first + i]
            if v > r or v < -r:
                if self.implausible is None:
                    self.implausible = (first + i, Quantity.TORQUE, v)
                self.reject(Rejection.IMPLAUSIBLE, can_id)
                return True
        return False


class _StartError(Exception):
    """A start-up step failed: ``why`` and the fields for the start event."""

    def __init__(self, why: str, **fields: Any) -> None:
        super().__init__(why)
        self.why = why
        self.fields = fields


# route kinds (ints: one dict lookup and an int compare per frame)
_R_POS, _R_STATUS, _R_DAQ, _R_EMCY, _R_HB, _R_MASTER, _R_SDO, _R_SRDO_N, _R_SRDO_I = range(9)

#: CANopen Safety (EN 50325-5): the daemon's stop SRDO (normal, inverted COB-ID; SRDO 64 of the
#: predefined set 0x101..0x180, every drive consumes it) and the object it carries
SRDO_STOP_COB_IDS = (0x17F, 0x180)
SRDO_STOP_OBJECT = 0x2100
#: its command values (UNSIGNED16): run (the refresh, every heartbeat) and stop
SRDO_RUN, SRDO_STOP = 0x0000, 0x0001
#: 0x13FE "configuration valid" (EN 50325-5: 0xA5 makes the SRDO configuration live)
SRDO_CONFIG_VALID = 0xA5
#: 0x1301 sub 1, information direction
SRDO_TX, SRDO_RX = 1, 2


def srdo_ids(node_id: int, k: int) -> tuple[int, int]:
    """(normal, inverted) COB-ID of a node's SRDO ``k`` (0-based): the predefined set gives node
    n the pair 0x101 + 2 (n - 1), +1; a node's further SRDOs take the next pairs."""
    base = 0x101 + 2 * (node_id - 1) + 2 * k
    return base, base + 1


def _inverse(data: bytes | bytearray) -> bytes:
    return bytes(b ^ 0xFF for b in data)


class Cia402Fieldbus:
    """The cia402 profile (module docstring) on one python-can bus; never raises per cycle."""

    profile = "cia402"

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC,
        *,
        log_frame: Callable[[can.Message], None] | None = None,
        log_frames: Callable[[list[can.Message]], None] | None = None,
        motor_position_rad: np.ndarray,
        motor_velocity_rad_s: np.ndarray,
        torque_nm: np.ndarray,
        plausibility: PlausibilityBounds | None,
    ) -> None:
        import canopen  # configuration only; the cycle never touches it

        from rtdaemon.fieldbus.native import bus_interface, local_frames_policy, log_channel

        self.cfg = cfg
        self.c = c = cfg.cia402
        self.bus = bus
        self.n = n = cfg.n_joints
        self.period_s = cfg.cycle.period_s
        self._log_frame = log_frame
        self._log_frames = log_frames
        self._recv = bus.recv
        # a cycle's queued frames in one call where the transport can (the in-process bus)
        self._recv_many = receive_many_function(bus.recv, bus)
        self._send = bus.send
        kind = bus_interface(bus)
        self.channel = log_channel(bus)
        self._drop_local, _ = local_frames_policy(bus)
        #: received frames carry this host's clock (the SYNC's time compares): _backlog
        self._stamps_trusted = kind in ("virtual", "socketcan")
        self.drive_ids = tuple(range(1, n + 1))
        self.daq_id = c.daq_node_id
        self.node_ids: tuple[int, ...] = (*self.drive_ids, self.daq_id)
        self.daemon_node_id = c.daemon_node_id
        self._daq_pdos = daq_tpdos(n)
        self.book = Cia402Book(
            n,
            len(self._daq_pdos),
            motor_position_rad=motor_position_rad,
            motor_velocity_rad_s=motor_velocity_rad_s,
            torque_nm=torque_nm,
            plausibility=plausibility,
        )
        self.network = canopen.Network(bus)
        self.drives = [
            self.network.add_node(node_id, str(cfg.resolve(c.eds_drive)))
            for node_id in self.drive_ids
        ]
        self.daq = self.network.add_node(self.daq_id, str(cfg.resolve(c.eds_daq)))
        self.last_send_error: tuple[int, str] | None = None
        self.last_wait_s = 0.0
        self.wait_spins = True  # the drain polls an empty queue (interface)
        self._drained = DrainResult()
        self.t_last_fresh = math.nan
        self.frame_budget = 4 * (self.book.n_sources + len(self.node_ids)) + 16
        rev = 2.0 * math.pi / c.position_increments_per_rev
        self._rad_per_inc = rev
        self._daq_nm_per_lsb = 0.01  # read from 0x2002 at start-up
        self._sync_overflow = c.sync_counter_overflow
        self._sync_counter = 0
        self._sync_msg = make_message(0x080, b"", fd=False)
        self._hb_id = 0x700 + self.daemon_node_id
        self._route: dict[int, tuple[int, int, Any]] = {}
        self._sync_t = 0.0  # time.time() just before the cycle's SYNC was handed to the bus
        self._stamp = [0.0] * self.book.n_sources  # msg.timestamp of each source's PDO
        self._rpdo_ids: list[int] = []
        self._cw_codecs: list[PdoCodec] = []
        #: the release RPDO2 (every drive consumes one COB-ID) and what the STOP now carries:
        #: the controlword of the category asked, the release frame (None: none asked)
        self._release_cob = release_cob_id(self.daemon_node_id)
        self._release_codec: PdoCodec | None = None
        self._stop_word = int(Command.QUICK_STOP)
        self._stop_category: int | None = None
        self._release_data: bytes | None = None
        self.stop_reaction = 0
        #: the back-off's parameters the start-up writes to the drives (0x2102 mm, 0x2103 ms)
        self._release_params = release_parameters(
            cfg.reaction.back_off_m, cfg.reaction.release_time_s
        )
        self._codecs: dict[str, PdoCodec] = {}
        #: the cycle of the first quick stop sent (None: none yet)
        self._stop_cycle: int | None = None
        self._stop_confirmed = False
        self._confirm_cycles = max(1, math.ceil(c.quick_stop_confirm_s / self.period_s - 1e-9))
        self.qs_option = c.quick_stop_option_code
        self._cycle = 0
        self.send_failures = 0
        self.receive_errors = 0
        self.sdo_frames = 0
        self.emcy_received = 0
        self.started = False
        self.start_report: StartReport | None = None
        #: CANopen Safety: the STOP and the torques as SRDOs (cia402.srdo)
        self.srdo = c.srdo
        self._stop_srdo = compile_layout(SRDO_STOP_COB_IDS[0], [(SRDO_STOP_OBJECT, 0, 0, 16, 0x06)])
        self._srdo_normal: list[bytes | None] = [None] * len(self._daq_pdos)
        self._srdo_t: list[float] = [0.0] * len(self._daq_pdos)
        self._srvt_s = c.srdo_srvt_ms * 1e-3
        #: a recorded log played back (rtdaemon.tools.replay): the live run configured the
        #: devices; the log starts at its first SYNC
        self.replay = bool(getattr(bus, "replay", False))
        self.mapping: dict[str, list[str]] = {}
        try:
            self._lay_out()
            self._build_route(self.mapping)
        except _StartError as exc:
            # an EDS that cannot carry the mapping: said by start(), which fails the same way
            self._layout_error: str | None = exc.why
        else:
            self._layout_error = None

    # ------------------------------------------------------------------ start-up

    def self_test(self) -> tuple[bool, str]:
        from rtdaemon.fieldbus.bus_errors import error_frame_self_test
        from rtdaemon.fieldbus.native import bus_interface

        return error_frame_self_test(self.bus, bus_interface(self.bus))

    def start(self) -> StartReport:
        """Bring every node to operation (module docstring); never raises."""
        import canopen

        if self._layout_error is not None:
            return self._report(StartReport(False, self._layout_error, {}))
        if self.replay:
            self.started = True
            return self._report(
                StartReport(
                    True,
                    "",
                    {
                        "profile": self.profile,
                        "replay": "the recorded run configured the devices; not again",
                        "pdo_mapping": self.mapping,
                    },
                )
            )
        notifier = can.Notifier(self.bus, self.network.listeners, timeout=0.01)
        self.network.notifier = notifier
        try:
            fields = self._start_up()
            report = StartReport(True, "", fields)
        except _StartError as exc:
            report = StartReport(False, exc.why, exc.fields)
        except canopen.SdoAbortedError as exc:  # a step not wrapped below
            report = StartReport(
                False,
                f"SDO abort 0x{exc.code:08X}: {sdo_abort_name(exc.code)}",
                {"sdo_abort_code": f"0x{exc.code:08X}", "sdo_abort": sdo_abort_name(exc.code)},
            )
        except Exception as exc:  # noqa: BLE001 - a start that failed is a report, not a crash
            report = StartReport(False, error_text(exc), {"error": error_text(exc)})
        finally:
            notifier.stop(timeout=1.0)
            self.network.notifier = None
        return self._report(report)

    def _report(self, report: StartReport) -> StartReport:
        self.start_report = report
        self.started = report.ok
        if not report.ok:
            report.fields.setdefault("why", report.why)
            report.fields.setdefault("profile", self.profile)
        return report

    def _sdo(self, node_id: int, what: str, fn: Callable[[], Any]) -> Any:
        """One SDO transfer; an abort or no answer ends the start-up, named."""
        import canopen

        try:
            return fn()
        except canopen.SdoAbortedError as exc:
            name = sdo_abort_name(exc.code)
            raise _StartError(
                f"node {node_id}: SDO abort 0x{exc.code:08X} ({name}) on {what}",
                node=node_id,
                object=what,
                sdo_abort_code=f"0x{exc.code:08X}",
                sdo_abort=name,
            ) from exc
        except canopen.SdoCommunicationError as exc:
            raise _StartError(
                f"node {node_id}: no SDO answer on {what} ({exc})", node=node_id, object=what
            ) from exc

    def _upload(self, node_id: int, index: int, sub: int) -> bytes:
        sdo = self.network[node_id].sdo
        what = f"0x{index:04X}:{sub:02X}"
        return bytes(self._sdo(node_id, what, lambda: sdo.upload(index, sub)))

    def _download(self, node_id: int, index: int, sub: int, data: bytes) -> None:
        sdo = self.network[node_id].sdo
        what = f"0x{index:04X}:{sub:02X}"
        self._sdo(node_id, what, lambda: sdo.download(index, sub, data))

    def _start_up(self) -> dict[str, Any]:
        c = self.c
        node_ids = self.node_ids
        for remote in (*self.drives, self.daq):
            remote.sdo.RESPONSE_TIMEOUT = c.sdo_timeout_s
        # 1. reset communication, every BOOT_UP awaited
        booted: set[int] = set()

        def on_bootup(can_id: int, data: bytearray, timestamp: float) -> None:
            if len(data) == 1 and data[0] == 0:
                booted.add(can_id - 0x700)

        for node_id in node_ids:
            self.network.subscribe(0x700 + node_id, on_bootup)
        try:
            self._put(0x000, bytes([NmtCommand.RESET_COMMUNICATION, 0]))
            deadline = time.monotonic() + c.bootup_timeout_s
            while time.monotonic() < deadline and len(booted) < len(node_ids):
                time.sleep(0.001)
        finally:
            for node_id in node_ids:
                self.network.unsubscribe(0x700 + node_id, on_bootup)
        missing = sorted(set(node_ids) - booted)
        if missing:
            raise _StartError(
                f"no BOOT_UP from node(s) {missing} within {c.bootup_timeout_s:g} s after NMT "
                "reset communication",
                nodes_missing=missing,
            )
        # 2. identity
        identity: dict[str, Any] = {}
        for node_id in node_ids:
            want = c.daq_identity if node_id == self.daq_id else c.drive_identity
            vals = [
                struct.unpack_from("<I", self._upload(node_id, 0x1018, sub))[0] for sub in (1, 2, 3)
            ]
            identity[str(node_id)] = [f"0x{v:08X}" for v in vals]
            fields = ("vendor_id", "product_code", "revision")
            for name, v, w in zip(fields, vals, want, strict=False):
                if v != w:
                    raise _StartError(
                        f"node {node_id}: identity 0x1018 {name} 0x{v:08X}, the config says "
                        f"0x{w:08X}",
                        node=node_id,
                        object="0x1018",
                        identity_field=name,
                        device=f"0x{v:08X}",
                        expected=f"0x{w:08X}",
                    )
        # 3. communication parameters
        period_us = int(round(self.period_s * 1e6))
        consumer = (self.daemon_node_id << 16) | c.drive_consumer_ms
        for node_id in node_ids:
            self._download(node_id, 0x1006, 0, struct.pack("<I", period_us))
            self._download(node_id, 0x1019, 0, struct.pack("<B", c.sync_counter_overflow))
            self._download(node_id, 0x1017, 0, struct.pack("<H", c.heartbeat_ms))
            self._download(node_id, 0x1016, 1, struct.pack("<I", consumer))
            if node_id != self.daq_id:
                self._download(node_id, 0x605A, 0, struct.pack("<h", self.qs_option))
                self._download(node_id, 0x605D, 0, struct.pack("<h", int(HALT_OPTION)))
                params = (BACK_OFF_DISTANCE_OBJECT, RELEASE_TIME_OBJECT)
                for index, value in zip(params, self._release_params, strict=True):
                    self._download(node_id, index, 0, struct.pack("<H", value))
        # the DAQ's torque resolution
        raw = self._upload(self.daq_id, DAQ_RESOLUTION_OBJECT, 0)
        self._daq_nm_per_lsb = struct.unpack_from("<H", raw)[0] * 1e-3
        # PDO mapping through canopen (it writes 0x1400.., 0x1600.., 0x1800.., 0x1A00.. by SDO)
        self._lay_out()
        for node_id, pdo, _, _, _ in self._pdo_plan():
            self._sdo(node_id, f"{pdo.name} mapping", pdo.save)
        mapping: dict[str, list[str]] = {}
        # 4. compiled codecs and the route
        self._build_route(mapping)
        if self.srdo:
            self._configure_srdo()
        # 5. NMT start, then the state machines
        self._put(0x000, bytes([NmtCommand.START_REMOTE_NODE, 0]))
        states = {}
        for j, node_id in enumerate(self.drive_ids):
            states[str(node_id)] = self._enable(j, node_id).name
        return {
            "profile": self.profile,
            "nodes": list(self.node_ids),
            "identity": identity,
            "pdo_mapping": mapping,
            "communication_cycle_us": period_us,
            "sync_counter_overflow": c.sync_counter_overflow,
            "heartbeat_ms": c.heartbeat_ms,
            "drive_consumer_ms": c.drive_consumer_ms,
            "quick_stop_option_code": QuickStopOption(self.qs_option).name,
            "daq_torque_lsb_nm": self._daq_nm_per_lsb,
            "drive_states": states,
        }

    def _configure_srdo(self) -> None:
        """EN 50325-5 by SDO: every drive consumes the daemon's stop SRDO (SCT, SRVT, the two
        COB-IDs, the mapping), the DAQ produces its torques as SRDOs; 0x13FE = 0xA5 on each."""
        c = self.c
        pack = struct.pack
        for node_id in self.drive_ids:
            normal, inverted = SRDO_STOP_COB_IDS
            self._download(node_id, 0x1301, 1, pack("<B", SRDO_RX))
            self._download(node_id, 0x1301, 2, pack("<H", c.srdo_stop_sct_ms))
            self._download(node_id, 0x1301, 3, pack("<B", c.srdo_srvt_ms))
            self._download(node_id, 0x1301, 5, pack("<I", normal))
            self._download(node_id, 0x1301, 6, pack("<I", inverted))
            entry = (SRDO_STOP_OBJECT << 16) | 16
            self._download(node_id, 0x1381, 0, pack("<B", 0))
            self._download(node_id, 0x1381, 1, pack("<I", entry))
            self._download(node_id, 0x1381, 2, pack("<I", entry))
            self._download(node_id, 0x1381, 0, pack("<B", 2))
            self._download(node_id, 0x13FE, 0, pack("<B", SRDO_CONFIG_VALID))
        sct_ms = max(1, int(round(self.period_s * 1e3)))
        for k, objs in enumerate(self._daq_pdos):
            normal, inverted = srdo_ids(self.daq_id, k)
            idx = 0x1301 + k
            self._download(self.daq_id, idx, 1, pack("<B", SRDO_TX))
            self._download(self.daq_id, idx, 2, pack("<H", sct_ms))
            self._download(self.daq_id, idx, 3, pack("<B", c.srdo_srvt_ms))
            self._download(self.daq_id, idx, 5, pack("<I", normal))
            self._download(self.daq_id, idx, 6, pack("<I", inverted))
            sizes = {DAQ_TORQUE_OBJECT: 16, DAQ_STATUS_OBJECT: 8}
            self._download(self.daq_id, 0x1381 + k, 0, pack("<B", 0))
            sub = 1
            for index, subindex in objs:
                entry = (index << 16) | (subindex << 8) | sizes[index]
                for _ in range(2):  # normal, then inverted: the same object
                    self._download(self.daq_id, 0x1381 + k, sub, pack("<I", entry))
                    sub += 1
            self._download(self.daq_id, 0x1381 + k, 0, pack("<B", sub - 1))
        self._download(self.daq_id, 0x13FE, 0, pack("<B", SRDO_CONFIG_VALID))

    def _pdo_plan(self) -> list[tuple[int, Any, tuple[tuple[int, int], ...], int, int]]:
        """Every PDO the profile maps: (node id, canopen PdoMap, objects, transmission type,
        COB-ID)."""
        plan = []
        for node_id in self.node_ids:
            node = self.network[node_id]
            daq = node_id == self.daq_id
            for k, objs in enumerate(self._daq_pdos if daq else DRIVE_TPDOS):
                cob = 0x180 + 0x100 * k + node_id
                plan.append((node_id, node.tpdo[k + 1], objs, TPDO_SYNC_EVERY, cob))
            if not daq:
                for k, objs in enumerate(DRIVE_RPDOS):
                    cob = 0x200 + 0x100 * k + node_id
                    plan.append((node_id, node.rpdo[k + 1], objs, RPDO_ASYNC, cob))
                release = node.rpdo[len(DRIVE_RPDOS) + 1]
                plan.append((node_id, release, DRIVE_RELEASE_RPDO, RPDO_ASYNC, self._release_cob))
        return plan

    def _lay_out(self) -> None:
        """The mapping into canopen's PdoMaps, without a bus (the EDS says the objects'
        types): the codecs and the route exist from construction, so a STOP goes out even when
        the start-up fails, and a replay decodes without one."""
        for node_id, pdo, objs, trans, cob in self._pdo_plan():
            pdo.clear()
            try:
                for index, sub in objs:
                    pdo.add_variable(index, sub)
            except KeyError as exc:
                raise _StartError(
                    f"node {node_id}: its EDS has no object {exc} to map", node=node_id
                ) from exc
            pdo.cob_id = cob
            pdo.trans_type = trans
            # with SRDOs the DAQ's torques go as SRDO pairs: its TPDOs are switched off
            pdo.enabled = not (self.srdo and node_id == self.daq_id)

    def _build_route(self, mapping: dict[str, list[str]]) -> None:
        route: dict[int, tuple[int, int, Any]] = {}
        self._cw_codecs = []
        self._rpdo_ids = []
        try:
            for j, node in enumerate(self.drives):
                pos = compile_pdo(node.tpdo[1])
                st = compile_pdo(node.tpdo[2])
                route[pos.cob_id] = (_R_POS, j, pos)
                route[st.cob_id] = (_R_STATUS, j, st)
                cw = compile_pdo(node.rpdo[1])
                self._cw_codecs.append(cw)
                self._rpdo_ids.append(cw.cob_id)
                for codec in (pos, st, cw):
                    mapping[f"0x{codec.cob_id:03X}"] = list(codec.names)
                # the release RPDO2: one COB-ID, the same layout on every drive
                self._release_codec = compile_pdo(node.rpdo[len(DRIVE_RPDOS) + 1])
            if self._release_codec is not None:
                rel = self._release_codec
                mapping[f"0x{rel.cob_id:03X} (every drive)"] = list(rel.names)
            first = 0
            for k in range(len(self._daq_pdos)):
                codec = compile_pdo(self.daq.tpdo[k + 1])
                if self.srdo:
                    # the same objects as SRDO k: the normal frame, then its inverse
                    normal, inverted = srdo_ids(self.daq_id, k)
                    route[normal] = (_R_SRDO_N, k, None)
                    route[inverted] = (_R_SRDO_I, k, (codec, first))
                    mapping[f"0x{normal:03X}/0x{inverted:03X} SRDO"] = list(codec.names)
                else:
                    route[codec.cob_id] = (_R_DAQ, k, (codec, first))
                    mapping[f"0x{codec.cob_id:03X}"] = list(codec.names)
                first += sum(1 for idx, _ in codec.objects if idx == DAQ_TORQUE_OBJECT)
        except PdoLayoutError as exc:
            raise _StartError(f"PDO mapping not decodable: {exc}") from exc
        for node_id in self.node_ids:
            route[0x080 + node_id] = (_R_EMCY, node_id, None)
            route[0x700 + node_id] = (_R_HB, node_id, None)
        srdo_own = SRDO_STOP_COB_IDS if self.srdo else ()
        for cob in (0x000, 0x080, self._hb_id, *self._rpdo_ids, self._release_cob, *srdo_own):
            route[cob] = (_R_MASTER, 0, None)
        for node_id in range(1, 128):
            route.setdefault(0x580 + node_id, (_R_SDO, node_id, None))
            route.setdefault(0x600 + node_id, (_R_SDO, node_id, None))
        self._route = route

    def _controlword(self, j: int, word: int) -> bool:
        codec = self._cw_codecs[j]
        return self._put(codec.cob_id, codec.encode(word))

    def _enable(self, j: int, node_id: int) -> DriveState:
        """Walk drive ``j`` to Operation Enabled by controlword RPDOs (statusword by SDO)."""
        deadline = time.monotonic() + self.c.enable_timeout_s
        state = DriveState.UNKNOWN
        while True:
            word = struct.unpack_from("<H", self._upload(node_id, 0x6041, 0))[0]
            state = drive_state(word)
            self.book.statusword[j] = word
            self.book.drive_status[j] = _STATUS_OF_LOW_BYTE[word & 0xFF]
            if state is DriveState.OPERATION_ENABLED:
                return state
            cmd = next_command(state)
            if cmd is None or time.monotonic() > deadline:
                raise _StartError(
                    f"drive {node_id} not brought to OPERATION_ENABLED: it stays "
                    f"{state.name} (statusword 0x{word:04X})",
                    node=node_id,
                    drive_state=state.name,
                    statusword=f"0x{word:04X}",
                )
            if cmd is Command.FAULT_RESET:
                self._controlword(j, 0)  # the reset acts on bit 7's rising edge
            self._controlword(j, int(cmd))
            time.sleep(0.001)

    # ------------------------------------------------------------------ per cycle

    def _put(self, can_id: int, data: bytes) -> bool:
        msg = make_message(can_id, data, fd=False)
        msg.is_rx = False
        try:
            self._send(msg)
        except Exception as exc:  # noqa: BLE001 - a refused frame is evidence, not a crash
            self.send_failures += 1
            self.last_send_error = (can_id, error_text(exc))
            return False
        msg.timestamp = time.time()
        msg.channel = self.channel
        if self._log_frame is not None:
            self._log_frame(msg)
        return True

    def begin_cycle(self, cycle: int) -> bool:
        """SYNC: 0 bytes, or the counter 1..overflow when 0x1019 is set (CiA 301)."""
        self._cycle = cycle
        if self._sync_overflow:
            self._sync_counter = self._sync_counter % self._sync_overflow + 1
            data = bytes((self._sync_counter,))
        else:
            data = b""
        self._sync_t = time.time()
        return self._put(0x080, data)

    def read(self, ev: ReadEvidence, window: ReadWindow) -> None:
        """The cycle's frames, routed by COB-ID (:func:`rtdaemon.fieldbus.drain.drain` bounds
        the read as on the native profile), then the quick stop's confirmation judged."""
        book = self.book
        book.begin_cycle()
        r = drain(
            self._recv,
            ev,
            window,
            self.frame_budget,
            book,
            self._accept,
            self._log_frame,
            self._drained,
            recv_many=self._recv_many,
            log_many=self._log_frames,
        )
        self.receive_errors += r.receive_errors
        self.last_wait_s = r.wait_s
        book.end_cycle()
        self.t_last_fresh = r.t_last_fresh
        if self._stop_cycle is not None and not self._stop_confirmed:
            self._judge_quick_stop()

    def _accept(self, msg: can.Message, t_rx: float) -> bool:
        """One frame by its COB-ID; True when it brought fresh values for a source."""
        book = self.book
        can_id = msg.arbitration_id
        if msg.is_error_frame:
            book.accept_error_frame(can_id, msg.data)
            return False
        if not msg.is_rx and self._drop_local:
            if (
                can_id == 0x080
                or can_id == self._hb_id
                or can_id in self._rpdo_ids
                or can_id == self._release_cob
            ):
                book.own_echoes += 1
            else:
                book.reject(Rejection.OWN_FRAME, can_id)
            return False
        r = self._route.get(can_id)
        if r is None:
            book.reject(Rejection.UNKNOWN_ID, can_id)
            return False
        kind, idx, codec = r
        data = msg.data
        got = book._got
        if kind == _R_POS:
            vals = codec.decode(data)
            if vals is None:
                book.reject(Rejection.WRONG_LENGTH, can_id)
            elif got[idx] and not self._backlog(idx):
                self._second_producer(can_id, idx)
            else:
                rad = self._rad_per_inc
                if book.position(idx, vals[0] * rad, vals[1] * rad, can_id):
                    book.fresh(idx, t_rx)
                    self._stamp[idx] = msg.timestamp
                    return True
            return False
        if kind == _R_STATUS:
            vals = codec.decode(data)
            src = book.n + len(book.daq_status) + idx
            if vals is None:
                book.reject(Rejection.WRONG_LENGTH, can_id)
            elif got[src] and not self._backlog(src):
                self._second_producer(can_id, src)
            else:
                word = vals[0]
                book.statusword[idx] = word
                code = _STATUS_OF_LOW_BYTE[word & 0xFF]
                book.drive_status[idx] = code
                if code:
                    book.status_alarm = True
                book.fresh(src, t_rx)
                self._stamp[src] = msg.timestamp
                return True
            return False
        if kind == _R_DAQ:
            self._daq(idx, codec, msg, t_rx)
            return bool(got[book.n + idx])
        if kind == _R_SRDO_N:
            self._srdo_normal[idx] = bytes(data)
            self._srdo_t[idx] = t_rx
            return False
        if kind == _R_SRDO_I:
            return bool(self._srdo_pair(idx, codec, msg, t_rx) and got[book.n + idx])
        if kind == _R_EMCY:
            self._emcy(idx, data, can_id)
        elif kind == _R_HB:
            self._heartbeat(idx, data, can_id, t_rx)
        elif kind == _R_MASTER:
            self._foreign_master(can_id)
        else:
            self.sdo_frames += 1
        return False

    def _backlog(self, source: int) -> bool:
        """Whether a second PDO of ``source`` in this read is a backlog caught up (True: the
        first is superseded) rather than a second producer (False).

        CANopen gives a PDO no counter, so the order is told by time where the bus stamps
        frames on this host's clock (``virtual``, ``socketcan``: the first PDO stamped before
        this cycle's SYNC went out was the previous cycle's, read late; one stamped after it
        cannot be, and the second is a second producer at once). ``udp_multicast`` (the
        simulation's cross-process transport) carries the sender's stamp, which says nothing
        here: there the newer PDO always supersedes, and a second producer is not detected
        (README, "CiA 402 over CANopen")."""
        book = self.book
        if self._stamps_trusted:
            if book._superseded[source] or not self._stamp[source] < self._sync_t:
                return False
        book.supersede(source)
        return True

    def _foreign_master(self, can_id: int) -> None:
        """A SYNC, NMT command, RPDO or the daemon's heartbeat from another node: judged as
        such before what follows from it (the drives answer a foreign SYNC with a second set of
        TPDOs, which would otherwise be named first as second producers)."""
        book = self.book
        book.reject(Rejection.FOREIGN_MASTER, can_id)
        book.fault(
            "FOREIGN_MASTER",
            {
                "cob_id": f"0x{can_id:03X}",
                "why": "another node sends a frame only the daemon may send (SYNC, NMT, "
                "an RPDO to a drive, the daemon's heartbeat)",
            },
        )

    def _second_producer(self, can_id: int, source: int) -> None:
        book = self.book
        book.reject(Cia402Rejection.SECOND_PRODUCER, can_id)
        book.fault(
            "BAD_FRAMES",
            {
                "reason": Cia402Rejection.SECOND_PRODUCER,
                "cob_id": f"0x{can_id:03X}",
                "source": book.source_names[source],
                "why": "two PDOs of one COB-ID after one SYNC: CANopen allows one producer "
                "per COB-ID and a PDO has no counter or CRC to tell them apart",
            },
        )

    def _daq(
        self, k: int, codec_first: tuple[PdoCodec, int], msg: can.Message, t_rx: float
    ) -> None:
        book = self.book
        codec, first = codec_first
        can_id = msg.arbitration_id
        src = book.n + k
        vals = codec.decode(msg.data)
        if vals is None:
            book.reject(Rejection.WRONG_LENGTH, can_id)
            return
        if book._got[src] and not self._backlog(src):
            self._second_producer(can_id, src)
            return
        lsb = self._daq_nm_per_lsb
        objs = codec.objects
        torques = [
            v * lsb for v, (idx, _) in zip(vals, objs, strict=True) if idx == DAQ_TORQUE_OBJECT
        ]
        if book.torque_implausible(first, torques, can_id):
            return
        book.torque_nm[first : first + len(torques)] = torques
        if objs[-1][0] == DAQ_STATUS_OBJECT:
            status = vals[-1]
            for i in range(len(book.daq_status)):
                book.daq_status[i] = status
            if status != DaqStatus.OK:
                book.status_alarm = True
        book.fresh(src, t_rx)
        self._stamp[src] = msg.timestamp

    def _srdo_pair(
        self, k: int, codec_first: tuple[PdoCodec, int], msg: can.Message, t_rx: float
    ) -> bool:
        """The inverted frame of the DAQ's SRDO ``k``: with its normal frame (read in this read
        or, split by the cycle's deadline, the one before), the same length, every bit
        inverted, within SRVT of it; then the normal data are the torques.
        Anything else is a corrupt safety frame pair: rejected and a fault (BAD_FRAMES)."""
        book = self.book
        normal = self._srdo_normal[k]
        can_id = msg.arbitration_id
        why = None
        if normal is None:
            why = "inverted frame without its normal frame"
        elif _inverse(msg.data) != normal:
            why = "the inverted frame is not the bitwise inverse of the normal one"
        elif t_rx - self._srdo_t[k] > self._srvt_s:
            why = f"the inverted frame came {t_rx - self._srdo_t[k]:.4f} s after (SRVT)"
        if why is not None:
            book.reject(Cia402Rejection.SRDO_INVALID, can_id)
            book.fault(
                "BAD_FRAMES",
                {
                    "reason": Cia402Rejection.SRDO_INVALID,
                    "cob_id": f"0x{can_id:03X}",
                    "source": book.source_names[book.n + k],
                    "why": why,
                },
            )
            return False
        self._srdo_normal[k] = None
        assert normal is not None
        fake = can.Message(arbitration_id=can_id, data=normal, timestamp=msg.timestamp)
        self._daq(k, codec_first, fake, t_rx)
        return True

    def _send_stop_srdo(self, command: int) -> bool:
        data = self._stop_srdo.encode(command)
        normal, inverted = SRDO_STOP_COB_IDS
        return self._put(normal, data) and self._put(inverted, _inverse(data))

    def _emcy(self, node: int, data: bytes | bytearray, can_id: int) -> None:
        book = self.book
        if len(data) != 8:
            book.reject(Rejection.WRONG_LENGTH, can_id)
            return
        self.emcy_received += 1
        code, register = struct.unpack_from("<HB", data)
        if code == 0:
            return  # error reset / no error: the statusword says the rest
        book.fault(
            "DRIVE_FAULT",
            {
                "node": node,
                "emcy_code": f"0x{code:04X}",
                "emcy_name": emcy_error_name(code),
                "error_register": f"0x{register:02X}",
                "vendor_data": bytes(data[3:8]).hex(),
            },
        )

    def _heartbeat(self, node: int, data: bytes | bytearray, can_id: int, t_rx: float) -> None:
        book = self.book
        if len(data) != 1:
            book.reject(Rejection.WRONG_LENGTH, can_id)
            return
        state = data[0] & 0x7F  # bit 7 is the node-guarding toggle, never set in a heartbeat
        book.heartbeat_state[node] = state
        book.heartbeat_t_rx_s[node] = t_rx
        book.heartbeat_news = True
        if state != _OPERATIONAL and book.heartbeat_alarm is None:
            book.heartbeat_alarm = (node, state)

    def _judge_quick_stop(self) -> None:
        """Every drive's statusword confirms the quick stop within the bound (cycles since the
        first quick stop was sent, counted from the cycle after it: its TPDOs answer the next
        SYNC)."""
        book = self.book
        opt, cat = self.qs_option, self._stop_category
        late = [
            j + 1 for j in range(self.n) if not quick_stop_confirmed(book.statusword[j], opt, cat)
        ]
        if not late:
            self._stop_confirmed = True
            return
        assert self._stop_cycle is not None
        cycles = self._cycle - self._stop_cycle
        if cycles > self._confirm_cycles:
            waited = cycles * self.period_s
            book.fault(
                "DRIVE_FAULT",
                {
                    "why": "quick stop not confirmed",
                    "drives": late,
                    "statuswords": [f"0x{book.statusword[j - 1]:04X}" for j in late],
                    "waited_s": round(waited, 6),
                    "bound_s": self.c.quick_stop_confirm_s,
                },
            )

    def set_stop_reaction(self, reaction: int) -> None:
        """The reaction every following STOP carries (``drivers.tables.encode_reaction``): the
        category as the controlword's command, a release in the release RPDO2 (module
        docstring). 0, not said: the quick stop of before, nothing more."""
        category, release = decode_reaction(int(reaction))
        self.stop_reaction = int(reaction)
        self._stop_category = category
        self._stop_word = STOP_CATEGORY_CONTROLWORD[1 if category is None else category]
        codec = self._release_codec
        if release is StopRelease.NONE or codec is None:
            self._release_data = None
        else:
            self._release_data = codec.encode(int(release))

    def write_stop(self, reason_code: int, joint_mask: int, trip_cycle: int) -> bool:
        """The STOP to every drive by RPDO: the release RPDO2 first when one is asked, then the
        controlword of the category asked (quick stop, 0x0002, when none is); the confirmation
        is judged from the statuswords (module docstring)."""
        ok = True
        word = self._stop_word
        if self._release_data is not None:
            ok = self._put(self._release_cob, self._release_data)
        for j in range(self.n):
            ok = self._controlword(j, word) and ok
        if self.srdo:
            ok = self._send_stop_srdo(SRDO_STOP) and ok
        if self._stop_cycle is None:
            self._stop_cycle = self._cycle
        return ok

    def write_heartbeat(self, nmt_state: int) -> bool:
        ok = self._put(self._hb_id, bytes((nmt_state & 0x7F,)))
        if self.srdo and self._stop_cycle is None:
            # the stop SRDO's refresh (the drives' SCT): "run" until the first STOP; from then
            # on write_stop sends "stop" every cycle
            ok = self._send_stop_srdo(SRDO_RUN) and ok
        return ok

    def is_stop(self, ident: int) -> bool:
        return (
            ident in self._rpdo_ids
            or ident == self._release_cob
            or (self.srdo and ident in SRDO_STOP_COB_IDS)
        )

    def drives_quick_stopped(self) -> bool:
        book = self.book
        opt, cat = self.qs_option, self._stop_category
        return all(quick_stop_confirmed(w, opt, cat) for w in book.statusword)

    def describe(self) -> dict[str, Any]:
        rep = self.start_report
        return {
            "profile": self.profile,
            "nodes": list(self.node_ids),
            "daemon_node_id": self.daemon_node_id,
            "eds_drive": self.c.eds_drive,
            "eds_daq": self.c.eds_daq,
            "sync_counter_overflow": self._sync_overflow,
            "start": None if rep is None else {"ok": rep.ok, "why": rep.why},
        }

    def counters(self) -> dict[str, int]:
        return {
            "send_failures": self.send_failures,
            "receive_errors": self.receive_errors,
            "sdo_frames": self.sdo_frames,
            "emcy_received": self.emcy_received,
        }

    def shutdown(self) -> str | None:
        try:
            self.bus.shutdown()
        except Exception as exc:  # noqa: BLE001
            return error_text(exc)
        return None
