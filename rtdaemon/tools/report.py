"""Audit directory -> the report an assessor signs: summary, trips, latencies, timeline, plots.

``build_report(run_dir)`` only reads; ``write_report(run_dir)`` also writes ``report.md``,
``report.html`` (the same text with every PNG embedded: one file to sign and archive),
``residuals.png``, one ``trip_<n>_cycle_<c>.png`` per trip (zoomed around it) and, with
simulator ground truth, ``contact_force.png``; it returns the markdown for the CLI to print.
Both accept the directory of a killed run: a missing shutdown event, a torn trace, an unfinished
BLF or absent files become notes in the report, not errors. :func:`run_dir_problem` says when a
directory is not a run directory at all (empty, unrelated, or the parent of runs), which the
CLI refuses with a non-zero exit.

Order of the report: a one-page summary (what ran and with which software and files, how long,
trips, faults, latency percentiles, audit completeness, the realtime settings the host granted),
what is missing or suspect, every trip in full (its values at the trip cycle, its delays, the
STOP frame on the bus, a zoomed plot), latencies per stage, the timeline, the overview plots,
and the start event in full.

One time base everywhere: seconds from the run's ``start`` event on the daemon's clock (the
simulated clock in lockstep, the monotonic clock in a realtime run), the cycle number beside. A
row with a cycle is placed at that cycle's start (from the trace); an event without a cycle at
the moment it was emitted. Rows are in time order; nothing is cut short.

All reading of the run directory goes through :func:`read_run` (one place to change when the
audit's layout changes).
"""

from __future__ import annotations

import base64
import html
import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.audit import blf_status, read_events, recover_blf
from rtdaemon.audit.framelog import BLF_FILE, FRAMES_NAME, RECOVERED_BLF_FILE
from rtdaemon.audit.reader import open_run
from rtdaemon.identity import file_sha256
from rtdaemon.tools.report_identification import draw as draw_identification
from rtdaemon.tools.report_identification import lines as identification_lines

__all__ = [
    "Report",
    "TimelineEntry",
    "TripInfo",
    "PlotMark",
    "RunFiles",
    "build_report",
    "write_report",
    "read_run",
    "run_dir_problem",
    "runs_under",
    "stage_latencies",
    "cycle_times_s",
    "final_audit_counts",
    "frames_completeness",
    "audit_loss_notes",
    "overview_marks",
    "trip_window",
    "STAGES",
    "PERCENTILES",
    "RUN_MARKERS",
]

#: (key, label, start field, end field); an end field alone is a duration already.
STAGES: tuple[tuple[str, str, str | None, str], ...] = (
    ("sync_to_last_frame", "SYNC sent -> last frame in", "t_sync_s", "t_last_frame_s"),
    (
        "last_frame_to_compute",
        "last frame in -> compute done",
        "t_last_frame_s",
        "t_compute_done_s",
    ),
    ("compute_to_stop", "compute done -> STOP sent", "t_compute_done_s", "t_stop_sent_s"),
    ("wakeup_lateness", "wake-up lateness", None, "lateness_s"),
    (
        "work",
        "daemon's own work per cycle, wall (no sleep, no frame wait, no simulator)",
        None,
        "work_us",
    ),
    ("cpu", "the same, loop thread CPU time", None, "cpu_us"),
)
#: fields already in µs (the others are seconds)
_US_FIELDS = frozenset({"cpu_us", "work_us"})
PERCENTILES = (50.0, 99.0, 99.9)
_MAX_PLOT_POINTS = 20_000
#: files any run directory holds at least one of (the trail creates them at open)
RUN_MARKERS = (
    "events.jsonl",
    "trace.dtype.json",
    "trace.bin",
    "frames.dtype.json",
    "frames.bin",
    "index.json",
)
#: cycles shown before the first and after the last mark of a trip's zoomed plot (at least)
TRIP_MARGIN_CYCLES = 40
#: trips plotted zoomed (each plot costs ~0.5 s); every trip beyond is still tabled in full
TRIP_PLOTS_MAX = 20
#: trace ``state`` value of STOPPED (rtdaemon.cycle.supervisor.State; not imported: the
#: report reads audits without the loop's modules)
_STATE_STOPPED = 2
#: the events that put the daemon in STOPPED (while_stopped ones are not new trips)
TRIP_EVENTS = ("collision", "fault", "latched_at_start")
_KIND_COLOURS = {"COLLISION": "tab:red", "LATCHED_AT_START": "tab:purple"}


def cycle_times_s(trace: np.ndarray) -> tuple[np.ndarray, str]:
    """Each traced cycle's time from the first: the daemon clock's ``t_cycle_s`` where the
    trace has it (simulated time in lockstep), else the wall-clock SYNC stamp."""
    if "t_cycle_s" in (trace.dtype.names or ()):
        return trace["t_cycle_s"] - trace["t_cycle_s"][0], "clock"
    return trace["t_sync_s"] - trace["t_sync_s"][0], "sync"


@dataclass
class StageLatency:
    """Percentiles of one stage in µs over the cycles where both times are known."""

    key: str
    label: str
    n: int
    p50_us: float = float("nan")
    p99_us: float = float("nan")
    p999_us: float = float("nan")
    max_us: float = float("nan")


@dataclass
class TimelineEntry:
    kind: str
    cycle: int | None
    #: seconds from the run's start event on the daemon's clock (see the module docstring)
    t_rel_s: float | None
    #: "cycle": the start of ``cycle`` (from the trace); "event": when the event was emitted;
    #: "sim": simulated time of the ground truth, where the cycle is not traced
    base: str
    source: str  # "events" or "sim_truth"
    detail: str = ""


@dataclass
class TripInfo:
    """One trip: the event that stopped the arm and everything the report says about it."""

    index: int  # 1-based
    kind: str  # "COLLISION" or the fault code (DEADLINE_MISS, STARTUP_TIMEOUT, ...)
    cycle: int
    t_rel_s: float | None
    event: dict[str, Any]
    stop_reason: str | None = None
    stop_cycle: int | None = None
    stop_event: dict[str, Any] | None = None
    onset_cycle: int | None = None
    onset_t_rel_s: float | None = None
    onset_contact: str | None = None
    #: per joint at the trip cycle: (name, primary residual, shadow residual, threshold)
    joints: list[tuple[str, float | None, float | None, float | None]] = field(default_factory=list)
    values_from: str = ""
    stop_frame: dict[str, Any] | None = None
    stop_frame_note: str = ""
    plot: str | None = None


@dataclass
class PlotMark:
    """A vertical line on a plot: what the assessor must see (tests assert on these)."""

    t_rel_s: float
    kind: str  # "onset", "trip", "stop", "stopped_span"
    label: str
    colour: str
    t_end_s: float | None = None  # stopped_span only


@dataclass
class RunFiles:
    """What :func:`read_run` read from a run directory (nothing else reads the files)."""

    events: list[dict[str, Any]] = field(default_factory=list)
    bad_event_lines: int = 0
    has_events_file: bool = False
    trace: np.ndarray | None = None
    trace_meta: dict[str, Any] = field(default_factory=dict)
    sim_truth: np.ndarray | None = None
    sim_meta: dict[str, Any] = field(default_factory=dict)
    #: frame records on disk (from file sizes; None: no bus log)
    n_frames: int | None = None
    #: the frame records around a cycle range (the segments holding it and one either side),
    #: read when asked: a long run's bus log is never loaded whole for the report
    frames_near: Callable[[tuple[int, int]], np.ndarray] | None = None
    #: (segment name, its BLF's status, its frame records) for every segment
    blfs: list[tuple[str, dict[str, Any], int]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)


@dataclass
class Report:
    run_dir: Path
    n_cycles: int = 0
    first_cycle: int | None = None
    last_cycle: int | None = None
    period_s: float | None = None
    latencies: list[StageLatency] = field(default_factory=list)
    timeline: list[TimelineEntry] = field(default_factory=list)
    detection: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    n_frames: int | None = None
    #: the audit's final counters (AuditTrail.stats()) and which event they came from;
    #: None: unknown, the run did not end cleanly
    audit: dict[str, Any] | None = field(default=None, repr=False)
    audit_source: str | None = None
    trace: np.ndarray | None = field(default=None, repr=False)
    trace_meta: dict[str, Any] = field(default_factory=dict, repr=False)
    sim_truth: np.ndarray | None = field(default=None, repr=False)
    sim_meta: dict[str, Any] = field(default_factory=dict, repr=False)
    frames_near: Callable[[tuple[int, int]], np.ndarray] | None = field(default=None, repr=False)
    events: list[dict[str, Any]] = field(default_factory=list, repr=False)
    trips: list[TripInfo] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)
    #: BLFs that are absent or unfinished while their segment logged frames
    blf_missing: list[str] = field(default_factory=list)
    #: the data behind each plot written: file name -> marks drawn on it
    plot_marks: dict[str, list[PlotMark]] = field(default_factory=dict, repr=False)
    #: the run's start on the daemon's clock (the time base's zero), and what it came from
    t0_s: float | None = None
    #: trip cycle -> the arm picture of its identification (rtdaemon.tools.report_identification)
    identification_svgs: dict[int, str] = field(default_factory=dict)

    def markdown(self) -> str:
        return _render(self)

    @property
    def name(self) -> str:
        """The run directory's name (also when given as ``.``)."""
        return self.run_dir.resolve().name

    @property
    def start(self) -> dict[str, Any] | None:
        return next((e for e in self.events if e.get("event") == "start"), None)

    @property
    def primary_name(self) -> str:
        return str(
            self.trace_meta.get("observer") or (self.start or {}).get("observer") or "primary"
        )

    @property
    def shadow_name(self) -> str | None:
        name = self.trace_meta.get("shadow_observer") or (self.start or {}).get("shadow_observer")
        return str(name) if name else None

    @property
    def clock_kind(self) -> str:
        """The clock the run actually ran on: what the clock said it granted (``rtdaemon run``
        runs on the realtime clock whatever ``cycle.clock`` in the config says), else the
        configured one."""
        start = self.start or {}
        granted = start.get("granted_rt") or {}
        return str(
            granted.get("clock") or start.get("clock") or self.trace_meta.get("clock") or "unknown"
        )

    def contact_name(self, j: int) -> str:
        names = self.sim_meta.get("contact_names") or []
        return str(names[j]) if j < len(names) and names[j] else f"contact {j}"


# ---------------------------------------------------------------------- the run directory


def run_dir_problem(path: str | Path) -> str | None:
    """Why ``path`` is not a run directory, or None when it is one (even a killed run's)."""
    path = Path(path)
    if not path.is_dir():
        return f"{path}: not a directory"
    if any((path / m).exists() for m in RUN_MARKERS):
        return None
    runs = runs_under(path)
    if runs:
        return (
            f"{path} is not a run directory but holds {len(runs)} run directories "
            "(newest last): "
            + ", ".join(r.name for r in runs)
            + f"; name one, e.g. `rtdaemon report {runs[-1]}`, or pass --latest"
        )
    if not any(path.iterdir()):
        return f"{path}: empty directory, not a run directory (no {', '.join(RUN_MARKERS)})"
    return f"{path}: not a run directory (none of {', '.join(RUN_MARKERS)} in it)"


def runs_under(path: str | Path) -> list[Path]:
    """The run directories directly under ``path``, oldest first (their names start with the
    UTC start time, so name order is time order)."""
    path = Path(path)
    if not path.is_dir():
        return []
    return sorted(
        p for p in path.iterdir() if p.is_dir() and any((p / m).exists() for m in RUN_MARKERS)
    )


def read_run(run_dir: Path) -> RunFiles:
    """Everything the report needs from ``run_dir``; never raises for missing or torn parts
    (each becomes a note)."""
    rf = RunFiles()
    rf.events, rf.bad_event_lines = read_events(run_dir)
    rf.has_events_file = (run_dir / "events.jsonl").exists()
    reader = open_run(run_dir)  # segmented or single-file alike
    if reader.has("trace"):
        try:
            rf.trace, rf.trace_meta = reader.trace()
        except (OSError, ValueError, KeyError) as exc:
            rf.notes.append(f"trace unreadable: {exc!r}")
    else:
        rf.notes.append("trace.dtype.json is missing: no latencies, no residual plot")
    if reader.has("sim_truth"):
        try:
            rf.sim_truth, rf.sim_meta = reader.stream("sim_truth")
        except (OSError, ValueError, KeyError) as exc:
            rf.notes.append(f"sim_truth unreadable: {exc!r}")
    if reader.has(FRAMES_NAME):
        try:
            rf.n_frames = reader.count(FRAMES_NAME)
            rf.frames_near = reader.frames
        except (OSError, ValueError, KeyError) as exc:
            rf.notes.append(f"frames.bin unreadable: {exc!r}")
    if reader.has(FRAMES_NAME):
        rf.blfs = [
            (seg.name, blf_status(seg.path / BLF_FILE), seg.rows(FRAMES_NAME))
            for seg in reader.segments
        ]
    for d in reader.deleted:
        rf.notes.append(f"retention deleted part of this run: {_value_text(d)}")
    return rf


# ---------------------------------------------------------------------- computing


def stage_latencies(trace: np.ndarray) -> list[StageLatency]:
    """Per-stage percentiles (numpy's default linear interpolation) in µs."""
    out = []
    names = set(trace.dtype.names or ())
    for key, label, start, end in STAGES:
        if end not in names or (start is not None and start not in names):
            out.append(StageLatency(key, label, 0))
            continue
        d = trace[end].astype(np.float64)
        if start is not None:
            d = d - trace[start]
        d = d[np.isfinite(d)] * (1.0 if end in _US_FIELDS else 1e6)
        if d.size == 0:
            out.append(StageLatency(key, label, 0))
            continue
        p = np.percentile(d, PERCENTILES)
        out.append(
            StageLatency(
                key, label, int(d.size), float(p[0]), float(p[1]), float(p[2]), float(d.max())
            )
        )
    return out


def _rising_edges(active: np.ndarray) -> np.ndarray:
    a = np.asarray(active, dtype=bool)
    return np.flatnonzero(a & ~np.concatenate(([False], a[:-1])))


def _num(v: float) -> str:
    """A float in full enough precision to be re-checked (6 significant digits)."""
    return f"{v:.6g}"


def _value_text(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return _num(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value_text(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_value_text(x)}" for k, x in v.items()) + "}"
    return str(v)


_EVENT_KEYS = frozenset({"event", "ts_wall", "t_mono_s", "cycle", "t_clock_s"})


def _detail(ev: dict[str, Any], t0_clock: float | None = None, t0_mono: float | None = None) -> str:
    """Every field of an event but its stamps, never shortened; the daemon-clock time ``t_s``
    and monotonic ``*_mono_s`` fields are said from the run's start, like the timeline."""
    kind = ev.get("event")
    if kind == "start":
        return "run identity and settings: see the summary; every field in the appendix"
    if kind == "audit_closed":
        return "the audit's final counters: see *Audit completeness* in the summary"
    parts = []
    for k, v in ev.items():
        if k in _EVENT_KEYS:
            continue
        if k == "t_s" and isinstance(v, float) and t0_clock is not None:
            parts.append(f"t_s={v - t0_clock:.6f} (from start)")
        elif k.endswith("_mono_s") and isinstance(v, float) and t0_mono is not None:
            parts.append(f"{k}={v - t0_mono:.6f} (from start)")
        else:
            parts.append(f"{k}={_value_text(v)}")
    return ", ".join(parts)


def final_audit_counts(events: list[dict[str, Any]]) -> tuple[dict[str, Any] | None, str | None]:
    """The audit's final counters and where they came from: the ``audit_closed`` event (taken
    after the trail's last write), else the ``shutdown`` event's ``audit`` (taken after the
    streams were drained for it), else ``(None, None)``: unknown, the run did not end
    cleanly."""
    closed = [e for e in events if e.get("event") == "audit_closed"]
    if closed:
        return {k: v for k, v in closed[-1].items() if k not in _EVENT_KEYS}, "audit_closed"
    shut = [e for e in events if e.get("event") == "shutdown" and isinstance(e.get("audit"), dict)]
    if shut:
        return dict(shut[-1]["audit"]), "shutdown"
    return None, None


def frames_completeness(audit: dict[str, Any] | None) -> str:
    """One phrase: what frames.bin holds of the frames logged, from the final counters."""
    if audit is None or "frames_seen" not in audit:
        return (
            "frames.bin's completeness is unknown, run did not end cleanly (no `shutdown` "
            "event; up to audit.trace_flush_s before the end may be missing)"
        )
    if not audit.get("raw_bus_log", True):
        return "the raw bus log was off"
    seen = int(audit.get("frames_seen") or 0)
    lost = audit.get("frames_lost")
    if lost is None:  # a trail from before frames_lost was counted
        lost = int(audit.get("frames_dropped") or 0)
    if lost:
        return f"frames.bin is missing {lost} of the {seen} frames logged"
    return f"frames.bin holds all {seen} frames logged"


def audit_loss_notes(events: list[dict[str, Any]], audit: dict[str, Any] | None) -> list[str]:
    """Exactly what the audit trail lost, from its final counters and its failure events."""
    notes: list[str] = []
    onsets: dict[str, list[dict[str, Any]]] = {}
    for e in events:
        if e.get("event") == "audit_degraded":
            onsets.setdefault(str(e.get("target")), []).append(e)
    for target, evs in onsets.items():
        notes.append(
            f"audit: writing {target} failed ({len(evs)} failure onset(s); first: "
            f"{evs[0].get('error')}); what was lost is counted below"
        )
    if audit is None:
        return notes
    for name, st in (audit.get("streams") or {}).items():
        lost = st.get("lost_rows")
        if lost is None:  # older trail: only the ring's dropped rows were counted
            if st.get("dropped_rows"):
                notes.append(f"{name}: writer fell behind, {st['dropped_rows']} rows dropped")
            continue
        if lost:
            notes.append(
                f"{name}.bin: {lost} of {st.get('committed')} committed rows are not on disk "
                f"({st.get('dropped_rows', 0)} overwritten in the ring before the writer could "
                f"write them, {st.get('unwritten_rows', 0)} still unwritten at close)"
            )
    if audit.get("raw_bus_log", True):
        lost = audit.get("frames_lost")
        if lost:
            notes.append(
                f"frames.bin: {lost} of {audit.get('frames_seen')} frames logged are not in it "
                f"({audit.get('frames_dropped', 0)} shed while the writer was behind or the "
                f"disk refused writes, {audit.get('frames_unwritten', 0)} still unwritten at "
                "close)"
            )
        elif lost is None and audit.get("frames_dropped"):
            notes.append(f"frames: {audit['frames_dropped']} frames dropped by the writer")
    n_ev = int(audit.get("events_lost") or 0) + int(audit.get("events_unwritten") or 0)
    if n_ev:
        notes.append(f"events.jsonl: {n_ev} event(s) never written (the disk refused them)")
    n_fd = int(audit.get("flight_dumps_unwritten") or 0) + int(
        audit.get("flight_dumps_failed") or 0
    )
    if n_fd:
        notes.append(f"flight recorder: {n_fd} dump(s) never written")
    if audit.get("degraded_now"):
        notes.append("audit: still failing at close: " + ", ".join(audit["degraded_now"]))
    if audit.get("writer_errors") and not onsets:
        notes.append(
            f"audit writer errors: {audit['writer_errors']} "
            f"(last: {audit.get('last_writer_error')})"
        )
    return notes


def _on_disk_mismatch(rep: Report) -> list[str]:
    """Files shorter or longer than the writer's final count say (edited or truncated since)."""
    audit = rep.audit or {}
    out = []
    trace_written = ((audit.get("streams") or {}).get("trace") or {}).get("written")
    if trace_written is not None and rep.trace is not None and len(rep.trace) != trace_written:
        out.append(f"trace.bin holds {len(rep.trace)} rows but the writer wrote {trace_written}")
    fw = audit.get("frames_written")
    if (
        fw is not None
        and rep.n_frames is not None
        and audit.get("raw_bus_log", True)
        and rep.n_frames != fw
    ):
        out.append(f"frames.bin holds {rep.n_frames} frames but the writer wrote {fw}")
    return out


def build_report(run_dir: str | Path) -> Report:
    """Read a run directory into a :class:`Report`; never raises for missing or torn parts."""
    run_dir = Path(run_dir)
    rep = Report(run_dir=run_dir)
    if not run_dir.is_dir():
        rep.notes.append(f"{run_dir} is not a directory")
        return rep

    rf = read_run(run_dir)
    rep.events = rf.events
    if not rf.has_events_file:
        rep.notes.append("events.jsonl is missing: no timeline")
    if rf.bad_event_lines:
        rep.notes.append(
            f"events.jsonl: {rf.bad_event_lines} unreadable line(s) (torn by a crash?)"
        )
    kinds = [e.get("event") for e in rf.events]
    if "shutdown" not in kinds:
        rep.notes.append(
            "no `shutdown` event: the run did not end cleanly (killed or crashed);"
            " up to audit.trace_flush_s before the end may be missing"
        )
    rep.audit, rep.audit_source = final_audit_counts(rf.events)
    rep.notes += audit_loss_notes(rf.events, rep.audit)
    rep.notes += rf.notes

    trace = rf.trace
    if trace is not None:
        rep.trace, rep.trace_meta = trace, rf.trace_meta
        rep.period_s = rf.trace_meta.get("period_s")
        if rf.trace_meta.get("torn_bytes"):
            rep.notes.append(
                f"trace.bin: torn last record ({rf.trace_meta['torn_bytes']} bytes) dropped"
            )
    if rep.period_s is None and rep.start and isinstance(rep.start.get("period_s"), float):
        rep.period_s = rep.start["period_s"]
    if trace is not None and len(trace):
        rep.n_cycles = len(trace)
        rep.first_cycle, rep.last_cycle = int(trace["cycle"][0]), int(trace["cycle"][-1])
        gaps = int(np.count_nonzero(np.diff(trace["cycle"].astype(np.int64)) != 1))
        if gaps:
            rep.notes.append(
                f"trace: {gaps} gap(s) in the cycle sequence (cycles the "
                "realtime clock skipped, or rows lost)"
            )
        rep.latencies = stage_latencies(trace)
    elif trace is not None:
        rep.notes.append("trace.bin holds no records")
    rep.sim_truth, rep.sim_meta = rf.sim_truth, rf.sim_meta
    rep.frames_near = rf.frames_near
    rep.n_frames = rf.n_frames

    rep.notes += _on_disk_mismatch(rep)
    frames_state = frames_completeness(rep.audit)
    # each segment's BLF against that segment's frames (a single-file run: the one segment)
    for seg_name, blf, rows in rf.blfs:
        where = BLF_FILE if seg_name == "." else f"{seg_name}/{BLF_FILE}"
        if not blf["exists"] and rows:
            rep.blf_missing.append(where)
            rep.notes.append(
                f"{where} was not written (the run never closed its trail, or it logged more "
                f"frames than are converted at close); {frames_state}, and `rtdaemon report` "
                "writes frames.recovered.blf from it"
            )
        if blf["exists"] and not blf["finished"] and (rows or blf["size_bytes"] > 144):
            rep.blf_missing.append(where)
            fixed = (run_dir / RECOVERED_BLF_FILE).exists()
            rep.notes.append(
                f"{where} is unfinished (the writer never stopped: header counts unset, last "
                f"container lost); {frames_state}"
                + (
                    "; frames.recovered.blf exists"
                    if fixed
                    else "; `rtdaemon.audit.recover_blf(run_dir)` rebuilds a replayable BLF from it"
                )
            )

    _timeline(rep)
    _trips(rep)
    return rep


class _Clock:
    """Seconds from the run's start (the daemon's clock) of a cycle or an event."""

    def __init__(self, rep: Report) -> None:
        self.cycles: np.ndarray | None = None
        self.t_cycles: np.ndarray | None = None
        trace = rep.trace
        start = rep.start
        self.t0: float | None = None
        self.use_mono = False
        if start is not None and isinstance(start.get("t_clock_s"), (int, float)):
            self.t0 = float(start["t_clock_s"])
        elif start is not None and isinstance(start.get("t_mono_s"), (int, float)):
            self.t0, self.use_mono = float(start["t_mono_s"]), True
        elif rep.events and isinstance(rep.events[0].get("t_clock_s"), (int, float)):
            self.t0 = float(rep.events[0]["t_clock_s"])
        if trace is not None and len(trace):
            self.cycles = trace["cycle"].astype(np.int64)
            names = trace.dtype.names or ()
            if "t_cycle_s" in names and self.t0 is not None and not self.use_mono:
                self.t_cycles = trace["t_cycle_s"].astype(np.float64) - self.t0
            else:
                # an older trace without the daemon clock's cycle times: from the first cycle
                # (start events carry no cycle; their offset to it is unknown and taken as 0)
                t, _ = cycle_times_s(trace)
                self.t_cycles = t.astype(np.float64)
        rep.t0_s = None if self.use_mono else self.t0
        self.period_s = rep.period_s

    def of_cycle(self, cycle: int) -> float | None:
        if self.cycles is None or self.t_cycles is None:
            return None
        i = int(np.searchsorted(self.cycles, cycle))
        if i < len(self.cycles) and self.cycles[i] == cycle:
            return float(self.t_cycles[i])
        return None

    def of_event(self, ev: dict[str, Any]) -> tuple[float | None, str]:
        cyc = ev.get("cycle")
        if isinstance(cyc, int):
            t = self.of_cycle(cyc)
            if t is not None:
                return t, "cycle"
        if self.t0 is None:
            return None, "-"
        key = "t_mono_s" if self.use_mono else "t_clock_s"
        v = ev.get(key)
        if isinstance(v, (int, float)):
            return float(v) - self.t0, "event"
        return None, "-"


def _sim_onsets(rep: Report, clock: _Clock) -> list[TimelineEntry]:
    """Every contact onset in the simulator's ground truth, named by the scenario."""
    sim = rep.sim_truth
    out: list[TimelineEntry] = []
    names = (sim.dtype.names or ()) if sim is not None else ()
    if sim is None or not len(sim) or "contact_active" not in names:
        return out
    active = sim["contact_active"].reshape(len(sim), -1)
    for j in range(active.shape[1]):
        for i in _rising_edges(active[:, j]):
            cyc = int(sim["cycle"][i]) if "cycle" in names else None
            t_rel = clock.of_cycle(cyc) if cyc is not None else None
            base = "cycle"
            if t_rel is None and "t_s" in names:
                t_rel, base = float(sim["t_s"][i]) - float(sim["t_s"][0]), "sim"
            force = ""
            if "contact_force_n" in names:
                f = sim["contact_force_n"].reshape(len(sim), -1)[:, j]
                end = (
                    i + int(np.argmax(~active[i:, j].astype(bool)))
                    if not active[i:, j].all()
                    else len(sim)
                )
                force = f", peak force {_num(float(f[i:end].max()))} N"
            out.append(
                TimelineEntry(
                    "contact onset (sim)",
                    cyc,
                    t_rel,
                    base,
                    "sim_truth",
                    f"{rep.contact_name(j)} (ground truth){force}",
                )
            )
    return out


def _timeline(rep: Report) -> None:
    clock = _Clock(rep)
    rows: list[tuple[float, int, int, TimelineEntry]] = []
    start = rep.start or {}
    t0_mono = start.get("t_mono_s") if isinstance(start.get("t_mono_s"), float) else None
    t0_clock = None if clock.use_mono else clock.t0
    for n, e in enumerate(rep.events):
        t, base = clock.of_event(e)
        entry = TimelineEntry(
            str(e.get("event", "?")),
            e.get("cycle"),
            t,
            base,
            "events",
            _detail(e, t0_clock, t0_mono),
        )
        rows.append((t if t is not None else float("inf"), 1, n, entry))
    onsets = _sim_onsets(rep, clock)
    for n, o in enumerate(onsets):
        # a ground-truth onset goes before the events of its own cycle (it caused them)
        rows.append((o.t_rel_s if o.t_rel_s is not None else float("inf"), 0, n, o))
    rows.sort(key=lambda r: (r[0], r[1], r[2]))
    rep.timeline = [r[3] for r in rows]

    # Detection delay, the number the paper reports: first contact onset -> first collision.
    coll = [e.cycle for e in rep.timeline if e.kind == "collision" and e.cycle is not None]
    stop = [e.cycle for e in rep.timeline if e.kind == "stop_sent" and e.cycle is not None]
    onset_cycles = [o.cycle for o in onsets if o.cycle is not None]
    if onset_cycles and coll:
        d = coll[0] - min(onset_cycles)
        rep.detection["onset_to_collision_cycles"] = d
        if rep.period_s:
            rep.detection["onset_to_collision_ms"] = d * rep.period_s * 1e3
    if coll and stop:
        rep.detection["collision_to_stop_cycles"] = stop[0] - coll[0]


def _trip_kind(ev: dict[str, Any]) -> str:
    kind = ev.get("event")
    if kind == "collision":
        return "COLLISION"
    if kind == "latched_at_start":
        return "LATCHED_AT_START"
    return str(ev.get("code") or "FAULT")


def _stop_reason_name(code: Any) -> str | None:
    try:
        from drivers import StopReason

        return StopReason(int(code)).name
    except (ValueError, TypeError, ImportError):
        return None if code is None else str(code)


def _row_at(trace: np.ndarray | None, cycle: int) -> np.ndarray | None:
    if trace is None or not len(trace):
        return None
    cyc = trace["cycle"].astype(np.int64)
    i = int(np.searchsorted(cyc, cycle))
    return trace[i] if i < len(cyc) and cyc[i] == cycle else None


def _floats(v: Any) -> list[float] | None:
    if isinstance(v, list) and all(isinstance(x, (int, float)) for x in v):
        return [float(x) for x in v]
    return None


def _trips(rep: Report) -> None:
    clock = _Clock(rep)
    onsets = [o for o in rep.timeline if o.kind == "contact onset (sim)" and o.cycle is not None]
    stops = [e for e in rep.events if e.get("event") == "stop_sent"]
    n = len(rep.trace_meta.get("joint_names") or []) or int((rep.start or {}).get("n_joints") or 0)
    names = list(rep.trace_meta.get("joint_names") or [f"j{i + 1}" for i in range(n)])
    static_thr = (
        _floats(rep.trace_meta.get("thresholds_nm"))
        or _floats((rep.start or {}).get("thresholds_nm"))
        or []
    )
    trip_events = [
        e
        for e in rep.events
        if e.get("event") in TRIP_EVENTS
        and not e.get("while_stopped")
        and isinstance(e.get("cycle"), int)
    ]
    for k, ev in enumerate(trip_events, start=1):
        cyc = int(ev["cycle"])
        t, _ = clock.of_event(ev)
        trip = TripInfo(k, _trip_kind(ev), cyc, t, ev)
        stop = next((s for s in stops if s.get("trip_cycle") == cyc), None)
        if stop is None:  # an older trail without trip_cycle: the first STOP at or after
            stop = next(
                (s for s in stops if isinstance(s.get("cycle"), int) and s["cycle"] >= cyc), None
            )
        if stop is not None:
            trip.stop_event = stop
            trip.stop_cycle = stop.get("cycle")
            trip.stop_reason = stop.get("reason")
        if trip.stop_reason is None and "reason_code" in ev:
            trip.stop_reason = _stop_reason_name(ev["reason_code"])
        if trip.kind == "COLLISION":
            before = [o for o in onsets if o.cycle is not None and o.cycle <= cyc]
            if before:
                o = before[-1]
                trip.onset_cycle, trip.onset_t_rel_s = o.cycle, o.t_rel_s
                trip.onset_contact = o.detail.split(" (ground truth)")[0]
        # the values at the trip cycle: the event's own (what the detector judged), else the
        # trace row of that cycle
        res = _floats(ev.get("residual_nm"))
        sh = _floats(ev.get("shadow_residual_nm"))
        thr = _floats(ev.get("threshold_nm")) or _floats(ev.get("thresholds_nm"))
        trip.values_from = "the trip event"
        row = _row_at(rep.trace, cyc)
        if res is None and row is not None and "residual_nm" in (row.dtype.names or ()):
            res = [float(x) for x in np.atleast_1d(row["residual_nm"])]
            trip.values_from = "the trace row of the trip cycle"
        if sh is None and row is not None and "shadow_residual_nm" in (row.dtype.names or ()):
            sh = [float(x) for x in np.atleast_1d(row["shadow_residual_nm"])]
        if thr is None and row is not None and "collision_threshold_nm" in (row.dtype.names or ()):
            thr = [float(x) for x in np.atleast_1d(row["collision_threshold_nm"])]
        if thr is None:
            thr = static_thr or None
        width = max(len(names), len(res or []), len(thr or []))
        for j in range(width):
            trip.joints.append(
                (
                    names[j] if j < len(names) else f"j{j + 1}",
                    res[j] if res and j < len(res) else None,
                    sh[j] if sh and j < len(sh) else None,
                    thr[j] if thr and j < len(thr) else None,
                )
            )
        if res is None:
            trip.values_from = "none: no residuals in the event or the trace at this cycle"
        _stop_frame(rep, trip)
        rep.trips.append(trip)


def _stop_codec(rep: Report) -> tuple[Any, str]:
    """The codec of the frame set the run used (its path and hash from the start event)."""
    soft = (rep.start or {}).get("software") or {}
    fs = soft.get("frame_set") or {}
    path = fs.get("path")
    if not path:
        return None, "the start event names no frame set"
    try:
        from drivers.codec import codec_for_dbc

        codec = codec_for_dbc(path)
    except Exception as exc:  # noqa: BLE001 - a missing DBC costs this row, not the report
        return None, f"the run's frame set {path} cannot be read ({type(exc).__name__})"
    sha = getattr(codec.frame_set, "sha256", None)
    if fs.get("sha256") and sha and sha != fs["sha256"]:
        # the file changed since (a comment, cycle times): decoded with it all the same, the
        # frame's E2E CRC over its id and bytes says whether the layout still fits
        return codec, (
            f"decoded with the frame set at {path} as it is now (sha256 {sha}), "
            f"not the run's ({fs['sha256']}); its E2E CRC checked"
        )
    return codec, ""


def _stop_frame(rep: Report, trip: TripInfo) -> None:
    """The first STOP frame the daemon put on the bus for this trip (frames.bin)."""
    if rep.frames_near is None or not rep.n_frames:
        trip.stop_frame_note = "no frames.bin (raw bus log off or absent)"
        return
    if trip.stop_cycle is None:
        trip.stop_frame_note = "no stop_sent event for this trip"
        return
    try:
        frames = rep.frames_near((int(trip.stop_cycle), int(trip.stop_cycle)))
    except (OSError, ValueError, KeyError) as exc:
        trip.stop_frame_note = f"frames.bin unreadable: {exc!r}"
        return
    codec, why = _stop_codec(rep)
    if codec is None:
        trip.stop_frame_note = why
        return
    rx_bit = 64  # framelog's "rx" flag: frames received, not sent by the daemon
    idx = np.flatnonzero(
        (frames["arbitration_id"] == codec.stop_id) & ((frames["flags"] & rx_bit) == 0)
    )
    want = int(trip.stop_cycle) % (1 << 16)
    for i in idx:
        r = frames[i]
        data = bytes(r["data"][: int(r["dlc"])])
        dec = codec.decode(int(r["arbitration_id"]), data)
        if not dec.values or len(dec.values) < 3 or int(dec.values[2]) != want:
            continue
        t = float(r["t_s"])
        trip.stop_frame = {
            "t_s": t,
            "id": int(r["arbitration_id"]),
            "data_hex": data.hex(),
            "reason": _stop_reason_name(dec.values[0]),
            "joint_mask": int(dec.values[1]),
            "cycle_mod_2_16": want,
        }
        if why:
            trip.stop_frame["decoded_with"] = why
        ev_wall = _wall_s(trip.event.get("ts_wall"))
        if ev_wall is not None:
            trip.stop_frame["after_trip_event_ms"] = (t - ev_wall) * 1e3
        return
    trip.stop_frame_note = (
        f"no STOP frame with cycle {want} (cycle {trip.stop_cycle} mod "
        f"2^16) in frames.bin ({len(idx)} STOP frames sent)"
    )


def _wall_s(ts: Any) -> float | None:
    if not isinstance(ts, str):
        return None
    try:
        return datetime.fromisoformat(ts.replace("Z", "+00:00")).timestamp()
    except ValueError:
        return None


def _utc(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat(timespec="microseconds").replace("+00:00", "Z")


# ---------------------------------------------------------------------- plots


def _envelope(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min/max per bucket, so a one-cycle spike survives decimation."""
    if len(t) <= _MAX_PLOT_POINTS:
        return t, y
    b = len(t) // (_MAX_PLOT_POINTS // 2)
    m = (len(t) // b) * b
    tb = t[:m].reshape(-1, b)[:, 0]
    yb = y[:m].reshape(-1, b)
    return np.repeat(tb, 2), np.column_stack((yb.min(1), yb.max(1))).ravel()


def _trip_colour(kind: str) -> str:
    return _KIND_COLOURS.get(kind, "tab:orange")


def _stopped_spans(rep: Report) -> list[tuple[float, float]]:
    """Where the trace says STOPPED, as (from, to) in the report's time base."""
    trace = rep.trace
    if trace is None or not len(trace) or "state" not in (trace.dtype.names or ()):
        return []
    clock = _Clock(rep)
    assert clock.t_cycles is not None
    stopped = trace["state"] == _STATE_STOPPED
    out = []
    for i in _rising_edges(stopped):
        rest = stopped[i:]
        j = i + (int(np.argmin(rest)) if not rest.all() else len(rest)) - 1
        out.append((float(clock.t_cycles[i]), float(clock.t_cycles[j])))
    return out


def overview_marks(rep: Report) -> list[PlotMark]:
    """The marks of the whole-run plots: every contact onset (named), every trip (by kind),
    every STOP sent for a trip, and the spans the daemon was STOPPED."""
    out: list[PlotMark] = []
    for e in rep.timeline:
        if e.kind == "contact onset (sim)" and e.t_rel_s is not None:
            out.append(
                PlotMark(e.t_rel_s, "onset", "onset " + e.detail.split(" (")[0], "tab:green")
            )
    for trip in rep.trips:
        if trip.t_rel_s is not None:
            out.append(
                PlotMark(trip.t_rel_s, "trip", f"trip: {trip.kind}", _trip_colour(trip.kind))
            )
    for a, b in _stopped_spans(rep):
        out.append(PlotMark(a, "stopped_span", "STOPPED", "tab:red", b))
    return out


def trip_window(rep: Report, trip: TripInfo) -> tuple[float, float, list[PlotMark]]:
    """A trip's zoomed plot: its time range and marks (onset, detection, STOP sent)."""
    clock = _Clock(rep)
    period = rep.period_s or 1e-3
    marks: list[PlotMark] = []
    if trip.onset_t_rel_s is not None:
        marks.append(
            PlotMark(
                trip.onset_t_rel_s,
                "onset",
                f"onset {trip.onset_contact} (cycle {trip.onset_cycle})",
                "tab:green",
            )
        )
    if trip.t_rel_s is not None:
        marks.append(
            PlotMark(
                trip.t_rel_s,
                "trip",
                f"detection: {trip.kind} (cycle {trip.cycle})",
                _trip_colour(trip.kind),
            )
        )
    if trip.stop_cycle is not None:
        ts = clock.of_cycle(int(trip.stop_cycle))
        if ts is not None:
            marks.append(PlotMark(ts, "stop", f"STOP sent (cycle {trip.stop_cycle})", "k"))
    times = [m.t_rel_s for m in marks] or [0.0]
    span = max(times) - min(times)
    margin = max(TRIP_MARGIN_CYCLES * period, 0.5 * span)
    return min(times) - margin, max(times) + margin, marks


def _legend(ax: Any, **kw: Any) -> None:
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    if uniq:
        ax.legend(uniq.values(), uniq.keys(), **kw)


def _draw_marks(ax: Any, marks: list[PlotMark]) -> None:
    for m in marks:
        if m.kind == "stopped_span":
            ax.axvspan(
                m.t_rel_s,
                m.t_end_s if m.t_end_s is not None else m.t_rel_s,
                color=m.colour,
                alpha=0.08,
                lw=0,
                label="STOPPED",
            )
        else:
            # a trip's line wider than the STOP's dash-dot: both show when they share a cycle
            ax.axvline(
                m.t_rel_s,
                color=m.colour,
                lw=2.4 if m.kind == "trip" else 1.0,
                alpha=0.7 if m.kind == "trip" else 1.0,
                ls={"stop": "-.", "onset": "--"}.get(m.kind, "-"),
                label=m.label,
            )


def plot_residuals(rep: Report, path: Path) -> bool:
    """Whole run: every joint's residuals (primary and shadow, named) against its threshold as
    the detector had it each cycle, with every trip, onset and STOPPED span marked."""
    trace = rep.trace
    if trace is None or not len(trace) or "residual_nm" not in (trace.dtype.names or ()):
        return False
    from matplotlib.figure import Figure

    clock = _Clock(rep)
    assert clock.t_cycles is not None
    t = clock.t_cycles
    res = trace["residual_nm"].reshape(len(trace), -1)
    n = res.shape[1]
    fields = trace.dtype.names or ()
    shadow = (
        trace["shadow_residual_nm"].reshape(len(trace), -1)
        if "shadow_residual_nm" in fields
        else None
    )
    thr_t = (
        trace["collision_threshold_nm"].reshape(len(trace), -1)
        if "collision_threshold_nm" in fields
        else None
    )
    names = rep.trace_meta.get("joint_names") or [f"j{i + 1}" for i in range(n)]
    thr = rep.trace_meta.get("thresholds_nm") or []
    marks = overview_marks(rep)
    fig = Figure(figsize=(10, 1.5 * n + 1.4), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    for j, ax in enumerate(axes):
        _draw_marks(ax, marks)
        if shadow is not None and np.isfinite(shadow[:, j]).any():
            ax.plot(
                *_envelope(t, shadow[:, j]),
                lw=0.6,
                color="0.55",
                label=f"{rep.shadow_name or 'shadow'} residual (shadow)",
            )
        ax.plot(
            *_envelope(t, res[:, j]),
            lw=0.8,
            color="tab:blue",
            label=f"{rep.primary_name} residual (decides)",
        )
        if thr_t is not None and np.isfinite(thr_t[:, j]).any() and thr_t[:, j].any():
            for s in (1, -1):
                ax.plot(
                    *_envelope(t, s * thr_t[:, j]),
                    color="k",
                    ls="--",
                    lw=0.7,
                    label="+/- threshold (as applied)",
                )
        elif j < len(thr):
            for s in (1, -1):
                ax.axhline(s * thr[j], color="k", ls="--", lw=0.7, label="+/- threshold")
        ax.set_ylabel(f"{names[j] if j < len(names) else j} [Nm]")
    for m in marks:  # the trip's kind written beside its line, not only in the legend
        if m.kind == "trip":
            axes[0].text(
                m.t_rel_s,
                0.95,
                " " + m.label.removeprefix("trip: "),
                transform=axes[0].get_xaxis_transform(),
                va="top",
                ha="left",
                fontsize="small",
                color=m.colour,
                fontweight="bold",
                bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1},
            )
    _legend(
        axes[0],
        loc="lower left",
        fontsize="small",
        ncol=3,
        bbox_to_anchor=(0.0, 1.02),
        borderaxespad=0.0,
    )
    axes[-1].set_xlabel("t from the run's start [s] (daemon clock)")
    fig.suptitle(f"{rep.name}: residuals vs threshold, every trip marked")
    fig.savefig(path, dpi=90)
    rep.plot_marks[path.name] = marks
    return True


def _sim_times(rep: Report, clock: _Clock) -> np.ndarray | None:
    sim = rep.sim_truth
    if sim is None:
        return None
    names = sim.dtype.names or ()
    if (
        "cycle" in names
        and clock.cycles is not None
        and clock.t_cycles is not None
        and len(clock.cycles) > 1
    ):
        # the traced cycles' times, extended by the period past the trace's ends
        c = sim["cycle"].astype(np.float64)
        return np.interp(
            c, clock.cycles.astype(np.float64), clock.t_cycles, left=np.nan, right=np.nan
        )
    return sim["t_s"] - sim["t_s"][0] if "t_s" in names else None


def plot_contact_force(rep: Report, path: Path) -> bool:
    sim = rep.sim_truth
    if sim is None or not len(sim) or "contact_force_n" not in (sim.dtype.names or ()):
        return False
    from matplotlib.figure import Figure

    clock = _Clock(rep)
    t = _sim_times(rep, clock)
    if t is None:
        return False
    f = sim["contact_force_n"].reshape(len(sim), -1)
    marks = overview_marks(rep)
    fig = Figure(figsize=(10, 3.5), layout="constrained")
    ax = fig.subplots()
    _draw_marks(ax, marks)
    for j in range(f.shape[1]):
        ax.plot(*_envelope(t, f[:, j]), lw=0.9, label=rep.contact_name(j))
    _legend(ax, fontsize="small", loc="upper left")
    ax.set_xlabel("t from the run's start [s] (daemon clock)")
    ax.set_ylabel("contact force [N] (ground truth)")
    fig.suptitle(f"{rep.name}: contact force, every trip marked")
    fig.savefig(path, dpi=90)
    rep.plot_marks[path.name] = marks
    return True


def plot_trip(rep: Report, trip: TripInfo, path: Path) -> bool:
    """One trip zoomed: force (ground truth), then each joint's residuals vs threshold."""
    trace = rep.trace
    if trace is None or not len(trace) or "residual_nm" not in (trace.dtype.names or ()):
        return False
    from matplotlib.figure import Figure

    clock = _Clock(rep)
    assert clock.t_cycles is not None
    lo, hi, marks = trip_window(rep, trip)
    sel = (clock.t_cycles >= lo) & (clock.t_cycles <= hi)
    if not sel.any():
        return False
    t = clock.t_cycles[sel]
    fields = trace.dtype.names or ()
    res = trace["residual_nm"].reshape(len(trace), -1)[sel]
    n = res.shape[1]
    shadow = (
        trace["shadow_residual_nm"].reshape(len(trace), -1)[sel]
        if "shadow_residual_nm" in fields
        else None
    )
    thr_t = (
        trace["collision_threshold_nm"].reshape(len(trace), -1)[sel]
        if "collision_threshold_nm" in fields
        else None
    )
    names = [j[0] for j in trip.joints] or [f"j{i + 1}" for i in range(n)]
    sim = rep.sim_truth
    ts = _sim_times(rep, clock)
    has_force = sim is not None and ts is not None and "contact_force_n" in (sim.dtype.names or ())
    # a fault is about timing and frames, not residuals: its plot shows those first
    has_timing = trip.kind != "COLLISION" and "lateness_s" in fields
    rows = n + (1 if has_force else 0) + (1 if has_timing else 0)
    fig = Figure(figsize=(10, 1.25 * rows + 1.6), layout="constrained")
    axes = list(fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0])
    if has_timing:
        ax = axes.pop(0)
        _draw_marks(ax, marks)
        ax.plot(
            t,
            trace["lateness_s"][sel] * 1e3,
            lw=1.0,
            color="tab:purple",
            marker=".",
            ms=2,
            label="wake-up lateness [ms]",
        )
        if "work_us" in fields:
            ax.plot(
                t,
                trace["work_us"][sel] * 1e-3,
                lw=0.8,
                color="tab:brown",
                label="daemon's work [ms]",
            )
        if rep.period_s:
            ax.axhline(rep.period_s * 1e3, color="0.3", lw=0.7, ls=":", label="cycle period")
        ax.set_ylabel("timing [ms]")
        if "frames_ok" in fields:
            ax2 = ax.twinx()
            ax2.plot(
                t,
                trace["frames_ok"][sel],
                lw=0.8,
                color="tab:olive",
                drawstyle="steps-post",
                label="frames accepted per cycle",
            )
            ax2.set_ylabel("frames")
            ax2.set_ylim(-0.5, max(1.0, float(trace["frames_ok"][sel].max())) * 1.15 + 0.5)
    if has_force:
        assert sim is not None and ts is not None
        ax = axes.pop(0)
        fsel = (ts >= lo) & (ts <= hi)
        f = sim["contact_force_n"].reshape(len(sim), -1)
        _draw_marks(ax, marks)
        for j in range(f.shape[1]):
            # a sample holds for its cycle: steps, so the onset is not drawn a cycle early
            ax.plot(ts[fsel], f[fsel, j], lw=1.0, drawstyle="steps-post", label=rep.contact_name(j))
        ax.set_ylabel("force [N]")
        _legend(ax, fontsize="x-small", loc="upper left")
    for j, ax in enumerate(axes):
        _draw_marks(ax, marks)
        if shadow is not None and np.isfinite(shadow[:, j]).any():
            ax.plot(
                t,
                shadow[:, j],
                lw=0.8,
                color="0.55",
                label=f"{rep.shadow_name or 'shadow'} (shadow)",
            )
        ax.plot(
            t,
            res[:, j],
            lw=1.0,
            color="tab:blue",
            marker=".",
            ms=2,
            label=f"{rep.primary_name} (decides)",
        )
        if thr_t is not None:
            for s in (1, -1):
                ax.plot(t, s * thr_t[:, j], color="k", ls="--", lw=0.7, label="+/- threshold")
        over = j + 1 in (trip.event.get("joints") or [])  # the joints the trip names
        ax.set_ylabel(
            f"{names[j] if j < len(names) else j} [Nm]" + (" TRIP" if over else ""),
            color="tab:red" if over else "k",
            fontweight="bold" if over else "normal",
        )
    first = fig.axes[0]  # the top panel (a twin axis is added after every subplot)
    handles: dict[str, Any] = {}
    for ax in fig.axes:
        h, lab = ax.get_legend_handles_labels()
        handles.update(zip(lab, h, strict=True))
    first.legend(
        handles.values(),
        handles.keys(),
        loc="lower left",
        fontsize="x-small",
        ncol=3,
        bbox_to_anchor=(0.0, 1.02),
        borderaxespad=0.0,
    )
    axes[-1].set_xlabel("t from the run's start [s] (daemon clock)")
    axes[-1].set_xlim(lo, hi)
    period = rep.period_s
    delays = []
    if trip.onset_cycle is not None:
        delays.append(f"onset -> detection {_ms(trip.cycle - trip.onset_cycle, period)}")
    if trip.stop_cycle is not None:
        delays.append(f"detection -> STOP sent {_ms(int(trip.stop_cycle) - trip.cycle, period)}")
    fig.suptitle(
        f"{rep.name}: trip {trip.index}, {trip.kind} at cycle {trip.cycle}"
        + ("\n" + "; ".join(delays) if delays else "")
    )
    fig.savefig(path, dpi=90)
    rep.plot_marks[path.name] = marks
    return True


# ---------------------------------------------------------------------- rendering


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def _cell(text: Any) -> str:
    return str(text).replace("|", "/").replace("\n", " ")


def _ms(cycles: int | None, period_s: float | None) -> str:
    if cycles is None:
        return "-"
    return f"{cycles} cycles" + (f" = {cycles * period_s * 1e3:.3f} ms" if period_s else "")


def _realtime_lines(start: dict[str, Any]) -> list[str]:
    g = start.get("granted_rt") or {}
    if not g:
        return ["not recorded in the start event"]
    if g.get("clock") == "lockstep":
        return [
            "lockstep clock: simulated time, no realtime scheduling requested (timing "
            "figures below are not the host's realtime behaviour)"
        ]
    out = []
    sf = g.get("sched_fifo")
    out.append(
        f"scheduler: SCHED_FIFO priority {sf}"
        if sf not in (False, None)
        else f"scheduler: SCHED_FIFO NOT granted ({g.get('sched_fifo_error', 'unknown')})"
    )
    if "sched_policy" in g:
        out.append(
            f"scheduler read back after the request: {g['sched_policy']} priority "
            f"{g.get('sched_priority')}"
        )
    ml = g.get("mlockall")
    if ml is not None:
        out.append(
            "memory: mlockall granted"
            if ml
            else f"memory: mlockall NOT granted ({g.get('mlockall_error', 'unknown')})"
        )
    if "cpu_affinity" in g:
        out.append(
            f"CPU affinity: {_value_text(g['cpu_affinity'])}"
            + (f" of {g['cpus_online']} online" if g.get("cpus_online") else "")
        )
    else:
        out.append("CPU affinity: not recorded by this version")
    for k in ("gc", "switch_interval_s"):
        if k in g:
            out.append(f"{k}: {_value_text(g[k])}")
    aw = start.get("audit_writer") or {}
    if aw:
        out.append(
            "audit writer: "
            + (
                f"SCHED_FIFO {aw.get('writer_sched_fifo')}"
                if aw.get("writer_sched_fifo") not in (False, None)
                else f"no SCHED_FIFO ({aw.get('writer_sched_error', 'unknown')})"
            )
            + (f", boost {aw['writer_boost']}" if aw.get("writer_boost") else "")
        )
    rest = {
        k: v
        for k, v in g.items()
        if k
        not in {
            "clock",
            "sched_fifo",
            "sched_fifo_error",
            "mlockall",
            "mlockall_error",
            "cpu_affinity",
            "cpus_online",
            "gc",
            "switch_interval_s",
            "sched_policy",
            "sched_priority",
        }
    }
    if rest:
        out.append("also: " + _value_text(rest))
    return out


def _audit_completeness(rep: Report) -> list[str]:
    audit = rep.audit
    if audit is None:
        return ["audit completeness: unknown, run did not end cleanly"]
    head = (
        "audit completeness: "
        + (
            (
                "complete (nothing handed to the trail is missing)"
                if audit["complete"]
                else "INCOMPLETE (see below)"
            )
            if audit.get("complete") is not None
            else "unrecorded"
        )
        + f", from the `{rep.audit_source}` event"
    )
    parts = []
    for name, st in (audit.get("streams") or {}).items():
        lost = st.get("lost_rows", st.get("dropped_rows", 0))
        parts.append(f"{name}: {lost} of {st.get('committed')} rows lost")
    if audit.get("raw_bus_log", True) and "frames_seen" in audit:
        parts.append(
            f"frames: {audit.get('frames_lost', audit.get('frames_dropped', 0))} of "
            f"{audit.get('frames_seen')} lost"
        )
    elif not audit.get("raw_bus_log", True):
        parts.append("frames: raw bus log off")
    if "events_written" in audit:
        lost = int(audit.get("events_lost") or 0) + int(audit.get("events_unwritten") or 0)
        parts.append(f"events: {lost} lost, {audit['events_written']} written")
    if "flight_dumps" in audit:
        parts.append(
            f"flight dumps: {audit['flight_dumps']} written, "
            f"{int(audit.get('flight_dumps_failed') or 0)} failed"
        )
    return [head] + (["  " + "; ".join(parts)] if parts else [])


def _summary(rep: Report) -> list[str]:
    start = rep.start or {}
    soft = start.get("software") or {}
    lines = ["## Summary", ""]
    shut = next((e for e in rep.events if e.get("event") == "shutdown"), None)
    scen = next((e for e in rep.events if e.get("event") == "scenario"), None)
    robot = start.get("robot") or rep.trace_meta.get("robot") or "unknown"
    period = rep.period_s
    lines.append(
        f"- run: `{rep.name}`; robot {robot}"
        + (f", {start['n_joints']} joints" if start.get("n_joints") else "")
        + (f", {period * 1e3:g} ms cycle" if period else "")
        + f", clock {rep.clock_kind}"
    )
    if scen:
        lines.append(
            f"- scenario: {scen.get('name')}: {scen.get('description')} ({scen.get('source')})"
        )
    lines.append(
        f"- observers: {rep.primary_name} decides"
        + (
            f", {rep.shadow_name} runs beside it as the shadow"
            if rep.shadow_name
            else ", no shadow"
        )
    )
    thr = _floats(start.get("thresholds_nm")) or _floats(rep.trace_meta.get("thresholds_nm"))
    if thr:
        lines.append("- static thresholds [Nm]: " + ", ".join(_num(x) for x in thr))
    lines.append(
        f"- software: rtdaemon {soft.get('rtdaemon_version', 'unknown')}, commit "
        f"{soft.get('git_commit') or 'unknown'}"
    )
    for key, label in (("config", "config"), ("urdf", "URDF"), ("frame_set", "frame set")):
        f = soft.get(key) or {}
        if key == "config" and not f:
            f = {"path": start.get("config_path"), "sha256": start.get("config_sha256")}
        now = file_sha256(f.get("path")) if f.get("path") else None
        check = (
            ""
            if not f.get("sha256") or not f.get("path")
            else "; the file is no longer there"
            if now is None
            else "; the file on disk still has it"
            if now == f["sha256"]
            else f"; the file on disk has CHANGED since the run (now {now})"
        )
        lines.append(
            f"- {label}: {f.get('path') or 'unknown'}, sha256 {f.get('sha256') or 'unknown'}{check}"
        )
    lines.append(f"- started: {start.get('ts_wall', 'no start event')}")
    dur = []
    if rep.n_cycles:
        dur.append(f"{rep.n_cycles} cycles traced ({rep.first_cycle}..{rep.last_cycle})")
        if period and rep.first_cycle is not None and rep.last_cycle is not None:
            dur.append(f"{(rep.last_cycle - rep.first_cycle + 1) * period:.3f} s of cycles")
    if (
        shut
        and start
        and isinstance(shut.get("t_mono_s"), float)
        and isinstance(start.get("t_mono_s"), float)
    ):
        dur.append(f"{shut['t_mono_s'] - start['t_mono_s']:.3f} s wall from start to shutdown")
    lines.append("- duration: " + ("; ".join(dur) if dur else "unknown"))
    if shut:
        lines.append(
            f"- ended: state {shut.get('state')}"
            + (
                ", latched (the next start comes up latched until a re-arm)"
                if shut.get("latched")
                else ""
            )
            + f"; {shut.get('cycles')} cycles run, overruns {shut.get('overruns')}, "
            f"deadline misses {shut.get('deadline_misses')}, skipped cycles "
            f"{shut.get('skipped_cycles')}"
        )
    else:
        lines.append("- ended: no `shutdown` event: the run did not end cleanly")
    if rep.trips:
        lines.append(f"- trips: {len(rep.trips)}")
        for tr in rep.trips:
            what = tr.kind + (
                f", joints {tr.event.get('joints')}, link {tr.event.get('link')}"
                if tr.kind == "COLLISION"
                else ""
            )
            lines.append(
                f"  - trip {tr.index}: {what} at cycle {tr.cycle} "
                f"(t = {_fmt(tr.t_rel_s, '.4f')} s), STOP {tr.stop_reason or '?'}"
            )
    else:
        lines.append("- trips: none")
    faults = [e for e in rep.events if e.get("event") == "fault"]
    if faults:
        counts: dict[str, list[int]] = {}
        for e in faults:
            counts.setdefault(str(e.get("code")), []).append(int(e.get("cycle") or -1))
        lines.append(
            "- faults: "
            + "; ".join(f"{code} x{len(c)} (first cycle {c[0]})" for code, c in counts.items())
        )
    else:
        lines.append("- faults: none")
    onsets = (shut or {}).get("fault_onsets")
    if onsets:
        lines.append(f"  - fault onsets by code (shutdown event): {_value_text(onsets)}")
    lat = {s.key: s for s in rep.latencies}
    shown = [
        k
        for k in ("work", "cpu", "compute_to_stop", "sync_to_last_frame", "wakeup_lateness")
        if k in lat and lat[k].n
    ]
    if shown:
        lines.append("- latency (µs, p50 / p99 / p99.9 / max):")
        for k in shown:
            s = lat[k]
            lines.append(
                f"  - {s.label}: {_fmt(s.p50_us)} / {_fmt(s.p99_us)} / "
                f"{_fmt(s.p999_us)} / {_fmt(s.max_us)} (n {s.n})"
            )
    ac = _audit_completeness(rep)
    lines.append("- " + ac[0])
    lines += [f"  - {x.strip()}" for x in ac[1:]]
    if rep.n_frames is not None:
        lines.append(f"- frames logged: {rep.n_frames}")
    rt = _realtime_lines(start) if start else ["no start event"]
    lines.append("- realtime settings as granted: " + rt[0])
    lines += [f"  - {x}" for x in rt[1:]]
    lines.append(
        f"- notes: {len(rep.notes)}" + (" (see *What is missing or suspect*)" if rep.notes else "")
    )
    return lines + [""]


def _detail_of(rep: Report, ev: dict[str, Any]) -> str:
    start = rep.start or {}
    t0_mono = start.get("t_mono_s") if isinstance(start.get("t_mono_s"), float) else None
    return _detail(ev, rep.t0_s, t0_mono)


def _trip_section(rep: Report, tr: TripInfo) -> list[str]:
    p = rep.period_s
    ev = tr.event
    lines = [
        f"### Trip {tr.index}: {tr.kind} at cycle {tr.cycle} (t = {_fmt(tr.t_rel_s, '.4f')} s)",
        "",
        "| | |",
        "|---|---|",
    ]
    lines.append(
        f"| kind | {tr.kind} (`{ev.get('event')}` event); STOP reason "
        f"{tr.stop_reason or 'unknown'} |"
    )
    if tr.kind == "COLLISION":
        lines.append(
            f"| joints over threshold | {_value_text(ev.get('joints'))} "
            f"(active: {_value_text(ev.get('joints_active'))}) |"
        )
        lines.append(f"| link | {ev.get('link')}: {_cell(ev.get('link_note') or '')} |")
    else:
        lines.append(f"| fault detail | {_cell(_detail_of(rep, ev))} |")
    if tr.onset_cycle is not None:
        lines.append(
            f"| contact onset (ground truth) | {_cell(tr.onset_contact)} at cycle "
            f"{tr.onset_cycle} (t = {_fmt(tr.onset_t_rel_s, '.4f')} s) |"
        )
        lines.append(f"| onset -> detection | {_ms(tr.cycle - tr.onset_cycle, p)} |")
    elif tr.kind == "COLLISION":
        lines.append(
            "| contact onset (ground truth) | none recorded (no simulator ground "
            "truth, or no contact before the trip) |"
        )
    if tr.stop_cycle is not None:
        lag = (tr.stop_event or {}).get("lag_cycles")
        lines.append(
            f"| detection -> STOP sent | {_ms(int(tr.stop_cycle) - tr.cycle, p)} "
            f"(stop_sent at cycle {tr.stop_cycle}, lag_cycles {lag}) |"
        )
        if tr.onset_cycle is not None:
            lines.append(f"| onset -> STOP sent | {_ms(int(tr.stop_cycle) - tr.onset_cycle, p)} |")
        row = _row_at(rep.trace, int(tr.stop_cycle))
        if (
            row is not None
            and "t_stop_sent_s" in (row.dtype.names or ())
            and np.isfinite(row["t_stop_sent_s"])
        ):
            lines.append(
                f"| within the STOP cycle | compute done -> STOP sent "
                f"{(row['t_stop_sent_s'] - row['t_compute_done_s']) * 1e6:.1f} µs; "
                f"SYNC -> STOP sent {(row['t_stop_sent_s'] - row['t_sync_s']) * 1e6:.1f}"
                " µs |"
            )
    else:
        lines.append("| STOP sent | no stop_sent event for this trip |")
    sf = tr.stop_frame
    if sf:
        after = sf.get("after_trip_event_ms")
        lines.append(
            f"| STOP frame on the bus | t = {sf['t_s']:.6f} s ({_utc(sf['t_s'])}), "
            f"id 0x{sf['id']:03X}, data {sf['data_hex']}: reason {sf['reason']}, "
            f"joint mask 0b{sf['joint_mask']:b}, cycle {sf['cycle_mod_2_16']} (mod "
            "2^16), from frames.bin"
            + (f"; {after:+.3f} ms after the trip event's wall stamp" if after is not None else "")
            + (f"; {sf['decoded_with']}" if sf.get("decoded_with") else "")
            + " |"
        )
    else:
        lines.append(f"| STOP frame on the bus | not found: {_cell(tr.stop_frame_note)} |")
    lines += [
        "",
        f"Every joint at the trip cycle (from {tr.values_from}; threshold as the "
        "detector applied it that cycle):",
        "",
    ]
    sh = rep.shadow_name or "shadow"
    lines += [
        f"| joint | {rep.primary_name} residual [Nm] | {sh} residual [Nm] | "
        "threshold [Nm] | abs(residual) / threshold | over |",
        "|---|---:|---:|---:|---:|---|",
    ]
    for name, r, s, t in tr.joints:
        ratio = abs(r) / t if r is not None and t else None
        over = "yes" if ratio is not None and ratio >= 1.0 else ""
        lines.append(
            f"| {name} | {_fmt(r, '+.4f')} | {_fmt(s, '+.4f')} | {_fmt(t, '.4f')} | "
            f"{_fmt(ratio, '.3f')} | {over} |"
        )
    if tr.plot:
        lines += ["", f"![trip {tr.index} zoomed]({tr.plot})"]
    return lines + [""]


def _render(rep: Report) -> str:
    lines = [f"# rtdaemon run report: {rep.name}", ""]
    lines += _summary(rep)
    if rep.notes:
        lines += ["## What is missing or suspect", ""] + [f"- {n}" for n in rep.notes] + [""]
    lines += ["## Trips", ""]
    if rep.trips:
        for tr in rep.trips:
            lines += _trip_section(rep, tr)
    else:
        lines += ["No trip: the daemon never stopped the arm for a collision or a fault.", ""]
    lines += identification_lines(rep.events, rep.identification_svgs)
    lines += ["## Latency per stage (µs)", ""]
    if rep.latencies:
        lines += ["| stage | n | p50 | p99 | p99.9 | max |", "|---|---:|---:|---:|---:|---:|"]
        for s in rep.latencies:
            lines.append(
                f"| {s.label} | {s.n} | {_fmt(s.p50_us)} | {_fmt(s.p99_us)} | "
                f"{_fmt(s.p999_us)} | {_fmt(s.max_us)} |"
            )
    else:
        lines.append("no trace records")
    if rep.clock_kind == "lockstep":
        lines += [
            "",
            "Lockstep run: the simulated drives answer inside the cycle, so *SYNC sent "
            "-> last frame in* holds the simulator's work (the plant's integration), not a "
            "bus latency; the daemon's own work is in the last two rows. Realtime figures "
            "come from `rtdaemon run` and the realtime benchmark.",
        ]
    lines += ["", "## Timeline", ""]
    if rep.timeline:
        lines += [
            "t [s] is the time from the run's `start` event on the daemon's clock "
            "(simulated in lockstep, monotonic in a realtime run): a row with a cycle at "
            "that cycle's start, a row without one when it was emitted. Rows in time "
            "order, every field shown.",
            "",
        ]
        lines += ["| t [s] | cycle | what | detail |", "|---:|---:|---|---|"]
        for e in rep.timeline:
            cyc = "-" if e.cycle is None else str(e.cycle)
            lines.append(f"| {_fmt(e.t_rel_s, '.4f')} | {cyc} | {e.kind} | {_cell(e.detail)} |")
    else:
        lines.append("no events")
    if rep.detection:
        lines += [""] + [
            f"- {k}: {_fmt(v, '.3g') if isinstance(v, float) else v}"
            for k, v in rep.detection.items()
        ]
    overview = [p for p in rep.plots if not p.startswith("trip_")]
    if overview:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in overview]
    if rep.start:
        lines += [
            "",
            "## Appendix: the start event in full",
            "",
            "```json",
            json.dumps(rep.start, indent=1, sort_keys=False, default=str),
            "```",
        ]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------- HTML


_CSS = """body{font-family:sans-serif;max-width:70em;margin:1em auto;padding:0 1em;
font-size:14px;line-height:1.35}table{border-collapse:collapse;margin:.5em 0}
td,th{border:1px solid #bbb;padding:2px 6px;vertical-align:top;overflow-wrap:anywhere}
th{background:#eee}li{overflow-wrap:anywhere}
td.r{text-align:right;font-variant-numeric:tabular-nums}img{max-width:100%}
pre{background:#f6f6f6;padding:.5em;overflow-x:auto;font-size:12px}code{font-size:95%}
@media print{h2{page-break-before:always}h2:first-of-type{page-break-before:avoid}}"""


def _inline(text: str) -> str:
    out = html.escape(text, quote=False)
    out = re.sub(r"`([^`]+)`", r"<code>\1</code>", out)
    out = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", out)
    return re.sub(r"(?<![\w*])\*([^*]+)\*(?![\w*])", r"<i>\1</i>", out)


def to_html(markdown: str, run_dir: Path) -> str:
    """The report's markdown (the subset :func:`_render` writes) as one self-contained HTML
    page: the PNGs are embedded, so the file alone is what is signed and archived."""
    body: list[str] = []
    lines = markdown.splitlines()
    i = 0
    title = "rtdaemon run report"
    while i < len(lines):
        line = lines[i]
        if line.startswith("```"):
            j = i + 1
            while j < len(lines) and not lines[j].startswith("```"):
                j += 1
            body.append("<pre>" + html.escape("\n".join(lines[i + 1 : j])) + "</pre>")
            i = j + 1
            continue
        m = re.match(r"^(#{1,4}) (.*)$", line)
        if m:
            n = len(m.group(1))
            if n == 1:
                title = m.group(2)
            body.append(f"<h{n}>{_inline(m.group(2))}</h{n}>")
        elif line.startswith("|"):
            j = i
            rows = []
            while j < len(lines) and lines[j].startswith("|"):
                rows.append([c.strip() for c in lines[j].strip().strip("|").split("|")])
                j += 1
            align = ["r" if c.endswith(":") else "" for c in rows[1]] if len(rows) > 1 else []
            out = ["<table>"]
            head = rows[0]
            if any(head):
                out.append("<tr>" + "".join(f"<th>{_inline(c)}</th>" for c in head) + "</tr>")
            for r in rows[2:]:
                out.append(
                    "<tr>"
                    + "".join(
                        f'<td class="{align[k] if k < len(align) else ""}">{_inline(c)}</td>'
                        for k, c in enumerate(r)
                    )
                    + "</tr>"
                )
            body.append("\n".join(out) + "</table>")
            i = j
            continue
        elif line.startswith("- ") or line.startswith("  - "):
            j = i
            out = ["<ul>"]
            nested = False
            while j < len(lines) and (lines[j].startswith("- ") or lines[j].startswith("  - ")):
                sub = lines[j].startswith("  - ")
                text = _inline(lines[j].lstrip()[2:])
                if sub:  # a sub-list lives inside its parent's <li>
                    out.append(("" if nested else "<ul>") + f"<li>{text}</li>")
                else:
                    out.append(
                        ("</ul></li>" if nested else "</li>" if j > i else "") + f"<li>{text}"
                    )
                nested = sub
                j += 1
            out.append(("</ul></li>" if nested else "</li>") + "</ul>")
            body.append("\n".join(out))
            i = j
            continue
        else:
            m = re.match(r"^!\[([^\]]*)\]\(([^)]+)\)$", line)
            if m:
                png = run_dir / m.group(2)
                if png.is_file():
                    data = base64.b64encode(png.read_bytes()).decode("ascii")
                    body.append(
                        f'<p><img alt="{html.escape(m.group(1))}" '
                        f'src="data:image/png;base64,{data}"></p>'
                    )
                else:
                    body.append(f"<p>[{html.escape(m.group(2))} missing]</p>")
            elif line.strip():
                body.append(f"<p>{_inline(line)}</p>")
        i += 1
    return (
        '<!DOCTYPE html>\n<html><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )


def write_report(run_dir: str | Path) -> str:
    """Write ``report.md``, ``report.html`` and the PNGs into ``run_dir``; return the
    markdown."""
    rep = build_report(run_dir)
    run_dir = Path(run_dir)
    if run_dir.is_dir():
        for name, fn in (
            ("residuals.png", plot_residuals),
            ("contact_force.png", plot_contact_force),
        ):
            try:
                if fn(rep, run_dir / name):
                    rep.plots.append(name)
            except Exception as exc:  # noqa: BLE001 - a plot must never cost the report
                rep.notes.append(f"{name} not drawn: {exc!r}")
        if len(rep.trips) > TRIP_PLOTS_MAX:
            rep.notes.append(
                f"{len(rep.trips)} trips: the first {TRIP_PLOTS_MAX} are plotted "
                "zoomed, every one is tabled in full"
            )
        for tr in rep.trips[:TRIP_PLOTS_MAX]:
            name = f"trip_{tr.index}_cycle_{tr.cycle}.png"
            try:
                if plot_trip(rep, tr, run_dir / name):
                    tr.plot = name
                    rep.plots.append(name)
            except Exception as exc:  # noqa: BLE001
                rep.notes.append(f"{name} not drawn: {exc!r}")
        try:
            rep.identification_svgs = draw_identification(rep.events, rep.trace, run_dir)
        except Exception as exc:  # noqa: BLE001 - a picture must never cost the report
            rep.notes.append(f"the identification's arm picture not drawn: {exc!r}")
        if rep.n_frames and rep.blf_missing and not (run_dir / RECOVERED_BLF_FILE).exists():
            try:
                recover_blf(run_dir)
                rep.notes.append(
                    "frames.recovered.blf written from frames.bin (replayable with "
                    "`python -m can.player`)"
                )
            except Exception as exc:  # noqa: BLE001
                rep.notes.append(f"frames.recovered.blf not written: {exc!r}")
    text = rep.markdown()
    if run_dir.is_dir():
        (run_dir / "report.md").write_text(text, encoding="utf-8")
        (run_dir / "report.html").write_text(to_html(text, run_dir), encoding="utf-8")
    return text
