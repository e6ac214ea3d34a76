"""sim_bus.generated: the scenarios generated for a robot fit it.

On dcra7 (7 joints, its URDF's collision cylinders; without them, axis and equivalent-radius
points) and planar2 (2 joints), in-process: the free motion stays inside every limit and the
drives' effort; each contact's obstacle sits on the link it names, is hit by the plant (the
simulated arm alone, no daemon) before the scenario ends, and loads the joints so that the
true link eq. 31 names is the one expected; the YAML a user gets loads back to the same
scenario.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.metadata
import math
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.core.dynamics import model_from_config
from sim_bus import generated
from sim_bus.contact import ObstacleSpec
from sim_bus.node import SimNode
from sim_bus.scenario import ScenarioReference, scenario_from_mapping
from sim_bus.trajectory import TrapezoidProfile

ROBOTS = ("dcra7", "planar2")


@functools.cache
def _generated(name):
    cfg = load_config(SHIPPED_CONFIG_DIR / f"{name}.yaml")
    return cfg, generated.generate(cfg)


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request):
    return _generated(request.param)


def _by_name(gens):
    return {g.scenario.name: g for g in gens}


def test_one_free_motion_and_one_contact_per_link(robot):
    cfg, gens = robot
    names = [g.scenario.name for g in gens]
    assert names == ["free_motion_all"] + [f"contact_link{k}" for k in range(1, cfg.n_joints + 1)]
    for g in gens:
        assert 0.5 <= g.scenario.duration_s <= 2.0, (g.scenario.name, g.scenario.duration_s)


def test_deterministic_for_a_seed(robot):
    cfg, gens = robot
    again = generated.generate(cfg)
    assert [g.mapping for g in again] == [g.mapping for g in gens]


def _sample_reference(sc, dt_s=0.002):
    ref = ScenarioReference(sc)
    ts = np.arange(0.0, sc.duration_s + dt_s, dt_s)
    q = np.array([ref.sample(float(t))[0] for t in ts])
    qd = np.array([ref.sample(float(t))[1] for t in ts])
    return ts, q, qd


def test_free_motion_moves_every_joint_within_its_limits(robot):
    cfg, gens = robot
    sc = _by_name(gens)["free_motion_all"].scenario
    assert sc.contacts == () and sc.expect.detect is False
    assert sorted(mv.joint for mv in sc.trajectory) == list(range(1, cfg.n_joints + 1))
    lo, hi = cfg.joint_array("position_min_rad"), cfg.joint_array("position_max_rad")
    span = np.minimum(hi - lo, 2 * math.pi)
    _, q, qd = _sample_reference(sc)
    # away from the limits: a quarter of the range (the start is the middle, the move a quarter)
    assert np.all(q >= lo + 0.24 * span) and np.all(q <= hi - 0.24 * span)
    assert np.all(np.ptp(q, axis=0) > 0.1 * span)  # every joint really moves
    assert np.all(
        np.abs(qd) <= generated.VELOCITY_FRACTION * cfg.joint_array("max_velocity_rad_s") + 1e-9
    )


def test_free_motion_within_the_drives_effort(robot):
    cfg, gens = robot
    sc = _by_name(gens)["free_motion_all"].scenario
    model = model_from_config(cfg)
    data = model.createData()
    profs = [
        (
            mv.joint - 1,
            TrapezoidProfile(
                [sc.initial_q_rad[mv.joint - 1]],
                [math.radians(mv.to_deg)],
                math.radians(mv.velocity_deg_s),
                math.radians(mv.acceleration_deg_s2),
                t_start_s=mv.start_s,
            ),
        )
        for mv in sc.trajectory
    ]
    limit = generated.EFFORT_FRACTION * np.minimum(
        cfg.joint_array("peak_torque_nm"), cfg.joint_array("torque_sensor_range_nm")
    )
    b = cfg.joint_array("motor_inertia_kgm2")
    worst = 0.0
    for t in np.arange(0.0, sc.duration_s, 0.001):
        q, qd, qdd = sc.initial_q_rad.copy(), np.zeros(cfg.n_joints), np.zeros(cfg.n_joints)
        for j, p in profs:
            pq, pqd = p.sample(float(t))
            q[j], qd[j], qdd[j] = pq[0], pqd[0], p.acceleration(float(t))[0]
        tau = np.asarray(pin.rnea(model, data, q, qd, qdd)) + b * qdd
        worst = max(worst, float(np.max(np.abs(tau) / limit)))
    assert worst <= 1.0 + 1e-6, worst


def test_each_contact_is_on_its_link_hit_while_its_joint_moves(robot):
    cfg, gens = robot
    model = model_from_config(cfg)
    for k in range(1, cfg.n_joints + 1):
        g = _by_name(gens)[f"contact_link{k}"]
        sc = g.scenario
        (ob,) = sc.contacts
        assert isinstance(ob, ObstacleSpec) and ob.body_mass_kg is None
        # the frame the point is fixed in is link k's body: it moves with joint k
        assert model.frames[model.getFrameId(ob.link)].parentJoint == k
        assert [mv.joint for mv in sc.trajectory] == [k]
        assert sc.expect.detect and sc.expect.link == g.plan["named"]
        assert sc.expect.max_delay_ms is not None


def test_the_expected_link_is_the_moving_joint_on_these_arms(robot):
    # dcra7 and planar2 admit, for every link, a posture and point where joint k crosses
    # first (margin >= isolation fraction): eq. 31 then names link k
    cfg, gens = robot
    for k in range(1, cfg.n_joints + 1):
        g = _by_name(gens)[f"contact_link{k}"]
        assert g.plan["margin"] >= cfg.detection.isolation_fraction, g.plan
        assert g.plan["clear"], g.plan  # no ratio near the isolation fraction
        assert g.scenario.expect.link == k


@pytest.fixture(scope="module")
def plant_runs(robot):
    """Every contact scenario on the plant alone (no daemon, no STOP), to its end."""
    cfg, gens = robot
    out = {}
    for g in gens[1:]:
        node = SimNode(cfg, g.scenario, None)
        node.run_cycles(int(round(g.scenario.duration_s / cfg.cycle.period_s)))
        out[g.scenario.name] = (g, node.truth_summary())
    return cfg, out


def test_the_plant_hits_each_obstacle_in_time_on_the_expected_link(plant_runs):
    cfg, runs = plant_runs
    for name, (g, s) in runs.items():
        sc = g.scenario
        onset = s["contact_onset_s"]
        assert onset is not None, name
        # hit near the planned time (the servo lags its reference by a few ms), with the
        # whole detection bound left before the end
        assert abs(onset - g.plan["t_hit_s"]) < 0.05, (name, onset, g.plan["t_hit_s"])
        assert onset + sc.expect.max_delay_ms / 1e3 <= sc.duration_s, name
        # the truth's own eq. 31: the highest joint whose true tau_ext exceeds the isolation
        # fraction of its threshold in the first episode
        assert s["truth_link"] == sc.expect.link, (name, s["episodes"][0])


def test_the_yaml_loads_back_to_the_same_scenario(robot, tmp_path):
    cfg, gens = robot
    for g in gens:
        text = generated.scenario_yaml(g)
        back = scenario_from_mapping(yaml.safe_load(text), cfg, source_path="x.yaml")
        assert dataclasses.replace(back, source_path="") == dataclasses.replace(
            g.scenario, source_path=""
        )
    paths = generated.write_scenarios(cfg, tmp_path)
    assert sorted(p.stem for p in paths) == sorted(g.scenario.name for g in gens)


def test_a_posture_gravity_cannot_hold_is_refused(robot):
    cfg, _ = robot
    weak = dataclasses.replace(
        cfg, joints=tuple(dataclasses.replace(j, peak_torque_nm=0.01) for j in cfg.joints)
    )
    with pytest.raises(generated.GenerationError, match="gravity alone"):
        generated.generate(weak)


def test_a_roll_link_without_geometry_is_touched_on_its_equivalent_radius(tmp_path):
    # dcra7's link1 turns about its own segment (j1 -> j2 along z): no axis point has a lever
    # about j1, so without collision shapes (the shipped URDF's removed) the point is on the
    # solid cylinder of the link's mass and axial inertia
    import re
    import shutil

    text = (SHIPPED_CONFIG_DIR / "dcra7.urdf").read_text()
    (tmp_path / "dcra7.urdf").write_text(
        re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
    )
    for name in ("dcra7.yaml", "dcra7.dbc"):
        shutil.copy(SHIPPED_CONFIG_DIR / name, tmp_path / name)
    cfg = load_config(tmp_path / "dcra7.yaml")
    g = _by_name(generated.generate(cfg))["contact_link1"]
    assert g.plan["point_source"].startswith("surface at its equivalent radius")
    model = model_from_config(cfg)
    inertia = model.inertias[1]
    radius = math.sqrt(2.0 * float(inertia.inertia[2, 2]) / float(inertia.mass))
    (ob,) = g.scenario.contacts
    assert math.hypot(ob.point_m[0], ob.point_m[1]) == pytest.approx(radius, abs=1e-4)


def test_with_collision_meshes_the_point_is_a_vertex_of_the_links_mesh(tmp_path):
    from rtdaemon.tools.cli import main

    files = importlib.metadata.files("example-robot-data") or []
    urdf = next(f for f in files if str(f).endswith("ur_description/urdf/ur5_robot.urdf"))
    path = tmp_path / "ur5.yaml"
    assert main(["config", "from-urdf", str(urdf.locate()), "--out", str(path)]) == 0
    cfg = load_config(path)
    model = model_from_config(cfg)
    full = pin.buildModelFromUrdf(str(urdf.locate()))
    geom = pin.buildGeomFromUrdf(
        full,
        str(urdf.locate()),
        pin.GeometryType.COLLISION,
        package_dirs=[str(p) for p in Path(str(urdf.locate())).parents],
    )
    for g in generated.generate(cfg)[1:]:
        k = g.plan["link"]
        assert g.plan["point_source"] == "collision geometry", g.plan
        (ob,) = g.scenario.contacts
        frame = model.frames[model.getFrameId(ob.link)]
        p_joint = frame.placement.act(np.asarray(ob.point_m))
        verts = np.vstack(
            [
                np.asarray(o.geometry.vertices()) @ np.asarray(o.placement.rotation).T
                + np.asarray(o.placement.translation)
                for o in geom.geometryObjects
                if full.names[o.parentJoint] == model.names[k] and hasattr(o.geometry, "vertices")
            ]
        )
        assert np.min(np.linalg.norm(verts - p_joint, axis=1)) < 1e-4, (k, ob.point_m)


def test_a_posture_the_servo_cannot_hold_still_is_refused():
    # planar2 with J1's motor-side D gain far above what a 1 kHz loop on its 3.7 kg m^2 rotor
    # takes (Kd T / B = 2.7): the arm at rest oscillates, growing; no scenario starts there
    cfg = load_config(SHIPPED_CONFIG_DIR / "planar2.yaml")
    bad = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, kd_nms_rad=(10000.0, cfg.sim.kd_nms_rad[1]))
    )
    with pytest.raises(generated.GenerationError, match="does not hold the posture"):
        generated.generate(bad)


def test_a_scaled_mesh_is_scaled_once(tmp_path):
    """Pinocchio's URDF loader applies a mesh's ``scale`` to its vertices; the generated
    contacts took ``meshScale`` on top, so a tetrahedron of 0.1 m at scale 2 reached 0.4 m
    instead of 0.2 m: contact points off the link's surface."""
    from types import SimpleNamespace

    import pinocchio as pin

    from rtdaemon.config import SHIPPED_CONFIG_DIR
    from sim_bus.generated import _collision_points

    (tmp_path / "tet.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    text = (
        (SHIPPED_CONFIG_DIR / "planar2.urdf")
        .read_text()
        .replace(
            '<link name="link2">\n',
            '<link name="link2">\n<collision><origin xyz="0.4 0 0" rpy="0 0 0"/>'
            '<geometry><mesh filename="tet.obj" scale="2 2 2"/></geometry></collision>\n',
        )
    )
    urdf = tmp_path / "mesh.urdf"
    urdf.write_text(text)
    model = pin.buildModelFromUrdf(str(urdf))
    points = _collision_points(SimpleNamespace(urdf_path=str(urdf)), model)
    k = model.getJointId(model.names[2])
    local = points[k] - [0.4, 0.0, 0.0]
    assert abs(local.max() - 0.2) < 1e-6 and abs(local.min()) < 1e-6  # float32 vertices
