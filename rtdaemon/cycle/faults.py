"""Faults: every doubt the daemon can have, with a reason code and the reaction it gets.

The principle: on any doubt the daemon commands the stop, latched, and says why. Nothing here
re-arms itself. :class:`FaultMonitor` is a protocol service like the collector: it reads what
the cycle saw (the collector's bookkeeping, the clock's lateness) and returns the first fault
found, without touching the bus.

Reason codes are a table (:class:`FaultCode`), each mapped to the STOP frame's ``reason_code``
(:class:`drivers.StopReason`) so the drives and the audit trail name the same cause.

The monitor also remembers, per cause, the last cycle it was seen, so that
:meth:`FaultMonitor.rearm_blocker` can refuse a re-arm while the specific cause of the latched
trip is still there, or was there less than :data:`REARM_CLEAN_S` ago.

Order of the checks (the first found is reported; a later one would only be a consequence):
the bus itself (error frames, failed sends, the start-up self-test), implausible values,
missing and stale sources, rejected frames, what the drives say, timing.
"""

from __future__ import annotations

import math
from enum import IntEnum
from typing import Any

import numpy as np

from drivers import DaqStatus, DriveStatus, StopReason
from rtdaemon.config import FaultSection
from rtdaemon.cycle.collect import FrameCollector

__all__ = ["FaultCode", "FAULT_STOP_REASON", "FaultMonitor", "REARM_CLEAN_S",
           "HEARTBEAT_LOSS_NOTE"]

#: how long a cause must have been absent before a re-arm is granted, s. Long against every
#: trip bound (3 cycles of missing or bad frames, 5 deadline misses: a few ms), so a cause that
#: flaps shows again inside it; short for an operator standing at the arm.
REARM_CLEAN_S = 0.1

#: what the event says when the STOP itself cannot be sent
HEARTBEAT_LOSS_NOTE = ("the STOP may not have reached the drives: their heartbeat-loss "
                       "reaction (daemon heartbeat silent) is the safe state")

#: drive states after which a DRIVE_FAULT may be re-armed: following the controller again
_DRIVE_REARM_STATES = frozenset({DriveStatus.OPERATION_ENABLED,
                                 DriveStatus.OPERATION_ENABLED_WARNING})
_DAQ_REARM_STATES = frozenset({DaqStatus.OK, DaqStatus.WARNING})


class FaultCode(IntEnum):
    """Audit reason codes of faults (``fault_code`` in the trace, ``code`` in events)."""

    NONE = 0
    #: a source's frames stopped for ``faults.missing_frame_cycles`` consecutive cycles
    FRAME_MISSING = 1
    #: a source never sent its first valid frame within ``faults.startup_frame_timeout_s``
    STARTUP_TIMEOUT = 2
    #: rejected frames (CRC, length, counter, unknown id) past the consecutive/rate bound
    BAD_FRAMES = 3
    #: frames arrive but the newest is older than ``faults.stale_s`` (monotonic receive time)
    STALE_DATA = 4
    #: a drive reports fault / fault reaction / STO in its status nibble
    DRIVE_FAULT = 5
    #: the DAQ reports a sensor fault or overrange
    SENSOR_FAULT = 6
    #: ``faults.deadline_misses_max`` consecutive late, overrun or skipped cycles
    DEADLINE_MISS = 7
    #: another node sends SYNC or STOP: two masters on one bus
    FOREIGN_MASTER = 8
    #: bus-off, error-passive or no-ACK error frame; a send that failed; error frames not enabled
    BUS_ERROR = 9
    #: a value the joint cannot physically produce
    IMPLAUSIBLE = 10
    #: an exception inside the daemon's own cycle
    INTERNAL_ERROR = 11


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
}

#: drive states that mean the drive is not following the controller
_DRIVE_FAULT_STATES = frozenset({DriveStatus.FAULT_REACTION_ACTIVE, DriveStatus.FAULT,
                                 DriveStatus.SAFE_TORQUE_OFF})
_DAQ_FAULT_STATES = frozenset({2, 3, 4})  # DaqStatus OVERRANGE, SENSOR_FAULT, NOT_CALIBRATED


_NO_FAULT = FaultCode.NONE  # a module global: the enum attribute costs ~65 ns per lookup


class FaultMonitor:
    """Judges each cycle; :meth:`check` returns a :class:`FaultCode` and sets ``detail``."""

    def __init__(self, limits: FaultSection, collector: FrameCollector, period_s: float) -> None:
        self.limits = limits
        self.collector = collector
        self.period_s = period_s
        self.missing_cycles = np.zeros(collector.n_sources, dtype=np.int64)
        self.bad_consecutive = 0
        self._bad_window = np.zeros(limits.bad_frame_window_cycles, dtype=np.int32)
        self._bad_in_window = 0
        self.late_consecutive = 0
        self.deadline_misses = 0
        self.overruns = 0
        self.skipped_cycles = 0
        self.detail: dict = {}
        self._foreign_seen = 0
        self._any_missing = False
        self._errors_seen = 0
        #: a send the bus refused since the last check: (can_id, error text), else None
        self.send_error: tuple[int, str] | None = None
        self.send_failures = 0
        #: why the start-up self-test refused (error frames not enabled), else None
        self.self_test_failure: str | None = None
        self.cycle = -1
        never = -(10**12)
        #: last cycle each cause was seen (for the re-arm); ``never`` before the first
        self.last_seen: dict[FaultCode, int] = {code: never for code in FaultCode}
        self.rearm_clean_cycles = max(1, math.ceil(REARM_CLEAN_S / period_s))

    def send_failed(self, can_id: int, error: BaseException) -> None:
        """The bus refused a frame (``can.CanError``/``OSError``): a BUS_ERROR at the next check."""
        self.send_failures += 1
        if self.send_error is None:
            self.send_error = (can_id, f"{type(error).__name__}: {error}")
        self.last_seen[FaultCode.BUS_ERROR] = self.cycle

    def internal_error(self, cycle: int, error: BaseException) -> FaultCode:
        """An exception inside the cycle's computation: INTERNAL_ERROR, with the exception."""
        self.last_seen[FaultCode.INTERNAL_ERROR] = cycle
        self.detail = {"error": f"{type(error).__name__}: {error}"}
        return FaultCode.INTERNAL_ERROR

    def check(self, cycle: int, t_now_s: float, t_start_s: float, lateness_s: float,
              overrun: bool, skipped: int = 0) -> FaultCode:
        """Judge one cycle. ``overrun``: the previous cycle's work ended after this cycle's
        start; ``skipped``: whole periods the clock skipped before this cycle."""
        self.cycle = cycle
        c = self.collector
        lim = self.limits
        # --- the bus itself, a value no joint produces: rare, one cheap test for all four
        if (c.bus_error is not None or self.send_error is not None or c.implausible is not None
                or self.self_test_failure is not None):
            code = self._bus_or_value(cycle)
            if code is not FaultCode.NONE:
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
            if t_now_s - t_start_s > lim.startup_frame_timeout_s:
                silent = [c.source_names[i] for i in np.flatnonzero(~c.ever_got)]
                self.detail = {"sources": silent, "timeout_s": lim.startup_frame_timeout_s}
                return FaultCode.STARTUP_TIMEOUT
        elif self._any_missing:
            worst = int(self.missing_cycles.max())
            if worst >= lim.missing_frame_cycles:
                late = [c.source_names[i] for i in
                        np.flatnonzero(self.missing_cycles >= lim.missing_frame_cycles)]
                self.detail = {"sources": late, "cycles": worst,
                               "bound_cycles": lim.missing_frame_cycles}
                return FaultCode.FRAME_MISSING
            # --- stale: a source silent this cycle whose newest frame is too old
            oldest = t_now_s - float(np.nanmin(c.t_rx_s))
            if oldest > lim.stale_s:
                self.detail = {"age_s": round(oldest, 6), "bound_s": lim.stale_s}
                return FaultCode.STALE_DATA
        # --- rejected frames: consecutive cycles with rejections, and a rate over a window
        bad = c.rejected_this_cycle
        slot = cycle % lim.bad_frame_window_cycles
        if bad or self._bad_in_window:
            self.bad_consecutive = self.bad_consecutive + 1 if bad else 0
            self._bad_in_window += bad - self._bad_window[slot]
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
                self.detail = {"last": c.last_rejection}
                return FaultCode.FOREIGN_MASTER
            if (self.bad_consecutive >= lim.bad_frame_consecutive
                    or self._bad_in_window > lim.bad_frame_max_in_window):
                self.detail = {"consecutive_cycles": self.bad_consecutive,
                               "in_window": int(self._bad_in_window),
                               "window_cycles": lim.bad_frame_window_cycles,
                               "last": c.last_rejection, "counts": dict(c.rejected)}
                if c.error_frames:
                    self.detail["error_classes"] = dict(c.error_classes)
                return FaultCode.BAD_FRAMES
        # --- what the drives and the DAQ say about themselves
        if c.status_alarm:
            got = c.got
            for j, status in enumerate(c.drive_status):
                if status in _DRIVE_FAULT_STATES and got[j]:
                    self.last_seen[FaultCode.DRIVE_FAULT] = cycle
                    self.detail = {"joint": j + 1,
                                   "drive_status": DriveStatus(int(status)).name}
                    return FaultCode.DRIVE_FAULT
            for k, status in enumerate(c.daq_status):
                if status in _DAQ_FAULT_STATES and got[c.n + k]:
                    self.last_seen[FaultCode.SENSOR_FAULT] = cycle
                    self.detail = {"frame": c.source_names[c.n + k], "daq_status": int(status)}
                    return FaultCode.SENSOR_FAULT
        # --- timing: late wake-ups, overruns and skipped periods, consecutive. A skipped
        # period is a cycle that never ran: each counts as a miss, and the cycle after a skip
        # does not reset the count (it is the end of the same pause).
        late = lateness_s > lim.lateness_max_s
        if late or overrun or skipped:
            misses = skipped + (1 if late or overrun else 0)
            self.late_consecutive += misses
            self.deadline_misses += misses
            self.overruns += overrun
            self.skipped_cycles += skipped
            self.last_seen[FaultCode.DEADLINE_MISS] = cycle
            if self.late_consecutive >= lim.deadline_misses_max:
                self.detail = {"consecutive": self.late_consecutive,
                               "bound": lim.deadline_misses_max,
                               "lateness_s": round(lateness_s, 6), "overrun": overrun,
                               "skipped_cycles": skipped}
                return FaultCode.DEADLINE_MISS
        else:
            self.late_consecutive = 0
        return _NO_FAULT

    def _bus_or_value(self, cycle: int) -> FaultCode:
        c = self.collector
        if self.self_test_failure is not None:
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            self.detail = {"error_class": "self_test", "reason": self.self_test_failure}
            return FaultCode.BUS_ERROR
        if self.send_error is not None:
            can_id, text = self.send_error
            self.send_error = None
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            self.detail = {"error_class": "send_failed", "can_id": f"0x{can_id:03X}",
                           "error": text, "safe_state": HEARTBEAT_LOSS_NOTE}
            return FaultCode.BUS_ERROR
        if c.bus_error is not None:
            self.last_seen[FaultCode.BUS_ERROR] = cycle
            self.detail = {**c.bus_error.as_fields(), "counts": dict(c.error_classes)}
            return FaultCode.BUS_ERROR
        if c.implausible is not None and c.plausibility is not None:
            joint, quantity, value = c.implausible
            self.last_seen[FaultCode.IMPLAUSIBLE] = cycle
            self.detail = c.plausibility.explain(joint, quantity, value)
            return FaultCode.IMPLAUSIBLE
        return FaultCode.NONE

    def rearm_blocker(self, fault: FaultCode) -> str | None:
        """Why a trip of cause ``fault`` may not be re-armed now (None: it may).

        Every cause must have been absent for :data:`REARM_CLEAN_S`; some also need a state
        now: the drives following the controller again, the DAQ OK, error frames enabled.
        """
        c = self.collector
        if fault is FaultCode.DRIVE_FAULT:
            for j, status in enumerate(c.drive_status):
                if int(status) not in _DRIVE_REARM_STATES:
                    return (f"drive j{j + 1} reports {DriveStatus(int(status)).name}, "
                            "not OPERATION_ENABLED")
        if fault is FaultCode.SENSOR_FAULT:
            for k, status in enumerate(c.daq_status):
                if int(status) not in _DAQ_REARM_STATES:
                    return f"{c.source_names[c.n + k]} reports DAQ status {int(status)}, not OK"
        if fault is FaultCode.BUS_ERROR and self.self_test_failure is not None:
            return f"error frames not enabled: {self.self_test_failure}"
        if fault is FaultCode.NONE:
            return None
        # a foreign master's or a bad frame's last sighting is a rejected frame too
        watch = {FaultCode.FOREIGN_MASTER: FaultCode.BAD_FRAMES,
                 FaultCode.STARTUP_TIMEOUT: FaultCode.FRAME_MISSING,
                 FaultCode.STALE_DATA: FaultCode.FRAME_MISSING}.get(fault, fault)
        ago = self.cycle - max(self.last_seen[fault], self.last_seen[watch])
        if ago < self.rearm_clean_cycles:
            what = {FaultCode.BAD_FRAMES: "a rejected frame",
                    FaultCode.FOREIGN_MASTER: "a rejected frame",
                    FaultCode.BUS_ERROR: "an error frame or a failed send",
                    FaultCode.IMPLAUSIBLE: "an implausible value",
                    FaultCode.DEADLINE_MISS: "a deadline miss",
                    FaultCode.INTERNAL_ERROR: "an internal error",
                    }.get(fault, "a missing frame")
            return (f"{fault.name}: {what} {ago} cycles ago; needs "
                    f"{self.rearm_clean_cycles} clean cycles ({REARM_CLEAN_S} s)")
        return None

    def counters(self) -> dict[str, Any]:
        """Totals for the shutdown event."""
        c = self.collector
        return {"deadline_misses": self.deadline_misses, "overruns": self.overruns,
                "skipped_cycles": self.skipped_cycles, "send_failures": self.send_failures,
                "error_frames": c.error_frames, "error_classes": dict(c.error_classes),
                "own_echoes": c.own_echoes}
