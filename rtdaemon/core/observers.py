"""External-torque observers of the paper: GM (eq. 9), ESO (eq. 13-15), RESO (eq. 16-17) and
MESO (eq. 24-25), behind one small interface, vectorized over joints.

Arrays in, arrays out: an observer knows nothing of buses or clocks. Each one is a linear
system per joint, ``x' = A x + b_y y + b_u u``, driven by a measured signal ``y`` and a known
input ``u`` that the rigid-body model supplies:

========  ==================  ========================  ==========================  ===========
observer  state x             y (measured)              u (known input)             residual
========  ==================  ========================  ==========================  ===========
GM        p_hat               p = M qd                  tau_p (eq. 22)              K (p - p_hat)
ESO       q_hat, qd_hat, f    q                         M^-1 tau_a (eq. 10)         M f_hat
RESO      qd_hat, f           qd                        M^-1 tau_a                  M f_hat
MESO      p_hat, tau_ext      p = M qd                  tau_p                       z2
========  ==================  ========================  ==========================  ===========

Gains by pole placement (eq. 29): all observer poles at ``-omega_o`` per joint, so
``beta = (2 w, w^2)`` for the second-order RESO/MESO and ``(3 w, 3 w^2, w^3)`` for the
third-order ESO; GM's pole is at ``-K``.

Discretization. The observers run on samples, and how the continuous design of the paper is
carried to samples decides their delays and whether their residual is zero when it should be:

* ``exact`` (default): the model inside the observer (a chain of integrators driven by ``u``:
  ``p' = tau_p + f``, ``f' = 0`` for MESO) is discretized exactly, and the observer gain is placed
  so that the discrete error poles sit at ``z = e^{-w T}``, the exact image of the continuous
  poles ``s = -w`` (Miklosovic, Radke and Gao's discrete ESO, "current estimator" form: the
  estimate of cycle k is corrected with the measurement of cycle k, then predicted to k+1).
  Because the internal model integrates ``u`` exactly as the sampled plant does, a constant
  ``tau_p`` leaves no residual and a constant ``tau_ext`` is reproduced with unit gain. A plain
  zero-order-hold discretization of the *observer* (``e^{A_obs T}``) has neither property: it
  treats the momentum as held between samples although it is the integral of ``u``, which
  leaves a false residual of ``K T / (1 - e^{-K T}) - 1`` (2.3 % of ``tau_p`` for GM at 1 kHz).
* ``euler``: forward Euler of the continuous observer, ``x+ = x + T (A x + beta (y - x0) + b u)``
  (prediction form; the poles move to about ``1 - w T``), kept because it is what a Simulink
  fixed-step model of the paper does.

GM is the first-order case: ``r_k = K_d (p_k - p_hat_k)``, ``p_hat+ = p_hat + T (tau_p + r_k)``
with ``K_d = (1 - e^{-K T}) / T`` (``exact``, the pole at ``e^{-K T}``) or ``K_d = K``
(``euler``). The hold on the inputs costs about half a sample of delay against continuous time
(0.5 ms at 1 kHz, 0.125 ms at 4 kHz); the current-estimator form gains about one sample back.
The tests measure both rates against the continuous-time theory.

Per step an observer does one matrix-vector product over a stacked ``[x; y; u]`` buffer and,
for ESO/RESO, one more with ``M``: nothing is allocated.

A cycle without a measurement (a lost frame) is :meth:`Observer.predict`: the state is carried
one period through the observer's own model with the last input and no correction, the exact
discretization's ``x+ = Phi x + Gamma u`` (the disturbance estimate held). Holding the state
instead would leave it a period behind the arm: the next measurement then shows the whole
period's momentum change as a residual step. A change of the rigid-body model between two
cycles (a payload) changes the measured momentum ``p = M qd`` at once;
:meth:`Observer.rebase_momentum` moves the momentum state by the same amount so the change
leaves no residual step.
"""

from __future__ import annotations

import abc
import math
from collections.abc import Sequence

import numpy as np

from rtdaemon.core.dynamics import RigidBodyModel, Terms

__all__ = [
    "Observer",
    "GM",
    "ESO",
    "RESO",
    "MESO",
    "OBSERVER_KINDS",
    "make_observer",
]


def _per_joint(value: float | Sequence[float] | np.ndarray, n: int, what: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{what} must be finite and > 0 per joint, got {arr}")
    return arr


def _ackermann(phi: np.ndarray, c: np.ndarray, char_poly: np.ndarray) -> np.ndarray:
    """Gain L placing the poles of ``phi - L c`` at the roots of ``char_poly`` (observer form)."""
    m = phi.shape[0]
    obs = np.vstack([c @ np.linalg.matrix_power(phi, i) for i in range(m)])
    alpha = sum(coef * np.linalg.matrix_power(phi, m - i) for i, coef in enumerate(char_poly))
    e_m = np.zeros(m)
    e_m[-1] = 1.0
    return alpha @ np.linalg.solve(obs, e_m)


class Observer(abc.ABC):
    """One residual generator for ``n`` joints.

    ``step(dyn, q, qd)`` takes the rigid-body terms of this cycle (``dyn`` already stepped with
    this cycle's q, qd, tau) and returns ``residual``, an array owned by the observer and
    overwritten in place each step: estimated external torque per joint, Nm.
    """

    #: the observer's name as the paper writes it
    name: str = ""
    #: which rigid-body terms the observer reads
    needs: Terms = Terms.MOMENTUM
    #: observer states per joint
    order: int = 0
    #: residual = the disturbance estimate itself (False: ESO/RESO multiply it by M)
    _residual_is_estimate: bool = True

    def __init__(self, n: int, period_s: float, discretization: str = "exact") -> None:
        if period_s <= 0:
            raise ValueError(f"period_s must be > 0, got {period_s}")
        if discretization not in ("exact", "euler"):
            raise ValueError(f"discretization must be 'exact' or 'euler', got {discretization!r}")
        self.n = n
        self.period_s = period_s
        self.discretization = discretization
        m = self.order
        # s = [x_0 (n), ..., x_{m-1} (n), y (n), u (n)]: component-major, so each slice is one
        # signal over all joints and a contiguous view. One product G s gives
        # [disturbance estimate of this cycle (n); predicted state for the next cycle (m n)].
        self._s = np.zeros((m + 2) * n)
        self._x = self._s[: m * n]
        self._y = self._s[m * n : (m + 1) * n]
        self._u = self._s[(m + 1) * n :]
        self._out = np.zeros((m + 1) * n)
        self._f_hat = self._out[:n]
        self._x_next = self._out[n:]
        self._g = self._transition()
        # GM and MESO report their estimate as it is: the residual is a view, not a copy.
        self.residual = self._f_hat if self._residual_is_estimate else np.zeros(n)
        self._started = False

    # -- what a subclass defines

    @abc.abstractmethod
    def _blocks(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        """Joint j's rows over its local ``[x_0..x_{m-1}, y, u]``.

        Returns (estimate row, next-state rows).
        """

    @abc.abstractmethod
    def _inputs(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        """Write this cycle's y and u into ``self._y`` and ``self._u``."""

    @abc.abstractmethod
    def _initial_state(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        """Start the states on the measurements, with zero disturbance (no start transient)."""

    def _output(self, dyn: RigidBodyModel) -> None:  # noqa: B027 - GM/MESO need nothing
        """Residual from this cycle's disturbance estimate; ESO and RESO multiply by M."""

    # -- shared machinery

    def _transition(self) -> np.ndarray:
        n, m = self.n, self.order
        g = np.zeros(((m + 1) * n, (m + 2) * n))
        for j in range(n):
            est, nxt = self._blocks(j)
            jc = [c * n + j for c in range(m + 2)]
            g[j, jc] = est
            g[np.ix_([n + r * n + j for r in range(m)], jc)] = nxt
        return g

    def step(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        self._inputs(dyn, q, qd)
        if not self._started:
            self._initial_state(dyn, q, qd)
            self._started = True
        np.dot(self._g, self._s, out=self._out)
        self._x[:] = self._x_next
        if not self._residual_is_estimate:
            self._output(dyn)
        return self.residual

    def predict(self, dyn: RigidBodyModel) -> np.ndarray:
        """A cycle without a measurement: carry the state one period with the last input and
        no correction (the residual is the disturbance estimate so carried). Before the
        first step there is nothing to carry: a no-op."""
        if not self._started:
            return self.residual
        self._predicted_measurement()  # zero innovation: the correction drops out
        np.dot(self._g, self._s, out=self._out)
        self._x[:] = self._x_next
        if not self._residual_is_estimate:
            self._output(dyn)
        return self.residual

    def _predicted_measurement(self) -> None:
        """y := what the state predicts it to be (state 0 for the integrator chains)."""
        self._y[:] = self._x[: self.n]

    def rebase_momentum(self, delta_p: np.ndarray) -> None:
        """The model changed between cycles and the momentum it computes moved by ``delta_p``
        at the same (q, qd): move the momentum state with it. ESO and RESO estimate q and qd,
        which a model change does not move: nothing to do."""
        if self.needs & Terms.MOMENTUM and self._started:
            self._x[: self.n] += delta_p

    def reset(self) -> None:
        """Forget all state: the next step starts again from its measurements."""
        self._s[:] = 0.0
        self._out[:] = 0.0
        self.residual[:] = 0.0  # a view of _out for GM/MESO: same memory, still zero
        self._started = False

    def discrete_poles(self) -> np.ndarray:
        """Poles of the discrete estimation-error dynamics per joint, shape (n, order).

        The true chain obeys the same next-state map with y = x_0, so the error evolves with the
        state block of the next-state rows alone.
        """
        m = self.order
        return np.array(
            [np.sort(np.linalg.eigvals(self._blocks(j)[1][:, :m]).real) for j in range(self.n)]
        )


class GM(Observer):
    """Generalized-momentum observer (eq. 9): ``r = K (p - p_hat)``, ``p_hat' = tau_p + r``.

    First order: ``r / tau_ext = K / (s + K)``.
    """

    name = "GM"
    needs = Terms.MOMENTUM
    order = 1

    def __init__(
        self,
        n: int,
        period_s: float,
        gain_1_s: float | Sequence[float],
        discretization: str = "exact",
    ) -> None:
        self.gain_1_s = _per_joint(gain_1_s, n, "GM gain")
        super().__init__(n, period_s, discretization)
        self._inv_kd = 1.0 / np.array([-self._blocks(j)[0][0] for j in range(n)])

    def _predicted_measurement(self) -> None:
        # GM's state holds no disturbance: the measurement that keeps r at its last value
        # (p = p_hat + r / K_d) carries p_hat with tau_p + r, as the plant would move
        np.multiply(self.residual, self._inv_kd, out=self._y)
        np.add(self._y, self._x, out=self._y)

    def _blocks(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        t, k = self.period_s, self.gain_1_s[j]
        k_d = (1.0 - np.exp(-k * t)) / t if self.discretization == "exact" else k
        est = np.array([-k_d, k_d, 0.0])  # r = K_d (p - p_hat)
        nxt = np.array([[1.0 - t * k_d, t * k_d, t]])  # p_hat + T (tau_p + r)
        return est, nxt

    def _inputs(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._y[:] = dyn.p
        self._u[:] = dyn.tau_p

    def _initial_state(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._x[:] = dyn.p


class _ESOBase(Observer):
    """The ESO family: an integrator chain with the disturbance as its last state.

    ``u_index`` is the state the known input drives; the measurement is state 0.
    """

    u_index: int = 0

    def __init__(
        self,
        n: int,
        period_s: float,
        omega_o_rad_s: float | Sequence[float],
        discretization: str = "exact",
    ) -> None:
        self.omega_o_rad_s = _per_joint(omega_o_rad_s, n, "observer bandwidth")
        super().__init__(n, period_s, discretization)

    def beta(self, j: int) -> np.ndarray:
        """Continuous gains: coefficients of (s + w)^order, the pole placement of eq. (29)."""
        return np.poly(np.full(self.order, -self.omega_o_rad_s[j]))[1:]

    def _blocks(self, j: int) -> tuple[np.ndarray, np.ndarray]:
        m, t, w = self.order, self.period_s, self.omega_o_rad_s[j]
        shift = np.eye(m, k=1)
        b_u = np.zeros(m)
        b_u[self.u_index] = 1.0
        c = np.zeros(m)
        c[0] = 1.0
        if self.discretization == "euler":
            # Prediction form of forward Euler: the estimate of this cycle is the updated state.
            beta = self.beta(j)
            phi_obs = np.eye(m) + t * (shift - np.outer(beta, c))
            nxt = np.column_stack([phi_obs, t * beta, t * b_u])
            return nxt[m - 1], nxt
        # Exact model: Phi = e^{shift T} (Taylor terminates), Gamma = int_0^T e^{shift s} ds b_u.
        phi = sum(
            (np.linalg.matrix_power(shift * t, i) / math.factorial(i) for i in range(m)),
            start=np.zeros((m, m)),
        )
        gamma = sum(
            (
                np.linalg.matrix_power(shift, i) @ b_u * t ** (i + 1) / math.factorial(i + 1)
                for i in range(m)
            ),
            start=np.zeros(m),
        )
        lam = np.exp(-w * t)
        l_pred = _ackermann(phi, c, np.poly(np.full(m, lam)))
        l_cur = np.linalg.solve(phi, l_pred)
        # Current estimator: x_bar = x_hat + L_c (y - x_hat_0); x_hat+ = Phi x_bar + Gamma u.
        corr = np.column_stack([np.eye(m) - np.outer(l_cur, c), l_cur, np.zeros(m)])
        nxt = phi @ corr
        nxt[:, m + 1] = gamma
        return corr[m - 1], nxt


class MESO(_ESOBase):
    """Modified ESO (eq. 24-25): second order on the momentum, no ``M^-1``; residual ``z2``.

    ``z2 / tau_ext = w^2 / (s + w)^2``.
    """

    name = "MESO"
    needs = Terms.MOMENTUM
    order = 2
    u_index = 0

    def _inputs(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._y[:] = dyn.p
        self._u[:] = dyn.tau_p

    def _initial_state(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._x[: self.n] = dyn.p
        self._x[self.n :] = 0.0


class RESO(_ESOBase):
    """Reduced-order ESO (eq. 16-17) on the measured ``qd``; residual ``M f_hat`` (eq. 15)."""

    name = "RESO"
    needs = Terms.INVERSE
    _residual_is_estimate = False
    order = 2
    u_index = 0

    def _inputs(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._y[:] = qd
        np.dot(dyn.m_inv, dyn.tau_a, out=self._u)

    def _initial_state(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._x[: self.n] = qd
        self._x[self.n :] = 0.0

    def _output(self, dyn: RigidBodyModel) -> None:
        np.dot(dyn.M, self._f_hat, out=self.residual)


class ESO(_ESOBase):
    """Third-order ESO (eq. 13-15) on the link position ``q``; residual ``M f_hat``."""

    name = "ESO"
    needs = Terms.INVERSE
    _residual_is_estimate = False
    order = 3
    u_index = 1

    def _inputs(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        self._y[:] = q
        np.dot(dyn.m_inv, dyn.tau_a, out=self._u)

    def _initial_state(self, dyn: RigidBodyModel, q: np.ndarray, qd: np.ndarray) -> None:
        n = self.n
        self._x[:n] = q
        self._x[n : 2 * n] = qd
        self._x[2 * n :] = 0.0

    def _output(self, dyn: RigidBodyModel) -> None:
        np.dot(dyn.M, self._f_hat, out=self.residual)


OBSERVER_KINDS: dict[str, type[Observer]] = {"GM": GM, "ESO": ESO, "RESO": RESO, "MESO": MESO}


def make_observer(
    kind: str,
    n: int,
    period_s: float,
    *,
    omega_o_rad_s: float | Sequence[float] = 200.0,
    gm_gain_1_s: float | Sequence[float] = 45.0,
    discretization: str = "exact",
) -> Observer:
    """An observer by the paper's name, with GM's gain or the ESO bandwidth as it needs."""
    if kind not in OBSERVER_KINDS:
        raise ValueError(f"unknown observer {kind!r}; one of {', '.join(OBSERVER_KINDS)}")
    if kind == "GM":
        return GM(n, period_s, gm_gain_1_s, discretization)
    eso = OBSERVER_KINDS[kind]
    assert issubclass(eso, _ESOBase)  # every kind but GM is an ESO, built with its bandwidth
    return eso(n, period_s, omega_o_rad_s, discretization)
