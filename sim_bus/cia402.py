"""Simulated CiA 402 drives and a torque DAQ: each a ``canopen`` LocalNode on the shipped EDS.

:class:`Cia402SimNode` is :class:`sim_bus.node.SimNode` (the same flexible-joint plant,
sensors, controller, contacts and ground truth) speaking CANopen instead of the native frame
set. Per node (drives 1..n, the DAQ on ``cia402.daq_node_id``), a ``canopen.LocalNode`` built
from ``cia402.eds_drive`` / ``eds_daq`` gives:

* the **SDO server** (``canopen``'s): a stock CANopen tool reads 0x1018, 0x6041 or the PDO
  mapping and writes the communication parameters; what the daemon writes lands in the node's
  object dictionary and is what the node then does (0x1006, 0x1016, 0x1017, 0x1019, 0x605A,
  the PDO mapping, read back at NMT start and compiled with the daemon's own codec compiler);
* the **NMT slave** (``canopen``'s state handling): reset communication sends BOOT_UP (one byte
  0), restores the communication area to the EDS and enters PRE-OPERATIONAL; start enters
  OPERATIONAL, where the TPDOs go out. The heartbeat producer runs in plant time (SYNCs x
  period, not canopen's wall-clock thread), every 0x1017 ms, one byte state, staggered by node;
* the **heartbeat consumer** (0x1016 sub 1: the daemon's node and time) and the SYNC watch
  (0x1006 x 3 in :meth:`run_standalone`'s wall time): on expiry every drive sends EMCY 0x8130
  (heartbeat error), enters FAULT and the arm brakes (category 1), as
  :meth:`SimNode._lose_daemon` does for the native drives;
* the **EMCY producer**: :meth:`Cia402SimNode.inject_fault` sends an EMCY and puts a drive in
  FAULT (the arm brakes); fault reset (controlword bit 7) leaves FAULT for Switch On Disabled;
* the **CiA 402 state machine** per drive (controlword RPDO, asynchronous: acted on receipt):
  Switch On Disabled → Ready To Switch On → Switched On → Operation Enabled; quick stop →
  Quick Stop Active, the arm braking per 0x605A (options 5–8 stay there; 1–4 go on to Switch
  On Disabled once the arm holds; 0, coast, is braked too: the plant has no free-wheel model);
* **the stop reaction** the daemon's STOP carries (``drivers.cia402.STOP_CATEGORY_CONTROLWORD``):
  the controlword's command is the IEC 60204-1 category the arm stops in (disable voltage 0,
  quick stop 1, halt 2: the drive stays in Operation Enabled), and the release RPDO2
  (manufacturer object 0x2101, one COB-ID every drive consumes) asks the release after a clamp
  (back off, float), begun when the arm holds, by a drive still powered (Quick Stop Active, or
  halted in Operation Enabled: not one in Switch On Disabled), over the distance and time the
  daemon wrote to 0x2102 / 0x2103 at start-up. Both go to
  :meth:`SimNode.stop_reaction` / :meth:`SimNode.ask_release`, the native drives' own;
* **synchronous TPDOs on SYNC** (transmission type 1..240 every that many SYNCs), each
  encoded by the struct codec compiled from the node's own PDO map. A SYNC of the wrong length
  for 0x1019 (0 bytes, or 1 with the counter) is ignored and counted, as CiA 301 says (EMCY
  0x8240 once).

The plant's lost frames (``plant.lost_frames``) drop a drive's position TPDO or a DAQ TPDO,
drawn as the native node draws its encoder and torque frames.

In one process (the rig, lockstep) the daemon's start-up runs SDO transfers while no SYNC
comes (and a re-arm starts up again mid-run): a pump thread services the bus every
:data:`_PUMP_PERIOD_S` until the bus is shut down. :meth:`service` takes a lock, so the
clock's calls and the pump never interleave, and the result is the same whoever drains a
frame: plant time moves only on SYNC, and the clock's ``service`` after a SYNC returns only
once that SYNC's TPDOs are out. In its own process (``python -m sim_bus``) there is no pump:
:meth:`run_standalone` serves everything.
"""

from __future__ import annotations

import functools
import math
import struct
import threading
import time
from typing import Any

import can
import numpy as np

from drivers import DaqStatus, make_message
from drivers.cia402 import (
    BACK_OFF_DISTANCE_OBJECT,
    RELEASE_TIME_OBJECT,
    STATUSWORD_OF_STATE,
    Command,
    Controlword,
    DriveState,
    NmtCommand,
    QuickStopOption,
    decode_command,
)
from drivers.cia402_codec import PdoCodec, compile_layout, compile_pdo
from drivers.tables import StopRelease
from rtdaemon.config import Config
from sim_bus.controller import ControlMode
from sim_bus.node import DAEMON_HEARTBEAT_CONSUMER_S, STOP_CATEGORY, SimNode
from sim_bus.scenario import Scenario

__all__ = ["Cia402SimNode", "EMCY_HEARTBEAT_ERROR", "EMCY_SYNC_LENGTH"]

#: EMCY codes the simulated drives send (CiA 301 Table 21)
EMCY_HEARTBEAT_ERROR = 0x8130
EMCY_SYNC_LENGTH = 0x8240
#: NMT state bytes (CiA 301)
_BOOT, _STOPPED, _OPERATIONAL, _PREOP = 0, 4, 5, 127
#: how often the pump thread looks at the bus (start-up SDO, and a re-arm's start-up)
_PUMP_PERIOD_S = 0.0005


class Cia402SimNode(SimNode):
    """The simulated arm on CANopen (module docstring)."""

    def __init__(
        self,
        cfg: Config,
        scenario: Scenario,
        bus: can.BusABC | None,
        *,
        heartbeat_consumer_s: float | None = DAEMON_HEARTBEAT_CONSUMER_S,
        pump: bool = True,
        **kwargs: Any,
    ) -> None:
        import canopen

        super().__init__(cfg, scenario, bus, heartbeat_consumer_s=heartbeat_consumer_s, **kwargs)
        c = cfg.cia402
        self.c = c
        self.network = canopen.Network(bus)
        n = self.n
        self.drive_ids = list(range(1, n + 1))
        self.daq_id = c.daq_node_id
        self.node_ids = [*self.drive_ids, self.daq_id]
        self.local: dict[int, Any] = {}
        for node_id in self.node_ids:
            eds = c.eds_daq if node_id == self.daq_id else c.eds_drive
            node = canopen.LocalNode(node_id, str(cfg.resolve(eds)))
            self.network.add_node(node)
            # heartbeats in plant time (below), not canopen's wall-clock thread
            # (an instance attribute over canopen's method: its producer is a wall-clock thread)
            node.nmt.start_heartbeat = functools.partial(  # type: ignore[method-assign]
                self._set_heartbeat, node_id
            )
            node.nmt._state = _BOOT
            node.add_read_callback(
                lambda nid=node_id, **kw: self._on_read(nid, kw["index"], kw["subindex"])
            )
            node.add_write_callback(
                lambda nid=node_id, **kw: self._on_write(
                    nid, kw["index"], kw["subindex"], kw["data"]
                )
            )
            self.local[node_id] = node
        self._hb_ms: dict[int, int] = {nid: 0 for nid in self.node_ids}
        self._hb_next: dict[int, int] = {}
        self.state: list[DriveState] = [DriveState.SWITCH_ON_DISABLED] * n
        self._rpdo_of: dict[int, tuple[int, PdoCodec]] = {}
        #: the release RPDO2's COB-ID -> the drives consuming it (one COB-ID, every drive)
        self._release_of: dict[int, list[tuple[int, PdoCodec]]] = {}
        #: each drive's clamp release object (0x2101) as last received, and halted (category 2)
        self.release_code = [0] * n
        self._halted = [False] * n
        self._tpdos: dict[int, list[tuple[PdoCodec, int, list, int | None]]] = {}
        #: CANopen Safety: the stop SRDO's COB-IDs once configured, its watch and counts
        self._srdo_rx: tuple[int, int] | None = None
        self._srdo_normal: tuple[bytes, int, float] | None = None
        #: plant time of the first invalid stop SRDO pair (None: none), for the truth summary
        self.srdo_invalid_first_s: float | None = None
        self._srdo_seen_cycle: int | None = None
        self._srdo_seen_wall: float | None = None
        self._srdo_sct_cycles = 0
        self._srdo_sct_s = 0.0
        self._srdo_srvt_s = 0.0
        self.srdo_valid = 0
        self.srdo_stops = 0
        self._qs_option = [int(QuickStopOption.SLOW_DOWN_ON_QUICK_STOP_RAMP)] * n
        self._sync_overflow = 0
        self._sync_expect = 1
        self.sync_errors = 0
        self.emcy_sent = 0
        self.quick_stops = 0
        self._sync_counter_seen = 0
        self._lock = threading.Lock()
        self._pump_stop = threading.Event()
        self._pump: threading.Thread | None = None
        self._daemon_hb_id = 0x700 + c.daemon_node_id
        self._rad_per_inc = 2.0 * math.pi / c.position_increments_per_rev
        self._lsb_nm = 0.01
        self._rated_mnm = 1_000_000.0
        if pump and bus is not None:
            self._pump = threading.Thread(
                target=self._pump_run, name="cia402-sim-pump", daemon=True
            )
            self._pump.start()

    # ------------------------------------------------------------------ bus side

    def _pump_run(self) -> None:
        bus = self.bus
        while not self._pump_stop.is_set() and not getattr(bus, "_is_shutdown", False):
            self.service()
            time.sleep(_PUMP_PERIOD_S)

    def stop_pump(self) -> None:
        self._pump_stop.set()
        if self._pump is not None and self._pump is not threading.current_thread():
            self._pump.join(timeout=1.0)

    def service(self) -> bool:
        with self._lock:
            return super().service()

    def handle(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            self.invalid_frames["error_or_remote"] += 1
            return
        can_id = msg.arbitration_id
        if can_id == 0x080:
            self._on_sync_frame(msg)
        elif can_id == self._daemon_hb_id:
            if len(msg.data) == 1:
                self.on_daemon_heartbeat()
            else:
                self.invalid_frames["wrong_length"] += 1
        elif can_id in self._rpdo_of:
            j, codec = self._rpdo_of[can_id]
            vals = codec.decode(msg.data)
            if vals is None:
                self.invalid_frames["wrong_length"] += 1
            elif self._nmt(self.drive_ids[j]) == _OPERATIONAL:
                self._controlword(j, int(vals[0]))
        elif can_id in self._release_of:
            for j, codec in self._release_of[can_id]:
                vals = codec.decode(msg.data)
                if vals is None:
                    self.invalid_frames["wrong_length"] += 1
                    return
                if self._nmt(self.drive_ids[j]) == _OPERATIONAL:
                    self._on_release(j, int(vals[0]))
        elif self._srdo_rx is not None and can_id in self._srdo_rx:
            self._on_stop_srdo(msg)
        elif can_id == 0x000:
            self._nmt_command(msg)
        elif 0x600 < can_id < 0x680:
            self.network.notify(can_id, msg.data, msg.timestamp)

    def _send_frame(self, can_id: int, data: bytes) -> bool:
        ok = self._send(make_message(can_id, data, fd=False))
        self.frames_sent += ok
        return ok

    def _nmt(self, node_id: int) -> int:
        return int(self.local[node_id].nmt._state)

    def _nmt_command(self, msg: can.Message) -> None:
        if len(msg.data) != 2:
            self.invalid_frames["wrong_length"] += 1
            return
        cmd, target = msg.data[0], msg.data[1]
        for node_id in self.node_ids if target == 0 else [target]:
            node = self.local.get(node_id)
            if node is None:
                continue
            if cmd in (NmtCommand.RESET_COMMUNICATION, NmtCommand.RESET_NODE):
                self._reset(node_id, full=cmd == NmtCommand.RESET_NODE)
            elif cmd == NmtCommand.START_REMOTE_NODE:
                self._configure_from_od(node_id)
                node.nmt._state = _OPERATIONAL
            elif cmd == NmtCommand.ENTER_PRE_OPERATIONAL:
                node.nmt._state = _PREOP
            elif cmd == NmtCommand.STOP_REMOTE_NODE:
                node.nmt._state = _STOPPED

    def _reset(self, node_id: int, *, full: bool) -> None:
        """Reset communication: the communication area back to the EDS, BOOT_UP, then
        PRE-OPERATIONAL (reset node: the whole dictionary and the drive's state too)."""
        node = self.local[node_id]
        for index in list(node.data_store):
            if full or index < 0x2000:
                del node.data_store[index]
        self._hb_ms[node_id] = 0
        self._hb_next.pop(node_id, None)
        if full and node_id in self.drive_ids:
            self.state[node_id - 1] = DriveState.SWITCH_ON_DISABLED
        node.nmt._state = _BOOT
        self._send_frame(0x700 + node_id, bytes((_BOOT,)))
        node.nmt._state = _PREOP
        self._hb_ms[node_id] = int(node.sdo[0x1017].raw)

    def _set_heartbeat(self, node_id: int, heartbeat_time_ms: int) -> None:
        """canopen's NMT slave starts its producer (0x1017 written, or boot): plant time here."""
        self._hb_ms[node_id] = int(heartbeat_time_ms)
        self._hb_next.pop(node_id, None)

    def _on_read(self, node_id: int, index: int, subindex: int) -> int | None:
        """An SDO upload of a live value (a tool or the daemon reading it), else None: the
        dictionary's stored value."""
        if node_id in self.drive_ids and index == 0x6041:
            return self.statusword(node_id - 1)
        return None

    def _on_write(self, node_id: int, index: int, subindex: int, data: bytes) -> None:
        """An SDO download the daemon (or a tool) made: the parameters a node acts on (0x1017
        is canopen's NMT slave's, through ``start_heartbeat``)."""
        if index == 0x1016 and subindex == 1:
            value = struct.unpack_from("<I", data)[0]
            ms = value & 0xFFFF
            if ms and self.heartbeat_consumer_s is not None:
                self.heartbeat_consumer_s = ms * 1e-3
                self._consumer_cycles = max(1, math.ceil(ms * 1e-3 / self.period_s - 1e-9))
        elif index == 0x1019:
            self._sync_overflow = data[0]
            self._sync_expect = 1

    def _configure_from_od(self, node_id: int) -> None:
        """NMT start: the PDO mapping and parameters now in the dictionary are what runs."""
        node = self.local[node_id]
        node.tpdo.read(from_od=False)  # through the node's own SDO server: its data store
        rows: list[tuple[PdoCodec, int, list, int | None]] = []
        for pdo in node.tpdo.map.values():
            if not pdo.enabled:
                continue
            codec = compile_pdo(pdo)
            every = pdo.trans_type if pdo.trans_type and pdo.trans_type <= 240 else 1
            rows.append((codec, every, list(codec.objects), None))
        rows += self._srdo_from_od(node_id)
        self._tpdos[node_id] = rows
        self._hb_ms[node_id] = int(node.sdo[0x1017].raw)
        if node_id in self.drive_ids:
            j = node_id - 1
            node.rpdo.read(from_od=False)
            if node.rpdo.map and node.rpdo[1].enabled:
                codec = compile_pdo(node.rpdo[1])
                self._rpdo_of = {k: v for k, v in self._rpdo_of.items() if v[0] != j}
                self._rpdo_of[codec.cob_id] = (j, codec)
            for cob in list(self._release_of):
                self._release_of[cob] = [r for r in self._release_of[cob] if r[0] != j]
            if 2 in node.rpdo.map and node.rpdo[2].enabled and node.rpdo[2].map:
                codec = compile_pdo(node.rpdo[2])
                self._release_of.setdefault(codec.cob_id, []).append((j, codec))
            self._qs_option[j] = int(node.sdo[0x605A].raw)
            # the back-off's parameters as the daemon wrote them (the arm's, one for all)
            self.back_off_m = int(node.sdo[BACK_OFF_DISTANCE_OBJECT].raw) * 1e-3
            self.release_time_s = int(node.sdo[RELEASE_TIME_OBJECT].raw) * 1e-3
            self._rated_mnm = float(node.sdo[0x6076].raw) or self._rated_mnm
        else:
            self._lsb_nm = float(node.sdo[0x2002].raw) * 1e-3

    def _srdo_from_od(self, node_id: int) -> list[tuple[PdoCodec, int, list, int | None]]:
        """CANopen Safety (EN 50325-5), when 0x13FE holds 0xA5: a consumer SRDO (0x1301 sub 1
        = 2, the drives: the daemon's stop command) is watched in :meth:`_on_stop_srdo`; a
        producer SRDO (= 1, the DAQ) becomes a row of SYNC-sent frames whose inverse follows
        (the normal objects are the odd mapping entries)."""
        node = self.local[node_id]
        od = node.object_dictionary
        if 0x13FE not in od or int(node.sdo[0x13FE].raw) != 0xA5:
            return []
        rows: list[tuple[PdoCodec, int, list, int | None]] = []
        for k in range(64):
            idx = 0x1301 + k
            if idx not in od:
                break
            direction = int(node.sdo[idx][1].raw)
            cob1, cob2 = int(node.sdo[idx][5].raw), int(node.sdo[idx][6].raw)
            if direction == 2:
                sct_ms = int(node.sdo[idx][2].raw)
                self._srdo_rx = (cob1, cob2)
                self._srdo_sct_cycles = max(1, math.ceil(sct_ms * 1e-3 / self.period_s - 1e-9))
                self._srdo_sct_s = sct_ms * 1e-3
                self._srdo_srvt_s = int(node.sdo[idx][3].raw) * 1e-3
            elif direction == 1:
                mapping = node.sdo[0x1381 + k]
                entries = []
                offset = 0
                for sub in range(1, int(mapping[0].raw) + 1, 2):
                    v = int(mapping[sub].raw)
                    index, subindex, bits = v >> 16, (v >> 8) & 0xFF, v & 0xFF
                    obj = od[index]
                    var = obj if subindex == 0 and not hasattr(obj, "subindices") else obj[subindex]
                    entries.append((index, subindex, offset, bits, var.data_type))
                    offset += bits
                codec = compile_layout(cob1, entries)
                rows.append((codec, 1, list(codec.objects), cob2))
        return rows

    def _on_stop_srdo(self, msg: can.Message) -> None:
        """The daemon's stop SRDO: the normal frame is kept; the inverted one must be its
        bitwise inverse within SRVT, else the drives go to their safe state (brake); a valid
        pair refreshes the SCT watch, and a stop command quick-stops every drive."""
        cob1, _ = self._srdo_rx or (None, None)
        now = time.monotonic()
        if msg.arbitration_id == cob1:
            self._srdo_normal = (bytes(msg.data), self.cycle, now)
            return
        normal = self._srdo_normal
        self._srdo_normal = None
        if (
            normal is None
            or bytes(b ^ 0xFF for b in msg.data) != normal[0]
            or len(normal[0]) != 2
            or (self.cycle != normal[1] and now - normal[2] > self._srdo_srvt_s)
        ):
            self.invalid_frames["srdo_invalid"] += 1
            if self.srdo_invalid_first_s is None:
                self.srdo_invalid_first_s = self.plant.t_s
            self._srdo_safe_state("srdo_invalid")
            return
        self.srdo_valid += 1
        self._srdo_seen_cycle = self.cycle
        self._srdo_seen_wall = now
        (command,) = struct.unpack("<H", normal[0])
        if command == 1:
            self.srdo_stops += 1
            for j, node_id in enumerate(self.drive_ids):
                if self._nmt(node_id) == _OPERATIONAL:
                    self._controlword(j, int(Command.QUICK_STOP))

    def _srdo_safe_state(self, reason: str) -> None:
        """The safety function's reaction: every drive quick-stops, the arm brakes."""
        for j in range(self.n):
            if self.state[j] is DriveState.OPERATION_ENABLED:
                self.state[j] = DriveState.QUICK_STOP_ACTIVE
        if self.brake_applied_s is None:
            self.controller.brake(STOP_CATEGORY)
            self.brake_applied_s = self.plant.t_s
            self.brake_reason = reason

    # ------------------------------------------------------------------ CiA 402

    def _controlword(self, j: int, word: int) -> None:
        """The drive's state machine on a controlword (CiA 402-2 Figure 5)."""
        cmd = decode_command(word)
        s = self.state[j]
        S = DriveState
        if cmd is Command.FAULT_RESET:
            if s is S.FAULT:
                self.state[j] = S.SWITCH_ON_DISABLED
            return
        if s in (S.FAULT, S.FAULT_REACTION_ACTIVE):
            return
        if cmd is Command.QUICK_STOP:
            if s is S.OPERATION_ENABLED:
                self.state[j] = S.QUICK_STOP_ACTIVE
                self._quick_stop(j, 1)
            elif s in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
                self.state[j] = S.SWITCH_ON_DISABLED
            return
        if cmd is Command.DISABLE_VOLTAGE:
            self.state[j] = S.SWITCH_ON_DISABLED
            if s is S.OPERATION_ENABLED:
                self._quick_stop(j, 0)  # power off while running: a category 0 stop
            return
        if s is S.QUICK_STOP_ACTIVE:
            return  # only disable voltage leaves it (and the stay options keep it)
        if cmd is Command.ENABLE_OPERATION and word & Controlword.HALT and s is S.OPERATION_ENABLED:
            if not self._halted[j]:
                self._halted[j] = True
                self._quick_stop(j, 2)  # halt: ramp to standstill, stay powered (category 2)
            return
        if cmd is Command.SHUTDOWN and s in (
            S.SWITCH_ON_DISABLED,
            S.SWITCHED_ON,
            S.OPERATION_ENABLED,
        ):
            self.state[j] = S.READY_TO_SWITCH_ON
        elif cmd is Command.SWITCH_ON and s in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
            self.state[j] = S.SWITCHED_ON
        elif cmd is Command.ENABLE_OPERATION and s in (S.SWITCHED_ON, S.READY_TO_SWITCH_ON):
            self.state[j] = S.OPERATION_ENABLED if s is S.SWITCHED_ON else s

    def _quick_stop(self, j: int, category: int) -> None:
        """Drive ``j`` stops in ``category``: the arm brakes (the first drive's category wins)
        unless the scenario ignores STOP, with the release its 0x2101 already asks."""
        self.quick_stops += 1
        code = self.release_code[j]
        asked = code in (1, 2) and self._powered_stop(j)  # category 0 leaves no power
        self.stop_reaction(category, StopRelease(code) if asked else None)

    def _powered_stop(self, j: int) -> bool:
        """Drive ``j`` stopped with its power stage on (what a release needs)."""
        s = self.state[j]
        return s is DriveState.QUICK_STOP_ACTIVE or (
            s is DriveState.OPERATION_ENABLED and self._halted[j]
        )

    def _on_release(self, j: int, code: int) -> None:
        """The release RPDO2 into drive ``j``'s 0x2101; asked of the arm when the drive is
        stopped and powered (a drive in Switch On Disabled has no torque to release with)."""
        self.release_code[j] = code
        if code in (1, 2) and self._powered_stop(j):
            self.ask_release(StopRelease(code))

    def inject_fault(self, node_id: int, code: int, register: int = 0x01) -> None:
        """A drive fault: EMCY ``code`` from ``node_id``, its drive in FAULT, the arm braking."""
        if node_id in self.drive_ids:
            self.state[node_id - 1] = DriveState.FAULT
        self._emcy(node_id, code, register)
        if self.brake_applied_s is None:
            self.controller.brake(STOP_CATEGORY)
            self.brake_applied_s = self.plant.t_s
            self.brake_reason = "drive_fault"

    def _emcy(self, node_id: int, code: int, register: int) -> None:
        self.emcy_sent += 1
        self._send_frame(0x080 + node_id, struct.pack("<HB5s", code, register, b"\0" * 5))

    def _lose_daemon(self, reason: str) -> None:
        """Heartbeat (or SYNC) lost: EMCY 0x8130 from every drive, FAULT, the arm brakes."""
        first = self.brake_applied_s is None
        super()._lose_daemon(reason)
        if first:
            for j, node_id in enumerate(self.drive_ids):
                self.state[j] = DriveState.FAULT
                self._emcy(node_id, EMCY_HEARTBEAT_ERROR, 0x11)

    def statusword(self, j: int) -> int:
        s = self.state[j]
        if s is DriveState.QUICK_STOP_ACTIVE and self._qs_option[j] <= int(
            QuickStopOption.SLOW_DOWN_ON_VOLTAGE_LIMIT
        ):
            if self.controller.mode is ControlMode.HOLDING:
                self.state[j] = s = DriveState.SWITCH_ON_DISABLED
        return STATUSWORD_OF_STATE.get(s, 0)

    # ------------------------------------------------------------------ SYNC

    def _on_sync_frame(self, msg: can.Message) -> None:
        data = msg.data
        want = 1 if self._sync_overflow else 0
        if len(data) != want:
            self.sync_errors += 1
            self.invalid_frames["sync_length"] += 1
            if self.sync_errors == 1:
                for node_id in self.node_ids:
                    self._emcy(node_id, EMCY_SYNC_LENGTH, 0x11)
            return
        if want:
            counter = data[0]
            if counter != self._sync_expect:
                self.invalid_frames["sync_counter"] += 1
            self._sync_expect = counter % self._sync_overflow + 1
        self.last_sync_cycle = self.cycle
        self._sync_seen_wall = time.monotonic()
        self.on_sync()

    def on_sync(self) -> None:
        """Sample, send the TPDOs of every OPERATIONAL node, heartbeats, then advance."""
        if self.brake_applied_s is None and self._heartbeat_expired():
            self._lose_daemon("daemon_heartbeat_lost")
        if (
            self._srdo_seen_cycle is not None
            and self.brake_applied_s is None
            and self.cycle - self._srdo_seen_cycle >= self._srdo_sct_cycles
        ):
            self._srdo_safe_state("srdo_sct_expired")
        reading = self.sample_sensors()
        if self.bus is not None:
            lose = self._loss_draw
            if self._loss_p > 0.0:
                self._loss_rng.random(out=self._loss_u)
                np.less(self._loss_u, self._loss_p, out=lose)
            pos = reading.motor_position_rad.tolist()
            vel = reading.motor_velocity_rad_s.tolist()
            inv = 1.0 / self._rad_per_inc
            gauge = reading.joint_torque_nm
            np.abs(gauge, out=self._abs_gauge)
            np.greater_equal(self._abs_gauge, self._range, out=self._clipped)
            daq_status = int(DaqStatus.OVERRANGE if self._clipped.any() else DaqStatus.OK)
            torques = gauge.tolist()
            lsb = self._lsb_nm
            k = self.cycle
            for node_id in self.node_ids:
                if self._nmt(node_id) != _OPERATIONAL:
                    continue
                drive = node_id != self.daq_id
                j = node_id - 1
                for p, (codec, every, objs, inverted) in enumerate(self._tpdos.get(node_id, ())):
                    if k % every:
                        continue
                    if drive and p == 0 and lose[j] or (not drive and lose[self.n + p]):
                        self._cycle_lost += 1
                        continue
                    vals = []
                    for index, sub in objs:
                        if index == 0x6064:
                            vals.append(_i32(pos[j] * inv))
                        elif index == 0x606C:
                            vals.append(_i32(vel[j] * inv))
                        elif index == 0x6041:
                            vals.append(self.statusword(j))
                        elif index == 0x6077:
                            # per mille of rated torque; the joint's torque stands in for the
                            # motor's (the plant's motor torque is the controller's, unlogged)
                            vals.append(_i16(torques[j] * 1e6 / self._rated_mnm))
                        elif index == 0x2000:
                            vals.append(_i16(torques[sub - 1] / lsb))
                        elif index == 0x2001:
                            vals.append(daq_status)
                        else:
                            vals.append(0)
                    data = codec.encode(*vals)
                    self._send_frame(codec.cob_id, data)
                    if inverted is not None:  # an SRDO: its inverse right after it
                        self._send_frame(inverted, bytes(b ^ 0xFF for b in data))
            self._heartbeats()
        self.step(reading.theta_rad, reading.thetad_rad_s)

    def _heartbeats(self) -> None:
        """Every node's 1-byte heartbeat every 0x1017 ms of plant time, staggered by node."""
        k = self.cycle
        for i, node_id in enumerate(self.node_ids):
            ms = self._hb_ms.get(node_id, 0)
            if not ms:
                continue
            every = max(1, int(round(ms * 1e-3 / self.period_s)))
            nxt = self._hb_next.get(node_id)
            if nxt is None:
                nxt = self._hb_next[node_id] = k + i % every
            if k >= nxt:
                self._send_frame(0x700 + node_id, bytes((self._nmt(node_id),)))
                self._hb_next[node_id] = k + every

    def truth_summary(self) -> dict[str, Any]:
        out = super().truth_summary()
        out["cia402"] = {
            "drive_states": [s.name for s in self.state],
            "nmt_states": {str(n): self._nmt(n) for n in self.node_ids},
            "quick_stops": self.quick_stops,
            "release_codes": list(self.release_code),
            "emcy_sent": self.emcy_sent,
            "sync_errors": self.sync_errors,
            "srdo_valid": self.srdo_valid,
            "srdo_stops": self.srdo_stops,
            "srdo_invalid_first_s": self.srdo_invalid_first_s,
        }
        return out


def _i32(x: float) -> int:
    v = int(round(x))
    return max(-(2**31), min(2**31 - 1, v))


def _i16(x: float) -> int:
    v = int(round(x))
    return max(-32768, min(32767, v))
