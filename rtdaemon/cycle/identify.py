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
the reaction back to 0.

**Where the decisions run.** Not on the loop's cycle thread: they take tens of ms of numpy and
Pinocchio (``compute_ms`` in their events), tens of periods without a bus read, a heartbeat or
a STOP refresh. They run once each, identify then classify, on a worker thread of normal
priority (:class:`rtdaemon.cycle.offload.Offload`), on a copy of the history taken in the cycle
they fall due (:meth:`ContactIdentifier.copy_to` into the preallocated rows of a
:meth:`ContactIdentifier.twin`: the loop goes on overwriting its own). The loop's share per
cycle is the record, the check of what is due, the copy and submit in that cycle, and a
non-blocking look for the result; the event is emitted, and the reaction byte put into the STOP,
in the cycle the result is collected. The events say ``due_cycle`` (when the decision fell
due; ``sample_cycle`` counts from it), their own ``cycle`` (when it was delivered) and
``compute_ms`` (the worker's wall time). In simulated (lockstep) time the loop waits for the
worker in the due cycle (``wait_for_result``), so a run gives the same events in the same
cycles as deciding inline did; on the realtime clock it never waits. The STOP is on the bus
since the crossing cycle and holds meanwhile.

**Failures.** An exception in a decision never reaches the loop: it is an
``identification_failed`` event (the stage, the error's type and message), the reaction stays
the trip's category (the stop holds: no release on doubt), and nothing more is decided for
that trip. A re-arm while a decision is in flight discards its result (the trip's generation
counter): it is never applied to the next trip, whose first decision waits for the worker to be
free. :meth:`TripFollowUp.close` (the loop's close) stops the worker, waiting a bounded time.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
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
    STAGE_NONE,
    ContactIdentifier,
    residual_lag_s,
)
from rtdaemon.core.observer_inverse import inverse_coefficients
from rtdaemon.cycle.offload import CLOSE_TIMEOUT_S, Offload

__all__ = ["TripFollowUp", "RELEASE_CODES"]

#: ``reaction.release.<kind>`` -> the STOP's release code
RELEASE_CODES = {
    "none": StopRelease.NONE,
    "back_off": StopRelease.BACK_OFF,
    "float": StopRelease.FLOAT,
}

#: in lockstep, how long the loop waits for a decision in its due cycle before it goes on
#: polling (a worker that never answers must not hang a simulation), s
LOCKSTEP_WAIT_S = 60.0
#: the stage names of ``identification_failed``
STAGE_NAMES = {STAGE_IDENTIFY: "identify", STAGE_CLASSIFY: "classify"}


@dataclass
class _Job:
    """The one decision in flight, preallocated: the loop fills the first four fields when it
    submits, the worker the last three; neither touches it while the other owns it."""

    stage: int = STAGE_NONE
    generation: int = 0
    due_cycle: int = -1
    trip_cycle: int | None = None
    fields: dict[str, Any] | None = None
    error: tuple[str, str] | None = None
    compute_ms: float = 0.0


class TripFollowUp:
    """Identification and reaction after a collision trip (module docstring)."""

    def __init__(
        self,
        cfg: Config,
        identifier: ContactIdentifier,
        emit: Callable[..., None],
        set_reaction: Callable[[int], Any] | None,
        *,
        wait_for_result: bool = True,
    ) -> None:
        self.cfg = cfg
        #: the loop's side: the ring it records into and the check of what is due
        self.identifier = identifier
        self._emit = emit
        self._set_reaction = set_reaction
        #: wait for a decision in the cycle it falls due (simulated time: deterministic runs)
        #: rather than look for its result in the following cycles (the realtime clock)
        self.wait_for_result = bool(wait_for_result)
        #: the reaction byte the STOP carries now (0: not said)
        self.reaction = 0
        self._trips_seen = 0
        self._trip_cycle: int | None = None
        #: the last ``identified`` / ``contact_kind`` fields (tests, the report)
        self.identified: dict[str, Any] | None = None
        self.kind: dict[str, Any] | None = None
        #: the worker's side: a copy of the ring (allocated once, here) it decides on
        self.decider = identifier.twin()
        self._job = _Job()
        self.worker = Offload(self._run_job, name="rtdaemon-identify")
        #: bumped by every trip and re-arm: a result of another generation is discarded
        self._generation = 0
        #: a decision of this trip failed: no further one is attempted for it
        self._given_up = False

    @classmethod
    def from_config(
        cls,
        cfg: Config,
        pipeline: Any,
        emit: Callable[..., None],
        set_reaction: Callable[[int], Any] | None,
        *,
        wait_for_result: bool = True,
    ) -> TripFollowUp:
        ident = cfg.identification
        model = pipeline.dynamics.model
        estimator = ContactEstimator.from_model(
            cfg.urdf_path,
            model,
            np.asarray(cfg.detection.thresholds_nm, dtype=float),
            friction_coefficient=ident.friction_coefficient,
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
            inverse_coefficients=inverse_coefficients(
                cfg.observer.primary,
                cfg.observer.omega_o_rad_s,
                cfg.observer.gm_gain_1_s,
                cfg.n_joints,
            ),
        )
        return cls(cfg, identifier, emit, set_reaction, wait_for_result=wait_for_result)

    def start(self) -> None:
        """Start the worker thread (the loop's start, after its clock: so a realtime loop's
        worker is made by its SCHED_FIFO thread and sets itself back to SCHED_OTHER)."""
        self.worker.start()

    def close(self, timeout_s: float = CLOSE_TIMEOUT_S) -> bool:
        """Stop the worker (the loop's close), waiting at most ``timeout_s`` for a decision
        still running; whether it stopped."""
        return self.worker.close(timeout_s)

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
        """One cycle's share (module docstring): never a decision, never a wait on the
        realtime clock."""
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
                self._generation += 1
                self._given_up = False
                self._put_reaction(encode_reaction(self.cfg.reaction.category))
        if ident.tripped and supervisor.state.name == "ARMED":
            ident.reset()  # a granted re-arm: the next trip is a new one
            self._trip_cycle = None
            self._generation += 1  # a decision still in flight is for the forgotten trip
            self._given_up = False
            self._put_reaction(0)
        worker = self.worker
        if worker.done:
            self._collect(cycle)
        if not ran or not ident.tripped or self._given_up or worker.busy:
            return
        stage = ident.step()
        if stage == STAGE_NONE:
            return
        self._submit(stage, cycle)
        if self.wait_for_result and worker.wait(LOCKSTEP_WAIT_S):
            self._collect(cycle)

    # ------------------------------------------------------------------ the loop's side

    def _submit(self, stage: int, cycle: int) -> None:
        """The ring as it is now into the worker's copy, and the decision to it."""
        self.identifier.copy_to(self.decider)
        job = self._job
        job.stage = stage
        job.generation = self._generation
        job.due_cycle = cycle
        job.trip_cycle = self._trip_cycle
        job.fields = None
        job.error = None
        self.worker.submit()

    def _collect(self, cycle: int) -> None:
        """A finished decision: its event in this cycle, and for the kind its reaction."""
        job = self._job
        worker = self.worker
        if job.error is None and worker.error is not None:  # raised past _run_job: never lost
            job.error = (type(worker.error).__name__, str(worker.error)[:300])
        worker.collect()
        if job.generation != self._generation:
            return  # the trip it was for was re-armed meanwhile: discarded
        base = {
            "trip_cycle": job.trip_cycle,
            "due_cycle": job.due_cycle,
            "compute_ms": job.compute_ms,
        }
        if job.error is not None or job.fields is None:
            self._given_up = True  # no later decision on a trip whose decision failed
            error_type, message = job.error or ("RuntimeError", "the decision returned nothing")
            self._emit(
                "identification_failed",
                cycle,
                stage=STAGE_NAMES.get(job.stage, str(job.stage)),
                error_type=error_type,
                error=message,
                reaction_byte=self.reaction,  # unchanged: the stop holds, nothing is released
                **base,
            )
            return
        self.identifier.adopt(self.decider)  # step() moves past this decision
        fields = job.fields
        fields.update(base)
        if job.stage == STAGE_IDENTIFY:
            fields["sample_cycle"] = job.due_cycle - fields.pop("samples_ago")
            self.identified = fields
            self._emit("identified", cycle, **fields)
        else:
            self._put_reaction(fields["reaction"]["reaction_byte"])
            self.kind = fields
            self._emit("contact_kind", cycle, **fields)

    # ------------------------------------------------------------------ the worker's side

    def _run_job(self) -> None:
        """The submitted decision, on the worker thread, on the copy; an exception becomes the
        job's error (the loop turns it into ``identification_failed``)."""
        job = self._job
        t0 = time.perf_counter()
        try:
            if job.stage == STAGE_IDENTIFY:
                job.fields = self._identify()
            else:
                job.fields = self._classify()
        except Exception as exc:  # noqa: BLE001 - any failure of a decision is an event
            job.error = (type(exc).__name__, str(exc)[:300])
        job.compute_ms = round((time.perf_counter() - t0) * 1e3, 2)

    def _identify(self) -> dict[str, Any]:
        d = self.decider
        fields = d.identify()
        est = d.identification
        assert est is not None
        regions = d.regions_by_link.get(est.estimate.link, ())
        a = assess(regions, "clamp", est.estimate.magnitude_n)  # quasi-static: the safe side
        fields["body_region"] = None if a is None else a.as_fields()
        fields["regions_may_meet"] = list(regions)
        return fields

    def _classify(self) -> dict[str, Any]:
        fields = self.decider.classify()
        kind = fields["contact_kind"]
        release_name = getattr(self.cfg.reaction.release, kind)
        reaction = encode_reaction(self.cfg.reaction.category, RELEASE_CODES[release_name])
        fields["reaction"] = {
            "stop_category": self.cfg.reaction.category,
            "release": release_name,
            "back_off_m": self.cfg.reaction.back_off_m if release_name == "back_off" else None,
            "release_time_s": (
                self.cfg.reaction.release_time_s if release_name == "back_off" else None
            ),
            "reaction_byte": reaction,
        }
        return fields
