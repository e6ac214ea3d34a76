"""``rtdaemon run``: the daemon against a real bus, on the realtime clock.

What a production start does, in order: load the config (strict), check the bus budget, open
the bus from the config only, create the audit directory, decide whether to come up latched
(a marker file left by a run that did not end cleanly: crash, SIGKILL, watchdog restart), ask
for realtime scheduling, run cycles until SIGTERM/SIGINT, then write the shutdown event, flush
the audit trail and remove the marker.

Signals: SIGTERM / SIGINT end the run after the current cycle; SIGUSR1 asks for a re-arm, which
the loop grants only if the cause of the trip is gone (the event says which).
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from pathlib import Path

from drivers import open_bus
from rtdaemon.audit import AuditTrail
from rtdaemon.config import Config
from rtdaemon.cycle.clock import RealtimeClock
from rtdaemon.cycle.loop import TRACE_EXTRA_FIELDS, CycleLoop

__all__ = ["RunOutcome", "run_daemon", "marker_path"]


@dataclass
class RunOutcome:
    run_dir: Path
    cycles: int
    state: str
    trips: int
    start_latched: bool


def marker_path(cfg: Config) -> Path:
    """Where the 'a run is in progress' marker lives (systemd's RuntimeDirectory if set)."""
    runtime = os.environ.get("RUNTIME_DIRECTORY")
    base = Path(runtime.split(":")[0]) if runtime else Path(cfg.audit.directory)
    return base / f"rtdaemon-{cfg.robot.name}.running"


def open_trail(cfg: Config, run_name: str, parent_dir: str | Path | None = None,
               lossless: bool | None = None, clock: object = None) -> AuditTrail:
    trail = AuditTrail.create(
        parent_dir if parent_dir is not None else cfg.audit.directory, run_name,
        trace_flush_s=cfg.audit.trace_flush_s,
        flight_recorder_cycles=cfg.audit.flight_recorder_cycles,
        raw_bus_log=cfg.audit.raw_bus_log, frame_data_bytes=64 if cfg.bus.fd else 8,
        lossless=(cfg.cycle.clock == "lockstep") if lossless is None else lossless,
        clock=clock)
    trail.open_trace([j.name for j in cfg.joints], cfg.detection.thresholds_nm,
                     cfg.cycle.period_s, extra_fields=TRACE_EXTRA_FIELDS,
                     meta={"config_sha256": cfg.sha256, "config_path": cfg.source_path,
                           "robot": cfg.robot.name, "clock": cfg.cycle.clock,
                           "observer": cfg.observer.primary,
                           "shadow_observer": cfg.observer.shadow})
    return trail


def run_daemon(cfg: Config, *, duration_s: float | None = None,
               audit_dir: str | Path | None = None) -> RunOutcome:
    marker = marker_path(cfg)
    marker.parent.mkdir(parents=True, exist_ok=True)
    start_latched = marker.exists()
    marker.write_text(f"{os.getpid()}\n")
    bus = open_bus(cfg.bus.interface, cfg.bus.channel, fd=cfg.bus.fd, bitrate=cfg.bus.bitrate,
                   data_bitrate=cfg.bus.data_bitrate,
                   receive_own_messages=cfg.bus.receive_own_messages)
    clock = RealtimeClock(cfg.cycle.period_s, cfg.cycle.spin_s, cfg.cycle.rt_priority)
    trail = open_trail(cfg, "run", audit_dir, lossless=False, clock=clock.now)
    loop = CycleLoop(cfg, bus, clock, trail, start_latched=start_latched)
    rearm_requested = False

    def on_term(signum: int, frame: object) -> None:
        loop.request_stop()

    def on_usr1(signum: int, frame: object) -> None:
        nonlocal rearm_requested
        rearm_requested = True

    old = {s: signal.signal(s, on_term) for s in (signal.SIGTERM, signal.SIGINT)}
    old[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_usr1)
    clean = False
    try:
        loop.start()
        n_cycles = None if duration_s is None else int(round(duration_s / cfg.cycle.period_s))
        k = 0
        while not loop._shutdown and (n_cycles is None or k < n_cycles):
            loop.run_cycle()
            k += 1
            if rearm_requested:
                rearm_requested = False
                ok, why = loop.rearm("SIGUSR1")
                if not ok:
                    trail.event("rearm_refused", loop.clock.cycle, reason=why)
        clean = True
    finally:
        loop.close()
        trail.close()
        bus.shutdown()
        for s, h in old.items():
            signal.signal(s, h)
        if clean:
            marker.unlink(missing_ok=True)
    return RunOutcome(trail.run_dir, loop.cycles_run, loop.state.name, len(loop.trips),
                      start_latched)
