"""Does the acceleration term of the collision level delay the detection of a real impact?

``python benchmarks/threshold_masking.py [--out DIR]``

An impact decelerates the link, so it produces the ``qdd`` that raises the level it must cross.
Runs the shipped impact scenarios (``impact_fast``, ``impact_outstretched``, ``clamp``) with

* ``fixed``: the paper's fixed thresholds (10 % of peak torque, gains zero, no friction
  compensation) on the config's arm;
* ``guarded``: velocity and acceleration terms on, the contact fraction 0.6 (the guard of
  rtdaemon/core/thresholds.py holds a joint's level from rising once its residual passes 0.6
  of it);
* ``unguarded``: the same gains with contact fraction 1.0, so the guard acts only above the
  collision level itself (too late to keep the level from rising before the crossing);

and prints the detection delay of each. Gains are illustrative, not calibrated (the
acceleration term capped at a third of the static threshold). Not a test: a figure.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

from rtdaemon.config import load_config, replace
from rtdaemon.tools.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = ("impact_fast", "impact_outstretched", "clamp")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "dcra7.yaml"))
    ap.add_argument("--out", default=None, help="parent of the audit directories")
    ap.add_argument("--velocity-gain", type=float, default=2.0, help="Nm per rad/s")
    ap.add_argument("--acceleration-gain", type=float, default=1.0, help="Nm per rad/s^2")
    args = ap.parse_args()
    cfg = load_config(args.config)
    # the base is the paper's rule, not the config's calibrated levels: the question is what
    # the state-dependent terms alone cost a real impact
    zeros = (0.0,) * cfg.n_joints
    cfg = replace(
        cfg,
        detection=dataclasses.replace(
            cfg.detection,
            thresholds_nm=tuple(0.1 * cfg.joint_array("peak_torque_nm")),
            velocity_gain_nms_rad=zeros,
            acceleration_gain_nms2_rad=zeros,
            acceleration_term_max_nm=zeros,
        ),
        compensation=dataclasses.replace(
            cfg.compensation,
            friction=dataclasses.replace(
                cfg.compensation.friction,
                coulomb_nm=zeros,
                stribeck_nm=zeros,
                viscous_nms_rad=zeros,
            ),
        ),
    )
    d = cfg.detection
    cap = tuple(t / 3.0 for t in d.thresholds_nm)
    n = cfg.n_joints
    on = dict(
        velocity_gain_nms_rad=(args.velocity_gain,) * n,
        acceleration_gain_nms2_rad=(args.acceleration_gain,) * n,
        acceleration_term_max_nm=cap,
    )
    variants = {
        "fixed": cfg,
        "guarded": replace(cfg, detection=dataclasses.replace(d, contact_fraction=0.6, **on)),
        "unguarded": replace(cfg, detection=dataclasses.replace(d, contact_fraction=1.0, **on)),
    }
    out = args.out or tempfile.mkdtemp(prefix="threshold_masking_")
    print(
        f"gains: {args.velocity_gain} Nm per rad/s, {args.acceleration_gain} Nm per rad/s^2, "
        f"acceleration term capped at {', '.join(f'{c:.1f}' for c in cap)} Nm"
    )
    print(f"{'scenario':20s} " + " ".join(f"{v:>18s}" for v in variants) + "   (delay ms)")
    for name in SCENARIOS:
        row = []
        for c in variants.values():
            e = simulate(c, name, audit_parent=out, report=False)
            delay = e["detection_delay_ms"]
            row.append("missed" if delay is None else f"{delay:.0f}")
        print(f"{name:20s} " + " ".join(f"{r:>18s}" for r in row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
