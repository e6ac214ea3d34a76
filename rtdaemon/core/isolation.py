"""Identification over a window after the trip: which link, where, how hard, which kind.

The STOP goes out in the cycle a residual crosses its level (the supervisor's job, unchanged).
At that instant the joints after the first one to cross have often not risen yet (the contact's
torque reaches them through the arm's dynamics and the observers' ~10 ms response), so eq. 31
read at the trip names too early a link. :class:`ContactIdentifier` keeps a short history of
the cycle's residual, q and q̇ (copied into preallocated rows: nothing allocated per cycle) and
decides after the trip, while the contact persists:

1. at ``window_s`` after the trip (:meth:`ContactIdentifier.identify`): eq. 31 on the per-joint
   peak |r| over the window (a joint that rose late still counts; one that has decayed too),
   and the single-contact estimate (:mod:`rtdaemon.core.contact_wrench`) at the window's sample
   with the strongest weighted residual, on that residual inverted through the observer
   (:mod:`rtdaemon.core.observer_inverse`; the residual trails τ_ext by :func:`residual_lag_s`,
   and without it a rising clamp force was read 40-50 % low): link, point, force, line of
   action, confidence;
2. when the arm has come to rest, at least ``kind_window_s`` after the trip and at most
   ``kind_window_max_s`` (:meth:`ContactIdentifier.classify`): the force profile at the
   identified point over the history and the observation, and the kind
   (:mod:`rtdaemon.core.contact_kind`); the body regions the link may meet and their limits
   (:mod:`rtdaemon.core.body_regions`) against the estimated peak.

Both return plain dicts for the ``identified`` / ``contact_kind`` events. Nothing here talks to a
bus: the loop feeds it (:meth:`ContactIdentifier.record`) and asks it (:meth:`step`). The
decisions (tens of ms of numpy and Pinocchio) do not run on the loop's cycle thread: the loop
copies the ring into a :meth:`ContactIdentifier.twin` (:meth:`ContactIdentifier.copy_to`,
preallocated rows) and a worker decides on the copy while the loop goes on recording into its
own (:mod:`rtdaemon.cycle.identify`); :meth:`ContactIdentifier.adopt` takes the decisions back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rtdaemon.core.body_regions import assess
from rtdaemon.core.contact_kind import KindRules, KindVerdict, classify, features
from rtdaemon.core.contact_wrench import ContactEstimate, ContactEstimator
from rtdaemon.core.observer_inverse import external_torque

__all__ = [
    "ContactIdentifier",
    "Identification",
    "STAGE_IDENTIFY",
    "STAGE_CLASSIFY",
    "residual_lag_s",
]

#: :meth:`ContactIdentifier.step` results.
STAGE_NONE = 0
STAGE_IDENTIFY = 1
STAGE_CLASSIFY = 2

#: History kept before the trip, s (the force's rise).
HISTORY_S = 0.1
#: The kind's force profile: one Jacobian per this many samples.
PROFILE_BLOCK = 5
#: τ_ext at the estimate's sample from the residual inverted through the observer
#: (:mod:`rtdaemon.core.observer_inverse`): a polynomial of the observer's order fitted over
#: this many samples either side of the sample (clipped to what is recorded: the window is
#: over, so the samples after it are there unless it is the last). 4 measured best of 3-6 on
#: the identification benchmark's first posture (``--reidentify``, before the friction cone and
#: the link rule: the force's median error 14.5 % against 15.5 % at 3, 14.6 % at 5, 16.7 % at 6).
LEAD_FIT_HALF_SAMPLES = 4


def residual_lag_s(
    kind: str,
    omega_o_rad_s: np.ndarray | tuple[float, ...],
    gm_gain_1_s: np.ndarray | tuple[float, ...],
    n: int,
) -> np.ndarray:
    """Per joint, how far the observer's residual trails a ramp of τ_ext (s): its poles all at
    ``-w`` (eq. 29), ``order / w``; GM's ``1 / K``. MESO's ``z2 / τ_ext = w² / (s + w)²`` trails
    by ``2 / w``, 10 ms at the shipped 200 rad/s: a clamp force rising at 10 kN/s reads 100 N
    low."""
    order = {"GM": 1, "MESO": 2, "RESO": 2, "ESO": 3}[kind]
    gain = np.broadcast_to(
        np.asarray(gm_gain_1_s if kind == "GM" else omega_o_rad_s, dtype=float), (n,)
    )
    return order / gain


@dataclass
class Identification:
    """What the window decided (filled by :meth:`ContactIdentifier.identify`)."""

    trip_index: int
    sample_index: int
    t_s: float
    link_eq31: int
    joints_active: tuple[int, ...]
    estimate: ContactEstimate
    point_local: np.ndarray


class ContactIdentifier:
    """History, window and decisions for one trip at a time (module docstring).

    ``thresholds_nm``: the detector's collision levels in force (the array itself: the loop
    overwrites it in place each cycle); ``regions_by_link``: link (1-based) -> the ISO/TS 15066
    regions it may meet.
    """

    def __init__(
        self,
        estimator: ContactEstimator,
        thresholds_nm: np.ndarray,
        *,
        period_s: float,
        window_s: float,
        kind_window_s: float,
        kind_window_max_s: float,
        isolation_fraction: float,
        rules: KindRules,
        regions_by_link: dict[int, tuple[str, ...]],
        residual_lag_s: np.ndarray | None = None,
        inverse_coefficients: np.ndarray | None = None,
    ) -> None:
        self.estimator = estimator
        self.residual_lag_s = (
            np.zeros(estimator.n) if residual_lag_s is None else np.asarray(residual_lag_s, float)
        )
        # the observer's inversion (observer_inverse.inverse_coefficients); without it a
        # first-order lead by residual_lag_s (GM's exact inverse)
        self.inverse_coefficients = (
            np.vstack([np.ones(estimator.n), self.residual_lag_s])
            if inverse_coefficients is None
            else np.asarray(inverse_coefficients, dtype=float)
        )
        self.thresholds_nm = thresholds_nm
        self.n = n = estimator.n
        self.period_s = float(period_s)
        self.window_cycles = max(0, int(round(window_s / period_s)))
        self.kind_cycles = max(self.window_cycles, int(round(kind_window_s / period_s)))
        self.kind_max_cycles = max(self.kind_cycles, int(round(kind_window_max_s / period_s)))
        self.history_cycles = int(round(HISTORY_S / period_s))
        self.capacity = cap = self.history_cycles + self.kind_max_cycles + 2
        self.isolation_fraction = float(isolation_fraction)
        self.rules = rules
        self.regions_by_link = dict(regions_by_link)
        self._t = np.zeros(cap)
        self._r = np.zeros((cap, n))
        self._q = np.zeros((cap, n))
        self._qd = np.zeros((cap, n))
        self._thr = np.zeros((cap, n))
        self._count = 0  # samples recorded since the last reset (the ring's write position)
        self._trip: int | None = None
        self.identification: Identification | None = None
        self.verdict: KindVerdict | None = None
        self._classified = False

    # ------------------------------------------------------------------ per cycle

    def record(self, t_s: float, q: np.ndarray, qd: np.ndarray, residual: np.ndarray) -> None:
        """One computed cycle's state (allocation-free: copies into the ring)."""
        row = self._count % self.capacity
        # row assignment, not copyto into row views: no view objects (~1 µs a cycle less)
        self._t[row] = t_s
        self._q[row] = q
        self._qd[row] = qd
        self._r[row] = residual
        self._thr[row] = self.thresholds_nm
        self._count += 1

    def trip(self) -> None:
        """The trip happened at the last recorded sample: the window starts."""
        if self._trip is None and self._count:
            self._trip = self._count - 1

    @property
    def tripped(self) -> bool:
        return self._trip is not None

    def step(self) -> int:
        """After :meth:`record`: which decision is due now (STAGE_*), each once per trip."""
        if self._trip is None:
            return STAGE_NONE
        after = self._count - 1 - self._trip
        if self.identification is None:
            return STAGE_IDENTIFY if after >= self.window_cycles else STAGE_NONE
        if self._classified:
            return STAGE_NONE
        if after >= self.kind_max_cycles:
            return STAGE_CLASSIFY
        if after >= self.kind_cycles:
            row = (self._count - 1) % self.capacity
            if float(np.abs(self._qd[row]).max()) <= self.rules.rest_speed_rad_s:
                return STAGE_CLASSIFY
        return STAGE_NONE

    # ------------------------------------------------------------------ decisions

    def _rows(self, first: int, last: int) -> np.ndarray:
        """Ring rows of absolute sample indices first..last (clipped to what the ring holds)."""
        first = max(first, self._count - self.capacity, 0)
        return np.arange(first, last + 1) % self.capacity

    def identify(self) -> dict[str, Any]:
        """Decision 1 (window end): eq. 31 over the window and the contact estimate."""
        assert self._trip is not None
        rows = self._rows(self._trip, self._count - 1)
        absolute = self._count - len(rows) + np.arange(len(rows))  # sample numbers of rows
        r = self._r[rows]
        thr = self._thr[rows]
        peak = np.abs(r).max(axis=0)
        thr_trip = self._thr[self._trip % self.capacity]
        active = tuple(
            int(i) + 1 for i in np.flatnonzero(peak > self.isolation_fraction * thr_trip)
        )
        link_eq31 = max(active) if active else 0
        strength = np.sum((r / thr) ** 2, axis=1)
        best = int(np.argmax(strength))
        pick = int(rows[best])
        q = self._q[pick]
        # The residual trails τ_ext by the observer's lag (residual_lag_s): τ_ext at the sample
        # is the residual inverted through the observer's transfer function (MESO: r + (2 / w)
        # r' + r'' / w²), its derivatives from a fit around the sample. A one-sided slope
        # up to the sample (the lead before) over-read an impact at its residual's peak by
        # 25-35 %: the slope of the rise, without the curvature that bends it.
        at = int(absolute[best])
        # the history before the trip too; after the sample, what is recorded (the sample is
        # mostly the window's last: the residuals still rise 10 ms after the trip, and the fit
        # is then one-sided, its curvature extrapolated)
        h = LEAD_FIT_HALF_SAMPLES
        fit = self._rows(at - h, min(at + h, self._count - 1))
        tau_ext = external_torque(
            self._t[fit], self._r[fit], float(self._t[pick]), self.inverse_coefficients
        )
        est = self.estimator.estimate(q, tau_ext)
        point_local = (
            self.estimator.local_point(q, est.link, np.array(est.point_m))
            if math.isfinite(est.magnitude_n)
            else np.zeros(3)
        )
        self.identification = Identification(
            trip_index=self._trip,
            sample_index=pick,
            t_s=float(self._t[pick]),
            link_eq31=link_eq31,
            joints_active=active,
            estimate=est,
            point_local=point_local,
        )
        out: dict[str, Any] = {
            "window_s": round(self.window_cycles * self.period_s, 6),
            "at_s": float(self._t[pick]),
            #: how many cycles before the deciding one the estimate's sample was taken
            "samples_ago": int(self._count - 1 - absolute[best]),
            "link_eq31": link_eq31,
            "joints_active": list(active),
            "peak_residual_nm": [round(float(x), 4) for x in peak],
            #: the external torque the estimate explains: the sample's residual plus its lead
            "tau_ext_nm": [round(float(x), 4) for x in tau_ext],
            "residual_lag_s": [round(float(x), 6) for x in self.residual_lag_s],
        }
        out.update(est.as_fields())
        return out

    def classify(self) -> dict[str, Any]:
        """Decision 2 (arm at rest, or the observation's end): kind, features, body regions."""
        assert self._trip is not None and self.identification is not None
        self._classified = True
        ident = self.identification
        est = ident.estimate
        rows = self._rows(self._trip - self.history_cycles, self._count - 1)
        trip_pos = int(np.flatnonzero(rows == self._trip % self.capacity)[0])
        t = self._t[rows]
        if math.isfinite(est.magnitude_n):
            # The force at the identified point along the whole profile; the posture's
            # Jacobian refreshed every PROFILE_BLOCK samples (the arm moves millimetres in a
            # few ms), which keeps this decision to a few ms of the worker's time.
            mags = np.empty(len(rows))
            for start in range(0, len(rows), PROFILE_BLOCK):
                block = rows[start : start + PROFILE_BLOCK]
                fmap = self.estimator.force_map(self._q[block[0]], est.link, ident.point_local)
                mags[start : start + len(block)] = np.linalg.norm(self._r[block] @ fmap.T, axis=1)
            direction = np.array(est.force_n) / max(est.magnitude_n, 1e-12)
            trip_row = self._trip % self.capacity
            v = self.estimator.point_velocity(
                self._q[trip_row], self._qd[trip_row], est.link, ident.point_local
            )
            along = float(v @ direction)
        else:
            w = 1.0 / self._thr[rows]
            mags = np.sqrt(np.sum((self._r[rows] * w) ** 2, axis=1))
            along = math.nan
        feat = features(t, mags, trip_pos, self._qd[rows[-1]], along)
        verdict = classify(feat, self.rules)
        self.verdict = verdict
        out: dict[str, Any] = {"link": est.link}
        out.update(verdict.as_fields())
        out["contact_kind"] = out.pop("kind")  # an event's own name is its kind
        regions = self.regions_by_link.get(est.link, ())
        a = assess(regions, verdict.kind, feat.peak_force_n)
        out["body_region"] = None if a is None else a.as_fields()
        out["regions_may_meet"] = list(regions)
        return out

    def reset(self) -> None:
        """Forget the trip (a rearm): the history goes on."""
        self._trip = None
        self.identification = None
        self.verdict = None
        self._classified = False

    # ------------------------------------------------------------------ off the cycle's thread

    def twin(self) -> ContactIdentifier:
        """The same settings, the same estimator and a ring of its own, allocated here once:
        where a worker decides (:meth:`identify`, :meth:`classify`) on what :meth:`copy_to`
        put in it while this one goes on recording. Only the worker may then use the
        estimator (its Pinocchio Data is not shared across threads)."""
        other = object.__new__(type(self))
        # the settings shared: none is written after __init__ (``thresholds_nm``, the
        # detector's live array, is read by record() only, which a twin never calls)
        other.__dict__.update(self.__dict__)
        for name in _RING:
            setattr(other, name, np.zeros_like(getattr(self, name)))
        other.reset()
        return other

    def copy_to(self, other: ContactIdentifier) -> None:
        """The ring, its write position, the trip and the decisions so far into ``other`` (a
        :meth:`twin` no decision is running on): allocation-free. The whole ring: identify
        reads back to a few samples before the trip, classify to ``HISTORY_S`` before it,
        which is nearly all of it (``capacity * (1 + 4 n)`` floats, once per decision)."""
        for name in _RING:
            np.copyto(getattr(other, name), getattr(self, name))
        other._count = self._count
        other._trip = self._trip
        other.identification = self.identification
        other.verdict = self.verdict
        other._classified = self._classified

    def adopt(self, other: ContactIdentifier) -> None:
        """The decisions ``other`` (the :meth:`twin` a worker decided on) made, once it is
        done: :meth:`step` moves past them."""
        self.identification = other.identification
        self.verdict = other.verdict
        self._classified = other._classified


#: the ring's rows (ContactIdentifier.record writes them; copy_to copies them)
_RING = ("_t", "_r", "_q", "_qd", "_thr")
