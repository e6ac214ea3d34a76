"""The cycle: read → compute → decide → write → record, at a fixed rate.

The daemon owns the cycle, as a CANopen master does. Every cycle it

1. waits for the cycle's start (:mod:`rtdaemon.cycle.clock`) and starts the cycle on the wire
   (:meth:`rtdaemon.fieldbus.interface.Fieldbus.begin_cycle`: SYNC with the counter on CAN);
2. **reads**: the fieldbus (:mod:`rtdaemon.fieldbus.interface`, the profile ``bus.profile``
   names) reads the cycle's inputs *in this thread* into its book until every source is in
   or, waiting for more, the collection deadline passes; whatever arrives, it stops after its
   budget or at the next cycle's start (a flood: the rest is left unread, and the cycle trips
   BAD_FRAMES); on the native profile every frame is checked for length, CRC and alive
   counter (:mod:`rtdaemon.fieldbus.collect`);
3. **computes**: θ → q, q̇ (:mod:`rtdaemon.core.joint_state`), then the residual pipeline
   (:mod:`rtdaemon.core.pipeline`: the rigid-body terms, friction compensation, the observers —
   MESO primary, GM shadow — and the detection levels that follow the state);
4. **decides**: the fault judge (:mod:`rtdaemon.cycle.faults`) turns the cycle's evidence into a
   verdict, and the supervisor (:mod:`rtdaemon.cycle.supervisor`), the one owner of the safety
   state, decides STARTING / ARMED / STOPPED;
5. **writes**: STOP in this same cycle when STOPPED — every cycle, however STOPPED was entered —
   and the daemon's heartbeat;
6. **records** the cycle into the audit trail (a memcpy; the writer thread does the I/O).

Nothing the bus does ends supervision: the fieldbus (:mod:`rtdaemon.fieldbus.interface`) turns
every exception on receive or send into evidence (BUS_ERROR), and the loop keeps cycling and
keeps trying to send STOP. An exception in the cycle's own computation is INTERNAL_ERROR. No
counter on the cycle's path can overflow: Python integers are unbounded, and what goes into the
trace's fixed-width fields is saturated (counts) or wrapped (the cycle number, documented).

When observers cannot run (a frame missing this cycle), they carry their state one period on
their own model (:meth:`rtdaemon.core.pipeline.ResidualPipeline.step_missing`), the cycle decides
nothing (level 0), and the judge trips after ``faults.missing_frame_cycles`` such cycles.

**Two levels.** The collision level crossed is the supervisor's ``crossed``: STOP, latched. The
contact level (a fraction of it, ``detection.contact_fraction``) opens a *contact episode*: one
``contact`` event with the joints, residuals and contact levels, counted, and a reduced-speed
request to the robot controller (when the fieldbus can send one); the episode ends, and full
speed is allowed again, after :data:`CONTACT_EPISODE_END_CYCLES` cycles at level 0.

**Payload.** :meth:`CycleLoop.request_payload` (and a payload the collector decoded from the
bus) is checked, then applied at the start of the next cycle, between two steps, with a
``payload_changed`` event.

* **Error frames** are counted by class (:mod:`rtdaemon.fieldbus.bus_errors`); bus-off,
  error-passive and no-ACK trip at once (BUS_ERROR). At :meth:`CycleLoop.start` a self-test
  refuses to arm on ``socketcan`` unless the socket has error frames enabled.
* **Own frames**: a frame this host sent is dropped before decoding (see
  :func:`rtdaemon.fieldbus.native.local_frames_policy` for how each interface tells).
* **Timing**: a cycle whose own work ends after the next cycle's start is an *overrun*; the
  next cycle's evidence counts it as a deadline miss, as it does a late wake-up and each period
  the realtime clock skipped.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import can
import numpy as np

from drivers import FrameCodec, NmtState, StopReason
from rtdaemon.audit.rowpack import RowPacker
from rtdaemon.config import Config, check_frame_set, frame_codec
from rtdaemon.core.joint_state import LinkStateEstimator
from rtdaemon.core.payload import check_payload
from rtdaemon.core.pipeline import LEVEL_COLLISION, LEVEL_CONTACT, ResidualPipeline
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.cycle.clock import Clock, LockstepClock
from rtdaemon.cycle.faults import (
    HEARTBEAT_LOSS_NOTE,
    CycleEvidence,
    FaultCode,
    FaultMonitor,
)
from rtdaemon.cycle.identify import TripFollowUp
from rtdaemon.cycle.sd_notify import Notifier
from rtdaemon.cycle.supervisor import ARM_ON_TIME_CYCLES, State, Supervisor, Trip
from rtdaemon.fieldbus import open_fieldbus
from rtdaemon.fieldbus.interface import Fieldbus, ReadWindow, StartReport
from rtdaemon.fieldbus.native import bus_interface, frame_budget_per_cycle, local_frames_policy
from rtdaemon.identity import software_identity

__all__ = [
    "State",
    "CycleLoop",
    "Trip",
    "TRACE_EXTRA_FIELDS",
    "HEARTBEAT_PERIOD_S",
    "ARM_ON_TIME_CYCLES",
    "bus_interface",
    "local_frames_policy",
    "frame_budget_per_cycle",
]

_thread_ns = time.thread_time_ns

#: the daemon's heartbeat period; the drives brake when it goes silent (see README)
HEARTBEAT_PERIOD_S = 0.010

#: fields the loop adds to the audit trace (see rtdaemon.audit.records.trace_dtype)
TRACE_EXTRA_FIELDS = (
    ("t_cycle_s", "<f8"),  # the cycle's start on the daemon's clock (simulated in lockstep)
    # the daemon's own work this cycle, excluding sleeping, waiting for frames and the
    # in-process simulator: as wall time (holds GIL waits) and as this thread's CPU time
    ("work_us", "<f4"),
    ("cpu_us", "<f4"),
    ("level", "u1"),  # the pipeline's decision: 0 none, 1 contact, 2 collision
)

#: the trace's scalar fields, in the order _record passes them to the row packer
TRACE_ROW_SCALARS = (
    "cycle",
    "t_cycle_s",
    "t_sync_s",
    "t_last_frame_s",
    "t_compute_done_s",
    "t_stop_sent_s",
    "lateness_s",
    "frames_ok",
    "frames_bad",
    "state",
    "fault_code",
    "work_us",
    "cpu_us",
    "level",
)

#: a contact episode ends after this many cycles at level 0 in a row (a contact that
#: flickers around its level is one episode, one event, one speed request)
CONTACT_EPISODE_END_CYCLES = 50

#: the speed scale asked of the robot controller during a contact episode. ISO/TS 15066's
#: transient-contact limits are met by slowing the arm, not by stopping it; a third of the
#: programmed speed is a conservative default until the cell's risk assessment sets one.
CONTACT_SPEED_SCALE = 0.3

#: rejected frames are logged as an event at most this often (all are counted, every cycle)
REJECTION_EVENT_EVERY_CYCLES = 100


# Enum members as module constants for the hot path: ``FaultCode.NONE`` is a class attribute
# lookup through the enum's metaclass (~65 ns in CPython 3.11), a module global ~8 ns.
_NO_FAULT = FaultCode.NONE
_ARMED = State.ARMED
_STOPPED = State.STOPPED


class _CycleTimes:
    """The current cycle's timestamps and CPU readings, passed between its steps."""

    __slots__ = (
        "t_cycle",
        "lateness",
        "t_sync",
        "t_last",
        "t_done",
        "t_stop",
        "cpu_before_wait",
        "cpu1",
        "thr0",
        "thr_sync",
        "thr1",
    )
    # clock times and perf_counter readings (s), thread CPU readings (ns)
    t_cycle: float
    lateness: float
    t_sync: float
    t_last: float
    t_done: float
    t_stop: float
    cpu_before_wait: float
    cpu1: float
    thr0: int
    thr_sync: int
    thr1: int

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)


class CycleLoop:
    """The daemon's cycle on one fieldbus, under one clock, recording into one audit trail.

    ``bus``: a :class:`rtdaemon.fieldbus.interface.Fieldbus` (any profile), or a python-can bus
    the profile ``bus.profile`` of ``cfg`` is opened on (:func:`rtdaemon.fieldbus.open_fieldbus`).

    ``start_latched``: come up STOPPED (True, or the reason as text); ``facts``: where the
    latch is persisted (:class:`rtdaemon.cycle.latch.SafetyFacts`; None in simulations).
    """

    def __init__(
        self,
        cfg: Config,
        bus: can.BusABC | Fieldbus,
        clock: Clock,
        trail: Any = None,
        *,
        codec: FrameCodec | None = None,
        start_latched: bool | str = False,
        notifier: Notifier | None = None,
        facts: Any = None,
        latched_reason: StopReason = StopReason.INTERNAL_ERROR,
        latched_record_kept: bool = False,
        on_event: Any = None,
    ) -> None:
        self.cfg = cfg
        #: ``on_event(kind, cycle, fields)`` after every event is recorded (the service's
        #: journal lines and STATUS; it must only queue, never block)
        self._on_event = on_event
        self.clock = clock
        self.trail = trail
        # the config's bus.dbc, checked against its joints (a codec given by a test too)
        if codec is None:
            codec = frame_codec(cfg)
        else:
            check_frame_set(cfg, codec.frame_set)
        self.codec = codec
        self.notifier = notifier or Notifier()
        n = cfg.n_joints
        self.n = n
        period = cfg.cycle.period_s
        self.period_s = period
        self.fd = cfg.bus.fd
        self.estimator = LinkStateEstimator(
            cfg.joint_array("gear_ratio"), cfg.joint_array("stiffness_nm_rad"), period
        )
        est = self.estimator
        self.plausibility = PlausibilityBounds.from_config(cfg, self.codec.encoder_resolution())
        if isinstance(bus, Fieldbus):
            self.fieldbus: Fieldbus = bus
        else:
            self.fieldbus = open_fieldbus(
                cfg,
                bus,
                codec=self.codec,
                log_frame=trail.frame if trail is not None else None,
                log_frames=trail.frames if trail is not None else None,
                motor_position_rad=est.motor_position_rad,
                motor_velocity_rad_s=est.motor_velocity_rad_s,
                torque_nm=est.torque_nm,
                plausibility=self.plausibility,
            )
        #: the transport the fieldbus runs on (a python-can bus for the CAN profiles)
        self.bus = getattr(self.fieldbus, "bus", bus)
        #: the fieldbus's book of the cycle's inputs (the frame collector on CAN)
        self.collector = self.fieldbus.book
        self.faults = FaultMonitor(
            cfg.faults, self.collector, period, node_ids=self.fieldbus.node_ids
        )
        self.evidence = CycleEvidence()
        self._window = ReadWindow(clock.now)
        self._window.lockstep = cfg.cycle.clock == "lockstep"
        self._times = _CycleTimes()
        self._t0: float | None = None  # set by start(); the supervisor begins in cycle one
        # the realtime clock counts the periods it skipped; the lockstep clock has none
        self._has_skip = hasattr(clock, "skipped_cycles")
        self._skipped_seen = 0
        self._overrun = False
        self._lateness_max_s = cfg.faults.lateness_max_s
        self._carry_send_error: tuple[int, str] | None = None
        self._sending_failed = False
        self._failed_this_cycle = False
        self._stop_failed_said = False
        self.pipeline = pipe = ResidualPipeline.from_config(cfg, kernels=cfg.cycle.kernels)
        # the pipeline's parts under the names the loop's users (tests, replay) know
        self.observers = pipe.observers
        self.primary = pipe.primary
        self.shadow = pipe.shadow
        self.dynamics = pipe.dynamics
        self.detector = pipe.detector
        #: contact episodes so far (each one ``contact`` event)
        self.contacts = 0
        self._in_contact = False
        self._quiet_cycles = 0
        self._speed_request = getattr(self.fieldbus, "send_speed_request", None)
        #: (mass_kg, com_m, inertia_kgm2, who) checked and waiting for the next cycle
        self._payload_pending: tuple[float, list[float], list[float], str] | None = None
        start_payload = self.dynamics.payload  # the config's, at start
        self._payload_now: tuple[Any, ...] | None = (
            float(start_payload.mass_kg),
            _plain_list(start_payload.com_m),
            _plain_list(start_payload.inertia_kgm2),
        )
        self._payload_refused: tuple[Any, ...] | None = None
        #: why the robot controller's latest PAYLOAD stands refused (None: accepted / none):
        #: evidence every cycle, so the judge trips and a re-arm waits for a payload it can take
        self._bus_payload_doubt: str | None = None
        lockstep = cfg.cycle.clock == "lockstep"
        latched_why = (
            start_latched
            if isinstance(start_latched, str)
            else "previous run did not end cleanly; re-arm explicitly"
            if start_latched
            else None
        )
        self.start_latched = latched_why is not None
        self.supervisor = Supervisor(
            period_s=period,
            arm_after_on_time=1 if lockstep else ARM_ON_TIME_CYCLES,
            startup_timeout_s=cfg.faults.startup_frame_timeout_s,
            emit=self._event,
            facts=facts,
            latched_why=latched_why,
            latched_reason=latched_reason,
            latched_record_kept=latched_record_kept,
            # on a real clock the latch's fsyncs run on a thread of their own, never in the
            # trip's cycle (rtdaemon.cycle.supervisor); in simulated time in the cycle
            persist_async=not isinstance(clock, LockstepClock),
        )
        #: the latch was written by the end of the run (:meth:`close`); False: the running
        #: fact must stay, so the next start is latched
        self.latch_settled = True
        #: after a collision trip: the identified / contact_kind events and the STOP's
        #: reaction (the fieldbus carries it when it can: ``set_stop_reaction``). Its decisions
        #: run on a worker thread; in simulated time the loop waits for them in the cycle they
        #: fall due (the same events in the same cycles, run after run), never on a real clock
        self.follow_up = TripFollowUp.from_config(
            cfg,
            pipe,
            self._event,
            getattr(self.fieldbus, "set_stop_reaction", None),
            wait_for_result=isinstance(clock, LockstepClock),
        )
        #: the STOP whose first successful send was logged (``stop_sent``)
        self._stop_said: tuple[int, int, int] | None = None
        self._trips_dumped = 0
        self._hb_every = max(1, int(round(HEARTBEAT_PERIOD_S / period)))
        self._wait_spins = bool(getattr(self.fieldbus, "wait_spins", True))
        #: the first cycle whose write sends the heartbeat: due by count, not ``cycle % every``,
        #: because the realtime clock's cycle index jumps over skipped periods, and a jump over
        #: the multiple would silence the heartbeat (and the stop SRDO's refresh with it) for a
        #: whole extra period; a few such jumps in a row let the drives' consumer time or SCT
        #: expire and brake the arm on a host pause the daemon rode through
        self._hb_due_cycle = 0
        self._deadline_fraction = cfg.cycle.collect_deadline_fraction
        self._lockstep = lockstep
        self._wd_interval = self.notifier.watchdog_interval_s
        self._wd_last = 0.0
        self.cycles_run = 0
        self.overruns = 0
        self.observer_cycles = 0
        self.trace = getattr(trail, "trace", None) if trail is not None else None
        # the trace's fixed-width fields: counts saturate, the cycle number wraps
        dt = self.trace.dtype if self.trace is not None else None
        self._frames_max = int(np.iinfo(dt["frames_bad"]).max) if dt is not None else 0
        self._cycle_mask = int(np.iinfo(dt["cycle"]).max) if dt is not None else 0
        # the trace row in one call (rtdaemon.audit.rowpack): the scalars _record passes, in
        # this order, and the arrays read from the loop's own buffers
        self._pack_row: Callable[..., Any] | None = None
        if self.trace is not None:
            arrays = [
                ("residual_nm", self.primary.residual),
                ("collision_threshold_nm", self.detector.thresholds_nm),
                ("torque_nm", self.collector.torque_nm),
                ("q_rad", self.estimator.q_rad),
                ("qd_rad_s", self.estimator.qd_rad_s),
            ]
            if self.shadow is not None:
                arrays.append(("shadow_residual_nm", self.shadow.residual))
            self.row_packer = RowPacker(
                self.trace, TRACE_ROW_SCALARS, arrays, kernels=cfg.cycle.kernels
            )
            self._pack_row = self.row_packer.pack
        #: wall time the last cycle spent in the clock's settle (in-process peers), s
        self.last_settle_s = 0.0
        #: wall time the last cycle polled an empty queue for frames still to come, s
        self.last_wait_s = 0.0
        self._rejection_logged = -REJECTION_EVENT_EVERY_CYCLES

    # ------------------------------------------------------------------ the state (read-only)

    @property
    def state(self) -> State:
        return self.supervisor.state

    @property
    def trip(self) -> Trip | None:
        return self.supervisor.trip

    @property
    def trips(self) -> list[Trip]:
        return self.supervisor.trips

    @property
    def done(self) -> bool:
        """A requested shutdown has sent its STOPs: :meth:`run` returns."""
        return self.supervisor.done

    # ------------------------------------------------------------------ public API

    def start(self) -> None:
        """Clock set-up (RT priority etc.), the error-frame self-test and the start event."""
        self.clock.start()
        # the audit writer at a realtime priority below the loop's, whenever the loop got one:
        # the trip's events reach disk even with another realtime task on the CPU
        prio = self.clock.granted.get("sched_fifo")
        writer = None
        if self.trail is not None and isinstance(prio, int) and not isinstance(prio, bool):
            writer = self.trail.set_writer_priority(prio)
        # made by this thread after the clock's set-up: a realtime worker is made at
        # SCHED_FIFO and sets itself back to SCHED_OTHER (rtdaemon.cycle.offload)
        self.follow_up.start()
        self.supervisor.start()  # the latch's writer thread, likewise
        t0 = self.clock.now()
        self._wd_last = time.monotonic()
        if self._has_skip:
            self._skipped_seen = self.clock.skipped_cycles
        fb = self.fieldbus
        ok, error_frames = fb.self_test()
        # refuse to arm while it fails: a daemon deaf to bus-off and missing ACKs must not be
        # relied on
        self.faults.set_self_test(ok, error_frames)
        # bring the devices to operation; a failure is judged every cycle (STOPPED, saying why)
        report = self._start_fieldbus()
        self._event(
            "start",
            config_sha256=self.cfg.sha256,
            config_path=self.cfg.source_path,
            robot=self.cfg.robot.name,
            n_joints=self.n,
            period_s=self.period_s,
            clock=self.cfg.cycle.clock,
            granted_rt=self.clock.granted,
            audit_writer=writer,
            observer=self.primary.name,
            shadow_observer=self.shadow.name if self.shadow else None,
            thresholds_nm=list(self.cfg.detection.thresholds_nm),
            detection=dataclasses.asdict(self.cfg.detection),
            friction_compensated=self.pipeline.friction.enabled,
            bus={
                "profile": self.cfg.bus.profile,
                "interface": self.cfg.bus.interface,
                "channel": self.cfg.bus.channel,
                "fd": self.fd,
                "receive_own_messages": self.cfg.bus.receive_own_messages,
            },
            error_frames=error_frames,
            self_test_passed=ok,
            fieldbus={
                **fb.describe(),
                **report.fields,
                "started": report.ok,
                "why": report.why or None,
            },
            plausibility_bounds=self.plausibility.as_fields(),
            kernels=self.kernel_paths(),
            fault_bounds=_bounds(self.cfg),
            start_latched=self.start_latched,
            latched_reason=(self.supervisor.latched_reason.name if self.start_latched else None),
            software=software_identity(
                self.cfg, self.codec.frame_set.path, self.codec.frame_set.sha256 or None
            ),
        )
        self._t0 = t0
        self.notifier.ready(
            "rtdaemon " + ("STOPPED (latched)" if self.start_latched else self.state.name)
        )

    def run(self, n_cycles: int | None = None, duration_s: float | None = None) -> None:
        """Run cycles until ``n_cycles``, ``duration_s`` of clock time, or a requested
        shutdown has sent its STOPs (:meth:`request_stop`)."""
        if duration_s is not None:
            n_by_time = int(round(duration_s / self.period_s))
            n_cycles = n_by_time if n_cycles is None else min(n_cycles, n_by_time)
        k = 0
        sup = self.supervisor
        while not sup.done and (n_cycles is None or k < n_cycles):
            self.run_cycle()
            k += 1

    def request_stop(self, why: str = "shutdown requested") -> None:
        """SIGTERM/SIGINT: STOP(SHUTDOWN) for a few cycles, then :meth:`run` returns."""
        self.supervisor.request_shutdown(why)

    def rearm(self, who: str = "operator") -> tuple[bool, str]:
        """Explicit re-arm after a trip; refused, with the reason, while the cause is present
        (see :meth:`rtdaemon.cycle.faults.FaultMonitor.rearm_blocker`)."""
        sup = self.supervisor
        blocker = None
        if sup.state is not _STOPPED:
            blocker = f"not stopped (state {sup.state.name})"
        else:
            if self.faults.self_test_failure is not None:
                self.faults.set_self_test(*self.fieldbus.self_test())
            if self.faults.start_failure is not None:
                self._start_fieldbus()  # try again: the devices may have been fixed
            crossed = self.primary.residual is not None and bool(
                self.detector.crossed(self.primary.residual)
            )
            blocker = self.faults.rearm_blocker(sup.latched_fault, crossed)
        ok, why = sup.rearm(self.clock.cycle, who, blocker)
        if ok:
            self._stop_said = None
        return ok, why

    def close(self) -> None:
        """The shutdown event; the caller closes the bus and the trail."""
        sup = self.supervisor
        self.follow_up.close()  # the identification worker, joined within a bounded time
        # a latch still being written is waited for (bounded): a clean end must not clear the
        # running fact before the trip's latch is on disk
        self.latch_settled = sup.close(self.clock.cycle)
        self._event(
            "shutdown",
            cycles=self.cycles_run,
            state=self.state.name,
            trips=len(self.trips),
            overruns=self.overruns,
            observer_cycles=self.observer_cycles,
            frames_accepted=self.collector.accepted,
            frames_rejected=dict(self.collector.rejected),
            fault_onsets=dict(sup.fault_onsets),
            latch_settled=self.latch_settled,
            latched=self.state is _STOPPED
            and sup.trip is not None
            and sup.trip.reason is not StopReason.SHUTDOWN,
            **self.fieldbus.counters(),
            **{k: v for k, v in self.faults.counters().items() if k != "overruns"},
        )
        self.notifier.stopping()
        self.clock.close()

    def _start_fieldbus(self) -> Any:
        """:meth:`Fieldbus.start`, never raising: a failure (or an exception from a profile)
        is the fault judge's start failure until a later start succeeds."""
        try:
            report = self.fieldbus.start()
        except Exception as exc:  # noqa: BLE001 - a profile's start must not end supervision
            report = StartReport(
                False, f"{type(exc).__name__}: {exc}"[:300], fault_code="BUS_ERROR"
            )
        self.faults.set_start_failure(
            None if report.ok else (report.fault_code, {"why": report.why})
        )
        return report

    # ------------------------------------------------------------------ the cycle

    def run_cycle(self) -> None:
        """One cycle: read → compute → decide → write → record."""
        ev = self._begin()  # wait for the cycle's start, SYNC out, in-process peers answer
        self._collect(ev)  # read: the cycle's frames, checked
        ran = self._compute(ev)  # compute: θ → q, dynamics, observers
        code = self._decide(ev, ran)  # decide: the judge's verdict, the supervisor's state
        self._write(ev.cycle)  # write: STOP while STOPPED (every cycle), the heartbeat
        self.supervisor.after_write(ev.cycle)  # a new latch persisted, once the STOP is out
        self._record_cycle(code)  # record: the trace row; the watchdog

    def _begin(self) -> CycleEvidence:
        clock = self.clock
        ev = self.evidence
        ev.clear()
        tm = self._times
        self._failed_this_cycle = False
        tm.lateness = lateness = clock.wait_next_cycle()
        ev.cycle = cycle = clock.cycle
        tm.t_cycle = clock.now()
        if self._t0 is not None:  # the first cycle: the supervisor starts (latched or not)
            self.supervisor.begin(cycle, self._t0)
            self._t0 = None
        ev.lateness_s = lateness
        ev.overrun = self._overrun
        if self._carry_send_error is not None:  # a send after the last cycle's decision
            ev.send_error = self._carry_send_error
            self._carry_send_error = None
        if self._has_skip and clock.skipped_cycles != self._skipped_seen:
            ev.skipped = clock.skipped_cycles - self._skipped_seen
            self._skipped_seen += ev.skipped
            self.collector.forget_previous()
        cpu0 = time.perf_counter()
        tm.thr0 = _thread_ns()
        if not self.fieldbus.begin_cycle(cycle):
            self._send_failed(ev)
        tm.t_sync = t_sync = time.perf_counter()
        tm.cpu_before_wait = t_sync - cpu0
        tm.thr_sync = _thread_ns()
        clock.settle()
        tm.cpu1 = time.perf_counter()
        tm.thr1 = _thread_ns()
        self.last_settle_s = tm.cpu1 - t_sync
        return ev

    def _decide(self, ev: CycleEvidence, ran: bool) -> FaultCode:
        collector = self.collector
        cycle = ev.cycle
        ev.t_s = self.clock.now()
        verdict = self.faults.check(ev)
        if (
            collector.rejected_this_cycle
            and cycle - self._rejection_logged >= REJECTION_EVENT_EVERY_CYCLES
        ):
            self._log_rejections(cycle)
        level = self.pipeline.level if ran else 0
        crossed = level == LEVEL_COLLISION
        sup = self.supervisor
        sup.decide(
            cycle,
            self._times.t_cycle,
            verdict,
            crossed,
            self._collision_fields,
            self.detector.joint_mask,
            collector.all_ever_got,
            sup.shutdown_requested and self.fieldbus.drives_quick_stopped(),
        )
        if level or self._in_contact:
            self._contact_episode(cycle, level)
        est = self.estimator
        self.follow_up.after_decide(
            cycle, self._times.t_cycle, ran, sup, est.q_rad, est.qd_rad_s, self.primary.residual
        )
        self._times.t_done = time.perf_counter()
        return verdict.code

    def _write(self, cycle: int) -> None:
        sup = self.supervisor
        fb = self.fieldbus
        tm = self._times
        tm.t_stop = np.nan
        stop = sup.stop_args
        if stop is not None:
            if fb.write_stop(*stop):
                tm.t_stop = time.perf_counter()
                if stop != self._stop_said:
                    self._stop_sent(cycle, tm.t_cycle, stop)
            else:
                self._send_failed(None)
        if len(sup.trips) != self._trips_dumped:
            self._trips_dumped = len(sup.trips)
            if self.trail is not None:
                self.trail.dump(sup.trips[-1].reason.name.lower(), cycle)
        if cycle >= self._hb_due_cycle:
            self._hb_due_cycle = cycle + self._hb_every
            state = NmtState.OPERATIONAL if sup.state is _ARMED else NmtState.PRE_OPERATIONAL
            if not fb.write_heartbeat(int(state)):
                self._send_failed(None)

    def _record_cycle(self, code: FaultCode) -> None:
        tm = self._times
        clock = self.clock
        # overrun: this cycle's work ended after the next cycle's start (judged next cycle).
        # A cycle already counted late is not counted again: one miss per cycle gone wrong.
        self._overrun = (
            tm.lateness <= self._lateness_max_s
            and clock.now() > tm.t_cycle - tm.lateness + self.period_s
        )
        if self._overrun:
            self.overruns += 1
        wait = self.last_wait_s  # waiting for inputs still to come: time, but no work
        work = (time.perf_counter() - tm.cpu1) + tm.cpu_before_wait - wait
        # a spinning wait burnt this thread's CPU (not work); a blocking one burnt none
        cpu_ns = (_thread_ns() - tm.thr1) + (tm.thr_sync - tm.thr0)
        if self._wait_spins:
            cpu_ns -= int(wait * 1e9)
        self._record(
            clock.cycle,
            tm.t_cycle,
            tm.t_sync,
            tm.t_last,
            tm.t_done,
            tm.t_stop,
            tm.lateness,
            code,
            work,
            cpu_ns,
        )
        self.cycles_run += 1
        if self._wd_interval is not None:
            now = time.monotonic()
            if now - self._wd_last >= self._wd_interval:
                self.notifier.watchdog()
                self._wd_last = now

    def _compute(self, ev: CycleEvidence) -> bool:
        """θ → q and the residual pipeline, when every source answered; else the pipeline's
        missing cycle (level 0, the observers carried a period)."""
        est = self.estimator
        announced = self.collector.payload_announced
        if announced is not None:
            self._payload_from_bus(announced)
        if self._payload_pending is not None:
            self._apply_payload()
        ev.payload_refused = self._bus_payload_doubt
        if not self.collector.complete:
            if self.pipeline.gap_policy == "predict":
                est.skip()  # the next tau_dot spans the real elapsed time
            else:
                est.reset()
            self.pipeline.step_missing()
            return False
        try:
            est.update()  # the collector decoded into its buffer
            self.pipeline.step(est.q_rad, est.qd_rad_s, self.collector.torque_nm)
        except Exception as exc:  # noqa: BLE001 - any doubt about our own numbers stops
            ev.internal_error = f"{type(exc).__name__}: {exc}"[:300]
            est.reset()
            return False
        self.observer_cycles += 1
        return True

    def kernel_paths(self) -> dict[str, str]:
        """Which of the hot path's steps run in a compiled kernel and which in the Python
        reference (``cycle.kernels``, :mod:`rtdaemon.kernels`): said in the start event and by
        the benchmarks. A step this run does not have (no trace, the thread writer's frame
        log) is left out; the inputs' check is ``python`` where the profile has no kernel
        for it (cia402, ethercat, the per-frame reference)."""
        paths = {
            "choice": self.cfg.cycle.kernels,
            "frame_check": getattr(self.collector, "kernel_path", "python"),
        }
        for step, owner in (
            ("pipeline", self.pipeline),
            ("trace_row", getattr(self, "row_packer", None)),
            ("frame_ring", getattr(self.trail, "frame_ring", None)),
        ):
            path = getattr(owner, "kernel_path", None)
            if path is not None:
                paths[step] = path
        return paths

    def _contact_episode(self, cycle: int, level: int) -> None:
        """A contact episode opens at the first contact-level cycle while ARMED (event, count,
        reduced-speed request) and closes after CONTACT_EPISODE_END_CYCLES quiet cycles."""
        if level:
            self._quiet_cycles = 0
            if not self._in_contact and level == LEVEL_CONTACT and self.supervisor.state is _ARMED:
                self._in_contact = True
                self.contacts += 1
                det = self.detector
                mask = det.contact_mask()
                sent = None
                if self._speed_request is not None:
                    sent = bool(self._speed_request(CONTACT_SPEED_SCALE, mask))
                    if not sent:
                        self._send_failed(None)
                self._event(
                    "contact",
                    cycle,
                    episode=self.contacts,
                    joints=[i + 1 for i in range(self.n) if mask >> i & 1],
                    residual_nm=[round(float(r), 4) for r in self.pipeline.residual_nm],
                    contact_threshold_nm=[round(float(t), 4) for t in det.contact_nm],
                    collision_threshold_nm=[round(float(t), 4) for t in det.thresholds_nm],
                    speed_scale=CONTACT_SPEED_SCALE,
                    speed_request_sent=sent,
                )
            return
        self._quiet_cycles += 1
        if self._quiet_cycles >= CONTACT_EPISODE_END_CYCLES:
            self._in_contact = False
            sent = None
            if self._speed_request is not None:
                sent = bool(self._speed_request(1.0, 0))
                if not sent:
                    self._send_failed(None)
            self._event(
                "contact_ended",
                cycle,
                episode=self.contacts,
                quiet_cycles=self._quiet_cycles,
                speed_request_sent=sent,
            )

    # ------------------------------------------------------------------ payload

    def request_payload(
        self, mass_kg: float, com_m: Any, inertia_kgm2: Any, who: str
    ) -> tuple[bool, str]:
        """Ask for a new payload in the model; checked now, applied at the start of the next
        cycle (between two pipeline steps). Returns (accepted, why)."""
        why = self._payload_refusal(mass_kg, com_m, inertia_kgm2)
        if why is not None:
            self._event(
                "payload_refused",
                self.clock.cycle,
                who=who,
                mass_kg=mass_kg,
                com_m=_plain_list(com_m),
                inertia_kgm2=_plain_list(inertia_kgm2),
                why=why,
            )
            return False, why
        com, inertia = _plain_list(com_m), _plain_list(inertia_kgm2)
        assert com is not None and inertia is not None  # check_payload took them: numbers
        self._payload_pending = (float(mass_kg), com, inertia, who)
        return True, "applied at the start of the next cycle"

    def _payload_refusal(self, mass_kg: float, com_m: Any, inertia_kgm2: Any) -> str | None:
        robot = self.cfg.robot
        return check_payload(
            mass_kg,
            com_m,
            inertia_kgm2,
            rated_kg=robot.rated_payload_kg,
            max_com_m=robot.payload_max_com_m,
        )

    def _payload_from_bus(self, announced: Any) -> None:
        """A PAYLOAD announcement the collector decoded: the same path as a request. The
        controller repeats it (10 Hz): only a payload different from the one in force (or
        pending) is a change."""
        mass, com, inertia = announced.mass_kg, announced.com_m, announced.inertia_kgm2
        key = (float(mass), _plain_list(com), _plain_list(inertia))
        if key == self._payload_now or (
            self._payload_pending is not None and key == self._payload_pending[:3]
        ):
            self._bus_payload_doubt = None
            return
        if key == self._payload_refused:
            return  # refused once, said once: not an event per repetition
        ok, why = self.request_payload(mass, com, inertia, who="bus")
        self._payload_refused = None if ok else key
        self._bus_payload_doubt = None if ok else f"{float(mass):g} kg: {why}"

    def _apply_payload(self) -> None:
        assert self._payload_pending is not None  # _compute calls this only when one waits
        mass, com, inertia, who = self._payload_pending
        self._payload_pending = None
        old = self._payload_now
        try:
            self.pipeline.set_payload(mass, com, inertia)
        except Exception as exc:  # noqa: BLE001 - a model that cannot take it keeps the old
            why = f"{type(exc).__name__}: {exc}"[:300]
            self._event(
                "payload_refused",
                self.clock.cycle,
                who=who,
                mass_kg=mass,
                com_m=com,
                inertia_kgm2=inertia,
                why=why,
            )
            if who == "bus":
                self._bus_payload_doubt = f"{float(mass):g} kg: {why}"
            return
        self._payload_now = (mass, com, inertia)
        self._event(
            "payload_changed",
            self.clock.cycle,
            who=who,
            old=None
            if old is None
            else {"mass_kg": old[0], "com_m": old[1], "inertia_kgm2": old[2]},
            new={"mass_kg": mass, "com_m": com, "inertia_kgm2": inertia},
        )

    def _collision_fields(self) -> dict[str, Any]:
        fields = self.detector.isolate(self.primary.residual).as_fields()
        if self.shadow is not None:
            fields["shadow_residual_nm"] = [round(float(r), 4) for r in self.shadow.residual]
        return fields

    def _stop_sent(self, cycle: int, t_cycle: float, stop: tuple[int, int, int]) -> None:
        """The first STOP of a trip (or of a latched start, or a shutdown) is on the bus."""
        self._stop_said = stop
        reason, mask, trip_cycle = stop
        self._event(
            "stop_sent",
            cycle=cycle,
            t_s=t_cycle,
            reason=StopReason(reason).name,
            joint_mask=mask,
            trip_cycle=trip_cycle,
            lag_cycles=cycle - trip_cycle,
        )

    def _log_rejections(self, cycle: int) -> None:
        """Rejected frames into the audit trail: every one is counted (and in the trace's
        ``frames_bad``), the reasons logged at most once per REJECTION_EVENT_EVERY_CYCLES so a
        babbling node cannot flood the trail."""
        c = self.collector
        self._event(
            "frames_rejected",
            cycle,
            this_cycle=c.rejected_this_cycle,
            last_reason=c.last_rejection[0] if c.last_rejection else None,
            last_can_id=(f"0x{c.last_rejection[1]:03X}" if c.last_rejection else None),
            totals=dict(c.rejected),
        )
        self._rejection_logged = cycle

    def _collect(self, ev: CycleEvidence) -> None:
        """The fieldbus reads the cycle's inputs into its book, within the cycle's window."""
        w = self._window
        w.deadline_s = self._times.t_cycle + self._deadline_fraction * self.period_s
        w.read_until_s = self.clock.now() + self.period_s
        fb = self.fieldbus
        fb.read(ev, w)
        self.last_wait_s = fb.last_wait_s
        self._times.t_last = fb.t_last_fresh

    def _send_failed(self, ev: CycleEvidence | None) -> None:
        """The bus refused a frame: evidence now (SYNC, before the decision) or next cycle.
        Events only at the start of a run of failures, so a dead interface does not flood the
        audit trail; a failing STOP is always said once per run."""
        fb = self.fieldbus
        err = fb.last_send_error
        if err is None:
            return
        if ev is not None:
            if ev.send_error is None:
                ev.send_error = err
        elif self._carry_send_error is None:
            self._carry_send_error = err
        can_id, text = err
        is_stop = fb.is_stop(can_id)
        if not self._sending_failed or (is_stop and not self._stop_failed_said):
            fields: dict[str, Any] = {"can_id": f"0x{can_id:03X}", "error": text}
            if is_stop:
                fields["safe_state"] = HEARTBEAT_LOSS_NOTE
                self._stop_failed_said = True
            self._event(
                "stop_send_failed" if is_stop else "bus_send_error", self.clock.cycle, **fields
            )
        self._sending_failed = True
        self._failed_this_cycle = True
        fb.last_send_error = None

    def _record(
        self,
        cycle: int,
        t_cycle: float,
        t_sync: float,
        t_last: float,
        t_done: float,
        t_stop: float,
        lateness: float,
        fault: FaultCode,
        work_s: float,
        cpu_ns: int,
    ) -> None:
        if self._sending_failed and not self._failed_this_cycle:
            self._sending_failed = False
            self._stop_failed_said = False
            self._event("bus_send_recovered", cycle, failures=self.fieldbus.send_failures)
        trace = self.trace
        if trace is None or self._pack_row is None:
            return
        c = self.collector
        cap = self._frames_max
        bad = c.rejected_this_cycle
        # TRACE_ROW_SCALARS' order; the arrays come from the buffers named in __init__
        self._pack_row(
            cycle & self._cycle_mask,
            t_cycle,
            t_sync,
            t_last,
            t_done,
            t_stop,
            lateness,
            c.n_got,
            bad if bad <= cap else cap,
            self.supervisor.state,
            fault,
            work_s * 1e6,
            cpu_ns * 1e-3,
            self.pipeline.level,
        )
        trace.commit()

    def _event(self, kind: str, cycle: int | None = None, **fields: Any) -> None:
        if self.trail is not None:
            self.trail.event(kind, cycle, **fields)
        if self._on_event is not None:
            self._on_event(kind, cycle, fields)


def _plain_list(values: Any) -> list[float] | None:
    try:
        return [float(v) for v in values]
    except (TypeError, ValueError):
        return None


def _bounds(cfg: Config) -> dict[str, Any]:
    """The fault bounds in force, for the start event."""
    return {f.name: getattr(cfg.faults, f.name) for f in dataclasses.fields(cfg.faults)}
