"""What one residual-pipeline step costs against the chain the loop ran before it existed.

``python benchmarks/pipeline_step.py [--calls 20000] [--rounds 3] [--config C]``

Per round, interleaved on the same recorded-looking inputs (a 7-joint sinusoid, torques from
inverse dynamics): the old chain (``RigidBodyModel.step``, MESO and GM ``step``,
``Detector.crossed``), ``ResidualPipeline.step`` with the config's defaults (friction off,
fixed thresholds), and ``ResidualPipeline.step`` with friction compensation and velocity and
acceleration terms on, each pipeline on its Python reference and on the compiled kernel
(``rtdaemon/core/_residual_kernel.c``; left out where it is not built). Prints the median
and p99 per round and the median of the round medians. Not a test: no pass/fail, a figure
(the machine is shared: read it with its load).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
import pinocchio as pin
import yaml

from rtdaemon.config import config_from_mapping, load_config
from rtdaemon.core.detect import Detector
from rtdaemon.core.dynamics import RigidBodyModel, Terms
from rtdaemon.core.observers import make_observer
from rtdaemon.core.pipeline import KERNEL_MODULE, ResidualPipeline
from rtdaemon.kernels import load_kernel
from rtdaemon.tools.bench import machine_info, time_calls

ROOT = Path(__file__).resolve().parents[1]


def _inputs(model: pin.Model, n_samples: int, period_s: float) -> list[tuple[np.ndarray, ...]]:
    data = model.createData()
    n = model.nv
    amp, w = np.linspace(0.3, 0.8, n), np.linspace(1.5, 3.0, n)
    out = []
    for k in range(n_samples):
        t = k * period_s
        q, qd, qdd = amp * np.sin(w * t), amp * w * np.cos(w * t), -amp * w * w * np.sin(w * t)
        out.append((q, qd, pin.rnea(model, data, q, qd, qdd).copy()))
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--calls", type=int, default=20_000)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cfg = load_config(args.config)
    n, period = cfg.n_joints, cfg.cycle.period_s
    obs = cfg.observer

    def old_chain():
        dyn = RigidBodyModel.from_config(cfg, Terms.MOMENTUM)
        observers = [
            make_observer(
                k,
                n,
                period,
                omega_o_rad_s=obs.omega_o_rad_s,
                gm_gain_1_s=obs.gm_gain_1_s,
                discretization=obs.discretization,
            )
            for k in (obs.primary, obs.shadow)
            if k
        ]
        det = Detector(np.array(cfg.detection.thresholds_nm), cfg.detection.isolation_fraction)

        def step(q, qd, tau):
            dyn.step(q, qd, tau)
            for ob in observers:
                ob.step(dyn, q, qd)
            return det.crossed(observers[0].residual)

        return step

    raw = yaml.safe_load(Path(args.config).read_text())
    raw["compensation"] = {
        "friction": {"coulomb_nm": 2.0, "stribeck_nm": 0.5, "viscous_nms_rad": 1.0}
    }
    raw["detection"].update(
        velocity_gain_nms_rad=2.0, acceleration_gain_nms2_rad=0.1, acceleration_term_max_nm=3.0
    )
    cfg_on = config_from_mapping(raw, source_path=args.config)
    paths = ["python"] + (["compiled"] if load_kernel(KERNEL_MODULE) is not None else [])
    variants = {"old chain": old_chain}
    for path in paths:
        variants[f"pipeline, defaults, {path}"] = lambda p=path: (
            ResidualPipeline.from_config(cfg, kernels=p).step
        )
        variants[f"pipeline, friction + state thresholds, {path}"] = lambda p=path: (
            ResidualPipeline.from_config(cfg_on, kernels=p).step
        )
    inputs = _inputs(RigidBodyModel.from_config(cfg).model, 2000, period)
    m = machine_info()
    print(
        f"machine: {m['cpu']}, {m['cores']} cores, Python {m['python']}, numpy {m['numpy']}, "
        f"pinocchio {m['pinocchio']}; load {os.getloadavg()[0]:.1f}"
    )
    print(
        f"one step, {cfg.robot.name} ({n} joints), {obs.primary} + {obs.shadow} shadow, "
        f"{args.calls} calls per round, µs"
    )
    medians: dict[str, list[float]] = {name: [] for name in variants}
    for r in range(args.rounds):
        for name, make in variants.items():
            step = make()
            res = time_calls(lambda i, step=step: step(*inputs[i % len(inputs)]), args.calls)
            medians[name].append(res["median"])
            print(f"  round {r + 1}  {name:50s} median {res['median']:7.2f}  p99 {res['p99']:7.2f}")
    for name, meds in medians.items():
        print(f"median of {args.rounds} round medians  {name:50s} {np.median(meds):7.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
