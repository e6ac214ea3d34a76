"""Which kind of contact: impact (transient), clamp (quasi-static, against a constraint), push
(a person guiding the arm), from the force profile at the identified point and the arm's state.

The paper's observation (Sec. 6): a dynamic impact shows a short residual peak, quasi-static
squeezing a residual that rises with the arm's motion into the constraint and stays. After the
stop the arm no longer moves, so the question is put to the force itself:

* **persistence**: the force at the end of the observation over its peak. A body that was hit
  recoils and leaves the contact: the force decays within tens of ms to a few % of its peak
  (ISO/TS 15066's transient contact; 5-9 % in ``benchmarks/identification.py``'s impacts); a
  trapped body stays compressed while the arm holds. A rigid support hit at speed shows both:
  an impact peak, then the clamp the arm holds (measured 22-47 % of that peak, and 70-90 % at
  0.2 m/s), so the default ``persist_ratio`` is 0.2, between the two.
* **arm at rest**: persistence only means something once the arm stands
  (``arm_speed_end_rad_s`` under ``rest_speed_rad_s``), else the force may just not have had
  time to fall.
* **point velocity along the force** before the trip: a clamp and an impact are the arm
  driving its point *into* the body (``point_speed_along_force_m_s < 0``: the point moves
  against the force it receives); a person pushing moves the point along the force, or holds it.
* **rise rate** of the force up to the trip: a person's push builds slowly (hundreds of N/s);
  an impact or a clamp at working speed in ms.

Rules (thresholds in ``identification.kind``, defaults below):

1. persistent and at rest: *push* when the point was not driven into the force and the rise
   was slow, else *clamp*;
2. not persistent with the arm at rest: *impact*;
3. the arm still moving at the observation's end (``kind_window_max_s``), the force persisting
   or not: *clamp* (the safe reading: a release follows). A force that fell while the arm has
   not come to rest is an arm bouncing on what it hit, not a body's recoil: in
   ``benchmarks/identification.py`` every such case was a rigid support hit at 1-1.5 m/s (5 of
   94 contacts, none of the soft bodies), the arm off it at that instant and, in 4 of the 5,
   back on it within 0.15 s, pressing into the position it braked to.

The decision is stated with every feature and the rule that decided it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["KIND_NAMES", "KindFeatures", "KindRules", "KindVerdict", "classify", "features"]

KIND_NAMES = ("impact", "clamp", "push")


@dataclass(frozen=True)
class KindRules:
    """Thresholds of :func:`classify` (``identification.kind`` in the config)."""

    persist_ratio: float = 0.2
    rest_speed_rad_s: float = 0.05
    push_rise_max_n_s: float = 1000.0
    push_point_speed_min_m_s: float = -0.02


@dataclass(frozen=True)
class KindFeatures:
    peak_force_n: float
    end_force_n: float
    persist_ratio: float
    rise_rate_n_s: float
    duration_s: float
    arm_speed_end_rad_s: float
    point_speed_along_force_m_s: float

    def as_fields(self) -> dict[str, Any]:
        return {k: (round(v, 4) if math.isfinite(v) else None) for k, v in self.__dict__.items()}


@dataclass(frozen=True)
class KindVerdict:
    kind: str
    rule: str
    features: KindFeatures
    extra: dict[str, Any] = field(default_factory=dict)

    def as_fields(self) -> dict[str, Any]:
        return {"kind": self.kind, "rule": self.rule, "features": self.features.as_fields()}


def features(
    t_s: np.ndarray,
    force_n: np.ndarray,
    trip_index: int,
    qd_end_rad_s: np.ndarray,
    point_speed_along_force_m_s: float,
) -> KindFeatures:
    """Features of a force-magnitude profile ``force_n`` sampled at ``t_s`` (the history before
    the trip and the observation after it; ``trip_index`` the trip's sample)."""
    f = np.abs(np.asarray(force_n, dtype=float))
    t = np.asarray(t_s, dtype=float)
    peak_i = int(np.argmax(f))
    peak = float(f[peak_i])
    end = float(f[-1])
    # Rise: from the last sample before the trip under 20 % of the force at the trip, to the
    # trip (what the detector saw build up).
    trip_i = min(max(trip_index, 0), len(f) - 1)
    f_trip = float(f[trip_i])
    low = np.flatnonzero(f[: trip_i + 1] <= 0.2 * f_trip)
    i0 = int(low[-1]) if low.size else 0
    dt = float(t[trip_i] - t[i0])
    rise = (f_trip - float(f[i0])) / dt if dt > 0 else math.inf
    above = np.flatnonzero(f >= 0.5 * peak) if peak > 0 else np.array([], dtype=int)
    duration = float(t[above[-1]] - t[above[0]]) if above.size else 0.0
    return KindFeatures(
        peak_force_n=peak,
        end_force_n=end,
        persist_ratio=end / peak if peak > 0 else 0.0,
        rise_rate_n_s=rise,
        duration_s=duration,
        arm_speed_end_rad_s=float(np.abs(np.asarray(qd_end_rad_s, dtype=float)).max()),
        point_speed_along_force_m_s=float(point_speed_along_force_m_s),
    )


def classify(feat: KindFeatures, rules: KindRules) -> KindVerdict:
    """The kind and the rule that decided it (module docstring)."""
    persistent = feat.persist_ratio >= rules.persist_ratio
    at_rest = feat.arm_speed_end_rad_s <= rules.rest_speed_rad_s
    if persistent and at_rest:
        driven = feat.point_speed_along_force_m_s < rules.push_point_speed_min_m_s
        slow = feat.rise_rate_n_s <= rules.push_rise_max_n_s
        if not driven and slow:
            return KindVerdict(
                "push",
                f"force persists ({feat.persist_ratio:.2f} of peak) with the arm at rest, the "
                f"point was not driven into it ({feat.point_speed_along_force_m_s:+.3f} m/s) "
                f"and it rose slowly ({feat.rise_rate_n_s:.0f} N/s)",
                feat,
            )
        return KindVerdict(
            "clamp",
            f"force persists ({feat.persist_ratio:.2f} of peak) with the arm at rest "
            f"({feat.arm_speed_end_rad_s:.3f} rad/s)"
            + (
                f", the point was driven into it ({feat.point_speed_along_force_m_s:+.3f} m/s)"
                if driven
                else f", it rose fast ({feat.rise_rate_n_s:.0f} N/s)"
            ),
            feat,
        )
    if persistent:
        return KindVerdict(
            "clamp",
            f"force persists ({feat.persist_ratio:.2f} of peak) and the arm has not come to "
            f"rest ({feat.arm_speed_end_rad_s:.3f} rad/s): read as a clamp (the safe side)",
            feat,
        )
    if not at_rest:
        return KindVerdict(
            "clamp",
            f"force fell to {feat.persist_ratio:.2f} of its peak but the arm has not come to "
            f"rest ({feat.arm_speed_end_rad_s:.3f} rad/s): a rebound, the force may come back; "
            "read as a clamp (the safe side)",
            feat,
        )
    return KindVerdict(
        "impact",
        f"force decayed to {feat.persist_ratio:.2f} of its peak within {feat.duration_s:.3f} s",
        feat,
    )
