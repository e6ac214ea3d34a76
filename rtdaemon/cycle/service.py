"""``rtdaemon run``: the daemon against a real bus, on the realtime clock.

What a production start does, in order: load the config (strict), check the bus budget, read the
two persisted safety facts (:mod:`rtdaemon.cycle.latch`) and decide whether to come up latched
(a persisted latch, a run that did not end cleanly, an unreadable state file, or a state
directory it cannot write), mark *running*, open the bus from the config only, create the audit
directory, ask for realtime scheduling, run cycles, and on SIGTERM/SIGINT send STOP(SHUTDOWN)
for a few cycles, write the shutdown event, flush the audit trail and clear *running*.

Signals: SIGTERM / SIGINT end the run cleanly (with STOP on the bus); SIGUSR1 asks for a re-arm,
which the supervisor grants only if the cause of the trip is gone (the event says which); SIGHUP
is logged and otherwise ignored (no config reload: a daemon that changes its thresholds while
it supervises is a surprise), never death.

What it says: one line to stderr (the journal) per state change and trip — armed, tripped (the
reason, fault code, joints, link and, for a collision, the residuals against the thresholds of
the joints over theirs), re-arm granted or refused (why), latched at start (why), shutdown — and
the same news as sd_notify ``STATUS=`` (state, cycle, trips, the last trip). Both are formatted
between cycles from events the loop queued (``CycleLoop(on_event=...)``), never per cycle.

The control socket (:mod:`rtdaemon.cycle.control`) is polled between cycles every
:data:`CONTROL_POLL_CYCLES` cycles: ``status`` and ``rearm`` (the same checks as SIGUSR1).
"""

from __future__ import annotations

import dataclasses
import signal
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivers import StopReason
from drivers.bus import open_configured_bus
from rtdaemon.audit import AuditTrail
from rtdaemon.config import Config, replace
from rtdaemon.cycle.clock import RealtimeClock
from rtdaemon.cycle.control import ControlServer, PayloadControl, control_socket_path
from rtdaemon.cycle.latch import SafetyFacts, state_directory
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, CycleLoop

__all__ = [
    "RunOutcome",
    "run_daemon",
    "safety_facts",
    "describe_event",
    "status_text",
    "status_fields",
    "CONTROL_POLL_CYCLES",
]

#: the control socket is polled once every this many cycles (20 ms at 1 kHz)
CONTROL_POLL_CYCLES = 20

#: the events that are news for the journal and STATUS (state changes, trips, re-arms)
SAID_EVENTS = frozenset(
    {
        "arm",
        "fault",
        "collision",
        "rearm",
        "rearm_refused",
        "latched_at_start",
        "shutdown_stop",
        "latch_persist_failed",
    }
)


@dataclass
class RunOutcome:
    run_dir: Path
    cycles: int
    state: str
    trips: int
    start_latched: bool
    #: the run ended STOPPED by a trip or a latch that only a re-arm clears
    latched: bool = False


def safety_facts(cfg: Config) -> SafetyFacts:
    """Where this robot's *running* and *latched* facts persist."""
    return SafetyFacts(state_directory(cfg.audit.state_directory), cfg.robot.name)


def _say(line: str) -> None:
    """One line to stderr (the journal under systemd); never raises."""
    try:
        print(f"rtdaemon: {line}", file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _fmt(v: Any) -> str:
    return f"{v:.3g}" if isinstance(v, float) else str(v)


def describe_event(kind: str, cycle: int | None, fields: dict[str, Any]) -> str | None:
    """The journal's line for one event of :data:`SAID_EVENTS` (None: not news)."""
    at = f" at cycle {cycle}" if cycle is not None else ""
    if kind == "arm":
        return f"ARMED{at} (on time for {fields.get('on_time_cycles')} cycles)"
    if kind in ("fault", "collision") and fields.get("while_stopped"):
        return None  # already STOPPED: the audit has it, the journal said the trip
    if kind == "fault":
        code = fields.get("code")
        rc = fields.get("reason_code")
        reason = (
            StopReason(rc).name
            if isinstance(rc, int) and rc in StopReason._value2member_map_
            else rc
        )
        detail = ", ".join(
            f"{k} {_fmt(v)}"
            for k, v in fields.items()
            if k not in ("code", "reason_code", "t_s", "while_stopped")
            and isinstance(v, (str, int, float, bool))
        )[:400]
        return (
            f"TRIPPED{at}: STOP {reason} (fault {code})"
            + (f": {detail}" if detail else "")
            + " — STOPPED, latched until a re-arm"
        )
    if kind == "collision":
        joints = list(fields.get("joints") or [])
        res = fields.get("residual_nm") or []
        thr = fields.get("threshold_nm") or []
        # joints are 1-based
        over = ", ".join(
            f"joint {j} residual {res[j - 1]:+.2f} Nm vs threshold {thr[j - 1]:g} Nm"
            for j in joints
            if 0 < j <= len(res) and j <= len(thr)
        )
        link = fields.get("link")
        note = fields.get("link_note")
        return (
            f"TRIPPED{at}: STOP COLLISION, joints {joints}, link {link}"
            + (f" ({note})" if note else "")
            + (f"; {over}" if over else "")
            + " — STOPPED, latched until a re-arm"
        )
    if kind == "rearm":
        cleared = fields.get("cleared") or {}
        was = (
            f", cleared the trip of cycle {cleared.get('cycle')} ({cleared.get('reason')}/"
            f"{cleared.get('fault')})"
            if cleared
            else ""
        )
        return f"re-arm granted{at} ({fields.get('who')}){was}: ARMED"
    if kind == "rearm_refused":
        return f"re-arm refused{at} ({fields.get('who')}): {fields.get('reason')}"
    if kind == "latched_at_start":
        return (
            f"LATCHED at start{at}: {fields.get('reason')} — STOPPED, sending STOP every "
            f"cycle; {fields.get('rearm')}"
        )
    if kind == "shutdown_stop":
        return (
            f"shutting down{at} ({fields.get('why')}; was {fields.get('state_before')}): "
            f"STOP {fields.get('stop_reason')}"
        )
    if kind == "latch_persist_failed":
        return f"the latch could not be persisted{at}: {fields.get('error')}"
    return None


def _latched(loop: CycleLoop) -> bool:
    trip = loop.trip
    return (
        loop.state.name == "STOPPED" and trip is not None and trip.reason is not StopReason.SHUTDOWN
    )


def status_text(loop: CycleLoop) -> str:
    """sd_notify STATUS: the state, the cycle, the trips and the last one."""
    state = loop.state.name + (" (latched)" if _latched(loop) else "")
    text = f"{state}; cycle {loop.clock.cycle}; {len(loop.trips)} trip(s)"
    if loop.trips:
        t = loop.trips[-1]
        text += f"; last trip cycle {t.cycle}: {t.reason.name} ({t.fault.name})"
    return text


def status_fields(
    loop: CycleLoop,
    trail: Any,
    control: ControlServer | None,
    payload: PayloadControl | None = None,
) -> dict[str, Any]:
    """The control socket's ``status`` reply."""
    last = None
    if loop.trips:
        t = loop.trips[-1]
        last = {
            "cycle": t.cycle,
            "t_s": t.t_s,
            "reason": t.reason.name,
            "fault": t.fault.name,
            "joint_mask": t.joint_mask,
            "fields": {
                k: v
                for k, v in t.fields.items()
                if isinstance(v, (str, int, float, bool, list, type(None)))
            },
        }
    audit = trail.stats()
    sup = loop.supervisor
    return {
        "ok": True,
        "robot": loop.cfg.robot.name,
        "state": loop.state.name,
        "latched": _latched(loop),
        "cycle": loop.clock.cycle,
        "cycles_run": loop.cycles_run,
        "trips": len(loop.trips),
        "last_trip": last,
        "shutting_down": bool(sup.shutdown_requested),
        "run_dir": str(trail.run_dir),
        "counters": {
            "overruns": loop.overruns,
            "observer_cycles": loop.observer_cycles,
            "frames_accepted": loop.collector.accepted,
            "frames_rejected": dict(loop.collector.rejected),
            "fault_onsets": dict(sup.fault_onsets),
            **loop.fieldbus.counters(),
            **{k: v for k, v in loop.faults.counters().items() if k != "overruns"},
            "control_requests": control.requests if control else 0,
            "control_errors": control.errors if control else 0,
        },
        "audit": {
            "complete": audit.get("complete"),
            # lost for good so far (rows overwritten, frames shed, events lost), as
            # opposed to what is merely still on its way to disk in a live run
            "lost_so_far": sum(
                int(st.get("dropped_rows", 0) or 0) for st in (audit.get("streams") or {}).values()
            )
            + int(audit.get("frames_dropped", 0) or 0)
            + int(audit.get("events_lost", 0) or 0),
            "degraded_now": audit.get("degraded_now"),
            "degraded_onsets": audit.get("degraded_onsets"),
            "frames_lost": audit.get("frames_lost"),
            "events_lost": audit.get("events_lost"),
        },
        **(payload.fields() if payload is not None else {}),
    }


def run_daemon(
    cfg: Config, *, duration_s: float | None = None, audit_dir: str | Path | None = None
) -> RunOutcome:
    # The service's clock is the monotonic one whatever cycle.clock says (that key chooses
    # for simulate / demo): the config the loop, the supervisor and the audit see must say so,
    # or a run would arm after one on-time cycle as in lockstep and record "lockstep".
    if cfg.cycle.clock != "realtime":
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="realtime"))
    facts = safety_facts(cfg)
    latched_why, record = facts.read()
    writable, where = facts.check_writable()
    if not writable:
        why = f"cannot persist the latch ({where}): the latch could not survive a restart"
        latched_why = f"{latched_why}; {why}" if latched_why else why
    latched_reason = StopReason.INTERNAL_ERROR
    if record is not None and record.get("reason") in StopReason.__members__:
        latched_reason = StopReason[record["reason"]]
    bus = open_configured_bus(cfg.bus)
    clock = RealtimeClock(cfg.cycle.period_s, cfg.cycle.spin_s, cfg.cycle.rt_priority)
    try:
        trail = AuditTrail.from_config(
            cfg,
            "run",
            parent_dir=audit_dir,
            lossless=False,
            clock=clock.now,
            extra_fields=TRACE_EXTRA_FIELDS,
        )
    except BaseException:
        bus.shutdown()
        raise
    # from here on the run is supervising: *running* until a clean exit
    if writable:
        ok, err = facts.set_running()
        if not ok:
            latched_why = f"{latched_why}; {err}" if latched_why else err
    news: list[tuple[str, int | None, dict[str, Any]]] = []

    def on_event(kind: str, cycle: int | None, fields: dict[str, Any]) -> None:
        if kind in SAID_EVENTS:  # queue only: said between cycles
            news.append((kind, cycle, fields))

    loop = CycleLoop(
        cfg,
        bus,
        clock,
        trail,
        start_latched=latched_why or False,
        facts=facts,
        latched_reason=latched_reason,
        latched_record_kept=record is not None,
        on_event=on_event,
    )
    rearm_requested = False

    def on_term(signum: int, frame: object) -> None:
        loop.request_stop(f"signal {signal.Signals(signum).name}")

    def on_usr1(signum: int, frame: object) -> None:
        nonlocal rearm_requested
        rearm_requested = True

    def on_hup(signum: int, frame: object) -> None:
        trail.event(
            "signal_ignored",
            loop.clock.cycle,
            signal="SIGHUP",
            why="no configuration reload while supervising; restart the service "
            "to load a new config",
        )

    control: ControlServer | None = None
    # the payload command and the resting estimate, where the loop can take a payload
    payload = PayloadControl(loop) if hasattr(loop, "request_payload") else None

    def ctl_status() -> dict[str, Any]:
        return status_fields(loop, trail, control, payload)

    def ctl_rearm() -> dict[str, Any]:
        ok, why = loop.rearm("control socket")
        return {
            "ok": True,
            "granted": ok,
            "why": why,
            "state": loop.state.name,
            "cycle": loop.clock.cycle,
        }

    control = ControlServer(
        control_socket_path(cfg.robot.name, facts.directory),
        {"status": ctl_status, "rearm": ctl_rearm},
        {"payload": payload.handle} if payload is not None else None,
    )
    try:
        control.open()
        control_said = f"control socket {control.path}"
    except OSError as err:
        control_said = f"no control socket ({control.path}: {err})"
        control = None

    def say_news() -> None:
        while news:
            kind, cycle, fields = news.pop(0)
            try:
                line = describe_event(kind, cycle, fields)
            except Exception as exc:  # never let a journal line end supervision
                line = f"{kind} at cycle {cycle} (unformatted: {type(exc).__name__})"
            if line is not None:
                _say(line)
        loop.notifier.status("rtdaemon " + status_text(loop))

    handlers = {
        signal.SIGTERM: on_term,
        signal.SIGINT: on_term,
        signal.SIGUSR1: on_usr1,
        signal.SIGHUP: on_hup,
    }
    old = {s: signal.signal(s, h) for s, h in handlers.items()}
    clean = False
    try:
        loop.start()
        _say(
            f"started ({cfg.robot.name}, {cfg.n_joints} joints, {cfg.cycle.period_s * 1e3:g} ms"
            f" cycle, state {loop.state.name}"
            + (f": latched, {latched_why}" if latched_why else "")
            + f"); audit {trail.run_dir}; {control_said}"
        )
        n_cycles = None if duration_s is None else int(round(duration_s / cfg.cycle.period_s))
        k = 0
        while not loop.done:
            if n_cycles is not None and k >= n_cycles:
                loop.request_stop("duration elapsed")
            loop.run_cycle()
            k += 1
            if payload is not None:
                payload.observe()
            if rearm_requested:
                rearm_requested = False
                loop.rearm("SIGUSR1")
            if control is not None and k % CONTROL_POLL_CYCLES == 0:
                control.poll()
            if news:
                say_news()
        clean = True
    finally:
        if control is not None:
            control.close()
        loop.close()
        trail.close()
        bus_err = loop.fieldbus.shutdown()
        if bus_err:
            _say(f"closing the bus: {bus_err}")
        for s, h in old.items():
            signal.signal(s, h)
        if clean and writable and not loop.latch_settled:
            _say("the trip's latch could not be written in time: the next start comes up latched")
        elif clean and writable:
            ok, clear_err = facts.clear_running()
            if not ok:
                _say(
                    f"could not clear the running fact ({clear_err}): the next start comes up "
                    "latched"
                )
    latched = _latched(loop) or (loop.state.name == "STOPPED" and facts.read()[1] is not None)
    _say(f"exiting after {loop.cycles_run} cycles: {status_text(loop)}")
    return RunOutcome(
        trail.run_dir,
        loop.cycles_run,
        loop.state.name,
        len(loop.trips),
        loop.start_latched,
        latched,
    )
