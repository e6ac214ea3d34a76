"""The paper's Sec. 4 simulation (Table 1, Fig. 3) on the planar 2-DOF arm, reproduced.

The flexible-joint plant of ``sim_bus`` runs under PID + gravity compensation through the
paper's square-wave references (hard accelerations at t = 1, 3, 5, 7 s); external torques act
on the joints; the four observers run side by side on what a real arm measures (motor-side
θ, θ̇ differenced by the drive, strain-gauge τ), with q and q̇ derived by
:class:`rtdaemon.core.joint_state.LinkStateEstimator` exactly as the daemon derives them.

Which joint gets which external torque: the paper's text says "square wave and triangle wave
respectively" for "the two joints", i.e. square on joint 1; its Fig. 3 caption and Table 1
measure the ramp delay on J1 and the rise time on J2. We follow the table and the caption: the
**triangle on joint 1** (in [3, 7] s) and the **square wave on joint 2** (in [2, 4] ∪ [7, 8] s),
and measure each metric on the joint where its wave is.

Every figure comes from running the simulation; the formulas of the transfer functions are only
printed beside them for comparison (and used by the tests).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rtdaemon.config import SHIPPED_CONFIG_DIR, Config, load_config, replace
from rtdaemon.core.dynamics import RigidBodyModel, Terms
from rtdaemon.core.joint_state import LinkStateEstimator
from rtdaemon.core.observers import OBSERVER_KINDS, make_observer
from rtdaemon.tools.bench import machine_info, observer_step_us
from sim_bus.controller import PidGravityController
from sim_bus.plant import FlexibleJointPlant
from sim_bus.sensors import JointSensors
from sim_bus.trajectory import paper_square_wave

__all__ = [
    "Table1Setup",
    "Table1Run",
    "simulate_table1",
    "table1_metrics",
    "run_table1",
    "format_table1",
    "plot_table1",
    "PAPER_TABLE1",
    "THEORY_TABLE1",
]

CONFIG_DIR = SHIPPED_CONFIG_DIR

#: Table 1 of the paper: (delay in J1 ms, rising time in J2 ms, computational time µs)
PAPER_TABLE1 = {
    "GM": (24.0, 55.0, 11.6),
    "RESO": (10.0, 16.0, 26.6),
    "MESO": (10.0, 16.0, 15.5),
    "ESO": (None, None, None),
}

#: continuous-time theory at K = 45 /s and w = 200 rad/s: (ramp delay ms, 10-90 % rise ms)
THEORY_TABLE1 = {
    "GM": (1e3 / 45, 1e3 * math.log(9) / 45),
    "RESO": (1e3 * 2 / 200, 1e3 * 3.3577 / 200),
    "MESO": (1e3 * 2 / 200, 1e3 * 3.3577 / 200),
    "ESO": (1e3 * 3 / 200, 1e3 * 4.2198 / 200),
}


@dataclass(frozen=True)
class Table1Setup:
    """The experiment's free choices (the paper gives none of these numbers)."""

    duration_s: float = 9.0
    #: square-wave reference amplitude per joint (rad); steps at the edges below
    reference_amplitude_rad: tuple[float, float] = (0.3, 0.3)
    reference_edges_s: tuple[float, ...] = (1.0, 3.0, 5.0, 7.0)
    #: triangle on joint 1: 0 at 3 s, peak at 5 s, 0 at 7 s
    triangle_joint: int = 0
    triangle_start_s: float = 3.0
    triangle_end_s: float = 7.0
    triangle_peak_nm: float = 30.0
    #: square on joint 2 in [2, 4] and [7, 8] s
    square_joint: int = 1
    square_intervals_s: tuple[tuple[float, float], ...] = ((2.0, 4.0), (7.0, 8.0))
    square_amplitude_nm: float = 20.0
    #: ramp-delay windows: the straight parts of the triangle, 0.3 s clear of its corners and
    #: of the reference steps (one falls on its apex at 5 s)
    ramp_windows_s: tuple[tuple[float, float], ...] = ((3.3, 4.7), (5.3, 6.7))
    #: noise window: the arm moving after the step at 1 s, no external torque yet
    noise_window_s: tuple[float, float] = (1.0, 2.0)
    #: the arm at rest before the first step: sensor noise alone
    rest_window_s: tuple[float, float] = (0.2, 1.0)

    def tau_ext(self, t_s: float) -> np.ndarray:
        out = np.zeros(2)
        a, b = self.triangle_start_s, self.triangle_end_s
        if a <= t_s <= b:
            mid = 0.5 * (a + b)
            out[self.triangle_joint] = self.triangle_peak_nm * (1.0 - abs(t_s - mid) / (mid - a))
        for lo, hi in self.square_intervals_s:
            if lo <= t_s < hi:
                out[self.square_joint] = self.square_amplitude_nm
        return out

    def square_edges(self) -> list[tuple[float, int, bool]]:
        """(time, +1 rising / -1 falling, clean) of every square-wave edge.

        An edge is not clean when it falls on a reference step: the residuals ring there from
        the actuator coupling and a rise time measured on it is meaningless (see the README).
        """
        edges = []
        for lo, hi in self.square_intervals_s:
            for t, sign in ((lo, 1), (hi, -1)):
                clean = all(abs(t - e) > 0.25 for e in self.reference_edges_s)
                edges.append((t, sign, clean))
        return edges


@dataclass
class Table1Run:
    t_s: np.ndarray
    tau_ext_nm: np.ndarray  # (N, 2)
    residual_nm: dict[str, np.ndarray]  # observer -> (N, 2)
    q_rad: np.ndarray
    setup: Table1Setup
    period_s: float


def simulate_table1(cfg: Config | None = None, setup: Table1Setup | None = None) -> Table1Run:
    """Run the plant and all four observers on the same measurements."""
    cfg = cfg or load_config(CONFIG_DIR / "planar2.yaml")
    setup = setup or Table1Setup()
    period = cfg.cycle.period_s
    n_steps = int(round(setup.duration_s / period))
    plant = FlexibleJointPlant.from_config(cfg, q0=np.zeros(cfg.n_joints))
    sensors = JointSensors.from_config(cfg)
    controller = PidGravityController.from_config(cfg)
    reference = paper_square_wave(setup.reference_amplitude_rad, edges_s=setup.reference_edges_s)
    estimator = LinkStateEstimator(
        cfg.joint_array("gear_ratio"), cfg.joint_array("stiffness_nm_rad"), period
    )
    dyn = RigidBodyModel.from_config(cfg, Terms.ALL)
    observers = {}
    for kind in OBSERVER_KINDS:
        observers[kind] = make_observer(
            kind,
            cfg.n_joints,
            period,
            omega_o_rad_s=cfg.observer.omega_o_rad_s,
            gm_gain_1_s=cfg.observer.gm_gain_1_s,
            discretization=cfg.observer.discretization,
        )
    residual = {kind: np.zeros((n_steps, cfg.n_joints)) for kind in observers}
    tau_ext = np.zeros((n_steps, cfg.n_joints))
    q_hist = np.zeros((n_steps, cfg.n_joints))

    def ext_fn(t_s: float, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        return setup.tau_ext(t_s)

    for k in range(n_steps):
        t = k * period
        reading = sensors.sample(t, plant.theta, plant.joint_torque_nm)
        estimator.update(
            reading.motor_position_rad, reading.motor_velocity_rad_s, reading.joint_torque_nm
        )
        dyn.step(estimator.q_rad, estimator.qd_rad_s, reading.joint_torque_nm)
        for kind, ob in observers.items():
            residual[kind][k] = ob.step(dyn, estimator.q_rad, estimator.qd_rad_s)
        tau_ext[k] = setup.tau_ext(t)
        q_hist[k] = plant.q
        q_d, qd_d = reference.sample(t)
        tau_m = controller.update(q_d, qd_d, reading.theta_rad, reading.thetad_rad_s, period)
        plant.advance(tau_m, period, ext_fn)
    return Table1Run(np.arange(n_steps) * period, tau_ext, residual, q_hist, setup, period)


def _window(t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return (t >= lo - 1e-9) & (t < hi - 1e-9)


def _crossing_s(t: np.ndarray, x: np.ndarray, level: float) -> float:
    """First time x crosses ``level`` upwards, linearly interpolated between samples."""
    above = np.flatnonzero(x >= level)
    if above.size == 0 or above[0] == 0:
        return math.nan
    i = above[0]
    return float(t[i - 1] + (level - x[i - 1]) / (x[i] - x[i - 1]) * (t[i] - t[i - 1]))


def ramp_delay_s(run: Table1Run, residual: np.ndarray) -> float:
    """Mean time shift between residual and true torque on the triangle's straight parts.

    On a line of slope s, a residual that lags by d reads ``tau(t) - s d``, so each sample
    gives ``d = (tau(t) - r(t)) / s``.
    """
    j = run.setup.triangle_joint
    t = run.t_s
    ext = run.tau_ext_nm[:, j]
    slope = np.gradient(ext, t)
    delays = []
    for lo, hi in run.setup.ramp_windows_s:
        m = _window(t, lo, hi)
        delays.append((ext[m] - residual[m, j]) / slope[m])
    return float(np.mean(np.concatenate(delays)))


def rise_times_s(run: Table1Run, residual: np.ndarray) -> list[dict]:
    """10-90 % rise (or fall) time of the residual at every square-wave edge."""
    j = run.setup.square_joint
    t = run.t_s
    out = []
    for t_edge, sign, clean in run.setup.square_edges():
        before = residual[_window(t, t_edge - 0.05, t_edge), j].mean()
        after = residual[_window(t, t_edge + 0.2, t_edge + 0.3), j].mean()
        m = _window(t, t_edge - 0.002, t_edge + 0.2)
        x = (residual[m, j] - before) / (after - before)  # 0 -> 1 whatever the direction
        tt = t[m]
        rise = _crossing_s(tt, x, 0.9) - _crossing_s(tt, x, 0.1)
        out.append(
            {
                "edge_s": t_edge,
                "direction": "rising" if sign > 0 else "falling",
                "clean": clean,
                "rise_time_ms": None if math.isnan(rise) else rise * 1e3,
            }
        )
    return out


def table1_metrics(run: Table1Run) -> dict[str, dict]:
    t = run.t_s
    metrics = {}
    for kind, r in run.residual_nm.items():
        edges = rise_times_s(run, r)
        clean = [e["rise_time_ms"] for e in edges if e["clean"]]
        noise = _window(t, *run.setup.noise_window_s)
        rest = _window(t, *run.setup.rest_window_s)
        metrics[kind] = {
            "ramp_delay_ms": ramp_delay_s(run, r) * 1e3,
            "rise_time_ms": float(np.mean(clean)),
            "rise_time_edges": edges,
            "noise_rms_nm": [float(v) for v in np.sqrt(np.mean(r[noise] ** 2, axis=0))],
            "rest_noise_rms_nm": [float(v) for v in np.sqrt(np.mean(r[rest] ** 2, axis=0))],
        }
    return metrics


def noise_free(cfg: Config) -> Config:
    """The same robot with exact sensors (no encoder or strain-gauge noise)."""
    return replace(
        cfg, sim=dataclasses.replace(cfg.sim, encoder_noise_rad=0.0, torque_noise_nm=0.0)
    )


def run_table1(*, n_bench_calls: int = 20_000, cfg: Config | None = None) -> dict:
    """The whole Table 1: simulation metrics and per-update compute time, as the JSON shape.

    Two runs of the same experiment: with the paper's encoder noise (the noise figures, and
    delays/rise times as the paper measured them, on a noisy residual) and with exact sensors
    (the delays and rise times of the observers' dynamics in the closed loop, free of the
    crossing-time bias that noise puts on a 10-90 % measurement: with GM's 0.8 Nm RMS on a
    20 Nm step, noise crosses the 90 % level early by several ms). The table reports the
    noise-free figures for delay and rise, and says so; the noisy ones are in the JSON.
    """
    cfg = cfg or load_config(CONFIG_DIR / "planar2.yaml")
    run = simulate_table1(cfg)
    noisy = table1_metrics(run)
    metrics = table1_metrics(simulate_table1(noise_free(cfg)))
    for kind, m in metrics.items():
        m["noise_rms_nm"] = noisy[kind]["noise_rms_nm"]
        m["rest_noise_rms_nm"] = noisy[kind]["rest_noise_rms_nm"]
        m["ramp_delay_ms_noisy"] = noisy[kind]["ramp_delay_ms"]
        m["rise_time_ms_noisy"] = noisy[kind]["rise_time_ms"]
        m["rise_time_edges_noisy"] = noisy[kind]["rise_time_edges"]
    dcra7 = load_config(CONFIG_DIR / "dcra7.yaml")
    for kind, m in metrics.items():
        b2 = observer_step_us(cfg, kind, n_bench_calls)
        b7 = observer_step_us(dcra7, kind, n_bench_calls)
        m["step_us_2dof"] = b2["median"]
        m["step_us_7dof"] = b7["median"]
        m["step_us_2dof_p99"] = b2["p99"]
        m["step_us_7dof_p99"] = b7["p99"]
        m["paper"] = dict(
            zip(("ramp_delay_ms", "rise_time_ms", "step_us"), PAPER_TABLE1[kind], strict=True)
        )
        m["theory"] = dict(zip(("ramp_delay_ms", "rise_time_ms"), THEORY_TABLE1[kind], strict=True))
    s = run.setup
    return {
        "dt_s": run.period_s,
        "observers": metrics,
        "_run": run,
        "setup": {
            "triangle_joint": s.triangle_joint + 1,
            "square_joint": s.square_joint + 1,
            "ramp_windows_s": s.ramp_windows_s,
            "noise_window_s": s.noise_window_s,
            "reference_amplitude_rad": s.reference_amplitude_rad,
            "triangle_peak_nm": s.triangle_peak_nm,
            "square_amplitude_nm": s.square_amplitude_nm,
            "bench_calls": n_bench_calls,
            "gm_gain_1_s": cfg.observer.gm_gain_1_s[0],
            "omega_o_rad_s": cfg.observer.omega_o_rad_s[0],
            "discretization": cfg.observer.discretization,
        },
        "machine": machine_info(),
    }


def _fmt(v: float | None, unit: str = "") -> str:
    return "—" if v is None else f"{v:.1f}{unit}"


def format_table1(result: dict) -> str:
    obs = result["observers"]
    lines = [
        f"Table 1 — planar 2-DOF, {result['dt_s'] * 1e3:g} ms cycle, GM K = "
        f"{result['setup']['gm_gain_1_s']:g} /s, ESO family w = "
        f"{result['setup']['omega_o_rad_s']:g} rad/s ({result['setup']['discretization']})",
        "",
        f"{'method':6} | {'delay J1 ms':>18} | {'rise J2 ms':>18} | {'noise RMS J1/J2 Nm':>18} "
        f"| {'µs/step 2-DOF':>14} | {'µs/step 7-DOF':>13}",
        f"{'':6} | {'ours (paper|thy)':>18} | {'ours (paper|thy)':>18} | {'(arm moving)':>18} "
        f"| {'ours (paper)':>14} | {'ours':>13}",
        "-" * 103,
    ]
    for kind in ("GM", "ESO", "RESO", "MESO"):
        m = obs[kind]
        p, th = m["paper"], m["theory"]
        d = f"{m['ramp_delay_ms']:.1f} ({_fmt(p['ramp_delay_ms'])}|{th['ramp_delay_ms']:.1f})"
        r = f"{m['rise_time_ms']:.1f} ({_fmt(p['rise_time_ms'])}|{th['rise_time_ms']:.1f})"
        nz = f"{m['noise_rms_nm'][0]:.2f} / {m['noise_rms_nm'][1]:.2f}"
        s2 = f"{m['step_us_2dof']:.1f} ({_fmt(p['step_us'])})"
        lines.append(
            f"{kind:6} | {d:>18} | {r:>18} | {nz:>18} | {s2:>14} | {m['step_us_7dof']:>13.1f}"
        )
    clean = ", ".join(f"{e['edge_s']:g}" for e in obs["MESO"]["rise_time_edges"] if e["clean"])
    dirty = ", ".join(f"{e['edge_s']:g}" for e in obs["MESO"]["rise_time_edges"] if not e["clean"])
    lines += [
        "",
        "delay: mean shift on the triangle's straight parts "
        f"{result['setup']['ramp_windows_s']} s (J{result['setup']['triangle_joint']}); rise: "
        f"10-90 % on the clean square edges at {clean} s "
        f"(J{result['setup']['square_joint']}); "
        + (f"the edge at {dirty} s falls on a reference step and is left out." if dirty else ""),
        "delay and rise from the run with exact sensors; with the paper's encoder noise "
        "(JSON *_noisy): "
        + ", ".join(
            f"{k} {obs[k]['ramp_delay_ms_noisy']:.1f}/{obs[k]['rise_time_ms_noisy']:.1f}"
            for k in ("GM", "ESO", "RESO", "MESO")
        )
        + " ms.",
        f"noise: RMS residual in {result['setup']['noise_window_s']} s, the arm moving after "
        "the step at 1 s, no external torque. µs/step: median over "
        f"{result['setup']['bench_calls']} updates incl. the dynamics terms each needs.",
    ]
    return "\n".join(lines)


def plot_table1(result: dict, path: str | Path) -> None:
    """Fig. 3: residual against the true external torque for each observer and joint."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run: Table1Run = result["_run"]
    kinds = ("GM", "ESO", "RESO", "MESO")
    fig, axes = plt.subplots(len(kinds), 2, figsize=(12, 10), sharex=True)
    for row, kind in enumerate(kinds):
        for j in range(2):
            ax = axes[row, j]
            ax.plot(run.t_s, run.tau_ext_nm[:, j], "k--", lw=1.0, label="true τ_ext")
            ax.plot(run.t_s, run.residual_nm[kind][:, j], lw=0.8, label=f"{kind} residual")
            ax.set_ylabel(f"{kind} J{j + 1} [Nm]")
            ax.grid(alpha=0.3)
            if row == 0:
                ax.legend(loc="upper left", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle("Estimation of the external torque (paper Fig. 3), planar 2-DOF")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
