"""Audit directory -> report: latency percentiles, detection timeline, plots.

``build_report(run_dir)`` only reads; ``write_report(run_dir)`` also writes ``report.md``,
``residuals.png`` and (with simulator ground truth) ``contact_force.png``, and returns the
markdown for the CLI to print. Both accept the directory of a killed run: a missing shutdown
event, a torn trace, an unfinished BLF or absent files become notes in the report, not errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rtdaemon.audit import (
    blf_status,
    read_events,
    read_frames,
    read_stream,
    read_trace,
    recover_blf,
)
from rtdaemon.audit.framelog import BLF_FILE, RECOVERED_BLF_FILE

#: (key, label, start field, end field); an end field alone is a duration already.
STAGES: tuple[tuple[str, str, str | None, str], ...] = (
    ("sync_to_last_frame", "SYNC sent -> last frame in", "t_sync_s", "t_last_frame_s"),
    ("last_frame_to_compute", "last frame in -> compute done", "t_last_frame_s",
     "t_compute_done_s"),
    ("compute_to_stop", "compute done -> STOP sent", "t_compute_done_s", "t_stop_sent_s"),
    ("wakeup_lateness", "wake-up lateness", None, "lateness_s"),
    ("work", "daemon's own work per cycle, wall (no sleep, no frame wait, no simulator)", None,
     "work_us"),
    ("cpu", "the same, loop thread CPU time", None, "cpu_us"),
)
#: fields already in µs (the others are seconds)
_US_FIELDS = frozenset({"cpu_us", "work_us"})


def cycle_times_s(trace: np.ndarray) -> tuple[np.ndarray, str]:
    """Each traced cycle's time from the first: the daemon clock's ``t_cycle_s`` where the
    trace has it (simulated time in lockstep), else the wall-clock SYNC stamp."""
    if "t_cycle_s" in (trace.dtype.names or ()):
        return trace["t_cycle_s"] - trace["t_cycle_s"][0], "clock"
    return trace["t_sync_s"] - trace["t_sync_s"][0], "sync"
PERCENTILES = (50.0, 99.0, 99.9)
_MAX_PLOT_POINTS = 20_000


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
    t_rel_s: float | None
    #: "sync": the traced SYNC time of ``cycle`` minus the first traced SYNC (the daemon's
    #: clock, simulated in lockstep); "mono": time.monotonic() since the ``start`` event, for
    #: events without a traced cycle. The two agree only on the realtime clock.
    base: str
    source: str  # "events" or "sim_truth"
    detail: str = ""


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
    events: list[dict[str, Any]] = field(default_factory=list, repr=False)
    plots: list[str] = field(default_factory=list)

    def markdown(self) -> str:
        return _render(self)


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
        out.append(StageLatency(key, label, int(d.size), float(p[0]), float(p[1]),
                                float(p[2]), float(d.max())))
    return out


def _rising_edges(active: np.ndarray) -> np.ndarray:
    a = np.asarray(active, dtype=bool)
    return np.flatnonzero(a & ~np.concatenate(([False], a[:-1])))


def _short(ev: dict[str, Any]) -> str:
    skip = {"event", "ts_wall", "t_mono_s", "cycle", "t_clock_s", "audit"}
    parts = []
    for k, v in ev.items():
        if k in skip:
            continue
        if isinstance(v, float):
            v = f"{v:.4g}"
        elif isinstance(v, list) and v and isinstance(v[0], float):
            v = "[" + ", ".join(f"{x:.3g}" for x in v) + "]"
        parts.append(f"{k}={v}")
    text = ", ".join(parts)
    return text if len(text) <= 160 else text[:157] + "..."


_EVENT_KEYS = frozenset({"event", "ts_wall", "t_mono_s", "cycle", "t_clock_s"})


def final_audit_counts(events: list[dict[str, Any]]) -> tuple[dict[str, Any] | None, str | None]:
    """The audit's final counters and where they came from: the ``audit_closed`` event (taken
    after the trail's last write), else the ``shutdown`` event's ``audit`` (taken after the
    streams were drained for it), else ``(None, None)``: unknown, the run did not end
    cleanly."""
    closed = [e for e in events if e.get("event") == "audit_closed"]
    if closed:
        return {k: v for k, v in closed[-1].items() if k not in _EVENT_KEYS}, "audit_closed"
    shut = [e for e in events if e.get("event") == "shutdown" and isinstance(e.get("audit"),
                                                                            dict)]
    if shut:
        return dict(shut[-1]["audit"]), "shutdown"
    return None, None


def frames_completeness(audit: dict[str, Any] | None) -> str:
    """One phrase: what frames.bin holds of the frames logged, from the final counters."""
    if audit is None or "frames_seen" not in audit:
        return ("frames.bin's completeness is unknown, run did not end cleanly (no `shutdown` "
                "event; up to audit.trace_flush_s before the end may be missing)")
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
        notes.append(f"audit: writing {target} failed ({len(evs)} failure onset(s); first: "
                     f"{evs[0].get('error')}); what was lost is counted below")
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
                f"write them, {st.get('unwritten_rows', 0)} still unwritten at close)")
    if audit.get("raw_bus_log", True):
        lost = audit.get("frames_lost")
        if lost:
            notes.append(
                f"frames.bin: {lost} of {audit.get('frames_seen')} frames logged are not in it "
                f"({audit.get('frames_dropped', 0)} shed while the writer was behind or the "
                f"disk refused writes, {audit.get('frames_unwritten', 0)} still unwritten at "
                "close)")
        elif lost is None and audit.get("frames_dropped"):
            notes.append(f"frames: {audit['frames_dropped']} frames dropped by the writer")
    n_ev = int(audit.get("events_lost") or 0) + int(audit.get("events_unwritten") or 0)
    if n_ev:
        notes.append(f"events.jsonl: {n_ev} event(s) never written (the disk refused them)")
    n_fd = int(audit.get("flight_dumps_unwritten") or 0) + int(
        audit.get("flight_dumps_failed") or 0)
    if n_fd:
        notes.append(f"flight recorder: {n_fd} dump(s) never written")
    if audit.get("degraded_now"):
        notes.append("audit: still failing at close: " + ", ".join(audit["degraded_now"]))
    if audit.get("writer_errors") and not onsets:
        notes.append(f"audit writer errors: {audit['writer_errors']} "
                     f"(last: {audit.get('last_writer_error')})")
    return notes


def _on_disk_mismatch(rep: Report) -> list[str]:
    """Files shorter or longer than the writer's final count say (edited or truncated since)."""
    audit = rep.audit or {}
    out = []
    trace_written = ((audit.get("streams") or {}).get("trace") or {}).get("written")
    if trace_written is not None and rep.trace is not None and len(rep.trace) != trace_written:
        out.append(f"trace.bin holds {len(rep.trace)} rows but the writer wrote "
                   f"{trace_written}")
    fw = audit.get("frames_written")
    if fw is not None and rep.n_frames is not None and audit.get("raw_bus_log", True) \
            and rep.n_frames != fw:
        out.append(f"frames.bin holds {rep.n_frames} frames but the writer wrote {fw}")
    return out


def build_report(run_dir: str | Path) -> Report:
    """Read a run directory into a :class:`Report`; never raises for missing or torn parts."""
    run_dir = Path(run_dir)
    rep = Report(run_dir=run_dir)
    if not run_dir.is_dir():
        rep.notes.append(f"{run_dir} is not a directory")
        return rep

    events, bad_lines = read_events(run_dir)
    rep.events = events
    if not (run_dir / "events.jsonl").exists():
        rep.notes.append("events.jsonl is missing: no timeline")
    if bad_lines:
        rep.notes.append(f"events.jsonl: {bad_lines} unreadable line(s) (torn by a crash?)")
    kinds = [e.get("event") for e in events]
    if "shutdown" not in kinds:
        rep.notes.append("no `shutdown` event: the run did not end cleanly (killed or crashed);"
                         " up to audit.trace_flush_s before the end may be missing")
    rep.audit, rep.audit_source = final_audit_counts(events)
    rep.notes += audit_loss_notes(events, rep.audit)

    trace = None
    if (run_dir / "trace.dtype.json").exists():
        try:
            trace, meta = read_trace(run_dir)
            rep.trace, rep.trace_meta = trace, meta
            rep.period_s = meta.get("period_s")
            if meta.get("torn_bytes"):
                rep.notes.append(f"trace.bin: torn last record ({meta['torn_bytes']} bytes)"
                                 " dropped")
        except (OSError, ValueError, KeyError) as exc:
            rep.notes.append(f"trace unreadable: {exc!r}")
    else:
        rep.notes.append("trace.dtype.json is missing: no latencies, no residual plot")
    if trace is not None and len(trace):
        rep.n_cycles = len(trace)
        rep.first_cycle, rep.last_cycle = int(trace["cycle"][0]), int(trace["cycle"][-1])
        gaps = int(np.count_nonzero(np.diff(trace["cycle"].astype(np.int64)) != 1))
        if gaps:
            rep.notes.append(f"trace: {gaps} gap(s) in the cycle sequence")
        rep.latencies = stage_latencies(trace)
    elif trace is not None:
        rep.notes.append("trace.bin holds no records")

    if (run_dir / "sim_truth.dtype.json").exists():
        try:
            rep.sim_truth, _ = read_stream(run_dir, "sim_truth")
        except (OSError, ValueError, KeyError) as exc:
            rep.notes.append(f"sim_truth unreadable: {exc!r}")

    if (run_dir / "frames.dtype.json").exists():
        try:
            rep.n_frames = len(read_frames(run_dir))
        except (OSError, ValueError, KeyError) as exc:
            rep.notes.append(f"frames.bin unreadable: {exc!r}")
    rep.notes += _on_disk_mismatch(rep)
    frames_state = frames_completeness(rep.audit)
    blf = blf_status(run_dir / BLF_FILE)
    if not blf["exists"] and rep.n_frames:
        rep.notes.append(
            "frames.blf was not written (the run never closed its trail, or it logged more "
            f"frames than are converted at close); {frames_state}, and `rtdaemon report` "
            "writes frames.recovered.blf from it")
    if blf["exists"] and not blf["finished"] and (rep.n_frames or blf["size_bytes"] > 144):
        fixed = (run_dir / RECOVERED_BLF_FILE).exists()
        rep.notes.append(
            "frames.blf is unfinished (the writer never stopped: header counts unset, last "
            f"container lost); {frames_state}"
            + ("; frames.recovered.blf exists" if fixed else
               "; `rtdaemon.audit.recover_blf(run_dir)` rebuilds a replayable BLF from it"))

    _timeline(rep)
    return rep


def _timeline(rep: Report) -> None:
    trace = rep.trace
    cycles: np.ndarray | None = None
    t_cycles: np.ndarray | None = None
    base = "sync"
    if trace is not None and len(trace):
        cycles = trace["cycle"].astype(np.int64)
        t_cycles, base = cycle_times_s(trace)
    start_mono = next((e["t_mono_s"] for e in rep.events if e.get("event") == "start"),
                      rep.events[0]["t_mono_s"] if rep.events else None)

    def t_of(cycle: int | None, t_mono: float | None) -> tuple[float | None, str]:
        if cycle is not None and cycles is not None and t_cycles is not None:
            i = int(np.searchsorted(cycles, cycle))
            if i < len(cycles) and cycles[i] == cycle:
                return float(t_cycles[i]), base
        if t_mono is not None and start_mono is not None:
            return float(t_mono) - float(start_mono), "mono"
        return None, "-"

    entries = []
    for e in rep.events:
        kind = e.get("event", "?")
        cyc = e.get("cycle")
        detail = "audit counters" if kind == "audit_closed" else _short(e)
        entries.append(TimelineEntry(kind, cyc, *t_of(cyc, e.get("t_mono_s")), "events",
                                     detail))
    sim = rep.sim_truth
    onset_cycles: list[int] = []
    onsets_found: list[TimelineEntry] = []
    sim_fields = (sim.dtype.names or ()) if sim is not None else ()
    if sim is not None and len(sim) and "contact_active" in sim_fields:
        active = sim["contact_active"].reshape(len(sim), -1)
        for j in range(active.shape[1]):
            for i in _rising_edges(active[:, j]):
                cyc = int(sim["cycle"][i]) if "cycle" in sim_fields else None
                onset_cycles.append(cyc if cyc is not None else -1)
                t_sim = float(sim["t_s"][i]) if "t_s" in sim_fields else None
                t_rel, base = t_of(cyc, None)
                if t_rel is None and t_sim is not None:
                    t_rel, base = t_sim - float(sim["t_s"][0]), "sim"
                onsets_found.append(TimelineEntry("contact onset (sim)", cyc, t_rel, base,
                                                  "sim_truth", f"contact {j}"))
    # Events stay in the order the loop emitted them (the one order all clocks agree on);
    # each ground-truth onset goes after the last event of an earlier cycle.
    for onset in sorted(onsets_found, key=lambda x: x.cycle if x.cycle is not None else -1):
        oc = onset.cycle if onset.cycle is not None else -1
        pos = None
        for idx, entry in enumerate(entries):
            if entry.cycle is not None and entry.source == "events":
                if entry.cycle < oc:
                    pos = idx + 1
                elif pos is None:
                    pos = idx
                    break
        if pos is None:
            pos = next((i for i, entry in enumerate(entries)
                        if entry.kind in ("shutdown", "audit_closed")), len(entries))
        entries.insert(pos, onset)
    rep.timeline = entries

    # Detection delay, the number the paper reports: first contact onset -> first collision.
    coll = [e.cycle for e in entries if e.kind == "collision" and e.cycle is not None]
    stop = [e.cycle for e in entries if e.kind == "stop_sent" and e.cycle is not None]
    onsets = [c for c in onset_cycles if c >= 0]
    if onsets and coll:
        d = coll[0] - onsets[0]
        rep.detection["onset_to_collision_cycles"] = d
        if rep.period_s:
            rep.detection["onset_to_collision_ms"] = d * rep.period_s * 1e3
    if coll and stop:
        rep.detection["collision_to_stop_cycles"] = stop[0] - coll[0]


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


def _marks(rep: Report, t0: float | None) -> list[tuple[float, str, str]]:
    out = []
    for e in rep.timeline:
        if e.t_rel_s is None:
            continue
        if e.kind == "contact onset (sim)":
            out.append((e.t_rel_s, "tab:green", "contact onset"))
        elif e.kind == "collision":
            out.append((e.t_rel_s, "tab:red", "collision"))
    return out


def plot_residuals(rep: Report, path: Path) -> bool:
    trace = rep.trace
    if trace is None or not len(trace) or "residual_nm" not in (trace.dtype.names or ()):
        return False
    from matplotlib.figure import Figure

    res = trace["residual_nm"].reshape(len(trace), -1)
    n = res.shape[1]
    shadow = trace["shadow_residual_nm"].reshape(len(trace), -1) \
        if "shadow_residual_nm" in (trace.dtype.names or ()) else None
    names = rep.trace_meta.get("joint_names") or [f"j{i + 1}" for i in range(n)]
    thr = rep.trace_meta.get("thresholds_nm") or []
    t, _ = cycle_times_s(trace)
    fig = Figure(figsize=(10, 1.6 * n + 1), layout="constrained")
    axes = fig.subplots(n, 1, sharex=True, squeeze=False)[:, 0]
    marks = _marks(rep, None)
    for j, ax in enumerate(axes):
        if shadow is not None and np.isfinite(shadow[:, j]).any():
            ax.plot(*_envelope(t, shadow[:, j]), lw=0.6, color="0.6", label="shadow")
        ax.plot(*_envelope(t, res[:, j]), lw=0.8, color="tab:blue", label="residual")
        if j < len(thr):
            for s in (1, -1):
                ax.axhline(s * thr[j], color="k", ls="--", lw=0.7)
        for x, color, label in marks:
            ax.axvline(x, color=color, lw=0.9, label=label)
        ax.set_ylabel(f"{names[j] if j < len(names) else j} [Nm]")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    axes[0].legend(uniq.values(), uniq.keys(), loc="upper right", fontsize="small", ncol=4)
    axes[-1].set_xlabel("t from the first traced cycle [s]")
    fig.suptitle("residuals vs +/- threshold")
    fig.savefig(path, dpi=90)
    return True


def plot_contact_force(rep: Report, path: Path) -> bool:
    sim = rep.sim_truth
    if sim is None or not len(sim) or "contact_force_n" not in (sim.dtype.names or ()):
        return False
    from matplotlib.figure import Figure

    f = sim["contact_force_n"].reshape(len(sim), -1)
    if "cycle" in (sim.dtype.names or ()) and rep.trace is not None and len(rep.trace):
        # Same time base as the residual plot: cycle -> traced SYNC time when possible.
        t = (sim["cycle"].astype(np.float64) - rep.trace["cycle"][0]) * (rep.period_s or 0.0)
    else:
        t = sim["t_s"] - sim["t_s"][0]
    fig = Figure(figsize=(10, 3.5), layout="constrained")
    ax = fig.subplots()
    for j in range(f.shape[1]):
        ax.plot(*_envelope(t, f[:, j]), lw=0.9, label=f"contact {j}")
    for x, color, label in _marks(rep, None):
        ax.axvline(x, color=color, lw=0.9, label=label)
    handles, labels = ax.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    ax.legend(uniq.values(), uniq.keys(), fontsize="small")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("contact force [N]")
    fig.savefig(path, dpi=90)
    return True


# ---------------------------------------------------------------------- rendering


def _fmt(x: float | None, spec: str = ".1f") -> str:
    return "-" if x is None or not np.isfinite(x) else format(x, spec)


def _render(rep: Report) -> str:
    lines = [f"# rtdaemon run report: {rep.run_dir.name}", ""]
    start = next((e for e in rep.events if e.get("event") == "start"), None)
    if start:
        lines.append(f"- started {start.get('ts_wall')}; " + _short(start))
    if rep.n_cycles:
        lines.append(f"- trace: {rep.n_cycles} cycles ({rep.first_cycle}..{rep.last_cycle})"
                     + (f", period {rep.period_s * 1e3:g} ms" if rep.period_s else ""))
    if rep.n_frames is not None:
        lines.append(f"- frames logged: {rep.n_frames}")
    if rep.audit is None:
        lines.append("- audit completeness: unknown, run did not end cleanly")
    elif rep.audit.get("complete") is not None:
        lines.append("- audit completeness: " + (
            "complete (nothing handed to the trail is missing)" if rep.audit["complete"]
            else "INCOMPLETE (see below)") + f", from the `{rep.audit_source}` event")
    lines.append("")
    if rep.notes:
        lines += ["## What is missing or suspect", ""] + [f"- {n}" for n in rep.notes] + [""]
    lines += ["## Latency per stage (µs)", ""]
    if rep.latencies:
        lines += ["| stage | n | p50 | p99 | p99.9 | max |", "|---|---:|---:|---:|---:|---:|"]
        for s in rep.latencies:
            lines.append(f"| {s.label} | {s.n} | {_fmt(s.p50_us)} | {_fmt(s.p99_us)} | "
                         f"{_fmt(s.p999_us)} | {_fmt(s.max_us)} |")
    else:
        lines.append("no trace records")
    if rep.trace_meta.get("clock") == "lockstep":
        lines += ["", "Lockstep run: the simulated drives answer inside the cycle, so *SYNC sent "
                  "-> last frame in* holds the simulator's work (the plant's integration), not a "
                  "bus latency; the daemon's own work is in the last two rows. Realtime figures "
                  "come from `rtdaemon run` and the realtime benchmark."]
    lines += ["", "## Detection timeline", ""]
    if rep.timeline:
        lines += ["| t [s] | base | cycle | what | detail |", "|---:|---|---:|---|---|"]
        for e in rep.timeline:
            cyc = "-" if e.cycle is None else str(e.cycle)
            lines.append(f"| {_fmt(e.t_rel_s, '.4f')} | {e.base} | {cyc} | {e.kind} | "
                         f"{e.detail.replace('|', '/')} |")
        lines += ["", "t: `clock` = the cycle's time on the daemon's clock from the first traced "
                  "cycle (simulated in lockstep); `sync` = wall-clock SYNC stamp from the first "
                  "traced SYNC (older traces); `mono` = monotonic time since `start`; `sim` = "
                  "simulated."]
    else:
        lines.append("no events")
    if rep.detection:
        lines += [""] + [f"- {k}: {_fmt(v, '.3g') if isinstance(v, float) else v}"
                         for k, v in rep.detection.items()]
    if rep.plots:
        lines += ["", "## Plots", ""] + [f"![{p}]({p})" for p in rep.plots]
    return "\n".join(lines) + "\n"


def write_report(run_dir: str | Path) -> str:
    """Write ``report.md`` and the PNGs into ``run_dir``; return the markdown."""
    rep = build_report(run_dir)
    run_dir = Path(run_dir)
    if run_dir.is_dir():
        for name, fn in (("residuals.png", plot_residuals),
                         ("contact_force.png", plot_contact_force)):
            try:
                if fn(rep, run_dir / name):
                    rep.plots.append(name)
            except Exception as exc:  # noqa: BLE001 - a plot must never cost the report
                rep.notes.append(f"{name} not drawn: {exc!r}")
        blf = blf_status(run_dir / BLF_FILE)
        if rep.n_frames and (not blf["exists"] or not blf["finished"]) \
                and not (run_dir / RECOVERED_BLF_FILE).exists():
            try:
                recover_blf(run_dir)
                rep.notes.append("frames.recovered.blf written from frames.bin (replayable with "
                                 "`python -m can.player`)")
            except Exception as exc:  # noqa: BLE001
                rep.notes.append(f"frames.recovered.blf not written: {exc!r}")
    text = rep.markdown()
    if run_dir.is_dir():
        (run_dir / "report.md").write_text(text, encoding="utf-8")
    return text
