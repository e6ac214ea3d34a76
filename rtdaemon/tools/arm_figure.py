"""A picture of the arm at the trip with the estimated contact point and force: SVG by hand.

Two views of the same instant, side (x-z) and top (x-y), world frame: the arm as a polyline
through its joint origins and the flange (Pinocchio's forward kinematics of the recorded q),
the estimated contact point (a red dot) with the force acting on the robot drawn as an arrow
ending at it (its length proportional to the force), and, when the run has ground truth, the
true point and force in grey for comparison. No plotting library: the report needs nothing but
the standard library and the model to draw it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import pinocchio as pin

__all__ = ["arm_chain_m", "arm_svg"]

#: an arrow for the largest force drawn is this long (m, in the picture's world units)
ARROW_M = 0.25
PANEL_PX = 320
MARGIN_M = 0.15
PANEL_Y0 = 30


def arm_chain_m(model: pin.Model, q: Sequence[float]) -> np.ndarray:
    """World positions of the base, every joint origin and the last frame (the flange)."""
    data = model.createData()
    pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
    pts = [np.zeros(3)] + [np.asarray(data.oMi[j].translation) for j in range(1, model.njoints)]
    pts.append(np.asarray(data.oMf[len(model.frames) - 1].translation))
    return np.array(pts)


def _arrow(
    p: np.ndarray, f: np.ndarray, scale: float, axes: tuple[int, int]
) -> tuple[float, float, float, float]:
    """Start and end (world units, 2-D) of a force arrow ending at p."""
    a, b = axes
    tail = p - f * scale
    return float(tail[a]), float(tail[b]), float(p[a]), float(p[b])


def arm_svg(
    chain_m: np.ndarray,
    point_m: Sequence[float] | None,
    force_n: Sequence[float] | None,
    *,
    truth_point_m: Sequence[float] | None = None,
    truth_force_n: Sequence[float] | None = None,
    title: str = "",
) -> str:
    """The SVG text (module docstring)."""
    chain = np.asarray(chain_m, dtype=float)
    p = None if point_m is None else np.asarray(point_m, dtype=float)
    f = None if force_n is None else np.asarray(force_n, dtype=float)
    tp = None if truth_point_m is None else np.asarray(truth_point_m, dtype=float)
    tf = None if truth_force_n is None else np.asarray(truth_force_n, dtype=float)
    mags = [float(np.linalg.norm(x)) for x in (f, tf) if x is not None and np.all(np.isfinite(x))]
    scale = ARROW_M / max(mags) if mags and max(mags) > 0 else 0.0
    pts = [chain]
    for point, force in ((p, f), (tp, tf)):
        if point is not None and np.all(np.isfinite(point)):
            pts.append(point[None, :])
            if force is not None and np.all(np.isfinite(force)):
                pts.append((point - force * scale)[None, :])
    allp = np.vstack(pts)
    lo = allp.min(axis=0) - MARGIN_M
    hi = allp.max(axis=0) + MARGIN_M
    out = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{2 * PANEL_PX + 30}" '
        f'height="{PANEL_PX + 60}" font-family="sans-serif" font-size="11">',
        '<defs><marker id="ah" markerWidth="8" markerHeight="8" refX="7" refY="4" '
        'orient="auto"><path d="M0,0 L8,4 L0,8 z" fill="#c00"/></marker>'
        '<marker id="ahg" markerWidth="8" markerHeight="8" refX="7" refY="4" '
        'orient="auto"><path d="M0,0 L8,4 L0,8 z" fill="#888"/></marker></defs>',
        f'<text x="10" y="16" font-size="13">{_esc(title)}</text>',
    ]
    for panel, (axes, name) in enumerate(
        (((0, 2), "side view (x right, z up)"), ((0, 1), "top view (x right, y up)"))
    ):
        a, b = axes
        span = max(hi[a] - lo[a], hi[b] - lo[b], 1e-6)
        ox = 10 + panel * (PANEL_PX + 10)
        oy = PANEL_Y0

        def xy(
            u: float, v: float, *, a: int = a, b: int = b, ox: int = ox, span: float = span
        ) -> tuple[float, float]:
            x = ox + (u - lo[a]) / span * PANEL_PX
            y = PANEL_Y0 + PANEL_PX - (v - lo[b]) / span * PANEL_PX
            return x, y

        out.append(
            f'<rect x="{ox}" y="{oy}" width="{PANEL_PX}" height="{PANEL_PX}" fill="none" '
            'stroke="#ccc"/>'
        )
        out.append(f'<text x="{ox + 4}" y="{oy + PANEL_PX + 14}">{name}</text>')
        line = " ".join(f"{x:.1f},{y:.1f}" for x, y in (xy(c[a], c[b]) for c in chain))
        out.append(
            f'<polyline points="{line}" fill="none" stroke="#246" stroke-width="4" '
            'stroke-linejoin="round"/>'
        )
        for c in chain:
            x, y = xy(c[a], c[b])
            out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="3" fill="#246"/>')
        for point, force, colour, marker in ((tp, tf, "#888", "ahg"), (p, f, "#c00", "ah")):
            if point is None or not np.all(np.isfinite(point)):
                continue
            x, y = xy(point[a], point[b])
            out.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="4" fill="{colour}"/>')
            if force is not None and np.all(np.isfinite(force)) and scale > 0:
                x0, y0, x1, y1 = _arrow(point, force, scale, axes)
                (sx, sy), (ex, ey) = xy(x0, y0), xy(x1, y1)
                if math.hypot(ex - sx, ey - sy) > 2:
                    out.append(
                        f'<line x1="{sx:.1f}" y1="{sy:.1f}" x2="{ex:.1f}" y2="{ey:.1f}" '
                        f'stroke="{colour}" stroke-width="2" marker-end="url(#{marker})"/>'
                    )
                out.append(
                    f'<text x="{sx + 4:.1f}" y="{sy - 4:.1f}" fill="{colour}">'
                    f"{float(np.linalg.norm(force)):.0f} N</text>"
                )
    legend = "red: the daemon's estimate (point, force on the robot)"
    if tp is not None:
        legend += "; grey: the simulator's truth"
    out.append(f'<text x="10" y="{PANEL_PX + 56}">{_esc(legend)}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _esc(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
