"""The daemon against the simulated arm, in one process, on ``virtual``, in lockstep.

The daemon (:class:`rtdaemon.cycle.loop.CycleLoop`) and the simulated drives
(:class:`sim_bus.node.SimNode`), wired by :class:`rtdaemon.tools.rig.Rig`, each open their own
python-can ``virtual`` bus on a private channel and talk only through frames; the lockstep
clock lets the node answer each SYNC before the daemon collects. Detection delays are therefore
exact, in simulated time, measured through the real bus objects and the real codecs.

What one scenario yields (the ``simulate`` / ``demo`` JSON entry): ground truth from the node
(contact onset, peak force, how long the force lasted, the link eq. 31 should name) beside the
daemon's verdict (detection cycle and time, joints over threshold, named link, the cycle its
STOP went out).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from drivers import StopReason
from rtdaemon.audit import read_trace, sim_truth_dtype  # read_trace: every segment of the run
from rtdaemon.config import SHIPPED_CONFIG_DIR, Config, ConfigError, replace
from rtdaemon.cycle.loop import CycleLoop
from rtdaemon.tools.report import write_report
from rtdaemon.tools.rig import Rig
from sim_bus.scenario import Scenario, load_scenario

__all__ = [
    "DEMO_SCENARIOS",
    "SHIPPED_SCENARIOS_ROBOT",
    "simulate",
    "scenario_path",
    "check_expectations",
]

SCENARIO_DIR = SHIPPED_CONFIG_DIR / "scenarios"
DEMO_SCENARIOS = ("free_motion", "impact_fast", "impact_outstretched", "clamp")
#: The robot the shipped scenarios are written for (its link names, postures and contact
#: points); ``rtdaemon demo`` on any other robot runs :mod:`sim_bus.generated`'s set.
SHIPPED_SCENARIOS_ROBOT = "dcra7"
#: cycles between two progress calls of :func:`simulate` (a few per second of wall time)
PROGRESS_CYCLES = 100


def scenario_path(name_or_path: str) -> Path:
    """A scenario by file path, or by name under the shipped ``config/scenarios``.

    :raises ConfigError: a name that is not shipped; the message lists the shipped names.
    """
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    path = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not path.exists():
        known = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.yaml")))
        raise ConfigError(
            str(SCENARIO_DIR),
            "scenario",
            f"unknown scenario {name_or_path!r}; "
            f"the shipped ones: {known} (or give a path to a .yaml file)",
        )
    return path


def simulate(
    cfg: Config,
    scenario: Scenario | str | Path,
    *,
    audit_parent: str | Path = "runs",
    report: bool = True,
    progress: Callable[[int, int], None] | None = None,
) -> dict[str, Any]:
    """Run one scenario; returns its JSON entry (plus ``run_dir`` and ``_truth``).

    ``progress(cycles done, cycles)`` is called every :data:`PROGRESS_CYCLES` cycles (a
    terminal's progress line: :class:`rtdaemon.tools.progress.Progress`).
    """
    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario_path(str(scenario)), cfg)
    if cfg.cycle.clock != "lockstep":
        cfg = replace(cfg, cycle=dataclasses.replace(cfg.cycle, clock="lockstep"))
    rig = Rig(cfg, scenario=scenario, audit_parent=audit_parent, lossless=True)
    loop, node, trail = rig.loop, rig.node, rig.trail
    assert trail is not None  # the rig keeps an audit trail unless told audit=False
    n_cycles = int(round(scenario.duration_s / cfg.cycle.period_s))
    with rig:
        rig.start()
        trail.event(
            "scenario",
            name=scenario.name,
            description=scenario.description,
            duration_s=scenario.duration_s,
            obey_stop=scenario.obey_stop,
            source=str(scenario.source_path),
        )
        done = 0
        while done < n_cycles and not loop.supervisor.done:
            step = min(PROGRESS_CYCLES, n_cycles - done)
            rig.run(step)
            done += step
            if progress is not None:
                progress(done, n_cycles)
        node.service()  # the last cycle's STOP reaches the drives too
        truth = node.truth_summary()
        arrays = node.truth_arrays()
        _write_truth(trail, cfg, arrays)
        for i, ep in enumerate(truth.get("episodes", [])):
            # onset_s is a sampled plant time: the SYNC of that cycle first sees the contact
            trail.event(
                "contact",
                cycle=int(round(ep["onset_s"] / cfg.cycle.period_s)),
                episode=i,
                **{k: v for k, v in ep.items() if k != "peak_tau_ext_nm"},
            )
        ident = identification_entry(cfg, loop, truth, arrays)
        if ident["truth"] is not None:
            # the simulator's truth at the estimate's instant, for the report's picture
            t = dict(ident["truth"])
            t["contact_kind"] = t.pop("kind")
            trail.event("contact_truth", cycle=int(round(t["at_s"] / cfg.cycle.period_s)) + 1, **t)
    entry = _entry(scenario, cfg, loop, truth, trail.run_dir)
    entry["force_at_detection_n"] = None
    if entry["detected_cycle"] is not None and len(arrays["t_s"]):
        # the state the detecting cycle's SYNC sampled is truth index cycle - 1
        k = min(max(entry["detected_cycle"] - 1, 0), len(arrays["t_s"]) - 1)
        forces = arrays["contact_force_n"].reshape(len(arrays["t_s"]), -1)
        entry["force_at_detection_n"] = float(forces[k].max()) if forces.shape[1] else 0.0
    entry.update(ident)
    entry["run_dir"] = str(trail.run_dir)
    entry["_truth"] = truth
    entry["_arrays"] = arrays
    if scenario.name == "cushion":
        entry["cushion"] = cushion_errors(trail.run_dir, arrays, truth, cfg)
    entry["expect"] = check_expectations(entry, scenario)
    if report:
        write_report(trail.run_dir)
    return entry


def _write_truth(trail: Any, cfg: Config, arrays: dict[str, np.ndarray]) -> None:
    n_contacts = max(
        1, arrays["contact_force_n"].shape[1] if arrays["contact_force_n"].ndim > 1 else 1
    )
    stream = trail.open_stream(
        "sim_truth",
        sim_truth_dtype(cfg.n_joints, n_contacts),
        period_s=cfg.cycle.period_s,
        meta={"contact_names": list(arrays.get("contact_names", []))},
        capacity_rows=len(arrays["t_s"]) + 16,
    )
    forces = arrays["contact_force_n"].reshape(len(arrays["t_s"]), -1)
    active = arrays["contact_active"].reshape(len(arrays["t_s"]), -1)
    for k, t in enumerate(arrays["t_s"]):
        rec = stream.next_record()
        # truth index k is the plant state at (k+1) T: what the SYNC of cycle k+1 samples
        rec.cycle[0] = k + 1
        rec.t_s[0] = t
        if forces.shape[1]:
            rec.contact_force_n[:] = forces[k]
            rec.contact_active[:] = active[k]
        else:
            rec.contact_force_n[:] = 0.0
            rec.contact_active[:] = 0
        rec.brake_applied[0] = arrays["brake"][k]
        rec.tau_ext_nm[:] = arrays["tau_ext_nm"][k]
        rec.link_friction_nm[:] = arrays["link_friction_nm"][k]
        rec.payload_mass_kg[0] = arrays["payload_mass_kg"][k]
        rec.frames_lost[0] = arrays["frames_lost"][k]
        stream.commit()


def _entry(
    scenario: Scenario, cfg: Config, loop: CycleLoop, truth: dict, run_dir: Path
) -> dict[str, Any]:
    period = cfg.cycle.period_s
    trip = next((t for t in loop.trips if t.reason is StopReason.COLLISION), None)
    onset = truth.get("contact_onset_s")
    entry: dict[str, Any] = {
        "name": scenario.name,
        "contact_onset_s": onset,
        "detected_s": None,
        "detection_delay_ms": None,
        "detected_cycle": None,
        "joints": [],
        "link": None,
        "stop_sent_s": None,
        "stop_cycle_lag": None,
        "peak_force_n": float(truth.get("peak_force_n") or 0.0),
        "force_duration_ms": float(truth.get("force_duration_ms") or 0.0),
        "truth_link": truth.get("truth_link"),
        "faults": [t.fault.name for t in loop.trips if t.reason is not StopReason.COLLISION],
    }
    if trip is not None:
        entry["detected_s"] = trip.cycle * period
        entry["detected_cycle"] = trip.cycle
        entry["joints"] = list(trip.fields.get("joints", []))
        entry["link"] = trip.fields.get("link")
        if onset is not None:
            entry["detection_delay_ms"] = (trip.cycle * period - onset) * 1e3
        trace, _ = read_trace(run_dir)
        stopped = trace[np.isfinite(trace["t_stop_sent_s"])]
        if len(stopped):
            first = int(stopped["cycle"][0])
            entry["stop_sent_s"] = first * period
            entry["stop_cycle_lag"] = first - trip.cycle
    return entry


def identification_entry(
    cfg: Config, loop: CycleLoop, truth: dict, arrays: dict[str, np.ndarray]
) -> dict[str, Any]:
    """The daemon's ``identification`` (its ``identified`` and ``contact_kind`` events) and the
    simulator's ``truth`` at the same ``at_s`` (link, point, force vector, kind), the peak
    contact force before and after the release, and when the force fell under the body
    region's quasi-static limit after the stop."""
    out: dict[str, Any] = {"identification": None, "truth": None, "reaction": None}
    ident = loop.follow_up.identified
    kind = loop.follow_up.kind
    if ident is None:
        return out
    period = cfg.cycle.period_s
    at_s = float(ident["at_s"])
    out["identification"] = {
        "link": ident["link"],
        "link_eq31": ident["link_eq31"],
        "point_m": ident["point_m"],
        "force_n": ident["force_n"],
        "kind": None if kind is None else kind["contact_kind"],
        "at_s": at_s,
        "confidence": ident["confidence"],
        "ambiguity_m": ident["ambiguity_m"],
        "force_magnitude_range_n": ident["force_magnitude_range_n"],
        "force_identifiable": ident["force_identifiable"],
        "kind_rule": None if kind is None else kind["rule"],
        "body_region": None if kind is None else kind["body_region"],
    }
    t = arrays["t_s"]
    forces = arrays["contact_force_n"].reshape(len(t), -1)
    if not len(t) or not forces.shape[1]:
        return out
    # the daemon's cycle c sampled truth index c - 1 (the plant state at c T)
    k = min(max(int(round(at_s / period)) - 1, 0), len(t) - 1)
    which = int(np.argmax(forces[k])) if forces[k].max() > 0 else int(np.argmax(forces.max(axis=0)))
    out["truth"] = {
        "link": int(arrays["contact_link"][which]),
        "point_m": [round(float(x), 4) for x in arrays["contact_point_m"][k, which]],
        "force_n": [round(float(x), 2) for x in arrays["contact_force_vec_n"][k, which]],
        "kind": str(arrays["contact_kind"][which]),
        "at_s": float(t[k]),
        "contact": str(arrays["contact_names"][which]),
    }
    total = forces.max(axis=1)
    stop_s = truth.get("stop_received_s")
    rel_s = truth.get("release_started_s")
    limit = None
    if kind is not None and kind.get("body_region"):
        limit = kind["body_region"]["quasi_static_limit_n"]
    reaction: dict[str, Any] = {
        "stop_category": truth.get("stop_category"),
        "release": truth.get("release_mode"),
        "release_started_s": rel_s,
        "peak_force_n": float(total.max()),
        "peak_force_before_release_n": float(total[t < rel_s].max()) if rel_s else None,
        "peak_force_after_release_n": float(total[t >= rel_s].max()) if rel_s else None,
        "force_at_end_n": float(total[-1]),
        "quasi_static_limit_n": limit,
        "below_limit_after_stop_s": None,
    }
    if stop_s is not None and limit is not None:
        over = np.flatnonzero((t >= stop_s) & (total > limit))
        after = t >= stop_s
        if not over.size:
            reaction["below_limit_after_stop_s"] = 0.0
        elif over[-1] + 1 < len(t) and after.any():
            reaction["below_limit_after_stop_s"] = float(t[over[-1] + 1] - stop_s)
    out["reaction"] = reaction
    return out


def check_expectations(entry: dict[str, Any], scenario: Scenario) -> dict[str, Any]:
    """Did the daemon do what the scenario expects? Each check named, all must hold."""
    exp = scenario.expect
    checks: dict[str, bool] = {}
    detected = entry["detected_cycle"] is not None
    checks["detected" if exp.detect else "no_alarm"] = detected == exp.detect
    checks["no_fault_trip"] = not entry["faults"]
    if exp.detect and detected:
        # the detection is of the contact only if the contact happened and came first: an
        # alarm before it (or without one) is a false alarm the other checks would let pass
        delay = entry["detection_delay_ms"]
        checks["after_contact"] = delay is not None and delay >= -1e-6
        if exp.link is not None:
            checks["link"] = entry["link"] == exp.link
        checks["stop_same_cycle"] = entry["stop_cycle_lag"] == 0
        if exp.max_delay_ms is not None and entry["detection_delay_ms"] is not None:
            checks["delay"] = entry["detection_delay_ms"] <= exp.max_delay_ms
    return {"ok": all(checks.values()), "checks": checks}


def cushion_errors(
    run_dir: Path, arrays: dict[str, np.ndarray], truth: dict, cfg: Config
) -> dict[str, Any]:
    """The paper's Fig. 6/7 comparison: RMS error of GM and MESO on J1 around each impact.

    The paper, without ground truth, takes the measured joint torque as the reference in the
    cruise phase (inertia trivial there). Here the true external torque is known, so both are
    given: against the true tau_ext and, as the paper does, against the measured torque minus
    its pre-impact level.
    """
    trace, meta = read_trace(run_dir)
    period = cfg.cycle.period_s
    out: dict[str, Any] = {"episodes": []}
    shadow = meta.get("shadow_observer") or "shadow"
    primary = meta.get("observer") or "primary"
    tau_ext = arrays["tau_ext_nm"][:, 0]
    for ep in truth.get("episodes", []):
        k0 = int(round(ep["onset_s"] / period))
        k1 = k0 + int(round(max(ep["force_duration_ms"], 50.0) / 1e3 / period)) + int(0.1 / period)
        k1 = min(k1, len(trace), len(tau_ext))
        if k1 <= k0:
            continue
        rows = trace[(trace["cycle"] >= k0) & (trace["cycle"] < k1)]
        ks = rows["cycle"].astype(int)
        ref = tau_ext[ks]
        measured = rows["torque_nm"][:, 0] - trace["torque_nm"][max(k0 - 5, 0), 0]
        item = {"onset_s": ep["onset_s"], "window_s": [k0 * period, k1 * period]}
        for name, col in ((primary, "residual_nm"), (shadow, "shadow_residual_nm")):
            r = rows[col][:, 0]
            item[f"rms_vs_true_{name}"] = float(np.sqrt(np.mean((r - ref) ** 2)))
            item[f"rms_vs_measured_{name}"] = float(np.sqrt(np.mean((r - measured) ** 2)))
        out["episodes"].append(item)
    return out
