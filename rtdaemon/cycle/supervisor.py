"""The supervisor: the one owner of the safety state, in the manner of a safety PLC.

Evidence in, state out; nothing else writes the state. Every cycle the loop hands it the fault
judge's :class:`~rtdaemon.cycle.faults.Verdict` and whether a residual crossed its threshold;
the supervisor answers with what the cycle must do on the bus (:attr:`Supervisor.stop_args`:
the STOP frame to send, or None) and records every transition as an event.

States (:class:`State`)::

    STARTING --(every source seen, on time for ARM_ON_TIME_CYCLES, no fault)--> ARMED
    STARTING --(a fault that cannot wait; or not armed by the start-up timeout)--> STOPPED
    ARMED    --(a crossing or any fault)--> STOPPED
    STOPPED  --(a granted re-arm)--> ARMED
    any      --(shutdown requested)--> STOPPED with reason SHUTDOWN, then the loop ends

The behaviour belongs to the state: in STOPPED, however it was entered (a trip, a latched start,
a refused re-arm, a shutdown), STOP goes out every cycle. The observers keep running, and a
crossing while STOPPED is still recorded as a ``collision`` event (on its rising edge), as is
each new fault, so the audit says what happened while latched.

The latch: a trip persists the *latched* fact (:class:`~rtdaemon.cycle.latch.SafetyFacts`) and
only a granted re-arm clears it; a start that finds it (or a *running* fact left by a run that
did not end cleanly, or a state file it cannot read) comes up STOPPED. Re-arm is an explicit
command, granted only when the judge says the latched trip's cause is gone and the state can be
persisted.

Persisting the latch is two fsyncs (the file, its directory): milliseconds on a quiet disk,
tens of ms on a busy one (38 ms measured on the two-process pair). Under a real clock that
would stall the loop in the trip's cycle, so the write runs on a worker thread
(:class:`~rtdaemon.cycle.offload.Offload`, ``persist_async``) while the loop goes on sending
STOP; the fsync releases the GIL. Nothing is lost by not waiting: the *running* fact, written
and fsync'd at start, already makes any start after a crash or power loss latched, and a clean
end waits for the write (:meth:`Supervisor.close`, bounded) before the service clears that
fact. A re-arm asked while it is in flight is refused (not waited for: it is handled between
two cycles), so a clear never overtakes the set. In lockstep the write is made in
the trip's cycle, as before.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

from drivers import StopReason
from rtdaemon.cycle.faults import FAULT_STOP_REASON, FaultCode, Verdict
from rtdaemon.cycle.offload import Offload

__all__ = [
    "State",
    "Trip",
    "Supervisor",
    "ARM_ON_TIME_CYCLES",
    "SHUTDOWN_STOP_MAX_S",
    "SHUTDOWN_STOP_MIN_CYCLES",
]

#: realtime: cycles on time in a row before the daemon arms (lockstep: 1); a count, not a
#: time, so a fast cycle needs no longer a perfect run than a slow one
ARM_ON_TIME_CYCLES = 20
#: on shutdown, STOP(SHUTDOWN) goes out for at least this many cycles ...
SHUTDOWN_STOP_MIN_CYCLES = 3
#: ... and until every drive reports QUICK_STOP_ACTIVE, or this long at most, s
SHUTDOWN_STOP_MAX_S = 0.05
#: while STOPPED, a crossing (or a fault) is recorded again only after it was absent this many
#: cycles in a row: a residual hovering at its threshold cannot flood the audit trail
QUIET_CYCLES_BEFORE_NEW_EVENT = 20


class State(IntEnum):
    """Daemon state (``state`` in the trace)."""

    STARTING = 0
    ARMED = 1
    STOPPED = 2


@dataclass
class Trip:
    """Why and when the daemon stopped the arm."""

    cycle: int
    t_s: float
    reason: StopReason
    fault: FaultCode
    joint_mask: int
    fields: dict[str, Any] = field(default_factory=dict)


_NO_FAULT = FaultCode.NONE
_STARTING, _ARMED, _STOPPED = State.STARTING, State.ARMED, State.STOPPED

Emit = Callable[..., None]


class Supervisor:
    """STARTING / ARMED / STOPPED, the arming streak, the latch, re-arm and the fault history.

    ``emit(kind, cycle, **fields)`` writes an event to the audit trail; ``facts`` persists the
    latch (None: nothing persisted, e.g. a lockstep simulation); ``latched_why``: the reason the
    start is latched (from the persisted facts), or None for a normal start.
    """

    def __init__(
        self,
        *,
        period_s: float,
        arm_after_on_time: int,
        startup_timeout_s: float,
        emit: Emit,
        facts: Any = None,
        latched_why: str | None = None,
        latched_reason: StopReason = StopReason.INTERNAL_ERROR,
        latched_record_kept: bool = False,
        persist_async: bool = False,
    ) -> None:
        """``latched_record_kept``: the persisted latch of an earlier trip is still there (a
        latched start then keeps that record rather than writing its own over it);
        ``persist_async``: persist the latch on a worker thread (module docstring), for a real
        clock."""
        self.period_s = period_s
        self.arm_after_on_time = int(arm_after_on_time)
        self.startup_timeout_s = float(startup_timeout_s)
        self._emit = emit
        self.facts = facts
        self.state = _STARTING
        self.trip: Trip | None = None
        self.trips: list[Trip] = []
        #: (reason, joint mask, trip cycle) of the STOP that STOPPED sends every cycle
        self.stop_args: tuple[int, int, int] | None = None
        self.on_time = 0
        self.t_start_s = 0.0
        self.start_latched = latched_why is not None
        self._latched_why = latched_why
        self._latched_reason = latched_reason
        self._latched_record_kept = latched_record_kept
        self._quiet_crossing = QUIET_CYCLES_BEFORE_NEW_EVENT
        self._quiet_fault = QUIET_CYCLES_BEFORE_NEW_EVENT
        self._fault_before = _NO_FAULT
        #: history of every fault seen (first cycle of each onset), for the shutdown event
        self.fault_onsets: dict[str, int] = {}
        self.shutdown_requested = False
        self.shutdown_reason = ""
        self._shutdown_cycle: int | None = None
        self._shutdown_t_s = 0.0
        #: the loop may end: the shutdown's STOPs went out
        self.done = False
        self._latch_pending: dict[str, Any] | None = None
        #: the latch write on its thread (None: written in the cycle), its arguments, result
        self._persister = (
            Offload(self._persist_job, "rtdaemon-latch")
            if persist_async and facts is not None
            else None
        )
        self._persist_args: dict[str, Any] = {}
        self._persist_result: tuple[bool, str] = (True, "")

    # ------------------------------------------------------------------ start

    def begin(self, cycle: int, t_s: float) -> None:
        """The first cycle is about to run; a latched start enters STOPPED now (and says so)."""
        self.t_start_s = t_s
        if self._latched_why is not None:
            reason = self._latched_reason
            fields = {
                "code": FaultCode.LATCHED_AT_START.name,
                "reason_code": int(reason),
                "reason": self._latched_why,
                "rearm": "explicit re-arm required (SIGUSR1)",
            }
            self._emit("latched_at_start", cycle, t_s=t_s, **fields)
            self.fault_onsets.setdefault(FaultCode.LATCHED_AT_START.name, cycle)
            self._enter_stopped(
                cycle,
                t_s,
                FaultCode.LATCHED_AT_START,
                reason,
                0,
                fields,
                persist=not self._latched_record_kept,
            )

    # ------------------------------------------------------------------ per cycle

    def decide(
        self,
        cycle: int,
        t_s: float,
        verdict: Verdict,
        crossed: bool,
        collision_fields: Callable[[], dict[str, Any]],
        joint_mask: Callable[[], int],
        all_sources_seen: bool,
        drives_quick_stopped: bool,
    ) -> None:
        """One cycle's decision. ``collision_fields``/``joint_mask`` are called only on a
        crossing (isolation is not free)."""
        fault = verdict.code
        state = self.state
        if state is _STARTING:
            fault = self._starting(cycle, t_s, verdict, all_sources_seen)
            state = self.state
            if state is _STARTING:
                if fault is not _NO_FAULT:
                    self._trip_fault(cycle, t_s, fault, verdict.detail)
                elif (
                    all_sources_seen
                    and self.on_time >= self.arm_after_on_time
                    and not self.shutdown_requested
                ):
                    self.state = _ARMED
                    self._emit("arm", cycle, on_time_cycles=self.on_time)
        elif state is _ARMED:
            if fault is not _NO_FAULT:
                self._trip_fault(cycle, t_s, fault, verdict.detail)
            elif crossed:
                self._trip_collision(cycle, t_s, collision_fields(), joint_mask())
        else:
            # STOPPED: keep saying what happens (onsets only, so nothing floods)
            if crossed:
                if self._quiet_crossing >= QUIET_CYCLES_BEFORE_NEW_EVENT:
                    self._emit(
                        "collision", cycle, t_s=t_s, while_stopped=True, **collision_fields()
                    )
                self._quiet_crossing = 0
            else:
                self._quiet_crossing += 1
            if fault is not _NO_FAULT and not verdict.expected_when_stopped:
                if (
                    fault is not self._fault_before
                    or self._quiet_fault >= QUIET_CYCLES_BEFORE_NEW_EVENT
                ):
                    self.fault_onsets.setdefault(fault.name, cycle)
                    self._emit(
                        "fault",
                        cycle,
                        t_s=t_s,
                        code=fault.name,
                        while_stopped=True,
                        **verdict.detail,
                    )
                    self._fault_before = fault
                self._quiet_fault = 0
            else:
                self._quiet_fault += 1
        if self.shutdown_requested:
            self._shutdown_step(cycle, t_s, drives_quick_stopped)

    def _starting(
        self, cycle: int, t_s: float, verdict: Verdict, all_sources_seen: bool
    ) -> FaultCode:
        """Before arming, what may wait waits: late cycles (cold caches, page faults before
        mlockall settles) reset the on-time streak, a drive not yet OPERATIONAL delays the
        arming. The wait is bounded: not armed by ``startup_timeout_s`` is STARTUP_TIMEOUT."""
        fault = verdict.code
        if fault is not _NO_FAULT and verdict.may_wait:
            self.on_time = 0
            fault = _NO_FAULT
        elif verdict.late:
            self.on_time = 0
        else:
            self.on_time += 1
        if fault is _NO_FAULT and t_s - self.t_start_s > self.startup_timeout_s:
            if not all_sources_seen:
                return self._startup_timeout(verdict, "not every source sent a valid frame")
            if self.on_time < self.arm_after_on_time:
                return self._startup_timeout(
                    verdict,
                    "cycle timing never settled before the "
                    "start-up timeout (or a drive never became "
                    "ready)",
                )
        return fault

    def _startup_timeout(self, verdict: Verdict, why: str) -> FaultCode:
        verdict.detail = {
            "reason": why,
            "timeout_s": self.startup_timeout_s,
            "on_time_cycles": self.on_time,
            "needed": self.arm_after_on_time,
            **verdict.startup_detail,
        }
        return FaultCode.STARTUP_TIMEOUT

    # ------------------------------------------------------------------ trips

    def _trip_fault(self, cycle: int, t_s: float, fault: FaultCode, detail: dict[str, Any]) -> None:
        reason = FAULT_STOP_REASON[fault]
        fields = {"code": fault.name, "reason_code": int(reason), **detail}
        self.fault_onsets.setdefault(fault.name, cycle)
        self._emit("fault", cycle, t_s=t_s, **fields)
        self._enter_stopped(cycle, t_s, fault, reason, 0, fields)

    def _trip_collision(self, cycle: int, t_s: float, fields: dict[str, Any], mask: int) -> None:
        self._emit("collision", cycle, t_s=t_s, **fields)
        self._enter_stopped(
            cycle, t_s, _NO_FAULT, StopReason.COLLISION, mask, {"t_s": t_s, **fields}
        )

    def _enter_stopped(
        self,
        cycle: int,
        t_s: float,
        fault: FaultCode,
        reason: StopReason,
        mask: int,
        fields: dict[str, Any],
        persist: bool = True,
    ) -> None:
        self.trip = Trip(cycle, t_s, reason, fault, mask, fields)
        self.trips.append(self.trip)
        self.state = _STOPPED
        # the trip's own crossing or fault was just said: its continuation is not news
        if reason is StopReason.COLLISION:
            self._quiet_crossing = 0
        if fault is not _NO_FAULT:
            self._fault_before = fault
            self._quiet_fault = 0
        self.stop_args = (int(reason), mask, cycle)
        if persist and self.facts is not None:
            # written after this cycle's STOP is on the bus (:meth:`after_write`): an fsync
            # must never delay the stop
            self._latch_pending = {"reason": reason.name, "fault": fault.name, "cycle": cycle}

    def after_write(self, cycle: int) -> None:
        """The cycle's frames are out: persist a new latch (fsync'd), in this cycle or, with
        ``persist_async``, handed to the latch thread (module docstring); a finished write's
        failure is said in the cycle it is seen."""
        persister = self._persister
        if persister is not None and persister.done:
            self._collect_persist(cycle)
        pending = self._latch_pending
        if pending is None:
            return
        if persister is None:
            self._latch_pending = None
            ok, why = self.facts.set_latched(**pending)
            if not ok:
                self._emit("latch_persist_failed", cycle, error=why)
        elif not persister.busy:  # else: kept until the write before it has ended
            self._latch_pending = None
            self._persist_args = pending
            persister.submit()

    def start(self) -> None:
        """Start the latch thread (from the loop's thread, after its clock's set-up: it sets
        itself below the loop's priority)."""
        if self._persister is not None:
            self._persister.start()

    def _persist_job(self) -> None:
        self._persist_result = self.facts.set_latched(**self._persist_args)

    def _collect_persist(self, cycle: int) -> None:
        persister = self._persister
        assert persister is not None
        persister.collect()
        if persister.error is not None:
            ok, why = False, f"{type(persister.error).__name__}: {persister.error}"
        else:
            ok, why = self._persist_result
        if not ok:
            self._emit("latch_persist_failed", cycle, error=why)

    def settle_persist(self, cycle: int, timeout_s: float = 2.0) -> bool:
        """Wait (at most ``timeout_s``) for a latch write on its thread, and write one still
        pending; whether nothing is left unwritten. At the end of the run only."""
        persister = self._persister
        if persister is None:
            return True
        if persister.busy:
            if not persister.wait(timeout_s):
                return False
            self._collect_persist(cycle)
        pending = self._latch_pending
        if pending is not None:
            self._latch_pending = None
            ok, why = self.facts.set_latched(**pending)
            if not ok:
                self._emit("latch_persist_failed", cycle, error=why)
        return True

    def _latch_written(self, cycle: int) -> bool:
        """No latch write in flight or waiting for the thread (a finished one collected)."""
        persister = self._persister
        if persister is None:
            return True
        if persister.done:
            self._collect_persist(cycle)
        return not persister.busy and self._latch_pending is None

    def close(self, cycle: int, timeout_s: float = 2.0) -> bool:
        """The end of the run: the latch written (or its failure said) and the thread stopped;
        whether the latch is settled (False: a write still hangs, and the running fact must
        stay, so the next start is latched)."""
        settled = self.settle_persist(cycle, timeout_s)
        if self._persister is not None:
            self._persister.close()
        return settled

    # ------------------------------------------------------------------ re-arm

    def rearm(self, cycle: int, who: str, blocker: str | None) -> tuple[bool, str]:
        """Grant a re-arm when ``blocker`` (the judge's, for the latched cause) is None and the
        cleared latch could be persisted; refuse with the reason otherwise."""
        why = blocker
        if why is None and self.state is not _STOPPED:
            why = f"not stopped (state {self.state.name})"
        if why is None and self.shutdown_requested:
            why = "shutting down"
        if why is None and self.facts is not None and not self._latch_written(cycle):
            # not waited for: a re-arm is handled between two cycles of a real clock
            why = "the trip's latch is still being written; ask again"
        if why is None and self.facts is not None:
            self._latch_pending = None
            ok, err = self.facts.clear_latched()
            if not ok:
                why = f"the cleared latch cannot be persisted: {err}"
        if why is not None:
            self._emit("rearm_refused", cycle, who=who, reason=why)
            return False, why
        was = self.trip
        self.state = _ARMED
        self.trip = None
        self.stop_args = None
        self._fault_before = _NO_FAULT
        self._quiet_crossing = self._quiet_fault = QUIET_CYCLES_BEFORE_NEW_EVENT
        self._emit(
            "rearm",
            cycle,
            who=who,
            cleared=None
            if was is None
            else {"cycle": was.cycle, "reason": was.reason.name, "fault": was.fault.name},
        )
        return True, "armed"

    @property
    def latched_reason(self) -> StopReason:
        """The STOP reason a latched start sends (the persisted trip's, else INTERNAL_ERROR)."""
        return self._latched_reason

    @property
    def latched_fault(self) -> FaultCode:
        return self.trip.fault if self.trip is not None else _NO_FAULT

    # ------------------------------------------------------------------ shutdown

    def request_shutdown(self, why: str) -> None:
        """SIGTERM/SIGINT: STOP(SHUTDOWN) for a bounded few cycles, then :attr:`done`."""
        if not self.shutdown_requested:
            self.shutdown_requested = True
            self.shutdown_reason = why

    def _shutdown_step(self, cycle: int, t_s: float, drives_quick_stopped: bool) -> None:
        if self._shutdown_cycle is None:
            self._shutdown_cycle = cycle
            self._shutdown_t_s = t_s
            was = self.state
            if was is not _STOPPED:
                # a clean stop: the arm is stopped on purpose, nothing latched
                self.state = _STOPPED
                self.stop_args = (int(StopReason.SHUTDOWN), 0, cycle)
            self._emit(
                "shutdown_stop",
                cycle,
                why=self.shutdown_reason,
                state_before=was.name,
                stop_reason=StopReason(self.stop_args[0]).name if self.stop_args else None,
            )
            return
        sent = cycle - self._shutdown_cycle + 1
        if sent >= SHUTDOWN_STOP_MIN_CYCLES and (
            drives_quick_stopped or t_s - self._shutdown_t_s >= SHUTDOWN_STOP_MAX_S
        ):
            if not self.done:
                self.done = True
                self._emit(
                    "shutdown_stop_done",
                    cycle,
                    stop_cycles=sent,
                    drives_quick_stopped=drives_quick_stopped,
                )
