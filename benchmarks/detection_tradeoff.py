"""False alarms against detection: what each detection setting buys on a simulated arm as built.

``python benchmarks/detection_tradeoff.py [--quick] [--out DIR] [--json FILE] [--workers 2]``
or ``rtdaemon bench detection [--quick]`` (``--traces DIR`` re-evaluates traces an earlier run
recorded, without simulating again; a recording cut short is evaluated on the runs that
finished, its manifest rebuilt from their directories).

**Recording** (the daemon's real loop against the simulated drives, in-process, lockstep:
:func:`rtdaemon.tools.simulate.simulate`; every run ``obey_stop: false``, so a run goes on
through a false alarm and every variant below is judged on the same motion and contact):

* a free-motion set, ``N_CHUNKS`` chunks of ``CHUNK_S`` (20 x 30 s = 10 min), generated here
  from ``SEED``: every joint moves point to point back and forth, cruise velocities up to its
  limit, on the as-built arm (``plant: {base: as_built}``); every second chunk carries an
  unannounced payload up to ``UNANNOUNCED_MAX_KG`` (10 % of rated), every fourth picks up an
  announced payload up to the rated 7 kg and puts it down (``plant.payload.changes`` with
  ``announce: true``: the simulated robot controller publishes it, the daemon applies it);
* a contact set: each link 1..7, contact-point speeds ``SPEEDS_M_S``, against a soft mounted
  body (the ISO/TS 15066 forearm of the shipped impacts: 2 kg behind 15 N/mm on a 200 N/m
  mount) and a fixed support (the clamp's 30 N/mm elastomer); the geometry from the
  Jacobian (:func:`contact_geometry`): a point on link i is moved by one joint at the speed
  that gives the point the target speed, and a plane is put across its path where it
  cruises. Recorded on the as-built arm and on the exact arm (no plant section).

**Evaluation** offline, with :class:`rtdaemon.core.pipeline.ResidualPipeline` over the traces
(the daemon's own decision path; announced payloads applied at the cycle the live daemon
applied them, from its ``payload_changed`` events): ``rtdaemon calibrate``'s identification
on the first half of the free-motion chunks gives the friction compensation and the
motion-dependent thresholds; the second half (held out) counts false alarms, the contact set
detections. Variants: thresholds ``paper-10%`` (the paper's rule, 10 % of peak torque, fixed:
15 / 15 / 8 / 8 / 3 / 3 / 3 Nm on dcra7, what the daemon shipped before calibration),
``fixed-cal`` (one fixed level per joint covering the first half with the margin),
``motion-cal`` (``static + kv |qd| + ka |qdd|`` from the first half); each with and without
friction compensation, with and without the announced payload applied, MESO or GM primary;
and the shipped candidate (``motion-cal`` and ``fixed-cal``, friction and payload compensated,
MESO) at the margins of ``MARGIN_SWEEP`` too; and ``shipped config``: config/dcra7.yaml as
the daemon runs it (its collision level, and its contact level: in free motion every contact
episode is a needless slow-down).

Figures: false alarms per hour of motion (alarm episodes, an episode ending after
``EPISODE_GAP_CYCLES`` quiet cycles) and the share of the motion spent in alarm (a higher level
can split one long alarm into several short ones, so episodes alone mislead), detection rate and
median / p95 delay on the contacts, all and >= 0.5 m/s. Detection = the collision level within
``DETECTION_WINDOW_MS`` of the true contact onset (the ground truth's first cycle with force):
60 ms, the bound the shipped impact scenarios expect (config/scenarios/impact_*.yaml,
``max_delay_ms``), and the paper's 20-30 ms detections plus its observer's 10 ms ramp delay with
margin. An alarm before the onset in a contact run is counted apart (``early``), not as a
detection.

Consistency check: for the shipped settings the offline pipeline's residuals and its first
collision cycle equal the live loop's recorded ones on every free-motion chunk (and its level
on every cycle if the trace records it).

Not a test: no pass/fail, figures (with the machine and the command) as a markdown table and
JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from multiprocessing import get_context
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from rtdaemon.config import Config, load_config, replace  # noqa: E402
from rtdaemon.tools import calibrate as cal  # noqa: E402

CONFIG = ROOT / "config" / "dcra7.yaml"
SEED = 20261219
N_CHUNKS, CHUNK_S = 20, 30.0
QUICK_CHUNKS, QUICK_CHUNK_S = 2, 12.0
SPEEDS_M_S = (0.2, 0.5, 1.0, 1.5)
QUICK_CONTACTS = ((3, 0.5), (4, 1.0), (6, 1.5))
SUPPORTS = ("soft", "fixed")
ARMS = ("as_built", "exact")
DETECTION_WINDOW_MS = 60.0
EPISODE_GAP_CYCLES = 50
MARGIN = 1.5
#: the paper's fixed thresholds, as a fraction of each joint's peak torque (Sec. 6.1)
PAPER_FRACTION_OF_PEAK = 0.1
#: the shipped candidate (friction and payload compensated, MESO) also at these margins: how
#: the false alarms fall and the detections go as the levels rise
MARGIN_SWEEP = (2.0, 3.0)
RATED_KG = 7.0
UNANNOUNCED_MAX_KG = 0.7
#: the chosen joint's approach: accelerate, cruise this long, then meet the obstacle
CRUISE_BEFORE_CONTACT_S = 0.15
CONTACT_RUN_AFTER_S = 0.25
#: a contact run's joint cruises at most at this fraction of its velocity limit
VELOCITY_USE = 0.95
#: a link no joint can move at any of SPEEDS_M_S (near the base) is tested once at this
#: fraction of the fastest its points can go, so every link has contacts
SLOW_LINK_FRACTION = 0.9
#: a contact point this far from the link's axis (tube radius of a cobot's links)
SURFACE_M = 0.06
#: soft mounted body: the shipped impacts' forearm (config/scenarios/impact_fast.yaml)
SOFT = {
    "stiffness_n_m": 15000.0,
    "damping_ns_m": 69.0,
    "body_mass_kg": 2.0,
    "mount_stiffness_n_m": 200.0,
    "mount_damping_ns_m": 30.0,
}
#: fixed support: the clamp's elastomer (config/scenarios/clamp.yaml)
FIXED = {"stiffness_n_m": 30000.0, "damping_ns_m": 100.0}


# --------------------------------------------------------------------------- scenarios


def _plant(base: str | None, extra: dict[str, Any] | None = None) -> dict[str, Any] | None:
    if base is None:
        return extra
    out: dict[str, Any] = {"base": base}
    if extra:
        out.update(extra)
    return out


def free_motion_mappings(
    cfg: Config,
    n_chunks: int,
    chunk_s: float,
    seed: int = SEED,
    plant_base: str | None = "as_built",
) -> list[dict[str, Any]]:
    """The free-motion chunks as scenario mappings (see the module doc); deterministic."""
    lo = np.degrees(cfg.joint_array("position_min_rad")) + 15.0
    hi = np.degrees(cfg.joint_array("position_max_rad")) - 15.0
    vmax = np.degrees(cfg.joint_array("max_velocity_rad_s"))
    out = []
    for i in range(n_chunks):
        rng = np.random.default_rng(seed + i)
        q0 = rng.uniform(lo, hi)
        moves = []
        for j in range(cfg.n_joints):
            to = float(rng.uniform(lo[j], hi[j]))
            if abs(to - q0[j]) < 20.0:
                to = float(
                    np.clip(q0[j] + (25.0 if q0[j] < (lo[j] + hi[j]) / 2 else -25.0), lo[j], hi[j])
                )
            moves.append(
                {
                    "joint": j + 1,
                    "to_deg": round(to, 3),
                    "velocity_deg_s": round(float(rng.uniform(0.25, 1.0)) * vmax[j], 3),
                    "acceleration_deg_s2": round(float(rng.uniform(150.0, 600.0)), 1),
                    "start_s": round(float(rng.uniform(0.2, 2.0)), 3),
                    "back_and_forth": True,
                    "dwell_s": round(float(rng.uniform(0.0, 1.0)), 3),
                }
            )
        payload: dict[str, Any] | None = None
        com = [round(float(x), 3) for x in rng.uniform(-0.05, 0.05, 2)] + [
            round(float(rng.uniform(0.0, 0.1)), 3)
        ]
        if i % 2 == 1:
            payload = {
                "mass_kg": round(float(rng.uniform(0.1, UNANNOUNCED_MAX_KG)), 3),
                "com_m": com,
                "announce": False,
            }
        if i % 4 == 2:
            big = round(float(rng.uniform(2.0, RATED_KG)), 3)
            t_pick = round(float(rng.uniform(0.2, 0.4)) * chunk_s, 3)
            t_put = round(float(rng.uniform(0.6, 0.8)) * chunk_s, 3)
            payload = {
                "mass_kg": 0.0,
                "announce": True,
                "changes": [
                    {"at_s": t_pick, "mass_kg": big, "com_m": com, "announce": True},
                    {"at_s": t_put, "mass_kg": 0.0, "announce": True},
                ],
            }
        m: dict[str, Any] = {
            "name": f"free{i:02d}",
            "description": f"trade-off free motion chunk {i}",
            "duration_s": chunk_s,
            "initial_q_deg": [round(float(x), 3) for x in q0],
            "trajectory": moves,
            "contacts": [],
            "obey_stop": False,
            "expect": {"detect": False},
        }
        plant = _plant(plant_base, {"payload": payload} if payload else None)
        if plant:
            m["plant"] = plant
        out.append(m)
    return out


#: the posture the contacts start from (deg): elbow bent, wrist bent, every link off the
#: J1 axis, so each link has points a joint can move at speed
CONTACT_POSTURE_DEG = (0.0, 30.0, 0.0, 70.0, 0.0, 40.0, 0.0)


def contact_geometry(
    cfg: Config, link: int, speed_m_s: float
) -> tuple[int, list[float], np.ndarray, float, float]:
    """Which joint moves (1-based), the point on ``link{link}`` (its frame), and the joint's
    start (rad), direction and cruise velocity (rad/s) for ``speed_m_s`` at the point.

    Candidates: points ``SURFACE_M`` off the link's axis at its CoM height and at its child
    joint's height; the joint is ``link`` itself when it can give the point the speed within
    ``VELOCITY_USE`` of its velocity limit, else the joint (<= link) with the longest lever.
    """
    import pinocchio as pin

    from rtdaemon.core.dynamics import model_from_config

    model = model_from_config(cfg)
    data = model.createData()
    q = np.radians(np.array(CONTACT_POSTURE_DEG[: cfg.n_joints], dtype=float))
    jid = model.getJointId(cfg.joints[link - 1].name)
    zs = {float(model.inertias[jid].lever[2])}
    if jid + 1 < model.njoints:
        zs.add(float(model.jointPlacements[jid + 1].translation[2]))
    vmax = cfg.joint_array("max_velocity_rad_s")
    best = None
    reach = 0.0
    for z in sorted(zs):
        for x, y in ((SURFACE_M, 0.0), (0.0, SURFACE_M), (-SURFACE_M, 0.0), (0.0, -SURFACE_M)):
            fid = model.addFrame(
                pin.Frame(
                    f"cand_{len(model.frames)}",
                    jid,
                    0,
                    pin.SE3(np.eye(3), np.array([x, y, z])),
                    pin.FrameType.OP_FRAME,
                )
            )
            data = model.createData()
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
            for k in range(link):
                lever = float(np.linalg.norm(jac[:3, k]))
                if lever < 1e-3:
                    continue
                w = speed_m_s / lever
                reach = max(reach, VELOCITY_USE * vmax[k] * lever)
                own = k == link - 1
                feasible = w <= VELOCITY_USE * vmax[k]
                score = (feasible, own, lever)
                if best is None or score > best[0]:
                    best = (score, k, [x, y, z], w)
    if best is None or not best[0][0]:
        raise ValueError(
            f"link {link}: no joint gives a point {speed_m_s} m/s (at most "
            f"{reach:.3f} m/s within {VELOCITY_USE:.0%} of a joint's velocity "
            "limit)"
        )
    _, k, point, w = best
    return k + 1, point, q, w, float(np.radians(300.0))


def contact_mapping(
    cfg: Config, link: int, speed_m_s: float, support: str, plant_base: str | None
) -> dict[str, Any]:
    """One contact run's scenario mapping: approach, cruise, meet a plane across the path."""
    import pinocchio as pin

    from rtdaemon.core.dynamics import model_from_config

    joint, point, q0, w, acc = contact_geometry(cfg, link, speed_m_s)
    k = joint - 1
    lo, hi = cfg.joints[k].position_min_rad, cfg.joints[k].position_max_rad
    t_acc = w / acc
    travel = 0.5 * w * t_acc + w * CRUISE_BEFORE_CONTACT_S
    sign = 1.0 if q0[k] + travel + 0.3 < hi - 0.05 else -1.0
    if not lo + 0.05 < q0[k] + sign * (travel + 0.3) < hi - 0.05:
        raise ValueError(f"link {link}, joint {joint}: no room for the approach")
    start_s = 0.2
    qc = q0.copy()
    qc[k] += sign * travel
    model = model_from_config(cfg)
    jid = model.getJointId(cfg.joints[link - 1].name)
    fid = model.addFrame(
        pin.Frame(
            "contact_point", jid, 0, pin.SE3(np.eye(3), np.array(point)), pin.FrameType.OP_FRAME
        )
    )
    data = model.createData()
    pin.computeJointJacobians(model, data, qc)
    pin.updateFramePlacements(model, data)
    p = data.oMf[fid].translation.copy()
    jac = pin.getFrameJacobian(model, data, fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
    v = jac[:3, k] * sign
    normal = -v / np.linalg.norm(v)  # the outward normal faces the approaching point
    t_contact = start_s + t_acc + CRUISE_BEFORE_CONTACT_S
    obstacle = {
        "kind": "obstacle",
        "name": f"{support}_link{link}",
        "link": f"link{link}",
        "point_m": [round(float(x), 6) for x in point],
        "shape": "plane",
        "position_m": [round(float(x), 6) for x in p],
        "normal": [round(float(x), 6) for x in normal],
        **(SOFT if support == "soft" else FIXED),
    }
    m: dict[str, Any] = {
        "name": f"contact_l{link}_{speed_m_s:g}_{support}",
        "description": f"link {link} at {speed_m_s} m/s into a {support} obstacle",
        "duration_s": round(t_contact + CONTACT_RUN_AFTER_S, 3),
        "initial_q_deg": [round(float(x), 6) for x in np.degrees(q0)],
        "trajectory": [
            {
                "joint": joint,
                "to_deg": round(float(np.degrees(q0[k] + sign * (travel + 0.3))), 4),
                "velocity_deg_s": round(float(np.degrees(w)), 4),
                "acceleration_deg_s2": round(float(np.degrees(acc)), 3),
                "start_s": start_s,
            }
        ],
        "contacts": [obstacle],
        "obey_stop": False,
        "expect": {"detect": True, "link": None, "max_delay_ms": DETECTION_WINDOW_MS},
    }
    plant = _plant(plant_base)
    if plant:
        m["plant"] = plant
    return m


def contact_mappings(
    cfg: Config, quick: bool, plant_base: str | None
) -> tuple[list[tuple[dict[str, Any], dict[str, Any]]], list[dict[str, Any]]]:
    """``(mapping, info)`` for the contact set (see the module doc), and the combinations no
    joint can give the speed (a link close to the base cannot reach 1.5 m/s), named."""
    pairs = (
        QUICK_CONTACTS
        if quick
        else [(i, v) for i in range(1, cfg.n_joints + 1) for v in SPEEDS_M_S]
    )
    arms = ("as_built",) if quick else ARMS
    out, skipped = [], []
    reachable = {}
    for link, v in pairs:
        try:
            contact_geometry(cfg, link, v)
            reachable.setdefault(link, []).append(v)
        except ValueError as exc:
            skipped.append({"link": link, "speed_m_s": v, "why": str(exc)})
    for link in sorted({lk for lk, _ in pairs} - set(reachable)):
        why = next(x["why"] for x in skipped if x["link"] == link)
        most = float(why.split("at most ")[1].split(" ")[0])
        reachable[link] = [math.floor(SLOW_LINK_FRACTION * most * 100) / 100]
    pairs = [(lk, v) for lk in sorted(reachable) for v in reachable[lk]]
    for arm in arms:
        for link, v in pairs:
            for support in SUPPORTS:
                m = contact_mapping(
                    cfg, link, v, support, plant_base if arm == "as_built" else None
                )
                m["name"] += f"_{arm}"
                out.append((m, {"link": link, "speed_m_s": v, "support": support, "arm": arm}))
    return out, skipped


# --------------------------------------------------------------------------- recording


def _record(job: tuple[str, dict[str, Any], dict[str, Any], str]) -> dict[str, Any]:
    """Worker: one scenario through the rig; its run directory and truth."""
    config_path, mapping, info, out_dir = job
    from rtdaemon.tools.simulate import simulate
    from sim_bus.scenario import scenario_from_mapping

    cfg = load_config(config_path)
    sc = scenario_from_mapping(mapping, cfg, source_path=str(CONFIG))
    t0 = time.perf_counter()
    e = simulate(cfg, sc, audit_parent=out_dir, report=False)
    onset = e["contact_onset_s"]
    return {
        **info,
        "name": mapping["name"],
        "run_dir": e["run_dir"],
        "onset_cycle": None if onset is None else int(round(onset / cfg.cycle.period_s)),
        "live_detected_cycle": e["detected_cycle"],
        "faults": e["faults"],
        "duration_s": mapping["duration_s"],
        "wall_s": time.perf_counter() - t0,
    }


def manifest_from_dirs(out: Path) -> list[dict[str, Any]]:
    """The manifest rebuilt from the finished run directories under ``out`` (a recording cut
    short: a run is finished when its ground truth, written last, is there)."""
    entries = []
    for d in sorted(p for p in out.iterdir() if (p / "sim_truth.bin").is_file()):
        name = d.name.split("-", 1)[1]
        events = cal._events(d)
        trip = next(
            (
                e.get("cycle")
                for e in events
                if e.get("event") == "collision" and not e.get("while_stopped")
            ),
            None,
        )
        # the ground truth's contact event (with onset_s), not the daemon's contact level
        onset = next(
            (
                e.get("cycle")
                for e in events
                if e.get("event") == "contact" and "onset_s" in e and e.get("episode") == 0
            ),
            None,
        )
        faults = [e.get("code") for e in events if e.get("event") == "fault"]
        e: dict[str, Any] = {
            "name": name,
            "run_dir": str(d),
            "live_detected_cycle": trip,
            "faults": faults,
            "onset_cycle": onset,
        }
        if name.startswith("free"):
            e.update(link=None, chunk=int(name[4:]))
        else:
            _, link, speed, support, arm = name.split("_", 4)
            e.update(
                link=int(link[1:]),
                speed_m_s=float(speed),
                support=support,
                arm="as_built" if arm == "as_built" else "exact",
            )
        entries.append(e)
    return entries


def record(
    config_path: Path, jobs: list[tuple[dict[str, Any], dict[str, Any]]], out: Path, workers: int
) -> list[dict[str, Any]]:
    out.mkdir(parents=True, exist_ok=True)
    args = [(str(config_path), m, i, str(out)) for m, i in jobs]
    return _map(_record, args, workers, "recording runs")


def _map(fn: Any, args: list[Any], workers: int, label: str) -> list[Any]:
    """``fn`` over ``args`` in order, on ``workers`` processes; a progress line on a terminal."""
    from rtdaemon.tools.progress import Progress

    bar = Progress(label, len(args), "runs")
    results: list[Any] = []
    if workers <= 1:
        for a in args:
            results.append(fn(a))
            bar.update(len(results))
    else:
        with get_context("spawn").Pool(workers) as pool:
            for r in pool.imap(fn, args, chunksize=1):
                results.append(r)
                bar.update(len(results))
    bar.done()
    return results


# --------------------------------------------------------------------------- evaluation


def _variant_cfg(
    cfg: Config, friction: cal.Identified | None, primary: str, env: cal.Envelope | None
) -> Config:
    """The config of one offline pass: friction compensation, primary observer, thresholds."""
    n = cfg.n_joints
    if friction is None:
        vs = cal._per_joint(cfg.compensation.friction.stribeck_velocity_rad_s, n)
        c = cal.with_friction(cfg, np.zeros(n), np.zeros(n), vs, np.zeros(n))
    else:
        c = cal.with_friction(
            cfg,
            friction.coulomb_nm,
            friction.stribeck_nm,
            friction.stribeck_velocity_rad_s,
            friction.viscous_nms_rad,
        )
    other = "MESO" if primary == "GM" else "GM"
    c = replace(c, observer=dataclasses.replace(c.observer, primary=primary, shadow=other))
    if env is not None:
        c = replace(
            c,
            detection=dataclasses.replace(
                c.detection,
                thresholds_nm=tuple(float(x) for x in np.maximum(env.static_nm, 1e-3)),
                velocity_gain_nms_rad=tuple(float(x) for x in env.velocity_gain_nms_rad),
                acceleration_gain_nms2_rad=tuple(float(x) for x in env.acceleration_gain_nms2_rad),
                acceleration_term_max_nm=tuple(float(x) for x in env.acceleration_term_max_nm),
            ),
        )
    return c


def _episodes(alarm: np.ndarray) -> list[int]:
    """Start rows of alarm episodes (an episode ends after EPISODE_GAP_CYCLES quiet rows)."""
    idx = np.flatnonzero(alarm)
    if not len(idx):
        return []
    starts = [int(idx[0])]
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        if b - a > EPISODE_GAP_CYCLES:
            starts.append(int(b))
    return starts


def _usable_mask(run: cal.RunData, res: cal.OfflineResult) -> np.ndarray:
    return cal._usable(run, res)


PASSES = [(f, p, o) for f in (False, True) for p in (False, True) for o in ("MESO", "GM")]


def _evaluate_run(job: tuple[str, dict[str, Any], dict[str, Any]]) -> dict[str, Any]:
    """Worker: every offline pass over one run; alarms per variant (rows or first cycle)."""
    config_path, entry, fit = job
    cfg = load_config(config_path)
    friction = fit["friction"]
    run = cal.read_run(
        entry["run_dir"],
        cfg,
        refuse_alarms=False,
        refuse_contacts=entry.get("link") is None,
        for_identification=False,
    )
    # the paper's rule (Sec. 6.1: 10 % of peak torque, fixed): today's detector before
    # calibration, 15 / 15 / 8 / 8 / 3 / 3 / 3 Nm on dcra7
    paper = PAPER_FRACTION_OF_PEAK * cfg.joint_array("peak_torque_nm")
    out: dict[str, Any] = {"name": entry["name"], "variants": {}}
    for fr, pay, prim in PASSES:
        env = fit["motion"][(fr, prim)]
        vcfg = _variant_cfg(cfg, friction if fr else None, prim, env)
        res = cal.run_pipeline_offline(vcfg, run, apply_payload_changes=pay)
        use = _usable_mask(run, res)
        r = np.abs(res.residual_nm)
        alarms = {
            "motion-cal": (res.level == 2) & use,
            "fixed-cal": np.any(r > fit["fixed"][(fr, prim)], axis=1) & use,
            "paper-10%": np.any(r > paper, axis=1) & use,
        }
        for thr, a in alarms.items():
            key = f"{thr}|{'fric' if fr else 'nofric'}|{'pay' if pay else 'nopay'}|{prim}"
            out["variants"][key] = _judge(a, run, entry, cfg)
        if fr is False and pay is True and prim == cfg.observer.primary:
            out["consistency"] = _consistency(cfg, run, entry)
        if fr and pay and prim == "MESO":
            for m, (senv, sfixed) in fit.get("sweep", {}).items():
                sres = cal.run_pipeline_offline(_variant_cfg(cfg, friction, prim, senv), run)
                for thr, a in (
                    (f"motion-cal x{m:g}", (sres.level == 2) & use),
                    (f"fixed-cal x{m:g}", np.any(r > sfixed, axis=1) & use),
                ):
                    out["variants"][f"{thr}|fric|pay|{prim}"] = _judge(a, run, entry, cfg)
    # the shipped config itself, every setting as the daemon runs it: its collision level
    # (STOP) and its contact level (a reduced-speed request: in free motion, a needless one)
    res = cal.run_pipeline_offline(cfg, run, apply_payload_changes=True)
    use = _usable_mask(run, res)
    fr = "fric" if res_friction_enabled(cfg) else "nofric"
    for thr, a in (
        ("shipped config", (res.level == 2) & use),
        ("shipped config, contact level", (res.level >= 1) & use),
    ):
        out["variants"][f"{thr}|{fr}|pay|{cfg.observer.primary}"] = _judge(a, run, entry, cfg)
    out["hours"] = float(use.sum()) * cfg.cycle.period_s / 3600.0
    return out


def res_friction_enabled(cfg: Config) -> bool:
    f = cfg.compensation.friction
    return any(
        float(np.max(np.abs(np.atleast_1d(v)))) > 0.0
        for v in (f.coulomb_nm, f.stribeck_nm, f.viscous_nms_rad)
    )


def _judge(
    alarm: np.ndarray, run: cal.RunData, entry: dict[str, Any], cfg: Config
) -> dict[str, Any]:
    if entry.get("link") is None:
        return {"episodes": len(_episodes(alarm)), "alarm_cycles": int(alarm.sum())}
    onset = entry["onset_cycle"]
    rows = np.flatnonzero(alarm)
    if onset is None:
        return {"detected": False, "early": False, "delay_ms": None, "no_contact": True}
    cyc = run.cycle[rows]
    early = bool(np.any(cyc < onset))
    after = cyc[cyc >= onset]
    delay = float((after[0] - onset) * cfg.cycle.period_s * 1e3) if len(after) else None
    return {
        "detected": (not early) and delay is not None and delay <= DETECTION_WINDOW_MS,
        "early": early,
        "delay_ms": delay,
    }


def _consistency(cfg: Config, run: cal.RunData, entry: dict[str, Any]) -> dict[str, Any]:
    """The shipped settings offline against the live loop's record of the same run."""
    res = cal.run_pipeline_offline(cfg, run)
    live = run.live_residual_nm
    comp = res.computed
    diff = float(np.max(np.abs(live[comp] - res.residual_nm[comp]))) if comp.any() else 0.0
    off = np.flatnonzero(res.level == 2)
    first_off = int(run.cycle[off[0]]) if len(off) else None
    out = {
        "max_residual_diff_nm": diff,
        "first_collision_offline": first_off,
        "first_collision_live": entry.get("live_detected_cycle"),
    }
    equal = first_off == out["first_collision_live"] and diff < 1e-3
    if run.live_level is not None:
        # the loop records the level of every cycle: compare them all, where it computed
        mismatch = np.flatnonzero((run.live_level != res.level) & comp)
        out["level_mismatches"] = int(len(mismatch))
        out["cycles_compared"] = int(comp.sum())
        equal = equal and not len(mismatch)
    out["equal"] = bool(equal)
    return out


def _fit(cfg: Config, first_half: list[str]) -> dict[str, Any]:
    """Calibrate on the first half: friction, then the envelope of each (friction, primary)."""
    c = cal.calibrate(cfg, first_half, MARGIN, accept_false_alarms=True)
    fit: dict[str, Any] = {
        "calibration": c,
        "friction": c.identified,
        "motion": {},
        "fixed": {},
        "sweep": {},
    }
    runs = [cal.read_run(d, cfg, refuse_alarms=False) for d in first_half]
    for fr in (False, True):
        for prim in ("MESO", "GM"):
            vcfg = _variant_cfg(cfg, c.identified if fr else None, prim, None)
            qd_l, qdd_l, r_l = [], [], []
            for run in runs:
                res = cal.run_pipeline_offline(vcfg, run)
                use = _usable_mask(run, res)
                qd_l.append(run.qd_rad_s[use])
                qdd_l.append(res.qdd_estimate_rad_s2[use])
                r_l.append(res.residual_nm[use])
            qd, qdd, r = np.vstack(qd_l), np.vstack(qdd_l), np.vstack(r_l)
            fit["motion"][(fr, prim)] = cal.envelope(r, qd, qdd, MARGIN, cfg.cycle.period_s)
            fit["fixed"][(fr, prim)] = cal.envelope(
                r, qd, qdd, MARGIN, cfg.cycle.period_s, fixed=True
            ).static_nm
            if fr and prim == "MESO":
                fit["sweep"] = {
                    m: (
                        cal.envelope(r, qd, qdd, m, cfg.cycle.period_s),
                        cal.envelope(r, qd, qdd, m, cfg.cycle.period_s, fixed=True).static_nm,
                    )
                    for m in MARGIN_SWEEP
                }
    return fit


def _pct(x: list[float], p: float) -> float | None:
    return float(np.percentile(x, p)) if x else None


def summarize(
    results: list[dict[str, Any]], manifest: dict[str, dict[str, Any]], cycle_s: float
) -> dict[str, Any]:
    free = [r for r in results if manifest[r["name"]].get("link") is None]
    contacts = [r for r in results if manifest[r["name"]].get("link") is not None]
    hours = sum(r["hours"] for r in free)
    keys = sorted(results[0]["variants"]) if results else []
    table = {}
    for key in keys:
        ep = sum(r["variants"][key]["episodes"] for r in free)
        # episodes alone can mislead: a higher level can split one long alarm into several
        # short ones; the time spent in alarm says how much of the motion was lost to them
        cycles = sum(r["variants"][key]["alarm_cycles"] for r in free)
        row: dict[str, Any] = {
            "false_alarm_episodes": ep,
            "false_alarms_per_hour": ep / hours if hours else None,
            "alarm_time_fraction": (cycles * cycle_s / 3600.0 / hours if hours else None),
        }
        for arm in ARMS:
            cs = [r for r in contacts if manifest[r["name"]]["arm"] == arm]
            if not cs:
                continue
            for label, sel in (
                ("all", cs),
                ("ge0.5", [r for r in cs if manifest[r["name"]]["speed_m_s"] >= 0.5]),
            ):
                v = [r["variants"][key] for r in sel]
                d = [x["delay_ms"] for x in v if x["detected"]]
                row[f"{arm}_{label}"] = {
                    "n": len(v),
                    "detected": sum(x["detected"] for x in v),
                    "rate": sum(x["detected"] for x in v) / len(v) if v else None,
                    "early": sum(x["early"] for x in v),
                    "median_delay_ms": _pct(d, 50),
                    "p95_delay_ms": _pct(d, 95),
                }
        table[key] = row
    return {
        "hours_free_motion_evaluated": hours,
        "variants": table,
        "consistency": [r["consistency"] for r in free if "consistency" in r],
    }


def markdown(summary: dict[str, Any]) -> str:
    arms = [a for a in ARMS if any(f"{a}_all" in v for v in summary["variants"].values())]
    head = [
        "thresholds",
        "friction comp.",
        "payload comp.",
        "primary",
        "FA/h",
        "FA episodes",
        "time in alarm %",
    ]
    for a in arms:
        head += [f"{a}: det. all", f"{a}: det. >=0.5", f"{a}: median/p95 ms", f"{a}: early"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def f(x: float | None, fmt: str) -> str:
        return "—" if x is None else format(x, fmt)

    for key, row in summary["variants"].items():
        thr, fr, pay, prim = key.split("|")
        cells = [
            thr,
            "on" if fr == "fric" else "off",
            "on" if pay == "pay" else "off",
            prim,
            f(row["false_alarms_per_hour"], ".1f"),
            str(row["false_alarm_episodes"]),
            f(
                None if row["alarm_time_fraction"] is None else 100 * row["alarm_time_fraction"],
                ".2f",
            ),
        ]
        for a in arms:
            al, ge = row.get(f"{a}_all"), row.get(f"{a}_ge0.5")
            cells += [
                f"{al['detected']}/{al['n']}",
                f"{ge['detected']}/{ge['n']}",
                f"{f(al['median_delay_ms'], '.0f')}/{f(al['p95_delay_ms'], '.0f')}",
                str(al["early"]),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _jsonable_fit(fit: dict[str, Any]) -> dict[str, Any]:
    c: cal.Calibration = fit["calibration"]
    idn, env = c.identified, c.envelope
    out = {
        "runs": c.runs,
        "margin": c.margin,
        "friction": {
            "coulomb_nm": idn.coulomb_nm,
            "stribeck_nm": idn.stribeck_nm,
            "stribeck_velocity_rad_s": idn.stribeck_velocity_rad_s,
            "viscous_nms_rad": idn.viscous_nms_rad,
        },
        "offset_nm": idn.offset_nm,
        "payload": {
            "mass_kg": idn.payload_mass_kg,
            "mass_se_kg": idn.payload_mass_se_kg,
            "com_m": idn.payload_com_m,
            "com_se_m": idn.payload_com_se_m,
        },
        "motion_thresholds": {},
        "fixed_thresholds": {},
    }
    for (fr, prim), e in fit["motion"].items():
        out["motion_thresholds"][f"{'fric' if fr else 'nofric'}|{prim}"] = {
            "static_nm": e.static_nm,
            "velocity_gain_nms_rad": e.velocity_gain_nms_rad,
            "acceleration_gain_nms2_rad": e.acceleration_gain_nms2_rad,
            "acceleration_term_max_nm": e.acceleration_term_max_nm,
            "noise_nm": e.noise_nm,
        }
    for (fr, prim), s in fit["fixed"].items():
        out["fixed_thresholds"][f"{'fric' if fr else 'nofric'}|{prim}"] = s
    for m, (e, s) in fit.get("sweep", {}).items():
        out["motion_thresholds"][f"fric|MESO|x{m:g}"] = {
            "static_nm": e.static_nm,
            "velocity_gain_nms_rad": e.velocity_gain_nms_rad,
            "acceleration_gain_nms2_rad": e.acceleration_gain_nms2_rad,
            "acceleration_term_max_nm": e.acceleration_term_max_nm,
        }
        out["fixed_thresholds"][f"fric|MESO|x{m:g}"] = s
    out["fragment"] = cal.fragment_text(c)
    out["calibrate_table"] = cal.format_table(c)
    del env
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a ~1-minute smoke version")
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("--out", default="runs/tradeoff", help="where the traces go")
    ap.add_argument(
        "--traces",
        default=None,
        help="re-evaluate this earlier --out (its manifest.json) without recording",
    )
    ap.add_argument("--json", default=None, help="write the figures here")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--plant-base",
        default="as_built",
        help="the as-built arm's plant.base (default as_built: config/plants)",
    )
    args = ap.parse_args(argv)
    from rtdaemon.tools.bench import machine_info

    cfg = load_config(args.config)
    t0 = time.perf_counter()
    if args.traces:
        out = Path(args.traces)
        if (out / "manifest.json").is_file():
            saved = json.loads((out / "manifest.json").read_text())
            manifest_list, skipped = saved["runs"], saved.get("skipped", [])
        else:  # a recording cut short: what finished
            manifest_list, skipped = manifest_from_dirs(out), []
            print(f"no manifest.json: {len(manifest_list)} finished runs found", flush=True)
    else:
        out = Path(args.out) / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        nch, chs = (QUICK_CHUNKS, QUICK_CHUNK_S) if args.quick else (N_CHUNKS, CHUNK_S)
        jobs = [
            (m, {"link": None, "chunk": i})
            for i, m in enumerate(free_motion_mappings(cfg, nch, chs, plant_base=args.plant_base))
        ]
        cjobs, skipped = contact_mappings(cfg, args.quick, args.plant_base)
        jobs += cjobs
        print(
            f"recording {len(jobs)} runs into {out} with {args.workers} workers; "
            f"{len(skipped)} contact combinations unreachable",
            flush=True,
        )
        manifest_list = record(Path(args.config), jobs, out, args.workers)
        (out / "manifest.json").write_text(
            json.dumps(
                {"runs": manifest_list, "skipped": skipped, "seed": SEED, "quick": args.quick},
                indent=1,
            )
        )
    t_rec = time.perf_counter() - t0
    manifest = {e["name"]: e for e in manifest_list}
    free = sorted((e for e in manifest_list if e.get("link") is None), key=lambda e: e["chunk"])
    half = max(1, len(free) // 2)
    first, second = free[:half], free[half:] or free[:half]
    print(
        f"calibrating on {len(first)} chunk(s), evaluating on {len(second)} + "
        f"{len(manifest_list) - len(free)} contacts",
        flush=True,
    )
    fit = _fit(cfg, [e["run_dir"] for e in first])
    print(cal.format_table(fit["calibration"]), flush=True)
    eval_entries = second + [e for e in manifest_list if e.get("link") is not None]
    jobs2 = [(args.config, e, fit) for e in eval_entries]
    results = _map(_evaluate_run, jobs2, args.workers, "evaluating runs")
    # the consistency check also on the calibration half (shipped settings, live vs offline)
    cons_first = []
    for e in first:
        run = cal.read_run(e["run_dir"], cfg, refuse_alarms=False)
        cons_first.append(_consistency(cfg, run, e))
    summary = summarize(results, manifest, cfg.cycle.period_s)
    summary["consistency"] = cons_first + summary["consistency"]
    wall = time.perf_counter() - t0
    text = markdown(summary)
    m = machine_info()
    print()
    print(
        f"machine: {m['cpu']}, {m['cores']} cores, {m['system']}, Python {m['python']}; "
        f"command: {' '.join(sys.argv)}"
    )
    print(
        f"free motion evaluated: {summary['hours_free_motion_evaluated'] * 60:.1f} min "
        f"(held out); detection window {DETECTION_WINDOW_MS:g} ms; margin {MARGIN}; "
        f"recording {t_rec:.0f} s, total {wall:.0f} s"
    )
    print(text)
    ok = all(c["equal"] for c in summary["consistency"])
    print(
        f"\nconsistency (shipped settings, offline pipeline vs live loop, "
        f"{len(summary['consistency'])} chunks): {'equal' if ok else 'DIFFERENT'}; max "
        f"residual difference "
        f"{max((c['max_residual_diff_nm'] for c in summary['consistency']), default=0):.2e}"
        f" Nm (the trace stores float32)"
    )
    if args.json:
        from rtdaemon.tools.output import write_json

        write_json(
            args.json,
            {
                "machine": m,
                "command": sys.argv,
                "seed": SEED,
                "traces": str(out),
                "window_ms": DETECTION_WINDOW_MS,
                "margin": MARGIN,
                "summary": summary,
                "fit": _jsonable_fit(fit),
                "runs": manifest_list,
                "contacts_unreachable": skipped,
                "per_run": results,
                "wall_s": wall,
                "record_s": t_rec,
            },
        )
        print(f"JSON: {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
