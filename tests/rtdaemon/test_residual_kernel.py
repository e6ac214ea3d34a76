"""The residual pipeline's compiled kernel (rtdaemon/core/_residual_kernel.c) against its Python
reference, side by side over random sequences of cycles.

Two pipelines from the same config, one ``kernels="compiled"``, one ``kernels="python"``, fed
the same steps (random q, qd and torque, large external torques that cross the levels), lost
cycles, resets, payload changes and steps the kernel's pipeline takes on the reference path
(the paths mixed), on dcra7 and planar2, with and without friction
compensation, with fixed and state-dependent levels, MESO with a GM shadow, MESO alone and GM
with a MESO shadow, at 1 and 4 kHz. What is compared, every cycle:

* identical: the level, the contact and collision masks, the acceleration estimate and the
  levels in force (the kernel does the reference's elementwise operations in its order; the
  levels depend on the residual only through the guard's comparison);
* within the rounding bound of the operation (not bit for bit, and why):

  - ``p = M qd`` and ``C^T qd``: numpy's products go through OpenBLAS (``dgemv``: its own
    summation order, fused multiply-adds), the kernel sums in index order. Both are within
    the textbook bound of an n-term dot product, ``n eps sum_j |a_j b_j|``, of the exact
    value, so of each other within twice that;
  - the friction torque: ``exp`` and ``tanh`` are glibc's in the kernel, numpy's own SIMD loops
    in the reference (measured here: exp up to 1 ulp apart, tanh up to 3);
  - everything the observers compute from those (states, residuals): exact arithmetic of the
    same transition on inputs a few ulp apart, so a few ulp of the terms summed, cycle by
    cycle. Across many cycles the observer carries them on (it is a filter): the long runs
    bound the drift relative to the size of the momentum and torque the run has seen.

A run with ``sync`` copies the reference's state into the kernel's before every cycle, so each
cycle starts equal and its difference is that one cycle's rounding: the tight bounds above. A
run without it lets the two drift apart as a loop would (the wide bound ``DRIFT_EPS``).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rtdaemon.config import config_from_mapping
from rtdaemon.core.pipeline import ResidualPipeline

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
EPS = np.finfo(float).eps
#: the drift of an unsynchronised run, in eps of the largest momentum or torque seen so far:
#: the observers' gains and poles carry each cycle's few-ulp difference on (measured: up to
#: ~90 eps over 32 x 100 random runs of up to 120 cycles; a filter, so it does not grow on)
DRIFT_EPS = 1e3

pytest.importorskip("rtdaemon.core._residual_kernel", reason="the compiled kernel is not built")


def _mapping(name: str) -> dict:
    return yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())


_BASE = {name: _mapping(name) for name in ("dcra7", "planar2")}


def _config(name, *, friction, adaptive, observers, period_s, contact_fraction):
    data = copy.deepcopy(_BASE[name])
    n = len(data["joints"])
    data["cycle"]["period_s"] = period_s
    data.setdefault("sim", {})["substep_s"] = 0.00005  # divides both rates (the plant's, unused)
    data["observer"]["primary"], data["observer"]["shadow"] = observers
    if data["observer"]["shadow"] is None:
        del data["observer"]["shadow"]
    det = data["detection"]
    det["thresholds_nm"] = [8.0 + 2.0 * j for j in range(n)]
    det["velocity_gain_nms_rad"] = [1.5] * n if adaptive else [0.0] * n
    det["acceleration_gain_nms2_rad"] = [0.02 * (j + 1) for j in range(n)] if adaptive else 0.0
    det["acceleration_term_max_nm"] = [3.0] * n
    det["contact_fraction"] = contact_fraction
    if friction:
        data["compensation"] = {
            "friction": {
                "coulomb_nm": [1.1 - 0.1 * j for j in range(n)],
                "stribeck_nm": [0.8 - 0.1 * j for j in range(n)],
                "stribeck_velocity_rad_s": 0.05,
                "viscous_nms_rad": [0.5] * n,
                "smoothing_velocity_rad_s": 0.01,
            }
        }
    else:
        data.pop("compensation", None)
    return config_from_mapping(data, source_path=str(CONFIG_DIR / f"{name}_kernel_test.yaml"))


def _pair(cfg):
    fast = ResidualPipeline.from_config(cfg, kernels="compiled")
    ref = ResidualPipeline.from_config(cfg, kernels="python")
    assert fast.kernel_path == "compiled" and ref.kernel_path == "python"
    return fast, ref


def _sync(src: ResidualPipeline, dst: ResidualPipeline) -> None:
    """Every state a step reads, copied in place from ``src`` into ``dst``."""
    for a, b in zip(src.observers, dst.observers, strict=True):
        b._s[:] = a._s
        b._out[:] = a._out
        b._started = a._started
    ta, tb = src.thresholds, dst.thresholds
    for name in ("qdd_estimate_rad_s2", "_qd_prev", "_dyn", "collision_nm", "contact_nm"):
        getattr(tb, name)[:] = getattr(ta, name)
    tb._started, tb._gap_cycles = ta._started, ta._gap_cycles


def _within(a, b, bound, what):
    a, b = np.asarray(a), np.asarray(b)
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b)), what
    excess = np.abs(a - b) - bound
    assert np.all(excess <= 0), (what, np.max(np.abs(a - b)), bound)


def _compare(fast, ref, q, qd, tau, *, synced, x_before, scale):
    assert fast.level == ref.level
    assert fast.detector.contact_mask() == ref.detector.contact_mask()
    assert fast.detector.joint_mask() == ref.detector.joint_mask()
    th_f, th_r = fast.thresholds, ref.thresholds
    assert np.array_equal(th_f.qdd_estimate_rad_s2, th_r.qdd_estimate_rad_s2)
    assert np.array_equal(th_f._qd_prev, th_r._qd_prev)
    assert np.array_equal(th_f.collision_nm, th_r.collision_nm)
    assert np.array_equal(th_f.contact_nm, th_r.contact_nm)
    assert np.array_equal(th_f._dyn, th_r._dyn)
    assert np.array_equal(fast._q_last, ref._q_last) and np.array_equal(fast._qd_last, ref._qd_last)
    dyn = ref.dynamics
    n = dyn.n
    m_abs = np.abs(dyn.mass_matrix(q))
    c_abs = np.abs(dyn.coriolis_matrix(q, qd))
    g_abs = np.abs(dyn.gravity(q))
    fr = ref.friction
    # the friction torque: exp and tanh a few ulp apart, each then scaled and summed
    f_bound = 8 * EPS * (fr.coulomb_nm + fr.stribeck_nm + np.abs(fr.torque_nm))
    _within(fast.friction_nm, ref.friction_nm, f_bound, "friction")
    # an n-term dot product is within n eps sum|a b| of exact: two of them within twice that
    p_bound = 2 * n * EPS * (m_abs @ np.abs(qd))
    ctq_bound = 2 * n * EPS * (c_abs.T @ np.abs(qd))
    tp_terms = np.abs(tau) + c_abs.T @ np.abs(qd) + g_abs + np.abs(fr.torque_nm)
    tp_bound = ctq_bound + f_bound + 4 * EPS * tp_terms
    if synced:
        _within(fast.dynamics.p, dyn.p, p_bound, "p")
        _within(fast.dynamics.tau_p, dyn.tau_p, tp_bound, "tau_p")
        for a, b, x0 in zip(fast.observers, ref.observers, x_before, strict=True):
            if x0 is None:
                continue  # its first step: the reference's, in both
            # the same transition G on the same state; its inputs y = p, u = tau_p as above
            mn = b.order * n
            d_in = np.zeros_like(b._s)
            d_in[mn : mn + n] = p_bound
            d_in[mn + n :] = tp_bound
            g_abs_obs = np.abs(b._g)
            s_used = np.concatenate([x0, b._s[mn:]])
            cols = b._s.size
            bound = g_abs_obs @ d_in + 2 * cols * EPS * (g_abs_obs @ np.abs(s_used))
            _within(a._out, b._out, bound, f"{b.name} out")
            _within(a._s, b._s, np.concatenate([bound[n:], d_in[mn:]]), f"{b.name} state")
    else:
        for a, b in zip(fast.observers, ref.observers, strict=True):
            _within(a._s, b._s, DRIFT_EPS * EPS * scale, f"{b.name} drift of the state")
            _within(a.residual, b.residual, DRIFT_EPS * EPS * scale, f"{b.name} drift of r")


_OBSERVERS = [("MESO", "GM"), ("MESO", None), ("GM", "MESO")]

_ops = st.lists(
    st.sampled_from(["step"] * 12 + ["hit"] * 4 + ["gap", "gap2", "reset", "payload", "mixed"]),
    min_size=20,
    max_size=120,
)


@settings(
    max_examples=100,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(
    name=st.sampled_from(["dcra7", "planar2"]),
    friction=st.booleans(),
    adaptive=st.booleans(),
    observers=st.sampled_from(_OBSERVERS),
    period_s=st.sampled_from([0.001, 0.00025]),
    contact_fraction=st.sampled_from([1.0, 0.6]),
    sync=st.booleans(),
    ops=_ops,
    seed=st.integers(0, 2**32 - 1),
)
def test_kernel_is_the_reference(
    name, friction, adaptive, observers, period_s, contact_fraction, sync, ops, seed
):
    cfg = _config(
        name,
        friction=friction,
        adaptive=adaptive,
        observers=observers,
        period_s=period_s,
        contact_fraction=contact_fraction,
    )
    fast, ref = _pair(cfg)
    n = fast.n
    rng = np.random.default_rng(seed)
    model, data = ref.dynamics.model, ref.dynamics.model.createData()
    q, qd, tau = np.zeros(n), np.zeros(n), np.zeros(n)  # the loop's arrays: same each cycle
    scale = 1.0
    for op in ops:
        if op in ("gap", "gap2"):
            for _ in range(1 + (op == "gap2")):
                assert fast.step_missing() == ref.step_missing() == 0
            continue
        if op == "reset":
            fast.reset()
            ref.reset()
            continue
        if op == "payload":
            mass = float(rng.uniform(0.0, 3.0))
            com, inertia = rng.uniform(-0.05, 0.05, 3), rng.uniform(1e-4, 1e-2, 3)
            fast.set_payload(mass, com, inertia)
            ref.set_payload(mass, com, inertia)
            continue
        # a motion the model explains, the measurement noise, and (a hit) an external torque
        q[:] = rng.uniform(-2.5, 2.5, n)
        qd[:] = rng.normal(0.0, 1.0, n) * rng.choice([0.005, 0.3, 2.0])
        tau[:] = pin.rnea(model, data, q, qd, rng.normal(0.0, 3.0, n))
        tau += rng.normal(0.0, 0.2, n)
        if op in ("hit", "mixed"):
            tau += rng.normal(0.0, 1.0, n) * rng.choice([5.0, 15.0, 60.0])
        if sync:
            _sync(ref, fast)
        x_before = [ob._x.copy() if ob._started else None for ob in ref.observers]
        if op == "mixed":  # the kernel's pipeline takes one step on the reference path
            level = fast._step_reference(q, qd, tau)
        else:
            level = fast.step(q, qd, tau)
        assert level == ref.step(q, qd, tau) == fast.level
        scale = max(
            scale, float(np.max(np.abs(ref.dynamics.p))), float(np.max(np.abs(ref.dynamics.tau_p)))
        )
        _compare(fast, ref, q, qd, tau, synced=sync, x_before=x_before, scale=scale)


def test_compiled_runs_the_kernel_and_python_the_reference(monkeypatch):
    cfg = _config(
        "dcra7",
        friction=True,
        adaptive=True,
        observers=("MESO", "GM"),
        period_s=0.00025,
        contact_fraction=0.8,
    )
    fast, ref = _pair(cfg)
    calls = {"fast": 0, "ref": 0}

    def counting(pipe, key):
        orig = pipe._step_reference

        def counted(*args):
            calls[key] += 1
            return orig(*args)

        monkeypatch.setattr(pipe, "_step_reference", counted)

    counting(fast, "fast")
    counting(ref, "ref")
    q, qd, tau = np.full(7, 0.3), np.full(7, 0.1), np.full(7, 1.0)
    for _ in range(50):
        fast.step(q, qd, tau)
        ref.step(q, qd, tau)
    # the kernel's pipeline ran the reference for the first step only (it seeds the observers)
    assert calls == {"fast": 1, "ref": 50}
    fast.reset()
    for _ in range(5):
        fast.step(q, qd, tau)
    assert calls["fast"] == 2  # and again after a reset
    # without the kernel's module, "compiled" is an error and "auto" the reference
    from rtdaemon.kernels import KernelError, load_kernel

    monkeypatch.setitem(__import__("sys").modules, "rtdaemon.core._residual_kernel", None)
    with pytest.raises(KernelError):
        load_kernel("rtdaemon.core._residual_kernel", "compiled")
    assert ResidualPipeline.from_config(cfg, kernels="auto").kernel_path == "python"


@pytest.mark.parametrize("observers", [("RESO", None), ("MESO", "ESO"), ("ESO", "GM")])
def test_observers_needing_m_inverse_run_the_reference(observers):
    cfg = _config(
        "planar2",
        friction=False,
        adaptive=False,
        observers=observers,
        period_s=0.001,
        contact_fraction=1.0,
    )
    pipe = ResidualPipeline.from_config(cfg, kernels="compiled")
    assert pipe.kernel_path == "python" and pipe._kernel is None
    pipe.step(np.zeros(2), np.zeros(2), np.zeros(2))


def test_pinocchio_terms_are_views_of_storage_never_reallocated():
    """The kernel holds data.M, data.C and data.g once: they must stay where they are through
    steps, model changes (a payload) and Pinocchio's other algorithms on the same data."""
    cfg = _config(
        "dcra7",
        friction=False,
        adaptive=False,
        observers=("MESO", "GM"),
        period_s=0.001,
        contact_fraction=1.0,
    )
    pipe = ResidualPipeline.from_config(cfg, kernels="compiled")
    dyn = pipe.dynamics

    def where():
        return [v.__array_interface__["data"][0] for v in dyn.momentum_term_views()]

    before = where()
    rng = np.random.default_rng(0)
    for k in range(200):
        q, qd = rng.normal(size=7), rng.normal(size=7)
        pipe.step(q, qd, rng.normal(size=7))
        if k == 100:
            pipe.set_payload(1.5, (0.0, 0.0, 0.05), (0.003, 0.003, 0.001))
            pin.computeAllTerms(dyn.model, dyn.data, q, qd)
            pin.aba(dyn.model, dyn.data, q, qd, np.zeros(7))
    assert where() == before
    m_view, c_view, g_view = dyn.momentum_term_views()
    q, qd = rng.normal(size=7), rng.normal(size=7)
    dyn.compute_momentum_terms(q, qd)
    assert np.array_equal(m_view, pin.crba(dyn.model, pin.Data(dyn.model), q))
    assert np.array_equal(m_view, m_view.T)  # whole and symmetric, as the kernel reads it
    assert np.array_equal(c_view, dyn.coriolis_matrix(q, qd))
    assert np.array_equal(g_view, dyn.gravity(q))


def test_kernel_takes_strided_inputs_and_refuses_others():
    """A column of a recorded run is a strided view: the kernel reads it as the reference does.
    What it cannot read (another length, another type) is refused before anything is written."""
    cfg = _config(
        "dcra7",
        friction=True,
        adaptive=True,
        observers=("MESO", "GM"),
        period_s=0.001,
        contact_fraction=0.8,
    )
    fast, ref = _pair(cfg)
    rng = np.random.default_rng(5)
    run = np.asfortranarray(rng.normal(size=(3, 40, 7)))  # q, qd, tau per cycle: strided rows
    for k in range(40):
        q, qd, tau = run[0, k], run[1, k], run[2, k] * 30.0
        assert not q.flags.c_contiguous
        assert fast.step(q, qd, tau) == ref.step(q.copy(), qd.copy(), tau.copy())
        _compare(fast, ref, q, qd, tau, synced=False, x_before=None, scale=100.0)
    state = [ob._s.copy() for ob in fast.observers]
    with pytest.raises(ValueError, match="float64 arrays of 7"):
        fast.step(q, qd, np.zeros(8))
    with pytest.raises(ValueError, match="float64 arrays of 7"):
        fast.step(q, qd, np.zeros(7, dtype=np.float32))
    assert all(np.array_equal(a, ob._s) for a, ob in zip(state, fast.observers, strict=True))


def _leaves(args):
    if isinstance(args, tuple):
        for a in args:
            yield from _leaves(a)
    elif isinstance(args, np.ndarray):
        yield args


def test_no_method_rebinds_an_array_the_kernel_holds():
    """The kernel holds the arrays once, at construction: every method of the pipeline and its
    parts must keep writing those very arrays (and the views of Pinocchio's storage stay put)."""
    cfg = _config(
        "dcra7",
        friction=True,
        adaptive=True,
        observers=("MESO", "GM"),
        period_s=0.00025,
        contact_fraction=0.8,
    )
    pipe = ResidualPipeline.from_config(cfg, kernels="compiled")

    def held():
        arrays = list(_leaves(pipe._kernel_args()))
        # arrays[:3] are data.M, data.C, data.g: a new view object each time, the same memory
        return [id(a) for a in arrays[3:]], [a.__array_interface__["data"][0] for a in arrays]

    before = held()
    rng = np.random.default_rng(2)
    q, qd, tau = np.zeros(7), np.zeros(7), np.zeros(7)
    for k in range(60):
        q[:], qd[:], tau[:] = rng.normal(size=7), rng.normal(size=7), rng.normal(size=7) * 20
        pipe.step(q, qd, tau)
        pipe._step_reference(q, qd, tau)
        if k % 7 == 3:
            pipe.step_missing()
        if k % 11 == 5:
            pipe.set_payload(float(k % 3), (0.0, 0.0, 0.05), (0.003, 0.003, 0.001))
        if k % 13 == 7:
            pipe.reset()
        pipe.thresholds.update(qd, pipe.residual_nm)
        pipe.thresholds.skip()
        pipe.friction.torque(qd)
        pipe.detector.level(pipe.residual_nm)
        pipe.detector.crossed(pipe.residual_nm)
        for ob in pipe.observers:
            ob.predict(pipe.dynamics)
            ob.rebase_momentum(np.full(7, 1e-3))
    pipe.dynamics.step(q, qd, tau)
    assert held() == before
