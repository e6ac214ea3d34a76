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
"""

from __future__ import annotations

import signal
import sys
from dataclasses import dataclass
from pathlib import Path

from drivers import StopReason, open_bus
from rtdaemon.audit import AuditTrail
from rtdaemon.config import Config
from rtdaemon.cycle.clock import RealtimeClock
from rtdaemon.cycle.latch import SafetyFacts, state_directory
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, CycleLoop

__all__ = ["RunOutcome", "run_daemon", "safety_facts"]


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


def run_daemon(cfg: Config, *, duration_s: float | None = None,
               audit_dir: str | Path | None = None) -> RunOutcome:
    facts = safety_facts(cfg)
    latched_why, record = facts.read()
    writable, where = facts.check_writable()
    if not writable:
        why = f"cannot persist the latch ({where}): the latch could not survive a restart"
        latched_why = f"{latched_why}; {why}" if latched_why else why
    latched_reason = StopReason.INTERNAL_ERROR
    if record is not None and record.get("reason") in StopReason.__members__:
        latched_reason = StopReason[record["reason"]]
    bus = open_bus(cfg.bus.interface, cfg.bus.channel, fd=cfg.bus.fd, bitrate=cfg.bus.bitrate,
                   data_bitrate=cfg.bus.data_bitrate,
                   receive_own_messages=cfg.bus.receive_own_messages)
    clock = RealtimeClock(cfg.cycle.period_s, cfg.cycle.spin_s, cfg.cycle.rt_priority)
    try:
        trail = AuditTrail.from_config(cfg, "run", parent_dir=audit_dir, lossless=False,
                                       clock=clock.now, extra_fields=TRACE_EXTRA_FIELDS)
    except BaseException:
        bus.shutdown()
        raise
    # from here on the run is supervising: *running* until a clean exit
    if writable:
        ok, err = facts.set_running()
        if not ok:
            latched_why = f"{latched_why}; {err}" if latched_why else err
    loop = CycleLoop(cfg, bus, clock, trail, start_latched=latched_why or False, facts=facts,
                     latched_reason=latched_reason, latched_record_kept=record is not None)
    rearm_requested = False

    def on_term(signum: int, frame: object) -> None:
        loop.request_stop(f"signal {signal.Signals(signum).name}")

    def on_usr1(signum: int, frame: object) -> None:
        nonlocal rearm_requested
        rearm_requested = True

    def on_hup(signum: int, frame: object) -> None:
        trail.event("signal_ignored", loop.clock.cycle, signal="SIGHUP",
                    why="no configuration reload while supervising; restart the service "
                        "to load a new config")

    handlers = {signal.SIGTERM: on_term, signal.SIGINT: on_term, signal.SIGUSR1: on_usr1,
                signal.SIGHUP: on_hup}
    old = {s: signal.signal(s, h) for s, h in handlers.items()}
    clean = False
    try:
        loop.start()
        _say(f"started ({cfg.robot.name}, {cfg.n_joints} joints, {cfg.cycle.period_s * 1e3:g} ms"
             f" cycle, state {loop.state.name}"
             + (f": latched, {latched_why}" if latched_why else "") + f"); audit {trail.run_dir}")
        n_cycles = None if duration_s is None else int(round(duration_s / cfg.cycle.period_s))
        k = 0
        trips_said = 0
        while not loop.done:
            if n_cycles is not None and k >= n_cycles:
                loop.request_stop("duration elapsed")
            loop.run_cycle()
            k += 1
            if rearm_requested:
                rearm_requested = False
                loop.rearm("SIGUSR1")
            if len(loop.trips) != trips_said:
                trips_said = len(loop.trips)
                t = loop.trips[-1]
                _say(f"STOPPED at cycle {t.cycle}: {t.reason.name} ({t.fault.name})")
        clean = True
    finally:
        loop.close()
        trail.close()
        err = loop.fieldbus.shutdown()
        if err:
            _say(f"closing the bus: {err}")
        for s, h in old.items():
            signal.signal(s, h)
        if clean and writable:
            ok, err = facts.clear_running()
            if not ok:
                _say(f"could not clear the running fact ({err}): the next start comes up "
                     "latched")
    latched = loop.state.name == "STOPPED" and facts.read()[1] is not None
    return RunOutcome(trail.run_dir, loop.cycles_run, loop.state.name, len(loop.trips),
                      loop.start_latched, latched)
