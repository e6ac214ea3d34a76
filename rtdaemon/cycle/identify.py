"""After a collision trip: the ``identified`` and ``contact_kind`` events and the STOP's reaction.

The loop calls :meth:`TripFollowUp.after_decide` once per cycle, after the supervisor decided
and before the STOP is written:

* every computed cycle, the state goes into :class:`rtdaemon.core.isolation.ContactIdentifier`'s
  history (copies into preallocated rows; nothing else happens while ARMED);
* in the cycle of a collision trip, the window starts and the STOP's reaction byte
  (``drivers.tables.encode_reaction``) becomes ``reaction.category`` with no release: the STOP
  of the crossing cycle already carries it;
* ``identification.window_s`` later: the ``identified`` event (eq. 31 over the window, link,
  point, force, line of action, confidence, what cannot be told; the body region's limits
  against the force so far, read as quasi-static until the kind is known);
* when the arm rests (or at the latest ``identification.kind_window_max_s``): the
  ``contact_kind`` event (kind, the rule and features that decided it, the body region's
  limit for that kind and whether the estimated peak exceeds it) and the release
  ``reaction.release.<kind>`` put into every following STOP.

A fault trip asks nothing (reaction 0: the drives' own stop). A re-arm forgets the trip and sets
the reaction back to 0. The decisions run once each, in the cycle they fall due (a few ms of
numpy, allocations allowed there, as for eq. 31's isolation at the trip); the STOP is already
on the bus since the crossing cycle.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.tables import StopRelease, encode_reaction
from rtdaemon.config import Config
from rtdaemon.core.body_regions import assess
from rtdaemon.core.contact_kind import KindRules
from rtdaemon.core.contact_wrench import ContactEstimator
from rtdaemon.core.isolation import (
    STAGE_CLASSIFY,
    STAGE_IDENTIFY,
    ContactIdentifier,
    residual_lag_s,
)

__all__ = ["TripFollowUp", "RELEASE_CODES"]

#: ``reaction.release.<kind>`` -> the STOP's release code
RELEASE_CODES = {
    "none": StopRelease.NONE,
    "back_off": StopRelease.BACK_OFF,
    "float": StopRelease.FLOAT,
}


class TripFollowUp:
    """Identification and reaction after a collision trip (module docstring)."""

    def __init__(
        self,
        cfg: Config,
        identifier: ContactIdentifier,
        emit: Callable[..., None],
        set_reaction: Callable[[int], Any] | None,
    ) -> None:
        self.cfg = cfg
        self.identifier = identifier
        self._emit = emit
        self._set_reaction = set_reaction
        #: the reaction byte the STOP carries now (0: not said)
        self.reaction = 0
        self._trips_seen = 0
        self._trip_cycle: int | None = None
        #: the last ``identified`` / ``contact_kind`` fields (tests, the report)
        self.identified: dict[str, Any] | None = None
        self.kind: dict[str, Any] | None = None

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        pipeline: Any,
        emit: Callable[..., None],
        set_reaction: Callable[[int], Any] | None,
    ) -> TripFollowUp:
        ident = cfg.identification
        model = pipeline.dynamics.model
        estimator = ContactEstimator.from_model(
            cfg.urdf_path, model, np.asarray(cfg.detection.thresholds_nm, dtype=float)
        )
        rules = KindRules(
            persist_ratio=ident.kind.persist_ratio,
            rest_speed_rad_s=ident.kind.rest_speed_rad_s,
            push_rise_max_n_s=ident.kind.push_rise_max_n_s,
            push_point_speed_min_m_s=ident.kind.push_point_speed_min_m_s,
        )
        identifier = ContactIdentifier(
            estimator,
            pipeline.detector.thresholds_nm,
            period_s=cfg.cycle.period_s,
            window_s=ident.window_s,
            kind_window_s=ident.kind_window_s,
            kind_window_max_s=ident.kind_window_max_s,
            isolation_fraction=cfg.detection.isolation_fraction,
            rules=rules,
            regions_by_link={r.link: tuple(r.regions) for r in ident.body_regions},
            residual_lag_s=residual_lag_s(
                cfg.observer.primary,
                cfg.observer.omega_o_rad_s,
                cfg.observer.gm_gain_1_s,
                cfg.n_joints,
            ),
        )
        return cls(cfg, identifier, emit, set_reaction)

    def _put_reaction(self, value: int) -> None:
        self.reaction = value
        if self._set_reaction is not None:
            self._set_reaction(value)

    def after_decide(
        self,
        cycle: int,
        t_s: float,
        ran: bool,
        supervisor: Any,
        q: np.ndarray,
        qd: np.ndarray,
        residual: np.ndarray,
    ) -> None:
        """One cycle's share (module docstring)."""
        ident = self.identifier
        if ran:
            ident.record(t_s, q, qd, residual)
        trips = supervisor.trips
        if len(trips) != self._trips_seen:
            self._trips_seen = len(trips)
            trip = trips[-1]
            if trip.cycle == cycle and int(trip.reason) == 1 and not ident.tripped and ran:
                ident.trip()  # StopReason.COLLISION, in its crossing cycle
                self._trip_cycle = cycle
                self._put_reaction(encode_reaction(self.cfg.reaction.category))
        if ident.tripped and supervisor.state.name == "ARMED":
            ident.reset()  # a granted re-arm: the next trip is a new one
            self._trip_cycle = None
            self._put_reaction(0)
            return
        if not ran or not ident.tripped:
            return
        stage = ident.step()
        if stage == STAGE_IDENTIFY:
            t0 = time.perf_counter()
            fields = ident.identify()
            # what the decision cost this cycle (once per trip; the STOP is already out)
            fields["compute_ms"] = round((time.perf_counter() - t0) * 1e3, 2)
            fields["trip_cycle"] = self._trip_cycle
            fields["sample_cycle"] = cycle - fields.pop("samples_ago")
            est = ident.identification
            assert est is not None
            regions = ident.regions_by_link.get(est.estimate.link, ())
            a = assess(regions, "clamp", est.estimate.magnitude_n)  # quasi-static: the safe side
            fields["body_region"] = None if a is None else a.as_fields()
            fields["regions_may_meet"] = list(regions)
            self.identified = fields
            self._emit("identified", cycle, **fields)
        elif stage == STAGE_CLASSIFY:
            t0 = time.perf_counter()
            fields = ident.classify()
            fields["compute_ms"] = round((time.perf_counter() - t0) * 1e3, 2)
            kind = fields["contact_kind"]
            release_name = getattr(self.cfg.reaction.release, kind)
            reaction = encode_reaction(self.cfg.reaction.category, RELEASE_CODES[release_name])
            self._put_reaction(reaction)
            fields["trip_cycle"] = self._trip_cycle
            fields["reaction"] = {
                "stop_category": self.cfg.reaction.category,
                "release": release_name,
                "back_off_m": self.cfg.reaction.back_off_m if release_name == "back_off" else None,
                "release_time_s": (
                    self.cfg.reaction.release_time_s if release_name == "back_off" else None
                ),
                "reaction_byte": reaction,
            }
            self.kind = fields
            self._emit("contact_kind", cycle, **fields)
