"""The cycle: SYNC → collect → decode → θ→q → observe → decide → act → record.

The daemon owns the cycle, as a CANopen master does. Every cycle it

1. waits for the cycle's start (:mod:`rtdaemon.cycle.clock`) and sends SYNC with the cycle counter;
2. drains its receive queue *in this thread* (``recv(timeout=0)``, no Notifier thread) until
   every expected frame of the cycle is in or the collection deadline passes;
3. checks length, CRC and alive counter of every frame (:mod:`rtdaemon.cycle.collect`) and
   judges the cycle (:mod:`rtdaemon.cycle.faults`);
4. turns motor-side θ into link q, q̇ (:mod:`rtdaemon.core.joint_state`), computes the rigid-body
   terms (:mod:`rtdaemon.core.dynamics`) and runs the primary observer (MESO) and the shadow (GM);
5. decides (:mod:`rtdaemon.core.detect`) and, on a crossing or a fault, sends STOP in this same
   cycle — latched: STOP goes out again every cycle until an explicit re-arm;
6. records the cycle into the audit trail (a memcpy; the writer thread does the I/O).

States (:class:`State`): STARTING until every source has sent a valid first frame, then ARMED;
STOPPED (latched) after any trip. Nothing re-arms by itself: :meth:`CycleLoop.rearm` is an
explicit command, refused while the cause is still present.

When observers cannot run (a frame missing this cycle), they hold their state; the fault
monitor trips after ``faults.missing_frame_cycles`` such cycles. A missing cycle is not
interpolated: after a gap the strain-gauge differencing restarts.

Hostile and broken input, judged before any value is used:

* **Error frames** are counted by class (:mod:`rtdaemon.fieldbus.bus_errors`); bus-off,
  error-passive and no-ACK trip at once (BUS_ERROR). A send the bus refuses
  (``can.CanError``/``OSError``: interface down, buffer full) is a BUS_ERROR in the same cycle
  if it was the SYNC, else the next; when the STOP itself cannot go out, the event says that
  the drives' heartbeat-loss
  reaction is the safe state. At :meth:`CycleLoop.start` a self-test refuses to arm on
  ``socketcan`` unless the socket has error frames enabled.
* **Own frames**: a frame this host sent is dropped before decoding (see
  :func:`local_frames_policy` for how each interface tells).
* **Timing**: a cycle whose own work ends after the next cycle's start is an *overrun*; the
  next cycle's check counts it as a deadline miss, as it does a late wake-up and each period
  the realtime clock skipped.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import can
import numpy as np

from drivers import FrameCodec, NmtState, StopReason, default_codec, make_message, next_counter
from rtdaemon.config import Config
from rtdaemon.core.detect import Detector
from rtdaemon.core.dynamics import RigidBodyModel, Terms
from rtdaemon.core.joint_state import LinkStateEstimator
from rtdaemon.core.observers import make_observer
from rtdaemon.core.plausibility import PlausibilityBounds
from rtdaemon.cycle.clock import Clock
from rtdaemon.cycle.collect import FrameCollector
from rtdaemon.cycle.faults import FAULT_STOP_REASON, HEARTBEAT_LOSS_NOTE, FaultCode, FaultMonitor
from rtdaemon.cycle.sd_notify import Notifier
from rtdaemon.fieldbus.bus_errors import error_frame_self_test

__all__ = ["State", "CycleLoop", "Trip", "TRACE_EXTRA_FIELDS", "HEARTBEAT_PERIOD_S",
           "bus_interface", "local_frames_policy"]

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
)


#: python-can bus class -> the interface name of the config
_BUS_CLASS_INTERFACE = {"SocketcanBus": "socketcan", "VirtualBus": "virtual",
                        "UdpMulticastBus": "udp_multicast"}


def bus_interface(bus: can.BusABC) -> str:
    """The live interface ``bus`` is (by its class), or its class name (a replay, a test double)."""
    name = type(bus).__name__
    return _BUS_CLASS_INTERFACE.get(name, name)


def local_frames_policy(bus: can.BusABC) -> tuple[bool, str]:
    """Whether frames with ``is_rx False`` are dropped on this bus, and why.

    python-can marks a received frame ``is_rx=False`` when it was created on this host:

    * ``virtual``: only the echo of this very bus object's own send (with
      ``receive_own_messages=True``); every peer's frame is ``is_rx=True``.
    * ``socketcan``: ``is_rx`` is ``not MSG_DONTROUTE``, and the kernel sets ``MSG_DONTROUTE`` on
      every frame sent *by any socket of this host*. Two socket options decide what comes back:
      ``CAN_RAW_RECV_OWN_MSGS`` (python-can's ``receive_own_messages``, kept false in
      production) delivers a socket's own frames back to it; ``CAN_RAW_LOOPBACK`` (python-can's
      ``local_loopback``, on by default) delivers a socket's frames to the *other* sockets of
      the host, as if they had come from the wire. On a physical link (``can0``) the drives are
      on the wire, so a sensor frame created on this host is a forgery or a misrouted tool:
      dropped. On a virtual netdev (``vcan0``) every frame is local, the simulator's too, so
      ``is_rx`` says nothing there and nothing is dropped by it.
    * ``udp_multicast``: never receives its own messages; ``is_rx`` is True.
    """
    if bus_interface(bus) == "socketcan":
        channel = str(getattr(bus, "channel", "") or "")
        real = os.path.realpath(f"/sys/class/net/{channel}")
        if real.startswith("/sys/devices/virtual/"):
            return False, f"{channel} is a virtual netdev: every frame is local, none dropped"
    return True, "frames created on this host (is_rx False) are dropped, never decoded"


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


# Enum members as module constants for the hot path: ``FaultCode.NONE`` is a class attribute
# lookup through the enum's metaclass (~65 ns in CPython 3.11), a module global ~8 ns.
_NO_FAULT = FaultCode.NONE
_STARTING = State.STARTING
_DEADLINE_MISS = FaultCode.DEADLINE_MISS
_STARTUP_TIMEOUT = FaultCode.STARTUP_TIMEOUT
#: rejected frames are logged as an event at most this often (all are counted, every cycle)
REJECTION_EVENT_EVERY_CYCLES = 100
#: realtime: cycles on time in a row before the daemon arms (lockstep: 1); a count, not a
#: time, so a fast cycle needs no longer a perfect run than a slow one
ARM_ON_TIME_CYCLES = 20
_ARMED = State.ARMED
_STOPPED = State.STOPPED


class CycleLoop:
    """The daemon's cycle on one bus, under one clock, recording into one audit trail."""

    def __init__(self, cfg: Config, bus: can.BusABC, clock: Clock, trail: Any = None, *,
                 codec: FrameCodec | None = None, start_latched: bool = False,
                 notifier: Notifier | None = None) -> None:
        self.cfg = cfg
        self.bus = bus
        self.clock = clock
        self.trail = trail
        self.codec = codec or default_codec()
        self.notifier = notifier or Notifier()
        n = cfg.n_joints
        self.n = n
        period = cfg.cycle.period_s
        self.period_s = period
        self.fd = cfg.bus.fd
        self.estimator = LinkStateEstimator(cfg.joint_array("gear_ratio"),
                                            cfg.joint_array("stiffness_nm_rad"), period)
        est = self.estimator
        self.plausibility = PlausibilityBounds.from_config(cfg, self.codec.encoder_resolution())
        self.collector = FrameCollector(self.codec, n, fd=self.fd,
                                        motor_position_rad=est.motor_position_rad,
                                        motor_velocity_rad_s=est.motor_velocity_rad_s,
                                        torque_nm=est.torque_nm,
                                        plausibility=self.plausibility)
        self.faults = FaultMonitor(cfg.faults, self.collector, period)
        self._drop_local, self._local_policy = local_frames_policy(bus)
        # the realtime clock counts the periods it skipped; the lockstep clock has none
        self._has_skip = hasattr(clock, "skipped_cycles")
        self._skipped_seen = 0
        self._overrun = False
        self._lateness_max_s = cfg.faults.lateness_max_s
        self._sending_failed = False
        self._stop_failed_said = False
        obs = cfg.observer
        kinds = [obs.primary] + ([obs.shadow] if obs.shadow else [])
        self.observers = [make_observer(k, n, period, omega_o_rad_s=obs.omega_o_rad_s,
                                        gm_gain_1_s=obs.gm_gain_1_s,
                                        discretization=obs.discretization) for k in kinds]
        self.primary = self.observers[0]
        self.shadow = self.observers[1] if len(self.observers) > 1 else None
        needs = Terms(0)
        for ob in self.observers:
            needs |= ob.needs
        self.dynamics = RigidBodyModel.from_config(cfg, needs)
        self.detector = Detector(np.array(cfg.detection.thresholds_nm),
                                 cfg.detection.isolation_fraction)
        self.state = State.STOPPED if start_latched else State.STARTING
        self.start_latched = start_latched
        self.trip: Trip | None = None
        self.trips: list[Trip] = []
        self._sync_counter = 0
        self._stop_counter = 0
        self._hb_counter = 0
        self._hb_every = max(1, int(round(HEARTBEAT_PERIOD_S / period)))
        self._deadline_fraction = cfg.cycle.collect_deadline_fraction
        self._lockstep = cfg.cycle.clock == "lockstep"
        self._stop_msg_args: tuple[int, int, int] | None = None
        self._t_start = 0.0
        self._wd_interval = self.notifier.watchdog_interval_s
        self._wd_last = 0.0
        self.cycles_run = 0
        self.overruns = 0
        self.observer_cycles = 0
        self._shutdown = False
        self._rec_fields: Any = None
        self.trace = getattr(trail, "trace", None) if trail is not None else None
        #: wall time the last cycle spent in the clock's settle (in-process peers), s
        self.last_settle_s = 0.0
        #: wall time the last cycle polled an empty queue for frames still to come, s
        self.last_wait_s = 0.0
        self._on_time = 0
        self._rejection_logged = -REJECTION_EVENT_EVERY_CYCLES
        self._arm_after_on_time = 1 if cfg.cycle.clock == "lockstep" else ARM_ON_TIME_CYCLES

    # ------------------------------------------------------------------ public API

    def start(self) -> None:
        """Clock set-up (RT priority etc.), the start event, and the first heartbeat."""
        self.clock.start()
        self._t_start = self.clock.now()
        self._wd_last = time.monotonic()
        if self._has_skip:
            self._skipped_seen = self.clock.skipped_cycles  # type: ignore[attr-defined]
        ok, error_frames = error_frame_self_test(self.bus, bus_interface(self.bus))
        if not ok:
            # refuse to arm: a daemon deaf to bus-off and missing ACKs must not be relied on
            self.faults.self_test_failure = error_frames
        self._event("start", config_sha256=self.cfg.sha256, config_path=self.cfg.source_path,
                    robot=self.cfg.robot.name, n_joints=self.n, period_s=self.period_s,
                    clock=self.cfg.cycle.clock, granted_rt=self.clock.granted,
                    observer=self.primary.name,
                    shadow_observer=self.shadow.name if self.shadow else None,
                    thresholds_nm=list(self.cfg.detection.thresholds_nm),
                    bus={"interface": self.cfg.bus.interface, "channel": self.cfg.bus.channel,
                         "fd": self.fd,
                         "receive_own_messages": self.cfg.bus.receive_own_messages},
                    error_frames=error_frames, self_test_passed=ok,
                    local_frames=self._local_policy,
                    plausibility_bounds=self.plausibility.as_fields(),
                    start_latched=self.start_latched)
        if self.start_latched:
            self._event("latched_at_start", reason="previous run did not end cleanly; "
                        "re-arm explicitly")
        self.notifier.ready(f"rtdaemon {self.state.name}")

    def run(self, n_cycles: int | None = None, duration_s: float | None = None) -> None:
        """Run cycles until ``n_cycles``, ``duration_s`` of clock time, or :meth:`request_stop`."""
        if duration_s is not None:
            n_by_time = int(round(duration_s / self.period_s))
            n_cycles = n_by_time if n_cycles is None else min(n_cycles, n_by_time)
        k = 0
        while not self._shutdown and (n_cycles is None or k < n_cycles):
            self.run_cycle()
            k += 1

    def request_stop(self) -> None:
        """Leave :meth:`run` after the current cycle (SIGTERM handler)."""
        self._shutdown = True

    def rearm(self, who: str = "operator") -> tuple[bool, str]:
        """Explicit re-arm after a trip; refused, with the reason, while the cause is present.

        Always: every source delivered a valid frame in the last cycle, none is counting
        missing cycles, every residual is below its threshold. Then the latched trip's own
        cause (:meth:`rtdaemon.cycle.faults.FaultMonitor.rearm_blocker`): the drives back in
        OPERATION_ENABLED, the DAQ OK, no rejected frame / error frame / failed send /
        implausible value / deadline miss for ``REARM_CLEAN_S``, error frames enabled.
        """
        why = self._rearm_blocker()
        if why is not None:
            self._event("rearm_refused", self.clock.cycle, who=who, reason=why)
            return False, why
        self.state = State.ARMED
        self.trip = None
        self._stop_msg_args = None
        self._event("rearm", self.clock.cycle, who=who)
        return True, "armed"

    def _rearm_blocker(self) -> str | None:
        if self.state is not State.STOPPED:
            return f"not stopped (state {self.state.name})"
        c = self.collector
        if not c.complete or not c.ever_got.all():
            return "not every source delivered a valid frame in the last cycle"
        if self.faults.missing_cycles.any():
            return "a source is still missing frames"
        if self.primary.residual is not None and self.detector.crossed(self.primary.residual):
            return "a residual is still above its threshold"
        fault = self.trip.fault if self.trip is not None else FaultCode.NONE
        if self.faults.self_test_failure is not None:
            ok, _ = error_frame_self_test(self.bus, bus_interface(self.bus))
            if ok:
                self.faults.self_test_failure = None
            fault = FaultCode.BUS_ERROR
        return self.faults.rearm_blocker(fault)

    def close(self) -> None:
        """The shutdown event; the caller closes the bus and the trail."""
        self._event("shutdown", cycles=self.cycles_run, state=self.state.name,
                    trips=len(self.trips), overruns=self.overruns,
                    observer_cycles=self.observer_cycles,
                    frames_accepted=self.collector.accepted,
                    frames_rejected=dict(self.collector.rejected),
                    **{k: v for k, v in self.faults.counters().items() if k != "overruns"})
        self.notifier.stopping()
        self.clock.close()

    # ------------------------------------------------------------------ the cycle

    def run_cycle(self) -> None:
        clock = self.clock
        lateness = clock.wait_next_cycle()
        cycle = clock.cycle
        t_cycle = clock.now()
        skipped = 0
        if self._has_skip and clock.skipped_cycles != self._skipped_seen:  # type: ignore
            skipped = clock.skipped_cycles - self._skipped_seen  # type: ignore
            self._skipped_seen += skipped
            self.collector.forget_previous()
        cpu0 = time.perf_counter()
        thr0 = _thread_ns()
        self._send(self.codec.sync_id, self.codec.encode_sync(cycle & 0xFFFF, self._sync_counter))
        self._sync_counter = next_counter(self._sync_counter)
        t_sync = time.perf_counter()
        cpu_before_wait = t_sync - cpu0
        thr_sync = _thread_ns()
        clock.settle()
        cpu1 = time.perf_counter()
        thr1 = _thread_ns()
        self.last_settle_s = cpu1 - t_sync
        t_last = self._collect(t_cycle)
        collector = self.collector
        fault = self.faults.check(cycle, clock.now(), self._t_start, lateness, self._overrun,
                                  skipped)
        if collector.rejected_this_cycle and cycle - self._rejection_logged >= \
                REJECTION_EVENT_EVERY_CYCLES:
            self._log_rejections(cycle)
        ran = False
        if collector.complete:
            est = self.estimator
            try:
                est.update()  # the collector decoded into its buffer
                self.dynamics.step(est.q_rad, est.qd_rad_s, collector.torque_nm)
                for ob in self.observers:
                    ob.step(self.dynamics, est.q_rad, est.qd_rad_s)
                ran = True
                self.observer_cycles += 1
            except Exception as exc:  # noqa: BLE001 - any doubt about our own numbers stops
                code = self.faults.internal_error(cycle, exc)
                if fault is _NO_FAULT:
                    fault = code
                est.reset()
        else:
            self.estimator.reset()
        if fault is not _NO_FAULT:
            self.faults.last_seen[fault] = cycle
        if self.state is _STARTING:
            fault = self._starting(cycle, fault)
        if self.state is _STARTING and collector.all_ever_got and fault is _NO_FAULT \
                and self._on_time >= self._arm_after_on_time:
            self.state = _ARMED
            self._event("arm", cycle=cycle)
        crossed = ran and self.detector.crossed(self.primary.residual)
        if self.state is _ARMED and (crossed or fault is not _NO_FAULT):
            self._trip(cycle, t_cycle, fault, crossed)
        elif self.state is _STARTING and fault is not _NO_FAULT:
            self._trip(cycle, t_cycle, fault, False)
        t_done = time.perf_counter()
        t_stop = np.nan
        if self.state is _STOPPED and self._stop_msg_args is not None:
            reason, mask, trip_cycle = self._stop_msg_args
            if self._send(self.codec.stop_id,
                          self.codec.encode_stop(reason, mask, trip_cycle & 0xFFFF,
                                                 self._stop_counter)):
                t_stop = time.perf_counter()
            self._stop_counter = next_counter(self._stop_counter)
        if cycle % self._hb_every == 0:
            self._heartbeat()
        # overrun: this cycle's work ended after the next cycle's start (judged next cycle).
        # A cycle already counted late is not counted again: one miss per cycle gone wrong.
        self._overrun = (lateness <= self._lateness_max_s
                         and clock.now() > t_cycle - lateness + self.period_s)
        if self._overrun:
            self.overruns += 1
        wait = self.last_wait_s  # spinning on an empty queue: CPU burnt, but no work
        work = (time.perf_counter() - cpu1) + cpu_before_wait - wait
        cpu_ns = (_thread_ns() - thr1) + (thr_sync - thr0) - int(wait * 1e9)
        self._record(cycle, t_cycle, t_sync, t_last, t_done, t_stop, lateness, fault, work,
                     cpu_ns)
        self.cycles_run += 1
        if self._wd_interval is not None:
            now = time.monotonic()
            if now - self._wd_last >= self._wd_interval:
                self.notifier.watchdog()
                self._wd_last = now

    def _log_rejections(self, cycle: int) -> None:
        """Rejected frames into the audit trail: every one is counted (and in the trace's
        ``frames_bad``), the reasons logged at most once per REJECTION_EVENT_EVERY_CYCLES so a
        babbling node cannot flood the trail."""
        c = self.collector
        self._event("frames_rejected", cycle, this_cycle=c.rejected_this_cycle,
                    last_reason=c.last_rejection[0] if c.last_rejection else None,
                    last_can_id=(f"0x{c.last_rejection[1]:03X}" if c.last_rejection else None),
                    totals=dict(c.rejected))
        self._rejection_logged = cycle

    def _starting(self, cycle: int, fault: FaultCode) -> FaultCode:
        """Timing while not yet armed delays arming instead of tripping.

        The first cycles of a fresh process run late (cold caches, page faults before
        mlockall settles); the daemon is not supervising yet, so late cycles then reset an
        on-time streak the arming waits for, rather than latching a DEADLINE_MISS that would
        keep it from ever arming. The wait is bounded: not armed by
        ``faults.startup_frame_timeout_s`` is a STARTUP_TIMEOUT trip. Lockstep needs no streak.
        """
        if fault is _DEADLINE_MISS:
            self.faults.late_consecutive = 0
            self._on_time = 0
            fault = _NO_FAULT
        elif self.faults.late_consecutive == 0:
            self._on_time += 1
        else:
            self._on_time = 0
        if (fault is _NO_FAULT and self.collector.all_ever_got
                and self._on_time < self._arm_after_on_time
                and self.clock.now() - self._t_start > self.cfg.faults.startup_frame_timeout_s):
            self.faults.detail = {"reason": "cycle timing never settled before the start-up "
                                  "timeout", "timeout_s": self.cfg.faults.startup_frame_timeout_s,
                                  "on_time_cycles": self._on_time,
                                  "needed": self._arm_after_on_time}
            fault = _STARTUP_TIMEOUT
        return fault

    def _collect(self, t_cycle: float) -> float:
        """Drain the receive queue until the cycle's frames are in or the deadline passes."""
        collector = self.collector
        collector.begin_cycle()
        bus = self.bus
        clock = self.clock
        trail = self.trail
        lockstep = self._lockstep
        drop_local = self._drop_local
        deadline = t_cycle + self._deadline_fraction * self.period_s
        t_last = np.nan
        # time spent polling an empty queue for frames still to come (realtime only): waiting,
        # not work, so the trace's work figures leave it out
        idle_since = None
        wait = 0.0
        while True:
            msg = bus.recv(timeout=0)
            if msg is None:
                if lockstep or collector.complete:
                    break
                now = clock.now()
                if now >= deadline:
                    break
                if idle_since is None:
                    idle_since = now
                continue
            t_rx = clock.now()
            if idle_since is not None:
                wait += t_rx - idle_since
                idle_since = None
            if trail is not None:
                trail.frame(msg)
            if msg.is_error_frame or not msg.is_rx:
                # one test on the hot path for both rare cases
                if msg.is_error_frame:
                    collector.accept_error_frame(msg.arbitration_id, msg.data)
                    continue
                if drop_local:
                    collector.accept_own_frame(msg.arbitration_id)
                    continue
            if collector.accept(msg.arbitration_id, msg.data, t_rx):
                t_last = time.perf_counter()
                if collector.complete and not lockstep:
                    break
        if idle_since is not None:
            wait += clock.now() - idle_since
        self.last_wait_s = wait
        collector.end_cycle()
        return t_last

    def _trip(self, cycle: int, t_cycle: float, fault: FaultCode, crossed: bool) -> None:
        if fault is not FaultCode.NONE:
            reason = FAULT_STOP_REASON[fault]
            mask = 0
            fields = {"code": fault.name, "reason_code": int(reason), **self.faults.detail}
            self._event("fault", cycle=cycle, t_s=t_cycle, **fields)
        else:
            reason = StopReason.COLLISION
            mask = self.detector.joint_mask()
            iso = self.detector.isolate(self.primary.residual)
            fields = {"t_s": t_cycle, **iso.as_fields()}
            if self.shadow is not None:
                fields["shadow_residual_nm"] = [round(float(r), 4) for r in self.shadow.residual]
            self._event("collision", cycle=cycle, **fields)
        self.trip = Trip(cycle, t_cycle, reason, fault, mask, fields)
        self.trips.append(self.trip)
        self.state = State.STOPPED
        self._stop_msg_args = (int(reason), mask, cycle)
        self._event("stop_sent", cycle=cycle, t_s=t_cycle, reason=reason.name,
                    joint_mask=mask)
        if self.trail is not None:
            self.trail.dump(reason.name.lower(), cycle)

    def _send(self, can_id: int, data: bytes) -> bool:
        """Send one frame; False when the bus refused it (then a BUS_ERROR is pending)."""
        msg = make_message(can_id, data, fd=self.fd)
        msg.is_rx = False  # the log then says which frames were the daemon's own
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            # The bus refusing a frame is itself a fault (interface down, buffer full): the
            # monitor trips BUS_ERROR. Never crash the loop. Events only at the start of a run
            # of failures, so a dead interface does not flood the audit trail.
            self.faults.send_failed(can_id, exc)
            is_stop = can_id == self.codec.stop_id
            if not self._sending_failed or (is_stop and not self._stop_failed_said):
                fields: dict[str, Any] = {"can_id": f"0x{can_id:03X}",
                                          "error": f"{type(exc).__name__}: {exc}"}
                if is_stop:
                    fields["safe_state"] = HEARTBEAT_LOSS_NOTE
                    self._stop_failed_said = True
                self._event("stop_send_failed" if is_stop else "bus_send_error",
                            self.clock.cycle, **fields)
            self._sending_failed = True
            return False
        if self._sending_failed:
            self._sending_failed = False
            self._stop_failed_said = False
            self._event("bus_send_recovered", self.clock.cycle, can_id=f"0x{can_id:03X}",
                        failures=self.faults.send_failures)
        if self.trail is not None:
            self.trail.frame(msg)
        return True

    def _heartbeat(self) -> None:
        state = NmtState.OPERATIONAL if self.state is _ARMED else NmtState.PRE_OPERATIONAL
        self._send(self.codec.heartbeat_ids[self.codec.daemon_node_id],
                   self.codec.encode_heartbeat(self.codec.daemon_node_id, int(state),
                                               self._hb_counter))
        self._hb_counter = next_counter(self._hb_counter)

    def _record(self, cycle: int, t_cycle: float, t_sync: float, t_last: float, t_done: float,
                t_stop: float, lateness: float, fault: FaultCode, work_s: float,
                cpu_ns: int) -> None:
        trace = self.trace
        if trace is None:
            return
        rec = trace.next_record()
        rec.cycle[0] = cycle
        rec.t_cycle_s[0] = t_cycle
        rec.t_sync_s[0] = t_sync
        rec.t_last_frame_s[0] = t_last
        rec.t_compute_done_s[0] = t_done
        rec.t_stop_sent_s[0] = t_stop
        rec.lateness_s[0] = lateness
        rec.frames_ok[0] = self.collector.n_got
        rec.frames_bad[0] = self.collector.rejected_this_cycle
        rec.state[0] = self.state
        rec.fault_code[0] = fault
        rec.work_us[0] = work_s * 1e6
        rec.cpu_us[0] = cpu_ns * 1e-3
        rec.residual_nm[:] = self.primary.residual
        if self.shadow is not None:
            rec.shadow_residual_nm[:] = self.shadow.residual
        rec.torque_nm[:] = self.collector.torque_nm
        rec.q_rad[:] = self.estimator.q_rad
        rec.qd_rad_s[:] = self.estimator.qd_rad_s
        trace.commit()

    def _event(self, kind: str, cycle: int | None = None, **fields: Any) -> None:
        if self.trail is not None:
            self.trail.event(kind, cycle, **fields)
