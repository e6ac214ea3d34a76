"""Joint-space references ``q_d(t), qd_d(t)`` for the simulated controller.

* :class:`StepReference` — piecewise-constant set points: the paper's Sec. 4 square waves. The
  reference jumps, so the PID saturates and the arm accelerates as hard as the drives allow
  ("violent acceleration processes starting at t = 1, 3, 5, 7 s"); :func:`paper_square_wave`
  builds that timeline.
* :class:`TrapezoidProfile` — per joint, from ``q_from`` to ``q_to`` with bounded velocity and
  acceleration (triangular when the move is too short to reach cruise), optionally back and
  forth with a dwell: the paper's Sec. 5 (J1, 280 deg/s^2, 60 deg/s) and Sec. 6.1 (J1/J2/J4 at
  75/40/80 deg/s) motions.

Every reference has ``sample(t_s) -> (q_d_rad, qd_d_rad_s)`` (new arrays) and
``acceleration(t_s)``; radians inside, :func:`deg` at the edges.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

__all__ = ["Reference", "StepReference", "TrapezoidProfile", "paper_square_wave", "deg"]


def deg(values: float | Sequence[float] | np.ndarray) -> np.ndarray:
    """Degrees (or deg/s, deg/s^2) to radians, as a float array."""
    return np.radians(np.asarray(values, dtype=float))


class Reference(Protocol):
    """A joint-space reference the controller follows."""

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(q_d_rad, qd_d_rad_s)`` at ``t_s``."""
        ...

    def acceleration(self, t_s: float) -> np.ndarray:
        """``qdd_d_rad_s2`` at ``t_s`` (zero where the reference is a step)."""
        ...


class StepReference:
    """Set points that jump at given times: ``positions_rad[i]`` holds from ``times_s[i]``.

    Before ``times_s[0]`` the reference is ``initial_rad``. Velocity and acceleration are zero
    (the jump itself is an impulse the controller sees only as a position error).
    """

    def __init__(
        self,
        initial_rad: Sequence[float] | np.ndarray,
        times_s: Sequence[float],
        positions_rad: Sequence[Sequence[float] | np.ndarray] | np.ndarray,
    ) -> None:
        self.initial_rad = np.array(initial_rad, dtype=float).reshape(-1)
        self.times_s = np.array(times_s, dtype=float).reshape(-1)
        self.positions_rad = np.array(positions_rad, dtype=float).reshape(
            self.times_s.size, self.initial_rad.size
        )
        if np.any(np.diff(self.times_s) <= 0.0):
            raise ValueError("times_s must be strictly increasing")

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        i = int(np.searchsorted(self.times_s, t_s, side="right"))
        q = self.initial_rad if i == 0 else self.positions_rad[i - 1]
        return q.copy(), np.zeros_like(q)

    def acceleration(self, t_s: float) -> np.ndarray:
        return np.zeros_like(self.initial_rad)


def paper_square_wave(
    amplitude_rad: Sequence[float] | np.ndarray,
    initial_rad: Sequence[float] | np.ndarray | None = None,
    edges_s: Sequence[float] = (1.0, 3.0, 5.0, 7.0),
) -> StepReference:
    """The paper's Sec. 4 reference: at rest at ``initial_rad`` (default 0: planar2 fully
    extended), then alternately ``initial + amplitude`` and ``initial`` from each edge on.

    The paper gives the edge times (its Fig. 2) but no amplitudes; pass them per joint.
    """
    amp = np.array(amplitude_rad, dtype=float).reshape(-1)
    q0 = np.zeros_like(amp) if initial_rad is None else np.array(initial_rad, dtype=float)
    positions = [q0 + amp if i % 2 == 0 else q0 for i in range(len(edges_s))]
    return StepReference(q0, edges_s, positions)


class TrapezoidProfile:
    """Per-joint trapezoidal velocity profiles, each joint timed on its own.

    Joint i moves from ``q_from_rad[i]`` to ``q_to_rad[i]`` starting at ``t_start_s``,
    accelerating at ``max_acceleration_rad_s2[i]`` to ``max_velocity_rad_s[i]``, cruising, and
    decelerating to rest on the target; a move shorter than ``v^2 / a`` never reaches cruise
    (triangular profile, peak ``sqrt(a d)``). With ``back_and_forth`` the joint dwells
    ``dwell_s`` at each end and returns, forever. Joints whose ``q_from == q_to`` stay put.
    """

    def __init__(
        self,
        q_from_rad: Sequence[float] | np.ndarray,
        q_to_rad: Sequence[float] | np.ndarray,
        max_velocity_rad_s: Sequence[float] | np.ndarray | float,
        max_acceleration_rad_s2: Sequence[float] | np.ndarray | float,
        *,
        t_start_s: float = 0.0,
        back_and_forth: bool = False,
        dwell_s: float = 0.0,
    ) -> None:
        self.q_from_rad = np.array(q_from_rad, dtype=float).reshape(-1)
        n = self.q_from_rad.size
        self.q_to_rad = np.array(q_to_rad, dtype=float).reshape(n)
        self.max_velocity_rad_s = np.broadcast_to(
            np.asarray(max_velocity_rad_s, dtype=float), (n,)
        ).copy()
        self.max_acceleration_rad_s2 = np.broadcast_to(
            np.asarray(max_acceleration_rad_s2, dtype=float), (n,)
        ).copy()
        if np.any(self.max_velocity_rad_s <= 0) or np.any(self.max_acceleration_rad_s2 <= 0):
            raise ValueError("max velocity and acceleration must be > 0")
        if dwell_s < 0.0:
            raise ValueError("dwell_s must be >= 0")
        self.t_start_s = float(t_start_s)
        self.back_and_forth = back_and_forth
        self.dwell_s = float(dwell_s)
        d = np.abs(self.q_to_rad - self.q_from_rad)
        v, a = self.max_velocity_rad_s, self.max_acceleration_rad_s2
        self._distance = d
        self._direction = np.sign(self.q_to_rad - self.q_from_rad)
        #: peak velocity each joint reaches (v_max, or less on a triangular move)
        self.peak_velocity_rad_s = np.minimum(v, np.sqrt(a * d))
        self._t_acc = self.peak_velocity_rad_s / a
        vp = self.peak_velocity_rad_s
        self._t_cruise = np.maximum(
            np.divide(d - vp * self._t_acc, vp, out=np.zeros(n), where=vp > 0), 0.0
        )
        #: duration of one move (from -> to), per joint
        self.move_duration_s = 2.0 * self._t_acc + self._t_cruise

    def _phase(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Time into the current move and its direction (+1 out, -1 back), per joint."""
        tau = np.full(self.q_from_rad.size, max(t_s - self.t_start_s, 0.0))
        sign = np.ones_like(tau)
        if self.back_and_forth:
            period = 2.0 * (self.move_duration_s + self.dwell_s)
            live = period > 0
            tau = np.where(live, np.mod(tau, np.where(live, period, 1.0)), 0.0)
            half = self.move_duration_s + self.dwell_s
            back = tau >= half
            tau = np.where(back, tau - half, tau)
            sign = np.where(back, -1.0, 1.0)
        return tau, sign

    def _profile(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Distance, speed and acceleration along a from -> to move at time tau into it."""
        a = self.max_acceleration_rad_s2
        vp, ta, tc, d = self.peak_velocity_rad_s, self._t_acc, self._t_cruise, self._distance
        t_end = self.move_duration_s
        tau = np.minimum(tau, t_end)
        accel = tau < ta
        decel = tau > ta + tc
        t_left = t_end - tau
        s = np.where(
            accel,
            0.5 * a * tau**2,
            np.where(decel, d - 0.5 * a * t_left**2, 0.5 * a * ta**2 + vp * (tau - ta)),
        )
        v = np.where(accel, a * tau, np.where(decel, a * t_left, vp))
        acc = np.where(accel, a, np.where(decel, -a, 0.0))
        acc = np.where(tau >= t_end, 0.0, acc)
        return s, v, acc

    def sample(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        tau, sign = self._phase(t_s)
        s, v, _ = self._profile(tau)
        # Outbound from q_from, or (back_and_forth) inbound from q_to.
        start = np.where(sign > 0, self.q_from_rad, self.q_to_rad)
        step = self._direction * sign
        return start + step * s, step * v

    def acceleration(self, t_s: float) -> np.ndarray:
        tau, sign = self._phase(t_s)
        _, _, acc = self._profile(tau)
        return self._direction * sign * acc

    @property
    def period_s(self) -> float:
        """Longest joint's back-and-forth period (one move when not back and forth)."""
        one = float(np.max(self.move_duration_s)) if self.move_duration_s.size else 0.0
        return 2.0 * (one + self.dwell_s) if self.back_and_forth else one
