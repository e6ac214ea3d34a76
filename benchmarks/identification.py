"""Identification benchmark: where, how hard, which kind, and what the reaction does.

``python benchmarks/identification.py [--quick] [--workers N] [--json F] [--out DIR]``

A fixed set of contacts, each one run through the daemon's loop against the simulated
**as-built** arm (``config/plants/dcra7_as_built.yaml``: not the daemon's model) with the
shipped config and the drives obeying its STOP: every link 1..7, three postures
(:data:`POSTURES_DEG`), contact-point speeds :data:`SPEEDS_M_S` (the links near the base only at
what their joints can give), a soft mounted body (an impact: the shipped impacts' forearm) and
a rigid support (a clamp: the arm stops and holds against it). The contact points are on the
URDF's ``<collision>`` shapes (:class:`_Geometry`: the surface point whose outward normal is
within acos(:data:`ALIGN_MIN`) of its velocity under one joint, not covered by another link,
nearest the middle of the link's surface; the plane tangent to the link there, so the force
is along the surface normal and the point is where the estimator looks; the approach and
the speeds are ``benchmarks/detection_tradeoff.py``'s). ``--postures 1,2`` runs a part of
the set only (the first posture was the one looked at while changing the estimator: the
other two are held out). The fixed-support runs of the first posture are made twice: with
the shipped reaction (a clamp is released: back off) and with ``reaction.release.clamp: none``.
Each result is appended to ``--results`` (JSON lines) as it finishes; ``--summarize F`` prints
the summary of such a file without running anything. With ``--out DIR`` the audit directories
are kept, each with the simulator's truth along the run (:data:`TRUTH_FILE`), and
``--reidentify F --out DIR`` runs the identification of the code checked out now on what those
runs recorded (the daemon's trace: its residual, q, q̇ and levels each cycle; the trip's cycle),
against the truth at the sample it picks, without simulating again: a change to the estimator
is measured on the very same contacts (the reaction's figures are the recorded run's).

Printed: link correct % (the ``identified`` event's link against the true contact link), eq. 31
on its own at the trip cycle, 5 ms and 10 ms after it (per-joint peak |r| since the trip) against
the link eq. 31's own rule gives on the true τ_ext (``truth_link``) and against the true link;
the point error median and p90 (m), all and on links 4-7; the force magnitude error median (%),
the direction error median (deg); kind correct %; and for the clamps the peak force, the force
0.5 s after the stop and the time the force took to fall under the region's quasi-static limit,
with and without the release. Every figure of the README's identification section comes from
this command.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import detection_tradeoff as dt  # noqa: E402  (the contact geometry, shared)

from rtdaemon.audit import read_trace  # noqa: E402
from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config, replace  # noqa: E402
from rtdaemon.tools.simulate import simulate  # noqa: E402
from sim_bus.scenario import scenario_from_mapping  # noqa: E402

#: three postures: detection_tradeoff's (elbow and wrist bent), a stretched one, a folded one
POSTURES_DEG = (
    (0.0, 30.0, 0.0, 70.0, 0.0, 40.0, 0.0),
    (20.0, 50.0, 30.0, 40.0, 30.0, 60.0, 20.0),
    (-30.0, 15.0, -20.0, 100.0, -40.0, 30.0, 45.0),
)
SPEEDS_M_S = (0.2, 0.5, 1.0, 1.5)
QUICK = [(4, 0.5), (7, 1.0), (3, 0.2), (6, 0.5)]
#: eq. 31 re-read this long after the trip (s)
EQ31_AFTER_S = (0.0, 0.005, 0.010)
#: the clamp force is judged this long after the stop (s)
CLAMP_JUDGE_S = 0.5
#: the simulator's truth along a run, kept in its audit directory for --reidentify
TRUTH_FILE = "truth_arrays.npz"


#: a contact point's outward surface normal within acos(ALIGN_MIN) of its velocity: the
#: obstacle's plane is tangent to the link there and the force along the normal, as a body
#: met by a link's surface pushes (the estimator's assumption, and the simulator's law)
ALIGN_MIN = 0.7
#: a candidate point is exposed (a body can reach it) when no other link's surface lies within
#: this distance of it at the posture: not a face covered by the next drive housing
EXPOSED_M = 0.03


class _Geometry:
    """Contact points on the URDF's ``<collision>`` surfaces (rtdaemon.core.contact_wrench's
    sampling), built once per process: the model, its Data and each link's surface."""

    def __init__(self, cfg: Any) -> None:
        from rtdaemon.core.contact_wrench import link_surfaces
        from rtdaemon.core.dynamics import model_from_config

        self.model = model_from_config(cfg)
        self.data = self.model.createData()
        self.surfaces = link_surfaces(cfg.urdf_path, self.model)
        self.vmax = cfg.joint_array("max_velocity_rad_s")

    def _at(self, q: np.ndarray, k: int, pts: np.ndarray, nrm: np.ndarray) -> tuple[Any, ...]:
        import pinocchio as pin

        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        m = self.data.oMi[k]
        rot, org = np.asarray(m.rotation), np.asarray(m.translation)
        jac = pin.getJointJacobian(self.model, self.data, k, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        r = pts @ rot.T  # from the joint origin, world axes
        # v_p per joint column: jv + jw x r  -> (P, n, 3)
        vel = jac[:3].T[None] + np.cross(jac[3:].T[None, :, :], r[:, None, :])
        return r + org, nrm @ rot.T, vel

    def contact(
        self, cfg: Any, link: int, speed_m_s: float
    ) -> tuple[int, list[float], list[float], np.ndarray, float, float]:
        """Which joint moves (1-based), the point and its outward normal on link ``link``'s
        collision surface (its frame), and the joint's start (rad), cruise velocity (rad/s) and
        acceleration: the point whose normal is best aligned with its velocity (at least
        ALIGN_MIN), moved by the link's own joint if it can give the speed, else by the joint
        with the longest lever; among the aligned points of that joint, the one nearest the
        middle of the link's surface (a mid-link contact, not a rim)."""
        q = np.radians(np.array(dt.CONTACT_POSTURE_DEG[: cfg.n_joints], dtype=float))
        surf = self.surfaces[link]
        pts, nrm = surf.fine_points, surf.fine_normals
        p_w, n_w, vel = self._at(q, link, pts, nrm)
        exposed = np.ones(len(pts), dtype=bool)
        for other, s_o in self.surfaces.items():
            if other == link:
                continue
            o_w, _, _ = self._at(q, other, s_o.points, s_o.normals)
            for start in range(0, len(p_w), 512):
                d = np.linalg.norm(p_w[start : start + 512, None, :] - o_w[None], axis=2)
                exposed[start : start + 512] &= d.min(axis=1) > EXPOSED_M
        centre = pts.mean(axis=0)
        best = None
        reach = 0.0
        for j in range(link):
            v = vel[:, j, :]
            lever = np.linalg.norm(v, axis=1)
            cos = np.einsum("pi,pi->p", v, n_w) / np.maximum(lever, 1e-12)
            ok = (np.abs(cos) >= ALIGN_MIN) & (lever >= 1e-3) & exposed
            if not ok.any():
                continue
            w_need = speed_m_s / np.maximum(lever, 1e-12)
            reach = max(reach, float((dt.VELOCITY_USE * self.vmax[j] * lever[ok]).max()))
            feasible = ok & (w_need <= dt.VELOCITY_USE * self.vmax[j])
            pool = feasible if feasible.any() else ok
            idx = np.flatnonzero(pool)
            i = int(idx[np.argmin(np.linalg.norm(pts[idx] - centre, axis=1))])
            score = (bool(feasible.any()), j == link - 1, float(lever[i]))
            if best is None or score > best[0]:
                best = (score, j, i, float(np.sign(cos[i])), float(w_need[i]))
        if best is None or not best[0][0]:
            raise ValueError(
                f"link {link}: no joint gives a point {speed_m_s} m/s (at most "
                f"{reach:.3f} m/s within {dt.VELOCITY_USE:.0%} of a joint's velocity limit)"
            )
        _, j, i, sign, w = best
        return (
            j + 1,
            [float(x) for x in pts[i]],
            [float(x) for x in nrm[i]],
            q,
            sign * w,
            float(np.radians(300.0)),
        )

    def mapping(self, cfg: Any, link: int, speed_m_s: float, support: str) -> dict[str, Any]:
        """One contact run: the joint approaches, cruises, and the point meets a plane tangent
        to the link's surface there (normal: the surface's, facing the link)."""
        joint, point, normal_local, q0, w_signed, acc = self.contact(cfg, link, speed_m_s)
        k = joint - 1
        w = abs(w_signed)
        move = 1.0 if w_signed >= 0 else -1.0  # the sense that drives the point into its normal
        lo, hi = cfg.joints[k].position_min_rad, cfg.joints[k].position_max_rad
        t_acc = w / acc
        travel = 0.5 * w * t_acc + w * dt.CRUISE_BEFORE_CONTACT_S
        if not lo + 0.05 < q0[k] + move * (travel + 0.3) < hi - 0.05:
            raise ValueError(f"link {link}, joint {joint}: no room for the approach")
        # start back by the travel, so the point meets the plane at the posture it was chosen at
        q_start = q0.copy()
        q_start[k] -= move * travel
        if not lo + 0.05 < q_start[k] < hi - 0.05:
            raise ValueError(f"link {link}, joint {joint}: no room for the approach")
        p_w, n_w, _ = self._at(q0, link, np.array([point]), np.array([normal_local]))
        start_s = 0.2
        t_contact = start_s + t_acc + dt.CRUISE_BEFORE_CONTACT_S
        obstacle = {
            "kind": "obstacle",
            "name": f"{support}_link{link}",
            "link": f"link{link}",
            "point_m": [round(x, 6) for x in point],
            "shape": "plane",
            "position_m": [round(float(x), 6) for x in p_w[0]],
            "normal": [round(float(x), 6) for x in -n_w[0]],
            **(dt.SOFT if support == "soft" else dt.FIXED),
        }
        return {
            "name": f"contact_l{link}_{speed_m_s:g}_{support}",
            "description": f"link {link} at {speed_m_s} m/s into a {support} obstacle",
            "duration_s": round(t_contact + dt.CONTACT_RUN_AFTER_S, 3),
            "initial_q_deg": [round(float(x), 6) for x in np.degrees(q_start)],
            "trajectory": [
                {
                    "joint": joint,
                    "to_deg": round(float(np.degrees(q_start[k] + move * (travel + 0.3))), 4),
                    "velocity_deg_s": round(float(np.degrees(w)), 4),
                    "acceleration_deg_s2": round(float(np.degrees(acc)), 3),
                    "start_s": start_s,
                }
            ],
            "contacts": [obstacle],
            "obey_stop": False,
            "expect": {"detect": True, "link": None, "max_delay_ms": dt.DETECTION_WINDOW_MS},
            "plant": {"base": "as_built"},
        }


def _mappings(
    cfg: Any, quick: bool, postures_used: tuple[int, ...] | None = None
) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    out = []
    geo = _Geometry(cfg)
    postures = POSTURES_DEG[:1] if quick else POSTURES_DEG
    for p_i, posture in enumerate(postures):
        if postures_used is not None and p_i not in postures_used:
            continue
        dt.CONTACT_POSTURE_DEG = posture  # the posture the contacts are chosen at
        pairs = QUICK if quick else [(lk, v) for lk in range(1, 8) for v in SPEEDS_M_S]
        reachable: dict[int, list[float]] = {}
        slow: dict[int, float] = {}
        for link, v in pairs:
            try:
                geo.contact(cfg, link, v)
                reachable.setdefault(link, []).append(v)
            except ValueError as exc:
                most = float(str(exc).split("at most ")[1].split(" ")[0])
                slow[link] = math.floor(dt.SLOW_LINK_FRACTION * most * 100) / 100
        for link, v in slow.items():
            if link not in reachable and v > 0.01:
                reachable[link] = [v]
        for link in sorted(reachable):
            for v in reachable[link]:
                for support in ("soft", "fixed"):
                    try:
                        m = geo.mapping(cfg, link, v, support)
                    except ValueError:
                        continue
                    m["obey_stop"] = True
                    m["duration_s"] = round(m["duration_s"] + 0.6, 3)  # the release and after
                    m["name"] += f"_p{p_i}"
                    info = {"link": link, "speed_m_s": v, "support": support, "posture": p_i}
                    # without a release: the clamps of the first posture (the comparison)
                    releases = (
                        ("back_off", "none") if support == "fixed" and p_i == 0 else ("back_off",)
                    )
                    for rel in releases:
                        mm = dict(m, name=f"{m['name']}_{rel}")
                        out.append((mm, dict(info, release=rel)))
    return out


def _eq31(trace: np.ndarray, trip_cycle: int, after_s: float, period_s: float, frac: float) -> int:
    rows = trace[
        (trace["cycle"] >= trip_cycle) & (trace["cycle"] <= trip_cycle + round(after_s / period_s))
    ]
    if not len(rows):
        return 0
    peak = np.abs(rows["residual_nm"]).max(axis=0)
    thr = rows["collision_threshold_nm"][0]
    active = np.flatnonzero(peak > frac * thr)
    return int(active[-1]) + 1 if active.size else 0


def run_one(job: tuple[dict[str, Any], dict[str, Any], str]) -> dict[str, Any]:
    mapping, info, out_dir = job
    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
    if info["release"] == "none":
        cfg = replace(
            cfg,
            reaction=_with_release(cfg.reaction, "none"),
        )
    sc = scenario_from_mapping(mapping, cfg)
    e = simulate(cfg, sc, audit_parent=out_dir, report=False)
    res: dict[str, Any] = dict(info, name=mapping["name"])
    res["detected"] = e["detected_cycle"] is not None
    res["truth_link_eq31"] = e["truth_link"]
    res["identification"] = e.get("identification")
    res["truth"] = e.get("truth")
    res["reaction"] = e.get("reaction")
    res["run_dir"] = str(e["run_dir"])
    if res["detected"]:
        trace, _ = read_trace(e["run_dir"])
        period = cfg.cycle.period_s
        res["eq31"] = {
            f"{a * 1e3:g}ms": _eq31(
                trace, e["detected_cycle"], a, period, cfg.detection.isolation_fraction
            )
            for a in EQ31_AFTER_S
        }
        arrays = e["_arrays"]
        np.savez_compressed(
            Path(e["run_dir"]) / TRUTH_FILE,
            **{k: np.asarray(arrays[k]) for k in _TRUTH_KEYS},
        )
        t = arrays["t_s"]
        f = arrays["contact_force_n"].reshape(len(t), -1).max(axis=1)
        stop_s = e["_truth"].get("stop_received_s")
        if stop_s is not None:
            k = np.flatnonzero(t >= stop_s + CLAMP_JUDGE_S)
            res["force_after_stop_n"] = float(f[k[0]]) if k.size else None
    return res


_TRUTH_KEYS = ("t_s", "contact_force_n", "contact_force_vec_n", "contact_point_m", "contact_link")


def _truth_at(truth: Any, at_s: float, period_s: float) -> dict[str, Any]:
    """The simulator's contact at the daemon's sample ``at_s`` (rtdaemon.tools.simulate's rule:
    cycle c sampled truth index c - 1; the contact pushing hardest then)."""
    t = truth["t_s"]
    forces = truth["contact_force_n"].reshape(len(t), -1)
    k = min(max(int(round(at_s / period_s)) - 1, 0), len(t) - 1)
    which = int(np.argmax(forces[k])) if forces[k].max() > 0 else int(np.argmax(forces.max(0)))
    return {
        "link": int(truth["contact_link"][which]),
        "point_m": [round(float(x), 4) for x in truth["contact_point_m"][k, which]],
        "force_n": [round(float(x), 2) for x in truth["contact_force_vec_n"][k, which]],
        "at_s": float(t[k]),
    }


def reidentify(results: list[dict[str, Any]], cfg: Any) -> list[dict[str, Any]]:
    """The runs' identification made again by the code checked out now, on their recorded
    traces (module docstring): each cycle's residual, q, q̇ and collision levels into a
    ContactIdentifier built as the daemon builds it, the trip at the recorded collision's
    cycle, the ``identified`` and ``contact_kind`` decisions when they fall due."""
    from rtdaemon.core.dynamics import model_from_config
    from rtdaemon.core.isolation import STAGE_CLASSIFY, STAGE_IDENTIFY
    from rtdaemon.cycle.identify import TripFollowUp

    class _Part:
        pass

    pipeline = _Part()
    pipeline.dynamics = _Part()
    pipeline.dynamics.model = model_from_config(cfg)
    pipeline.detector = _Part()
    pipeline.detector.thresholds_nm = np.asarray(cfg.detection.thresholds_nm, dtype=float).copy()
    follow = TripFollowUp.from_config(cfg, pipeline, lambda *a, **k: None, None)
    ident = follow.identifier
    levels = pipeline.detector.thresholds_nm  # the identifier reads the levels from here
    out = []
    try:
        for res in results:
            if not (res["detected"] and res["identification"] and res.get("run_dir")):
                out.append(res)
                continue
            run = Path(res["run_dir"])
            trace, _ = read_trace(run)
            truth = np.load(run / TRUTH_FILE)
            trip = next(
                e["cycle"]
                for e in map(json.loads, (run / "events.jsonl").read_text().splitlines())
                if e.get("event") == "collision"
            )
            ident.reset()
            ident._count = 0  # a fresh history, this run's only (the ring is overwritten)
            fields = kind = None
            for row in trace:
                np.copyto(levels, row["collision_threshold_nm"])
                ident.record(
                    float(row["t_cycle_s"]), row["q_rad"], row["qd_rad_s"], row["residual_nm"]
                )
                if int(row["cycle"]) == trip:
                    ident.trip()
                stage = ident.step() if ident.tripped else 0
                if stage == STAGE_IDENTIFY:
                    fields = ident.identify()
                elif stage == STAGE_CLASSIFY:
                    kind = ident.classify()
                    break
            if fields is None:
                out.append(dict(res, identification=None))
                continue
            new = dict(res)
            new["identification"] = dict(
                res["identification"],
                link=fields["link"],
                point_m=fields["point_m"],
                force_n=fields["force_n"],
                at_s=fields["at_s"],
                kind=None if kind is None else kind["contact_kind"],
            )
            new["truth"] = dict(
                res["truth"], **_truth_at(truth, fields["at_s"], cfg.cycle.period_s)
            )
            out.append(new)
    finally:
        close = getattr(follow, "close", None)
        if close is not None:
            close()
    return out


def _with_release(reaction: Any, clamp: str) -> Any:
    import dataclasses

    return dataclasses.replace(reaction, release=dataclasses.replace(reaction.release, clamp=clamp))


def _pct(xs: list[float], p: float) -> float | None:
    return float(np.percentile(xs, p)) if xs else None


def summarize(results: list[dict[str, Any]]) -> dict[str, Any]:
    main = [
        r for r in results if r["release"] == "back_off" and r["detected"] and r["identification"]
    ]
    n = len(main)
    ok_link = [r for r in main if r["identification"]["link"] == r["truth"]["link"]]
    kind_ok = [r for r in main if r["identification"]["kind"] == r["truth"]["kind"]]
    pe, pe47, me, de = [], [], [], []
    for r in main:
        ident, truth = r["identification"], r["truth"]
        p, pt = np.array(ident["point_m"]), np.array(truth["point_m"])
        f, ft = np.array(ident["force_n"]), np.array(truth["force_n"])
        if np.all(np.isfinite(p)) and np.all(np.isfinite(pt)):
            err = float(np.linalg.norm(p - pt))
            pe.append(err)
            if truth["link"] >= 4:
                pe47.append(err)
        nf, nt = float(np.linalg.norm(f)), float(np.linalg.norm(ft))
        if nt > 1.0 and np.isfinite(nf):
            me.append(abs(nf - nt) / nt * 100.0)
            de.append(float(np.degrees(np.arccos(np.clip(f @ ft / max(nf * nt, 1e-12), -1, 1)))))
    eq31 = {}
    for key in ("0ms", "5ms", "10ms"):
        impacts = [r for r in main if r["support"] == "soft" and "eq31" in r]
        eq31[key] = {
            "vs_truth_link_eq31_pct": 100.0
            * sum(r["eq31"][key] == r["truth_link_eq31"] for r in impacts)
            / max(len(impacts), 1),
            "vs_true_link_pct": 100.0
            * sum(r["eq31"][key] == r["truth"]["link"] for r in impacts)
            / max(len(impacts), 1),
            "impacts": len(impacts),
        }
    clamps: dict[str, Any] = {}
    for rel in ("back_off", "none"):
        cs = [
            r for r in results if r["support"] == "fixed" and r["release"] == rel and r["detected"]
        ]
        peaks = [r["reaction"]["peak_force_n"] for r in cs if r["reaction"]]
        after = [r["force_after_stop_n"] for r in cs if r.get("force_after_stop_n") is not None]
        below = [
            r["reaction"]["below_limit_after_stop_s"]
            for r in cs
            if r["reaction"] and r["reaction"]["quasi_static_limit_n"] is not None
        ]
        clamps[rel] = {
            "runs": len(cs),
            "peak_force_median_n": _pct(peaks, 50),
            "peak_force_max_n": max(peaks) if peaks else None,
            "force_0_5s_after_stop_median_n": _pct(after, 50),
            "force_0_5s_after_stop_max_n": max(after) if after else None,
            "under_limit_within_0_5s": sum(b is not None and b <= CLAMP_JUDGE_S for b in below),
            "judged": len(below),
        }
    per_link: dict[int, Any] = {}
    for lk in range(1, 8):
        on = [r for r in main if r["truth"]["link"] == lk]
        per_link[lk] = (
            None
            if not on
            else {
                "runs": len(on),
                "correct_pct": 100.0 * sum(r["identification"]["link"] == lk for r in on) / len(on),
                "named": sorted({r["identification"]["link"] for r in on}),
            }
        )
    return {
        "contacts": n,
        "not_detected": [r["name"] for r in results if not r["detected"]],
        "link_correct_pct": 100.0 * len(ok_link) / max(n, 1),
        "link_correct_pct_by_link": per_link,
        "eq31_alone": eq31,
        "point_error_m": {"median": _pct(pe, 50), "p90": _pct(pe, 90), "n": len(pe)},
        "point_error_links_4_7_m": {
            "median": _pct(pe47, 50),
            "p90": _pct(pe47, 90),
            "n": len(pe47),
        },
        "force_magnitude_error_median_pct": _pct(me, 50),
        "force_direction_error_median_deg": _pct(de, 50),
        "kind_correct_pct": 100.0 * len(kind_ok) / max(n, 1),
        "kind_wrong": [
            (r["name"], r["identification"]["kind"], r["truth"]["kind"])
            for r in main
            if r["identification"]["kind"] != r["truth"]["kind"]
        ],
        "clamps": clamps,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="four links at one posture")
    ap.add_argument(
        "--postures",
        help="only these of POSTURES_DEG, e.g. 1,2 (a held-out part: the others tuned on)",
    )
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--json", help="write every run's result and the summary here")
    ap.add_argument("--out", help="audit directories (default: a temporary one)")
    ap.add_argument("--results", help="append each run's result here (JSON lines)")
    ap.add_argument("--summarize", help="only summarize a --results file")
    ap.add_argument(
        "--reidentify",
        help="a --results file of runs made with --out: identify again on their traces",
    )
    args = ap.parse_args(argv)
    if args.summarize:
        done = [json.loads(x) for x in Path(args.summarize).read_text().splitlines() if x]
        print(json.dumps(summarize(done), indent=1, default=float))
        return 0
    cfg = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")
    if args.reidentify:
        done = [json.loads(x) for x in Path(args.reidentify).read_text().splitlines() if x]
        again = reidentify(done, cfg)
        summary = summarize(again)
        print(json.dumps(summary, indent=1, default=float))
        if args.json:
            Path(args.json).write_text(
                json.dumps({"summary": summary, "runs": again}, default=float)
            )
        return 0
    used = tuple(int(x) for x in args.postures.split(",")) if args.postures else None
    jobs = _mappings(cfg, args.quick, used)
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="ident_"))
    print(f"{len(jobs)} runs (audit under {out})", file=sys.stderr)
    work = [(m, info, str(out / m["name"])) for m, info in jobs]
    results = []

    def keep(res: dict[str, Any]) -> None:
        results.append(res)
        print(f"  {len(results)}/{len(work)} {res['name']}", file=sys.stderr)
        if args.results:
            with open(args.results, "a") as fh:
                fh.write(json.dumps(res, default=float) + "\n")

    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as pool:
            for res in pool.map(run_one, work):
                keep(res)
    else:
        for w in work:
            keep(run_one(w))
    summary = summarize(results)
    print(json.dumps(summary, indent=1, default=float))
    if args.json:
        Path(args.json).write_text(json.dumps({"summary": summary, "runs": results}, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
