"""The report's identification section: what the daemon said after each collision trip.

From the run's events: ``identified`` (link, eq. 31 over the window, point, force, line of
action, confidence, what the joints cannot tell), ``contact_kind`` (kind, the rule and features,
the body region and its limits, the reaction asked) and, in a simulated run, ``contact_truth``
(the simulator's point, force, link and kind at the same instant). Every estimated peak above
its region's limit is marked **EXCEEDED**. :func:`draw` writes, per trip, an SVG of the arm at
the estimate's instant (``identified_<cycle>.svg``, :mod:`rtdaemon.tools.arm_figure`) with the
point and the force arrow, when the run's config (the start event's path) can still be read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["draw", "lines"]


def _of(events: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [e for e in events if e.get("event") == kind]


def _after(events: list[dict[str, Any]], ident: dict[str, Any], kind: str) -> dict | None:
    trip = ident.get("trip_cycle")
    return next((e for e in _of(events, kind) if e.get("trip_cycle") == trip), None)


def _truth_for(events: list[dict[str, Any]], ident: dict[str, Any]) -> dict | None:
    at = ident.get("at_s")
    return next(
        (e for e in _of(events, "contact_truth") if at is not None and abs(e["at_s"] - at) < 1e-6),
        None,
    )


def _vec(v: Any) -> str:
    return "—" if not v else "[" + ", ".join(f"{float(x):.3f}" for x in v) + "]"


def _region(r: dict[str, Any] | None) -> str:
    if not r:
        return "no body region configured for this link (identification.body_regions)"
    mark = "**EXCEEDED**" if r.get("exceeded") else "within"
    return (
        f"{r['region']}: transient {r['transient_limit_n']:.0f} N, quasi-static "
        f"{r['quasi_static_limit_n']:.0f} N; estimated peak {r['peak_n']:.0f} N against the "
        f"{r['limit_kind'].replace('_', '-')} limit {r['limit_applied_n']:.0f} N "
        f"(x{r['ratio']}): {mark}"
    )


def lines(events: list[dict[str, Any]], svgs: dict[int, str]) -> list[str]:
    """Markdown of the section (empty when no trip was identified)."""
    idents = _of(events, "identified")
    if not idents:
        return []
    out = ["## Identification", ""]
    exceed = 0
    for ident in idents:
        kind = _after(events, ident, "contact_kind")
        truth = _truth_for(events, ident)
        cyc = ident.get("trip_cycle")
        out += [
            f"### After the trip at cycle {cyc}",
            "",
            "| | daemon | simulator (truth) |",
            "|---|---|---|",
        ]
        t = truth or {}
        out.append(
            f"| at | t = {ident['at_s']:.4f} s (window {ident['window_s']} s) | "
            + (f"t = {t['at_s']:.4f} s |" if truth else "— |")
        )
        out.append(
            f"| link | {ident['link']} (eq. 31 over the window: {ident['link_eq31']}, active "
            f"joints {ident['joints_active']}) | {t.get('link', '—')} |"
        )
        out.append(f"| point (world, m) | {_vec(ident['point_m'])} | {_vec(t.get('point_m'))} |")
        out.append(
            f"| force on the robot (world, N) | {_vec(ident['force_n'])}, "
            f"{ident['force_magnitude_n']:.1f} N (as well explained: "
            f"{ident['force_magnitude_range_n'][0]:.0f}..{ident['force_magnitude_range_n'][1]:.0f}"
            f" N) | {_vec(t.get('force_n'))} |"
        )
        out.append(
            f"| confidence | {ident['confidence']} (misfit {ident['misfit']}, points up to "
            f"{ident['ambiguity_m']} m apart fit as well; force identifiable: "
            f"{ident['force_identifiable']}) | |"
        )
        if ident.get("note"):
            out.append(f"| what the joints cannot tell | {ident['note']} | |")
        if kind:
            feats = ", ".join(f"{k} {v}" for k, v in kind["features"].items())
            out.append(
                f"| kind | {kind['contact_kind']}: {kind['rule']} | {t.get('contact_kind', '—')} |"
            )
            out.append(f"| features | {feats} | |")
            region = kind.get("body_region")
            if region and region.get("exceeded"):
                exceed += 1
            out.append(f"| body region | {_region(region)} | |")
            r = kind.get("reaction") or {}
            out.append(
                f"| reaction asked | stop category {r.get('stop_category')}, release "
                f"{r.get('release')}"
                + (
                    f" ({r['back_off_m']} m over {r['release_time_s']} s)"
                    if r.get("back_off_m")
                    else ""
                )
                + f"; STOP reaction byte 0x{int(r.get('reaction_byte', 0)):02X} |  |"
            )
        else:
            out.append("| kind | not decided (the run ended first) | |")
        out.append("")
        if cyc in svgs:
            out += [f"![the arm at the estimate, cycle {cyc}]({svgs[cyc]})", ""]
    out.insert(
        2,
        f"Body-region limits exceeded by an estimated peak: {exceed} "
        f"of {len(idents)} identified contact(s). The daemon estimates these forces "
        "from its joint residuals; it is not a certified power-and-force limiter.",
    )
    out.insert(3, "")
    return out


def draw(events: list[dict[str, Any]], trace: np.ndarray | None, run_dir: Path) -> dict[int, str]:
    """``identified_<cycle>.svg`` per identified trip; {trip cycle: file name}."""
    idents = _of(events, "identified")
    start = next((e for e in events if e.get("event") == "start"), None)
    if not idents or start is None or trace is None or "q_rad" not in (trace.dtype.names or ()):
        return {}
    path = start.get("config_path")
    if not path or not Path(path).exists():
        return {}
    from rtdaemon.config import load_config
    from rtdaemon.core.dynamics import model_from_config
    from rtdaemon.tools.arm_figure import arm_chain_m, arm_svg

    model = model_from_config(load_config(path))
    out: dict[int, str] = {}
    period = start.get("period_s") or None
    for ident in idents:
        cyc = ident.get("sample_cycle")
        rows = trace[trace["cycle"] == cyc] if cyc is not None else trace[:0]
        if not len(rows):
            continue
        q = rows["q_rad"][0]
        truth = _truth_for(events, ident)
        name = f"identified_{ident.get('trip_cycle')}.svg"
        svg = arm_svg(
            arm_chain_m(model, q),
            ident["point_m"],
            ident["force_n"],
            truth_point_m=truth["point_m"] if truth else None,
            truth_force_n=truth["force_n"] if truth else None,
            title=f"after the trip at cycle {ident.get('trip_cycle')}: link {ident['link']}, "
            f"{ident['force_magnitude_n']:.0f} N" + (f" (period {period} s)" if period else ""),
        )
        (run_dir / name).write_text(svg, encoding="utf-8")
        out[int(ident.get("trip_cycle") or 0)] = name
    return out
