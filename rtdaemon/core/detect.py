"""Collision decision and isolation (paper Sec. 3.4, eq. 31).

Detection is component-wise: a contact is declared when ``|r_j| > threshold_j`` for at least one
joint j. Isolation: a contact on link i shows on residuals 1..i only, so the highest joint whose
residual stands clearly above its noise names the link. "Clearly above its noise" is
``|r_j| > isolation_fraction * threshold_j`` (the thresholds are set at several times the noise,
paper Sec. 6.1, so half a threshold is still well above it). The link so named is where the
contact is, or a later link whose contact force happens to pass through the axes of the
joints after it (then their residuals stay zero too: eq. 31 cannot tell the two apart).

Two levels (:meth:`Detector.level`): above the collision threshold of any joint is a collision
(2: the supervisor stops the arm); else above the contact threshold of any joint is a contact
(1: the loop asks the controller to slow down); else 0. The thresholds may follow the state
(:mod:`rtdaemon.core.thresholds`): the detector then holds the caller's arrays, which the
caller overwrites in place each cycle, and isolation is judged against the thresholds in force.

The hot path (:meth:`Detector.crossed`, :meth:`Detector.level`) allocates nothing;
:meth:`Detector.isolate` runs once, when a crossing is found.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Detector", "Isolation"]

_count = np.count_nonzero


@dataclass(frozen=True)
class Isolation:
    """What a crossing says about where the contact is (1-based joint and link numbers)."""

    joints_over_threshold: tuple[int, ...]
    joints_active: tuple[int, ...]
    link: int
    residual_nm: tuple[float, ...]
    threshold_nm: tuple[float, ...]

    @property
    def note(self) -> str:
        n = len(self.residual_nm)
        if self.link == n:
            return f"contact on link {self.link}"
        return (
            f"contact on link {self.link}, or on a later link with the force through the "
            f"axes of joints {self.link + 1}..{n}"
        )

    def as_fields(self) -> dict:
        return {
            "joints": list(self.joints_over_threshold),
            "joints_active": list(self.joints_active),
            "link": self.link,
            "link_note": self.note,
            "residual_nm": [round(r, 4) for r in self.residual_nm],
            "threshold_nm": list(self.threshold_nm),
        }


class Detector:
    """Per-joint thresholds on a residual vector.

    ``contact_nm``: the contact level per joint (default: the collision thresholds, i.e. no
    separate contact level). ``share``: keep the given float arrays themselves (the caller
    updates them in place) instead of copies.
    """

    def __init__(
        self,
        thresholds_nm: np.ndarray,
        isolation_fraction: float = 0.5,
        *,
        contact_nm: np.ndarray | None = None,
        share: bool = False,
    ) -> None:
        self.thresholds_nm = (
            thresholds_nm if share else np.asarray(thresholds_nm, dtype=float).copy()
        )
        if np.any(self.thresholds_nm <= 0):
            raise ValueError("thresholds must be > 0")
        if not 0.0 < isolation_fraction <= 1.0:
            raise ValueError("isolation_fraction must be in (0, 1]")
        self.isolation_fraction = float(isolation_fraction)
        if contact_nm is None:
            self.contact_nm = self.thresholds_nm
        else:
            self.contact_nm = contact_nm if share else np.asarray(contact_nm, dtype=float).copy()
        self._abs = np.zeros_like(self.thresholds_nm)
        self._over = np.zeros(self.thresholds_nm.shape, dtype=bool)
        self._over_contact = np.zeros(self.thresholds_nm.shape, dtype=bool)

    def crossed(self, residual_nm: np.ndarray) -> bool:
        """True when any joint's |residual| exceeds its threshold."""
        np.abs(residual_nm, out=self._abs)
        np.greater(self._abs, self.thresholds_nm, out=self._over)
        return bool(self._over.any())

    def level(self, residual_nm: np.ndarray) -> int:
        """2 when any joint is over its collision threshold, 1 when any is over its contact
        level, else 0 (after it, :meth:`joint_mask` names the collision joints and
        :meth:`contact_mask` the contact ones)."""
        a = self._abs
        np.abs(residual_nm, out=a)
        np.greater(a, self.thresholds_nm, out=self._over)
        np.greater(a, self.contact_nm, out=self._over_contact)
        # count_nonzero, not ndarray.any(): one C call (~0.5 µs) against any()'s trip through
        # numpy's Python-level _methods (~2 µs); the same answer on a bool array
        if _count(self._over):
            return 2
        return 1 if _count(self._over_contact) else 0

    def contact_mask(self) -> int:
        """Bit i set for joint i+1 over its contact level (after :meth:`level`)."""
        mask = 0
        for i in np.flatnonzero(self._over_contact):
            mask |= 1 << int(i)
        return mask

    def joint_mask(self) -> int:
        """Bit i set for joint i+1 over its threshold (after :meth:`crossed`)."""
        mask = 0
        for i in np.flatnonzero(self._over):
            mask |= 1 << int(i)
        return mask

    def isolate(self, residual_nm: np.ndarray) -> Isolation:
        a = np.abs(np.asarray(residual_nm, dtype=float))
        over = tuple(int(i) + 1 for i in np.flatnonzero(a > self.thresholds_nm))
        active = tuple(
            int(i) + 1 for i in np.flatnonzero(a > self.isolation_fraction * self.thresholds_nm)
        )
        link = max(active) if active else (max(over) if over else 0)
        return Isolation(
            over,
            active,
            link,
            tuple(float(r) for r in residual_nm),
            tuple(float(t) for t in self.thresholds_nm),
        )
