"""The residual pipeline: with the schema's defaults (fixed thresholds, no friction
compensation) it computes exactly what the loop computed before it existed; friction
compensation removes a known link friction; a model change re-based leaves no residual step;
lost cycles predicted instead of held.

The rigid arm these tests drive has no link friction and its model is exact, so they run the
paper's fixed thresholds without friction compensation (:func:`tests.detection_settings.
paper_config`), not the shipped detection calibrated for the as-built arm."""

import dataclasses
from pathlib import Path

import can
import numpy as np
import pinocchio as pin
import pytest
import yaml
from alloc_check import net_bytes

from drivers import default_codec
from rtdaemon.config import config_from_mapping
from rtdaemon.core.detect import Detector
from rtdaemon.core.dynamics import RigidBodyModel, Terms
from rtdaemon.core.friction import FrictionModel
from rtdaemon.core.observers import make_observer
from rtdaemon.core.pipeline import ResidualPipeline
from tests.detection_settings import paper_config, paper_mapping

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
CFG = paper_config()  # 15 / 15 / 8 / 8 / 3 / 3 / 3 Nm fixed, nothing compensated
CODEC = default_codec()
T = CFG.cycle.period_s
Q0 = np.array([0.0, 0.5, 0.0, 1.0, 0.0, 0.3, 0.0])
AMP = np.array([0.6, 0.3, 0.4, 0.5, 0.6, 0.6, 0.8])  # rad
W = np.array([2.0, 2.5, 1.5, 3.0, 2.0, 2.5, 3.0])  # rad/s: qd up to 1.5 rad/s


def _trajectory(k):
    t = k * T
    return (Q0 + AMP * np.sin(W * t), AMP * W * np.cos(W * t), -AMP * W**2 * np.sin(W * t))


def _torque(model, data, k):
    """The joint torque that moves a rigid arm of ``model`` along the trajectory."""
    q, qd, qdd = _trajectory(k)
    return q, qd, pin.rnea(model, data, q, qd, qdd).copy()


def _cfg(**detection):
    return dataclasses.replace(CFG, detection=dataclasses.replace(CFG.detection, **detection))


@pytest.mark.parametrize("kernels", ["python", "compiled"])
def test_with_defaults_it_is_the_chain_the_loop_ran_before(kernels):
    """The reference is that chain bit for bit; the compiled kernel within the rounding of its
    sums (test_residual_kernel.py: 1e3 eps of the largest momentum or torque), every level the
    same."""
    if kernels == "compiled":
        pytest.importorskip("rtdaemon.core._residual_kernel")
    pipe = ResidualPipeline.from_config(CFG, kernels=kernels)
    assert pipe.kernel_path == kernels
    # the loop's own construction before the pipeline (MESO + GM shadow, fixed thresholds)
    obs = CFG.observer
    old = [
        make_observer(
            k,
            7,
            T,
            omega_o_rad_s=obs.omega_o_rad_s,
            gm_gain_1_s=obs.gm_gain_1_s,
            discretization=obs.discretization,
        )
        for k in (obs.primary, obs.shadow)
    ]
    dyn = RigidBodyModel.from_config(CFG, Terms.MOMENTUM)
    det = Detector(np.array(CFG.detection.thresholds_nm), CFG.detection.isolation_fraction)
    model, data = dyn.model, dyn.model.createData()
    crossings, scale = 0, 1.0
    for k in range(N_CYCLES):
        q, qd, tau = _torque(model, data, k)
        if 800 <= k < 900:
            tau[3] -= 12.0  # an external torque on J4 that crosses its 8 Nm
        level = pipe.step(q, qd, tau)
        dyn.step(q, qd, tau)
        for ob in old:
            ob.step(dyn, q, qd)
        crossed = det.crossed(old[0].residual)
        if kernels == "python":
            assert np.array_equal(pipe.residual_nm, old[0].residual)
            assert np.array_equal(pipe.shadow_residual_nm, old[1].residual)
        else:
            scale = max(scale, np.max(np.abs(dyn.p)), np.max(np.abs(dyn.tau_p)))
            tol = 1e3 * np.finfo(float).eps * scale
            assert np.max(np.abs(pipe.residual_nm - old[0].residual)) <= tol
            assert np.max(np.abs(pipe.shadow_residual_nm - old[1].residual)) <= tol
        assert (level == 2) == crossed
        assert np.array_equal(pipe.collision_threshold_nm, det.thresholds_nm)
        crossings += crossed
        if crossed:
            assert pipe.detector.joint_mask() == det.joint_mask()
            got, want = pipe.detector.isolate(pipe.residual_nm), det.isolate(old[0].residual)
            if kernels == "compiled":  # its residual_nm: the floats above, within tol
                got, want = (dataclasses.replace(i, residual_nm=()) for i in (got, want))
            assert got == want
    assert crossings > 50


def test_contact_level_below_the_collision_level():
    pipe = ResidualPipeline.from_config(_cfg(contact_fraction=0.5))
    model, data = pipe.dynamics.model, pipe.dynamics.model.createData()
    levels = []
    for k in range(600):
        q, qd, tau = _torque(model, data, k)
        if k >= 200:
            tau[3] -= 6.0 if k < 400 else 10.0  # 0.75 then 1.25 of J4's 8 Nm
        levels.append(pipe.step(q, qd, tau))
    assert set(levels[:200]) == {0}
    assert set(levels[300:400]) == {1} and set(levels[500:]) == {2}
    assert pipe.level == 2 and pipe.detector.contact_mask() == 1 << 3


FRICTION = {
    "coulomb_nm": [3.0, 3.0, 2.0, 2.0, 0.5, 0.5, 0.5],
    "stribeck_nm": [1.0, 1.0, 0.5, 0.5, 0.2, 0.2, 0.2],
    "stribeck_velocity_rad_s": 0.1,
    "viscous_nms_rad": [4.0, 4.0, 2.0, 2.0, 0.5, 0.5, 0.5],
    "smoothing_velocity_rad_s": 0.01,
}


def test_friction_compensation_removes_a_known_link_friction():
    data = paper_mapping()
    data["compensation"] = {"friction": FRICTION}
    cfg_f = config_from_mapping(data, source_path=str(CONFIG_DIR / "friction.yaml"))
    comp, plain = ResidualPipeline.from_config(cfg_f), ResidualPipeline.from_config(CFG)
    friction = FrictionModel.from_config(cfg_f)
    model, pdata = comp.dynamics.model, comp.dynamics.model.createData()
    worst_comp, worst_plain, worst_f = np.zeros(7), np.zeros(7), np.zeros(7)
    for k in range(3000):
        q, qd, tau = _torque(model, pdata, k)
        tau += friction.torque(qd)  # the drive pushes through the link-side friction too
        comp.step(q, qd, tau)
        plain.step(q, qd, tau)
        if k >= 100:  # after the observers' start
            worst_comp = np.maximum(worst_comp, np.abs(comp.residual_nm))
            worst_plain = np.maximum(worst_plain, np.abs(plain.residual_nm))
            worst_f = np.maximum(worst_f, np.abs(friction.torque_nm))
    print("max |residual| Nm, friction not compensated:", np.round(worst_plain, 3))
    print("max |residual| Nm, compensated:             ", np.round(worst_comp, 3))
    # uncompensated, the residual is the friction (up to the observer's lag); compensated,
    # what is left is the sampling error of the trajectory, under 5 % of the friction
    assert np.all(worst_plain > 0.8 * worst_f)
    assert np.all(worst_comp < 0.05 * worst_f)
    assert np.array_equal(comp.friction_nm, comp.friction.torque_nm)


def _heavier_last_link(model):
    last = model.njoints - 1
    model.inertias[last] = model.inertias[last] + pin.Inertia(
        2.0, np.array([0.0, 0.0, 0.08]), np.diag([0.004, 0.004, 0.002])
    )


@pytest.mark.parametrize("rebase", [True, False])
def test_a_model_change_rebased_leaves_no_residual_step(rebase):
    pipe = ResidualPipeline.from_config(CFG)
    truth = pin.Model(pipe.dynamics.model)  # the arm as it really is, a copy
    tdata = truth.createData()
    k_change = 1000  # mid-motion: qd is large on every joint
    before, after = 0.0, 0.0
    for k in range(1300):
        if k == k_change:
            _heavier_last_link(truth)  # the gripper closed on a part
            if rebase:
                pipe.change_model(lambda: _heavier_last_link(pipe.dynamics.model))
            else:
                _heavier_last_link(pipe.dynamics.model)
        q, qd, tau = _torque(truth, tdata, k)
        pipe.step(q, qd, tau)
        ratio = np.max(np.abs(pipe.residual_nm) / pipe.collision_threshold_nm)
        if 500 <= k < k_change:
            before = max(before, ratio)
        elif k >= k_change:
            after = max(after, ratio)
    print(f"rebase={rebase}: max |r|/threshold before {before:.4f}, after {after:.4f}")
    if rebase:
        # what is left is the one period in which the arm itself changed between two samples
        # (the torque of the last old-arm sample integrated into the new arm's momentum)
        assert after < 0.05
    else:
        assert after > before + 0.1  # what the re-basing removes


def test_set_payload_goes_through_the_model_and_rebases():
    pipe = ResidualPipeline.from_config(CFG)
    model, data = pipe.dynamics.model, pipe.dynamics.model.createData()
    for k in range(600):
        pipe.step(*_torque(model, data, k))
    q, qd = pipe._q_last.copy(), pipe._qd_last.copy()
    p_before = pipe.dynamics.mass_matrix(q) @ qd
    x_before = pipe.primary._x[:7].copy()
    x_shadow = pipe.shadow._x[:7].copy()
    pipe.set_payload(2.0, (0.0, 0.0, 0.08), (0.004, 0.004, 0.002))
    assert pipe.dynamics.payload.mass_kg == 2.0
    delta = pipe.dynamics.mass_matrix(q) @ qd - p_before
    assert np.max(np.abs(delta)) > 0.01
    assert np.allclose(pipe.primary._x[:7] - x_before, delta, rtol=0, atol=1e-12)
    assert np.allclose(pipe.shadow._x[:7] - x_shadow, delta, rtol=0, atol=1e-12)


@pytest.mark.parametrize("kernels", ["python", "compiled"])
def test_step_allocates_nothing(kernels):
    if kernels == "compiled":
        pytest.importorskip("rtdaemon.core._residual_kernel")
    data = yaml.safe_load((CONFIG_DIR / "dcra7.yaml").read_text())
    data["compensation"] = {"friction": FRICTION}
    data["detection"].update(
        velocity_gain_nms_rad=1.0, acceleration_gain_nms2_rad=0.1, acceleration_term_max_nm=3.0
    )
    cfg = config_from_mapping(data, source_path=str(CONFIG_DIR / "x.yaml"))
    pipe = ResidualPipeline.from_config(cfg, kernels=kernels)
    assert pipe.kernel_path == kernels
    model, pdata = pipe.dynamics.model, pipe.dynamics.model.createData()
    q, qd, tau = _torque(model, pdata, 300)
    assert net_bytes(lambda: pipe.step(q, qd, tau)) < 2_000
    assert net_bytes(pipe.step_missing) < 2_000


# ---------------------------------------------------------------- lost cycles: predict vs hold


class _DropEncoder(can.BusABC):
    """The daemon's bus, losing one drive's encoder frame in the cycles of ``drop``."""

    def __init__(self, inner: can.BusABC, can_id: int, drop: set[int]) -> None:
        self.inner, self.can_id, self.drop = inner, can_id, drop
        self.clock = None
        self._can_protocol = inner.protocol
        super().__init__("drop")
        self.channel = "drop"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            msg = self.inner.recv(timeout)
            if (
                msg is None
                or msg.arbitration_id != self.can_id
                or self.clock.cycle not in self.drop
            ):
                return msg, False

    def shutdown(self) -> None:
        super().shutdown()  # the rig shuts the inner bus down


#: where the gaps fall in free_motion (lost cycles, first lost cycle): J2 and J4 speeding up
#: (280 deg/s^2 from 0.2 s) and slowing down (from 1.6 s): where the momentum changes fastest
GAPS = [(1, 250), (2, 350), (3, 450), (1, 1620), (2, 1720), (3, 1820)]
WINDOW = 30  # cycles after a gap in which its step is measured
N_CYCLES = 1900


def _lost_cycles_run(policy, drop):
    """The primary residual of every cycle of free_motion on the simulated arm, with J4's
    encoder frame lost in the cycles of ``drop``; ``policy``: what a lost cycle does."""
    from rtdaemon.config import FaultSection, replace
    from rtdaemon.tools.rig import Rig
    from rtdaemon.tools.simulate import scenario_path
    from sim_bus.scenario import load_scenario

    # timing bounds of the test profile: 3 lost cycles must not stop the arm mid-measurement
    cfg = replace(CFG, faults=FaultSection.from_profile("noisy_host"))
    sc = load_scenario(scenario_path("free_motion"), cfg)
    holder = {}

    def wrap(raw):
        holder["bus"] = _DropEncoder(raw, CODEC.encoder_ids[3], drop)
        return holder["bus"]

    residual = np.zeros((N_CYCLES, 7))
    with Rig(cfg, scenario=sc, audit=False, wrap_bus=wrap) as rig:
        holder["bus"].clock = rig.clock
        rig.start()
        rig.loop.pipeline.gap_policy = policy
        for k in range(N_CYCLES):
            rig.run(1)
            residual[k] = rig.loop.pipeline.residual_nm
        assert rig.loop.trips == []
        lost = N_CYCLES - rig.loop.observer_cycles
    return residual, lost


def test_lost_cycles_predicted_leave_a_smaller_residual_step_than_held():
    """The step a gap leaves: max over the joints and the WINDOW cycles after it of
    |residual - residual of the same run without the gap| / threshold."""
    drop = {c + i for g, c in GAPS for i in range(g)}
    thr = np.asarray(CFG.detection.thresholds_nm)
    ref, lost_ref = _lost_cycles_run("predict", set())
    first = min(c for _, c in GAPS)
    steps = {}
    for policy in ("hold", "predict"):
        r, lost = _lost_cycles_run(policy, drop)
        assert lost == lost_ref + len(drop)
        assert np.array_equal(r[:first], ref[:first])
        steps[policy] = [
            float(np.max(np.abs(r[c + g : c + g + WINDOW] - ref[c + g : c + g + WINDOW]) / thr))
            for g, c in GAPS
        ]
    for i, (g, c) in enumerate(GAPS):
        level = float(np.max(np.abs(ref[c - WINDOW : c]) / thr))
        print(
            f"{g} lost cycle(s) at {c * T:.2f} s (|r|/threshold {level:.3f} before): step "
            f"hold {steps['hold'][i]:.4f}, predict {steps['predict'][i]:.4f} of a threshold"
        )
    for i in range(len(GAPS)):
        assert steps["hold"][i] > 2 * steps["predict"][i]
        assert steps["predict"][i] < 0.05
