"""Faults: every doubt the daemon can have, with a reason code and the reaction it gets.

The principle: on any doubt the daemon commands the stop, latched, and says why. Nothing here
re-arms itself and nothing here owns the safety state (:mod:`rtdaemon.cycle.supervisor` does).
:class:`FaultMonitor` is a judge: it reads one cycle's evidence (:class:`CycleEvidence`: what
the bus raised, the clock's lateness, the collector's bookkeeping of the frames) and returns a
:class:`Verdict`, without touching the bus or the state. Nobody writes its fields but itself.

Reason codes are a table (:class:`FaultCode`), each mapped to the STOP frame's ``reason_code``
(:class:`drivers.StopReason`) so the drives and the audit trail name the same cause.

The monitor also remembers, per cause, the last cycle it was seen, so that
:meth:`FaultMonitor.rearm_blocker` can refuse a re-arm while the specific cause of the latched
trip is still there, or was there less than :data:`REARM_CLEAN_S` ago.

Order of the checks (the first found is reported; a later one would only be a consequence):
the bus itself (exceptions on receive or send, error frames, the start-up self-test), a flood,
implausible values, missing and stale sources, rejected frames, what the drives say (status and
heartbeats), timing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from drivers import DaqStatus, DriveStatus, NmtState, StopReason
from rtdaemon.config import FaultSection
from rtdaemon.fieldbus.interface import SourceBook

__all__ = [
    "FaultCode",
    "FAULT_STOP_REASON",
    "FaultMonitor",
    "REARM_CLEAN_S",
    "HEARTBEAT_LOSS_NOTE",
    "CycleEvidence",
    "Verdict",
]

#: how long a cause must have been absent before a re-arm is granted, s. Long against every
#: trip bound (3 cycles of missing or bad frames, 5 deadline misses: a few ms), so a cause that
#: flaps shows again inside it; short for an operator standing at the arm.
REARM_CLEAN_S = 0.1

#: what the event says when the STOP itself cannot be sent
HEARTBEAT_LOSS_NOTE = (
    "the STOP may not have reached the drives: their heartbeat-loss "
    "reaction (daemon heartbeat silent) is the safe state"
)

#: drive states after which a DRIVE_FAULT may be re-armed: following the controller again
_DRIVE_REARM_STATES = frozenset(
    {DriveStatus.OPERATION_ENABLED, DriveStatus.OPERATION_ENABLED_WARNING}
)
_DAQ_REARM_STATES = frozenset({DaqStatus.OK, DaqStatus.WARNING})


class FaultCode(IntEnum):
    """Audit reason codes of faults (``fault_code`` in the trace, ``code`` in events)."""

    NONE = 0
    #: a source's frames stopped for ``faults.missing_frame_cycles`` consecutive cycles
    FRAME_MISSING = 1
    #: not armed within ``faults.startup_frame_timeout_s``: a source never sent a valid frame,
    #: or the cycle's timing (or a drive) never settled; raised by the supervisor alone
    STARTUP_TIMEOUT = 2
    #: rejected frames (CRC, length, counter, unknown id) past the consecutive/rate bound
    BAD_FRAMES = 3
    #: frames arrive but the newest is older than ``faults.stale_s`` (monotonic receive time)
    STALE_DATA = 4
    #: a drive reports fault / fault reaction / STO / a quick stop it was not sent in its status
    #: nibble, or a drive's or the DAQ's heartbeat is silent, BOOT_UP or not OPERATIONAL
    DRIVE_FAULT = 5
    #: the DAQ reports a sensor fault or overrange
    SENSOR_FAULT = 6
    #: ``faults.deadline_misses_max`` consecutive late, overrun or skipped cycles
    DEADLINE_MISS = 7
    #: another node sends SYNC, STOP or the daemon's heartbeat: two masters on one bus
    FOREIGN_MASTER = 8
    #: bus-off, error-passive or no-ACK error frame; a send or a receive that raised; error
    #: frames not enabled
    BUS_ERROR = 9
    #: a value the joint cannot physically produce, or a payload announced on the bus that the
    #: model refuses (the arm carries what the daemon cannot model)
    IMPLAUSIBLE = 10
    #: an exception inside the daemon's own cycle
    INTERNAL_ERROR = 11
    #: the start found a persisted latch, a run that did not end cleanly, or an unreadable
    #: state file: STOPPED from the first cycle until an explicit re-arm
    LATCHED_AT_START = 12


FAULT_STOP_REASON: dict[FaultCode, StopReason] = {
    FaultCode.FRAME_MISSING: StopReason.FRAME_TIMEOUT,
    FaultCode.STARTUP_TIMEOUT: StopReason.FRAME_TIMEOUT,
    FaultCode.BAD_FRAMES: StopReason.E2E_FAULT,
    FaultCode.STALE_DATA: StopReason.FRAME_TIMEOUT,
    FaultCode.DRIVE_FAULT: StopReason.DRIVE_FAULT,
    FaultCode.SENSOR_FAULT: StopReason.DRIVE_FAULT,
    FaultCode.DEADLINE_MISS: StopReason.DEADLINE_MISS,
    FaultCode.FOREIGN_MASTER: StopReason.E2E_FAULT,
    FaultCode.BUS_ERROR: StopReason.E2E_FAULT,
    FaultCode.IMPLAUSIBLE: StopReason.E2E_FAULT,
    FaultCode.INTERNAL_ERROR: StopReason.INTERNAL_ERROR,
    FaultCode.LATCHED_AT_START: StopReason.INTERNAL_ERROR,
}

#: drive states that mean the drive is not following the controller: its own fault, STO, or a
#: quick stop someone else commanded (while ARMED the daemon sent none)
_DRIVE_FAULT_STATES = frozenset(
    {
        DriveStatus.FAULT_REACTION_ACTIVE,
        DriveStatus.FAULT,
        DriveStatus.SAFE_TORQUE_OFF,
        DriveStatus.QUICK_STOP_ACTIVE,
    }
)
#: what a drive reports once it obeyed our STOP: no news while STOPPED
_QUICK_STOP = int(DriveStatus.QUICK_STOP_ACTIVE)
_OPERATIONAL = int(NmtState.OPERATIONAL)


@dataclass(slots=True)
class CycleEvidence:
    """What one cycle saw besides the frames (those are in the collector). Reused every cycle:
    the loop fills it, the judge reads it; :meth:`clear` at the start of each cycle."""

    cycle: int = -1
    t_s: float = 0.0
    lateness_s: float = 0.0
    #: the previous cycle's work ended after this cycle's start
    overrun: bool = False
    #: whole periods the clock skipped before this cycle
    skipped: int = 0
    #: exceptions the bus raised on receive this cycle (type: message), at most a few
    receive_errors: list[str] = field(default_factory=list)
    #: the first send the bus refused this cycle: (can_id, error text)
    send_error: tuple[int, str] | None = None
    #: frames read this cycle beyond what one period of the bus can carry (a flood)
    frames_over_budget: int = 0
    #: an exception inside the cycle's own computation
    internal_error: str | None = None
    #: the robot controller announces a payload the model refuses (over rated, CoM out of
    #: reach, not a body): the arm carries what the model cannot take. Set every cycle while
    #: its latest announcement stands refused.
    payload_refused: str | None = None

    def clear(self) -> None:
        if self.receive_errors:
            self.receive_errors.clear()
        self.send_error = None
        self.frames_over_budget = 0
        self.internal_error = None
        self.payload_refused = None
        self.overrun = False
        self.skipped = 0


@dataclass(slots=True)
class Verdict:
    """The judge's answer for one cycle (reused; read it before the next :meth:`check`)."""

    code: FaultCode = FaultCode.NONE
    detail: dict = field(default_factory=dict)
    #: this cycle counted as late (a miss), whatever the code
    late: bool = False
    #: before arming, this fault delays the arming instead of tripping (timing, drives not
    #: yet operational); once armed it trips like any other
    may_wait: bool = False
    #: the consequence of our own STOP (drives quick-stopped): not news while STOPPED
    expected_when_stopped: bool = False
    #: silent sources, for a STARTUP_TIMEOUT the supervisor may raise
    startup_detail: dict = field(default_factory=dict)


_DAQ_FAULT_STATES = frozenset({2, 3, 4})  # DaqStatus OVERRANGE, SENSOR_FAULT, NOT_CALIBRATED


_NO_FAULT = FaultCode.NONE  # a module global: the enum attribute costs ~65 ns per lookup


class FaultMonitor:
    """Judges each cycle's evidence: :meth:`check` returns the cycle's :class:`Verdict`."""

    def __init__(
        self,
        limits: FaultSection,
        collector: SourceBook,
        period_s: float,
        *,
        node_ids: tuple[int, ...] = (),
    ) -> None:
        """``node_ids``: the CANopen nodes whose heartbeats are consumed (drives and DAQ)."""
        self.limits = limits
        self.collector = collector
        self.period_s = period_s
        self.node_ids = tuple(node_ids)
        self.missing_cycles = np.zeros(collector.n_sources, dtype=np.int64)
        self.bad_consecutive = 0
        self._bad_window = np.zeros(limits.bad_frame_window_cycles, dtype=np.int64)
        self._bad_in_window = 0
        self.late_consecutive = 0
        self.deadline_misses = 0
        self.overruns = 0
        self.skipped_cycles = 0
        self.receive_errors = 0
        self.floods = 0
        self._foreign_seen = 0
        self._any_missing = False
        self._errors_seen = 0
        #: why the start-up self-test refused (error frames not enabled), else None
        self.self_test_failure: str | None = None
        #: why the fieldbus could not bring its devices to operation (an SDO abort, a wrong
        #: identity, a subdevice that stays out of OP): ``(FaultCode name, detail)``, else None
        self.start_failure: tuple[str, dict[str, Any]] | None = None
        self.verdict = Verdict()
        self._t_start_s: float | None = None
        self._hb_deadline_s = -math.inf  # first cycle: judge the heartbeats
        self.cycle = -1
        never = -(10**12)
        #: last cycle each cause was seen (for the re-arm); ``never`` before the first
        self.last_seen: dict[FaultCode, int] = {code: never for code in FaultCode}
        self.rearm_clean_cycles = max(1, math.ceil(REARM_CLEAN_S / period_s))

    def set_self_test(self, ok: bool, what: str) -> None:
        """The error-frame self-test's result (at start, and again before a re-arm)."""
        self.self_test_failure = None if ok else what

    def set_start_failure(self, failure: tuple[str, dict[str, Any]] | None) -> None:
        """The fieldbus start-up's result (at start, and again before a re-arm): a failure is
        judged every cycle, so the daemon stays STOPPED saying why."""
        self.start_failure = failure

    def _forget_skipped_slots(self, cycle: int, skipped: int) -> None:
        """The rejection window is indexed by period: the periods the clock skipped saw no
        frames, so their slots must read 0, not the count of the cycle one window earlier
        (which would keep old rejections in the rate past their window). Only after a skip."""
        w = self._bad_window
        size = len(w)
        for k in range(1, min(skipped, size) + 1):
            slot = (cycle - k) % size
            self._bad_in_window -= int(w[slot])
            w[slot] = 0

    def check(self, ev: CycleEvidence) -> Verdict:
        """Judge one cycle: the first fault found, with its detail."""
        v = self.verdict
        v.code = self._judge(ev, v)
        if v.code is not _NO_FAULT:
            self.last_seen[v.code] = ev.cycle
        return v

    def _judge(self, ev: CycleEvidence, v: Verdict) -> FaultCode:
        cycle = ev.cycle
        self.cycle = cycle
        if self._t_start_s is None:
            self._t_start_s = ev.t_s
        v.late = False
        v.may_wait = False
        v.expected_when_stopped = False
        c = self.collector
        lim = self.limits
        # --- timing first in bookkeeping (every cycle counts), judged last
        late = ev.lateness_s > lim.lateness_max_s
        timing_miss = late or ev.overrun or ev.skipped
        if timing_miss:
            misses = ev.skipped + (1 if late or ev.overrun else 0)
            self.late_consecutive += misses
            self.deadline_misses += misses
            self.overruns += ev.overrun
            self.skipped_cycles += ev.skipped
            self.last_seen[FaultCode.DEADLINE_MISS] = cycle
            if ev.skipped and self._bad_in_window:
                self._forget_skipped_slots(cycle, ev.skipped)
            v.late = True
        else:
            self.late_consecutive = 0
        # --- the bus itself, a flood, a value no joint produces, our own computation: rare,
        # one cheap test for all
        if (
            ev.receive_errors
            or ev.send_error is not None
            or c.bus_error is not None
            or c.implausible is not None
            or self.self_test_failure is not None
            or self.start_failure is not None
            or c.profile_fault is not None
            or ev.frames_over_budget
            or ev.internal_error is not None
            or ev.payload_refused is not None
        ):
            code = self._bus_or_value(ev, v)
            if code is not _NO_FAULT:
                return code
        # --- frames missing: count per source, consecutive (numpy only when one is missing)
        if c.n_got == c.n_sources:
            if self._any_missing:
                self.missing_cycles[:] = 0
                self._any_missing = False
        else:
            self._any_missing = True
            got = c.got
            np.add(self.missing_cycles, ~got, out=self.missing_cycles, casting="unsafe")
            self.missing_cycles[got] = 0
            self.last_seen[FaultCode.FRAME_MISSING] = cycle
        if not c.all_ever_got:
            # never heard from yet: the supervisor's start-up timeout decides
            v.startup_detail = {"sources": [c.source_names[i] for i in np.flatnonzero(~c.ever_got)]}
        elif self._any_missing:
            worst = int(self.missing_cycles.max())
            if worst >= lim.missing_frame_cycles:
                late_src = [
                    c.source_names[i]
                    for i in np.flatnonzero(self.missing_cycles >= lim.missing_frame_cycles)
                ]
                v.detail = {
                    "sources": late_src,
                    "cycles": worst,
                    "bound_cycles": lim.missing_frame_cycles,
                }
                return FaultCode.FRAME_MISSING
            # --- stale: a source silent this cycle whose newest frame is too old
            oldest = ev.t_s - float(np.nanmin(c.t_rx_s))
            if oldest > lim.stale_s:
                v.detail = {"age_s": round(oldest, 6), "bound_s": lim.stale_s}
                return FaultCode.STALE_DATA
        # --- rejected frames: consecutive cycles with rejections, and a rate over a window
        bad = c.rejected_this_cycle
        slot = cycle % lim.bad_frame_window_cycles
        if bad or self._bad_in_window:
            self.bad_consecutive = self.bad_consecutive + 1 if bad else 0
            self._bad_in_window += bad - int(self._bad_window[slot])
            self._bad_window[slot] = bad
        if bad:
            self.last_seen[FaultCode.BAD_FRAMES] = cycle
            if c.error_frames != self._errors_seen:
                self._errors_seen = c.error_frames
                self.last_seen[FaultCode.BUS_ERROR] = cycle
            foreign = c.rejected["foreign_master_frame"]
            if foreign != self._foreign_seen:
                self._foreign_seen = foreign
                self.last_seen[FaultCode.FOREIGN_MASTER] = cycle
                v.detail = {
                    "last": c.last_rejection,
                    "why": "another node sends a frame only the daemon may send "
                    "(SYNC, STOP or the daemon's heartbeat)",
                }
                return FaultCode.FOREIGN_MASTER
            if (
                self.bad_consecutive >= lim.bad_frame_consecutive
                or self._bad_in_window > lim.bad_frame_max_in_window
            ):
                v.detail = {
                    "consecutive_cycles": self.bad_consecutive,
                    "in_window": int(self._bad_in_window),
                    "window_cycles": lim.bad_frame_window_cycles,
                    "last": c.last_rejection,
                    "counts": dict(c.rejected),
                }
                if c.error_frames:
                    v.detail["error_classes"] = dict(c.error_classes)
                return FaultCode.BAD_FRAMES
        # --- what the drives and the DAQ say about themselves
        if c.status_alarm:
            code = self._status(cycle, v)
            if code is not _NO_FAULT:
                return code
        # --- their heartbeats: consumer time and NMT state (CiA 301); judged when one
        # arrives or when the earliest consumer time runs out, not every cycle
        if self.node_ids and (c.heartbeat_news or ev.t_s > self._hb_deadline_s):
            code = self._heartbeats(ev, v)
            if code is not _NO_FAULT:
                return code
        # --- timing: late wake-ups, overruns and skipped periods, consecutive. A skipped
        # period is a cycle that never ran: each counts as a miss, and the cycle after a skip
        # does not reset the count (it is the end of the same pause).
        if timing_miss and self.late_consecutive >= lim.deadline_misses_max:
            v.detail = {
                "consecutive": self.late_consecutive,
                "bound": lim.deadline_misses_max,
                "lateness_s": round(ev.lateness_s, 6),
                "overrun": ev.overrun,
                "skipped_cycles": ev.skipped,
            }
            v.may_wait = True
            return FaultCode.DEADLINE_MISS
        return _NO_FAULT

    def _status(self, cycle: int, v: Verdict) -> FaultCode:
        c = self.collector
        got = c.got
        for j, status in enumerate(c.drive_status):
            if status in _DRIVE_FAULT_STATES and got[j]:
                self.last_seen[FaultCode.DRIVE_FAULT] = cycle
                v.detail = {
                    "joint": j + 1,
                    "node": j + 1,
                    "drive_status": DriveStatus(int(status)).name,
                }
                if int(status) == _QUICK_STOP:
                    v.detail["why"] = "the drive is quick-stopped and the daemon sent no STOP"
                    v.may_wait = True
                    v.expected_when_stopped = True
                return FaultCode.DRIVE_FAULT
        for k, status in enumerate(c.daq_status):
            if status in _DAQ_FAULT_STATES and got[c.n + k]:
                self.last_seen[FaultCode.SENSOR_FAULT] = cycle
                v.detail = {"frame": c.source_names[c.n + k], "daq_status": int(status)}
                return FaultCode.SENSOR_FAULT
        return _NO_FAULT

    def _heartbeats(self, ev: CycleEvidence, v: Verdict) -> FaultCode:
        """A drive or DAQ node whose heartbeat is silent past the consumer time, or whose NMT
        state is not OPERATIONAL (a BOOT_UP means it restarted: its state is lost)."""
        c = self.collector
        c.heartbeat_news = False
        consumer = self.limits.heartbeat_consumer_s
        t0 = self._t_start_s if self._t_start_s is not None else ev.t_s
        # until a fault is gone, judge again every cycle
        self._hb_deadline_s = -math.inf
        earliest = math.inf
        alarm = c.heartbeat_alarm
        for node in self.node_ids:
            state = c.heartbeat_state.get(node)
            if alarm is not None and alarm[0] == node:
                state = alarm[1]  # what it said this cycle, whatever it said after
            since = max(c.heartbeat_t_rx_s.get(node, t0), t0)
            if ev.t_s - since > consumer:
                v.detail = {
                    "node": node,
                    "heartbeat": "silent",
                    "silent_s": round(ev.t_s - since, 6),
                    "consumer_s": consumer,
                }
                v.may_wait = True
                self.last_seen[FaultCode.DRIVE_FAULT] = ev.cycle
                return FaultCode.DRIVE_FAULT
            if state is not None and state != _OPERATIONAL:
                name = NmtState(state).name if state in _NMT_VALUES else str(state)
                v.detail = {
                    "node": node,
                    "heartbeat": "state",
                    "nmt_state": name,
                    "why": "restarted (its state is lost)" if state == 0 else "not OPERATIONAL",
                }
                v.may_wait = True
                self.last_seen[FaultCode.DRIVE_FAULT] = ev.cycle
                return FaultCode.DRIVE_FAULT
            earliest = min(earliest, since + consumer)
        self._hb_deadline_s = earliest
        return _NO_FAULT

    def _bus_or_value(self, ev: CycleEvidence, v: Verdict) -> FaultCode:
        c = self.collector
        cycle = ev.cycle
        if self.self_test_failure is not None:
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            v.detail = {"error_class": "self_test", "reason": self.self_test_failure}
            return FaultCode.BUS_ERROR
        if self.start_failure is not None:
            code = FaultCode[self.start_failure[0]]
            self.last_seen[code] = cycle
            v.detail = {"error_class": "start_up", **self.start_failure[1]}
            return code
        if ev.receive_errors:
            self.receive_errors += len(ev.receive_errors)
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            v.detail = {
                "error_class": "receive_failed",
                "error": ev.receive_errors[0],
                "this_cycle": len(ev.receive_errors),
                "total": self.receive_errors,
            }
            return FaultCode.BUS_ERROR
        if ev.send_error is not None:
            can_id, text = ev.send_error
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            v.detail = {
                "error_class": "send_failed",
                "can_id": f"0x{can_id:03X}",
                "error": text,
                "safe_state": HEARTBEAT_LOSS_NOTE,
            }
            return FaultCode.BUS_ERROR
        if c.profile_fault is not None:
            name, detail = c.profile_fault
            code = FaultCode[name]
            self.last_seen[code] = cycle
            v.detail = dict(detail)
            return code
        if c.bus_error is not None:
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            v.detail = {**c.bus_error.as_fields(), "counts": dict(c.error_classes)}
            return FaultCode.BUS_ERROR
        if ev.frames_over_budget:
            self.floods += 1
            self.last_seen[FaultCode.BAD_FRAMES] = cycle
            v.detail = {
                "reason": "flood",
                "frames_over_budget": ev.frames_over_budget,
                "why": "more frames in one cycle than the bus can carry in a period; "
                "the rest was left unread",
            }
            return FaultCode.BAD_FRAMES
        if c.implausible is not None and c.plausibility is not None:
            joint, quantity, value = c.implausible
            self.last_seen[FaultCode.IMPLAUSIBLE] = cycle
            v.detail = c.plausibility.explain(joint, quantity, value)
            return FaultCode.IMPLAUSIBLE
        if ev.internal_error is not None:
            v.detail = {"error": ev.internal_error}
            return FaultCode.INTERNAL_ERROR
        if ev.payload_refused is not None:
            self.last_seen[FaultCode.IMPLAUSIBLE] = cycle
            v.detail = {
                "what": "payload announced by the robot controller",
                "why": ev.payload_refused,
            }
            return FaultCode.IMPLAUSIBLE
        return _NO_FAULT

    def rearm_blocker(self, fault: FaultCode, residual_crossed: bool) -> str | None:
        """Why a trip of cause ``fault`` may not be re-armed now (None: it may).

        Always: every source delivered a valid frame in the last cycle, none is counting
        missing cycles, no residual above its threshold, every drive following the controller
        (OPERATION_ENABLED) and every consumed heartbeat OPERATIONAL and fresh. Then the cause
        itself must have been absent for :data:`REARM_CLEAN_S`; some also need a state now: the
        DAQ OK, error frames enabled.
        """
        c = self.collector
        if not c.complete or not c.ever_got.all():
            return "not every source delivered a valid frame in the last cycle"
        if self.missing_cycles.any():
            return "a source is still missing frames"
        if residual_crossed:
            return "a residual is still above its threshold"
        for j, status in enumerate(c.drive_status):
            if int(status) not in _DRIVE_REARM_STATES:
                return (
                    f"drive j{j + 1} reports {DriveStatus(int(status)).name}, "
                    "not OPERATION_ENABLED (reset the drives first)"
                )
        for node in self.node_ids:
            state = c.heartbeat_state.get(node)
            if state is not None and state != _OPERATIONAL:
                return f"node {node} heartbeat state {state}, not OPERATIONAL"
        if self.self_test_failure is not None:
            return f"error frames not enabled: {self.self_test_failure}"
        if self.start_failure is not None:
            return f"the fieldbus start-up failed: {self.start_failure[1].get('why', '')}"
        if fault is FaultCode.SENSOR_FAULT:
            for k, status in enumerate(c.daq_status):
                if int(status) not in _DAQ_REARM_STATES:
                    return f"{c.source_names[c.n + k]} reports DAQ status {int(status)}, not OK"
        if fault is FaultCode.NONE or fault is FaultCode.LATCHED_AT_START:
            return None
        # a foreign master's or a bad frame's last sighting is a rejected frame too
        watch = {
            FaultCode.FOREIGN_MASTER: FaultCode.BAD_FRAMES,
            FaultCode.STARTUP_TIMEOUT: FaultCode.FRAME_MISSING,
            FaultCode.STALE_DATA: FaultCode.FRAME_MISSING,
        }.get(fault, fault)
        ago = self.cycle - max(self.last_seen[fault], self.last_seen[watch])
        if ago < self.rearm_clean_cycles:
            what = {
                FaultCode.BAD_FRAMES: "a rejected frame",
                FaultCode.FOREIGN_MASTER: "a rejected frame",
                FaultCode.BUS_ERROR: "a bus error (error frame, failed send or receive)",
                FaultCode.IMPLAUSIBLE: "an implausible value",
                FaultCode.DEADLINE_MISS: "a deadline miss",
                FaultCode.INTERNAL_ERROR: "an internal error",
                FaultCode.DRIVE_FAULT: "a drive fault",
            }.get(fault, "a missing frame")
            return (
                f"{fault.name}: {what} {ago} cycles ago; needs "
                f"{self.rearm_clean_cycles} clean cycles ({REARM_CLEAN_S} s)"
            )
        return None

    def counters(self) -> dict[str, Any]:
        """Totals for the shutdown event."""
        c = self.collector
        return {
            "deadline_misses": self.deadline_misses,
            "overruns": self.overruns,
            "skipped_cycles": self.skipped_cycles,
            "flood_cycles": self.floods,
            "error_frames": c.error_frames,
            "error_classes": dict(c.error_classes),
            "own_echoes": c.own_echoes,
        }


_NMT_VALUES = frozenset(int(s) for s in NmtState)
