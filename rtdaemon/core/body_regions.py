"""ISO/TS 15066 body regions and their force limits, and what a contact's peak means for them.

ISO/TS 15066:2016 Annex A, Table A.2 gives per body region the maximum permissible force of a
*quasi-static* contact (clamping, squeezing: the body part is trapped and the force persists).
For a *transient* contact (the body part can recoil, the force lasts well under 0.5 s) A.3.4
allows twice that value, except for the skull and forehead and the face, where the standard
gives no transient allowance (a transient contact there is not to be permitted by design): the
table below states ``transient_permitted=False`` and uses the quasi-static value as the
transient limit, so such a contact always counts as an exceedance of its kind.

These are the standard's force values only; its pressure values (N/cm²) need the contact area,
which the joints cannot tell, and are not used. Nothing here makes the daemon a certified
power-and-force limiter: it *estimates* a contact force from its joint residuals and compares
the estimate with the limits of the regions the config says a link may meet.

:func:`limits_for` picks, among the regions a link may meet, the most restrictive one (the
lowest limit for the contact's kind); :func:`assess` compares an estimated peak with it.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = [
    "BODY_REGIONS",
    "BodyRegion",
    "RegionAssessment",
    "TRANSIENT_FACTOR",
    "assess",
    "limits_for",
]

#: ISO/TS 15066 A.3.4: transient-contact force limit = this x the quasi-static one.
TRANSIENT_FACTOR = 2.0


@dataclass(frozen=True)
class BodyRegion:
    """One body region of ISO/TS 15066 Table A.2 with its force limits, N."""

    name: str
    quasi_static_n: float
    transient_permitted: bool = True

    @property
    def transient_n(self) -> float:
        return self.quasi_static_n * (TRANSIENT_FACTOR if self.transient_permitted else 1.0)


def _table(*rows: BodyRegion) -> dict[str, BodyRegion]:
    return {r.name: r for r in rows}


#: ISO/TS 15066:2016 Table A.2, maximum permissible quasi-static force per body region.
BODY_REGIONS: dict[str, BodyRegion] = _table(
    BodyRegion("skull_forehead", 130.0, transient_permitted=False),
    BodyRegion("face", 65.0, transient_permitted=False),
    BodyRegion("neck", 150.0),
    BodyRegion("back_shoulders", 210.0),
    BodyRegion("chest", 140.0),
    BodyRegion("abdomen", 110.0),
    BodyRegion("pelvis", 180.0),
    BodyRegion("upper_arm_elbow", 150.0),
    BodyRegion("lower_arm_wrist", 160.0),
    BodyRegion("hand_finger", 140.0),
    BodyRegion("thigh_knee", 220.0),
    BodyRegion("lower_leg", 130.0),
)


@dataclass(frozen=True)
class RegionAssessment:
    """An estimated peak force against the most restrictive region a link may meet."""

    region: str
    transient_limit_n: float
    quasi_static_limit_n: float
    peak_n: float
    kind: str  # the contact's kind the limit was chosen for
    limit_n: float  # the limit that applies to that kind
    exceeded: bool

    def as_fields(self) -> dict:
        return {
            "region": self.region,
            "transient_limit_n": self.transient_limit_n,
            "quasi_static_limit_n": self.quasi_static_limit_n,
            "peak_n": round(self.peak_n, 2),
            "limit_applied_n": self.limit_n,
            "limit_kind": "transient" if self.kind == "impact" else "quasi_static",
            "exceeded": self.exceeded,
            "ratio": round(self.peak_n / self.limit_n, 3) if self.limit_n > 0 else None,
        }


def limits_for(regions: tuple[str, ...] | list[str], kind: str) -> BodyRegion | None:
    """The region among ``regions`` with the lowest limit for ``kind`` (``impact`` uses the
    transient limit; ``clamp``, ``push`` and an undecided kind the quasi-static one, the safe
    side). None when the link meets no region. Unknown names raise KeyError (the config checks
    them on load)."""
    if not regions:
        return None
    rows = [BODY_REGIONS[r] for r in regions]
    if kind == "impact":
        return min(rows, key=lambda r: r.transient_n)
    return min(rows, key=lambda r: r.quasi_static_n)


def assess(
    regions: tuple[str, ...] | list[str], kind: str, peak_n: float
) -> RegionAssessment | None:
    """``peak_n`` (the estimated contact force's peak) against the limit of ``kind``."""
    r = limits_for(regions, kind)
    if r is None:
        return None
    limit = r.transient_n if kind == "impact" else r.quasi_static_n
    return RegionAssessment(
        region=r.name,
        transient_limit_n=r.transient_n,
        quasi_static_limit_n=r.quasi_static_n,
        peak_n=float(peak_n),
        kind=kind,
        limit_n=limit,
        exceeded=bool(peak_n > limit),
    )
