"""The identification's parts on their own: body-region limits, the kind's rules, the contact
estimate on the daemon's model, the config's checks and the simulated drives' release."""

import dataclasses
import math

import numpy as np
import pinocchio as pin
import pytest
import yaml

from rtdaemon.config import SHIPPED_CONFIG_DIR, ConfigError, config_from_mapping, load_config
from rtdaemon.core.body_regions import BODY_REGIONS, assess, limits_for
from rtdaemon.core.contact_kind import KindFeatures, KindRules, classify, features
from rtdaemon.core.contact_wrench import SURFACE_STEP_M, ContactEstimator, link_surfaces
from rtdaemon.core.dynamics import model_from_config
from sim_bus.controller import ControlMode, PidGravityController

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")


# ---------------------------------------------------------------- body regions


def test_iso_ts_15066_limits_and_the_most_restrictive_region():
    assert BODY_REGIONS["hand_finger"].quasi_static_n == 140.0
    assert BODY_REGIONS["hand_finger"].transient_n == 280.0
    # no transient allowance for the face: its transient limit is the quasi-static one
    assert BODY_REGIONS["face"].transient_n == BODY_REGIONS["face"].quasi_static_n == 65.0
    assert limits_for(["chest", "hand_finger", "lower_arm_wrist"], "clamp").quasi_static_n == 140
    assert limits_for(["lower_arm_wrist", "upper_arm_elbow"], "impact").name == "upper_arm_elbow"
    assert limits_for([], "clamp") is None


def test_assessment_uses_the_limit_of_the_kind():
    a = assess(["hand_finger"], "impact", 200.0)
    assert a is not None and a.limit_n == 280.0 and not a.exceeded
    b = assess(["hand_finger"], "clamp", 200.0)
    assert b is not None and b.limit_n == 140.0 and b.exceeded
    assert b.as_fields()["ratio"] == pytest.approx(200 / 140, rel=1e-3)


# ---------------------------------------------------------------- the kind


def _profile(kind: str):
    t = np.arange(0.0, 0.25, 0.001)
    trip = 100
    if kind == "impact":  # a fast peak that decays within 40 ms
        f = np.where(t < 0.1, 0.0, 150.0 * np.exp(-((t - 0.1) / 0.02)))
        f[:trip] = np.linspace(0, 150, trip) * (np.arange(trip) > 95)
    elif kind == "clamp":  # fast rise, stays
        f = np.clip((t - 0.095) * 30000.0, 0.0, 250.0)
    else:  # a push: 300 N/s, stays
        f = np.clip(t * 300.0, 0.0, 60.0)
    return t, f, trip


@pytest.mark.parametrize(
    "kind, along",
    [("impact", -0.2), ("clamp", -0.2), ("push", 0.0)],
)
def test_each_kind_from_its_profile(kind, along):
    t, f, trip = _profile(kind)
    feat = features(t, f, trip, np.zeros(7), along)
    verdict = classify(feat, KindRules())
    assert verdict.kind == kind, verdict.rule
    assert verdict.as_fields()["features"]["peak_force_n"] == pytest.approx(f.max(), rel=1e-6)


def test_a_persisting_force_with_the_arm_still_moving_reads_as_a_clamp():
    feat = KindFeatures(100.0, 90.0, 0.9, 50.0, 0.2, 0.5, 0.0)
    assert classify(feat, KindRules()).kind == "clamp"


def test_a_force_gone_while_the_arm_still_bounces_reads_as_a_clamp():
    # a rigid support hit at speed: the arm rebounds and is off it when the kind is due (the
    # force 1 % of its peak) but not at rest; it comes back onto the support, so the safe
    # reading is a clamp (a release follows), not an impact (nothing follows)
    bouncing = KindFeatures(900.0, 9.0, 0.01, 30000.0, 0.08, 0.3, -0.8)
    verdict = classify(bouncing, KindRules())
    assert verdict.kind == "clamp" and "rebound" in verdict.rule
    # the same decay with the arm at rest is the body's recoil: an impact
    recoiled = dataclasses.replace(bouncing, arm_speed_end_rad_s=0.01)
    assert classify(recoiled, KindRules()).kind == "impact"


# ---------------------------------------------------------------- the contact estimate


@pytest.fixture(scope="module")
def estimator():
    model = model_from_config(CFG)
    return ContactEstimator.from_model(
        CFG.urdf_path, model, np.asarray(CFG.detection.thresholds_nm, dtype=float)
    )


def _normal_force(estimator, link, point_local, normal_local, q, force_n=80.0):
    """tau = J_p^T F for the link's surface point nearest ``point_local`` (its joint frame)
    whose outward normal is nearest ``normal_local``, F = force_n along the inward normal."""
    surf = estimator.surfaces[link]
    score = np.linalg.norm(surf.fine_points - point_local, axis=1) - 0.01 * (
        surf.fine_normals @ np.asarray(normal_local, dtype=float)
    )
    i = int(np.argmin(score))
    estimator._kinematics(q)
    pts, jp = estimator.point_jacobians(q, link, surf.fine_points[i : i + 1])
    normal = np.asarray(estimator.data.oMi[link].rotation) @ surf.fine_normals[i]
    return pts[0], jp[0] @ (-force_n * normal)


Q_GENERAL = np.array([0.3, 0.5, 0.2, 1.2, 0.3, 0.4, 0.1])


def test_the_shipped_urdf_gives_every_link_its_collision_shapes(estimator):
    assert {k: s.source for k, s in estimator.surfaces.items()} == {
        k: "collision geometry" for k in range(1, 8)
    }
    # the forearm tube (config/dcra7.urdf: r 0.045 m about link 4's axis, z 0.06..0.44)
    side = estimator.surfaces[4].fine_points
    radial = np.linalg.norm(side[:, :2], axis=1)
    assert radial.max() == pytest.approx(0.045, abs=1e-9)
    assert side[:, 2].min() == pytest.approx(0.06) and side[:, 2].max() == pytest.approx(0.44)


def test_a_force_along_the_tool_axis_is_named_the_flange(estimator):
    # every wrist axis passes through the wrist centre: a force on the flange face along the
    # tool axis loads none of joints 5..7, exactly as a contact at the forearm's end would; the
    # forearm's points explain the torques only with forces off their normals (a higher cost):
    # the flange is named (the earliest link that explains them was, before: link 4)
    point, tau = _normal_force(estimator, 7, [0.0, 0.0, 0.15], [0.0, 0.0, 1.0], Q_GENERAL)
    assert np.abs(tau[4:]).max() < 1e-9
    est = estimator.estimate(Q_GENERAL, tau)
    assert est.link == 7
    assert np.linalg.norm(np.array(est.point_m) - point) < 0.03 + SURFACE_STEP_M
    assert "link(s) 4, 5, 6 explain the torques as well" in est.note


def test_a_radial_force_on_a_roll_link_is_named_its_own_link(estimator):
    # link 7's flange is a cylinder about J7's axis: a force normal to its side passes through
    # that axis and J7 sees nothing; link 6 (the J7 drive next to it) explains the same torques
    # too, at a higher cost: the flange is named, at the point (the earliest link that explains
    # them was, before: link 6, a few cm away)
    point, tau = _normal_force(estimator, 7, [0.04, 0.0, 0.13], [1.0, 0.0, 0.0], Q_GENERAL)
    assert abs(tau[6]) < 1e-9
    est = estimator.estimate(Q_GENERAL, tau)
    assert est.link == 7
    assert np.linalg.norm(np.array(est.point_m) - point) < 0.03 + SURFACE_STEP_M
    assert "link(s) 6 explain the torques as well" in est.note


def test_a_contact_near_the_base_is_not_named_a_later_link(estimator):
    # a later link's points reproduce link 2's two torques too, with a longer lever and so a
    # smaller force; the force prior alone named link 3 (before the earliest-link rule)
    point, tau = _normal_force(
        estimator, 2, [0.05, 0.0, 0.1], [1.0, 0.0, 0.0], Q_GENERAL, force_n=300.0
    )
    est = estimator.estimate(Q_GENERAL, tau)
    assert est.link == 2
    assert not est.force_identifiable
    assert "explain the torques as well" in est.note


@pytest.mark.parametrize(
    "link, point, normal",
    [
        (4, [0.045, 0.0, 0.3], [1.0, 0.0, 0.0]),
        (4, [0.0, -0.045, 0.2], [0.0, -1.0, 0.0]),
        (5, [0.05, 0.03, 0.0], [1.0, 0.0, 0.0]),
        (6, [0.045, 0.0, 0.08], [1.0, 0.0, 0.0]),
    ],
)
def test_a_normal_force_on_a_general_posture_is_recovered(estimator, link, point, normal):
    # noise-free: tau = J_p^T F of a point on the link's collision surface and a force along
    # its inward normal, at a posture without aligned axes
    p, tau = _normal_force(estimator, link, point, normal, Q_GENERAL)
    est = estimator.estimate(Q_GENERAL, tau)
    assert est.link == link
    # the 3 cm, plus one candidate spacing (the surface is sampled every 1 cm)
    assert np.linalg.norm(np.array(est.point_m) - p) < 0.03 + SURFACE_STEP_M
    assert abs(est.magnitude_n - 80.0) / 80.0 < 0.15
    assert est.magnitude_range_n[0] <= est.magnitude_n <= est.magnitude_range_n[1]


def test_the_friction_cone_names_the_link_whose_surface_the_force_is_normal_to(estimator):
    # a normal force on the flange's side (the benchmark's first posture) whose torques the J7
    # drive housing (link 6) explains at a lower cost, but only with a force far off its
    # surface's normal: within the cone (mu 0.3, 17 deg) only the flange explains them
    q = np.radians([0.0, 30.0, 0.0, 70.0, 0.0, 40.0, 0.0])
    point, tau = _normal_force(estimator, 7, [-0.0227, -0.0329, 0.15], [-0.568, -0.823, 0.0], q)
    cone = ContactEstimator(
        estimator.model, estimator.surfaces, estimator.weights, friction_coefficient=0.3
    )
    est = cone.estimate(q, tau)
    assert est.link == 7
    assert np.linalg.norm(np.array(est.point_m) - point) < 0.03
    assert abs(est.magnitude_n - 80.0) / 80.0 < 0.05
    # the half-space alone (no cone) names link 6, with the force 14 % high
    assert estimator.friction_coefficient is None
    half = estimator.estimate(q, tau)
    assert half.link == 6 and half.magnitude_n > 1.1 * 80.0


def test_without_a_force_in_any_cone_the_half_space_decides(estimator):
    # a force 60 deg off link 4's normal (outside any cone of mu <= 1.7): no candidate passes
    # the cone, and the estimate is the half-space's, not "nothing explains it"
    surf = estimator.surfaces[4]
    i = int(np.argmin(np.linalg.norm(surf.fine_points - [0.045, 0.0, 0.3], axis=1)))
    estimator._kinematics(Q_GENERAL)
    _, jp = estimator.point_jacobians(Q_GENERAL, 4, surf.fine_points[i : i + 1])
    rot = np.asarray(estimator.data.oMi[4].rotation)
    normal, along = rot @ surf.fine_normals[i], rot[:, 2]
    force = 80.0 * (-0.5 * normal + np.sqrt(3) / 2 * along)
    tau = jp[0] @ force
    cone = ContactEstimator(
        estimator.model, estimator.surfaces, estimator.weights, friction_coefficient=0.3
    )
    est, half = cone.estimate(Q_GENERAL, tau), estimator.estimate(Q_GENERAL, tau)
    assert math.isfinite(est.magnitude_n)
    assert est.link == half.link and est.point_m == half.point_m


def test_every_primitive_and_a_mesh_become_candidate_surfaces(tmp_path):
    # a box and a sphere on link 1, a scaled mesh (a tetrahedron, OBJ) on link 2: points on
    # each shape's surface with outward normals; the mesh's triangles sampled, its scale
    # applied once (Pinocchio's loader applies it: not again here)
    (tmp_path / "tet.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    text = (SHIPPED_CONFIG_DIR / "planar2.urdf").read_text()
    text = text.replace(
        '<link name="link1">\n',
        '<link name="link1">\n<collision><origin xyz="0.2 0 0" rpy="0 0 0"/>'
        '<geometry><box size="0.4 0.06 0.04"/></geometry></collision>'
        '<collision><origin xyz="0.4 0 0" rpy="0 0 0"/>'
        '<geometry><sphere radius="0.05"/></geometry></collision>\n',
    ).replace(
        '<link name="link2">\n',
        '<link name="link2">\n<collision><origin xyz="0.4 0 0" rpy="0 0 0"/>'
        '<geometry><mesh filename="tet.obj" scale="2 2 2"/></geometry></collision>\n',
    )
    urdf = tmp_path / "shapes.urdf"
    urdf.write_text(text)
    model = pin.buildModelFromUrdf(str(urdf))
    surfaces = link_surfaces(urdf, model)
    assert surfaces[1].source == surfaces[2].source == "collision geometry"
    p1, n1 = surfaces[1].fine_points, surfaces[1].fine_normals
    in_box = np.all(np.abs(p1 - [0.2, 0, 0]) <= [0.2 + 1e-9, 0.03 + 1e-9, 0.02 + 1e-9], axis=1)
    on_sphere = np.abs(np.linalg.norm(p1 - [0.4, 0, 0], axis=1) - 0.05) < 1e-9
    assert np.all(in_box | on_sphere) and in_box.any() and on_sphere.any()
    p2, n2 = surfaces[2].fine_points - [0.4, 0, 0], surfaces[2].fine_normals
    assert p2.max() == pytest.approx(0.2) and p2.min() == pytest.approx(0.0)
    assert len(p2) > 100  # the faces, not the 4 vertices
    slanted = np.abs(p2.sum(axis=1) - 0.2) < 1e-9  # the face x + y + z = 0.2
    assert np.allclose(n2[slanted], np.full(3, 3**-0.5))
    assert np.allclose(np.linalg.norm(n1, axis=1), 1.0)


def _ramp_identification(estimator, lag_s):
    """A clamp force rising 20 kN/s on link 4 for 30 ms, seen through a residual that trails
    it by MESO's 2 / w (10 ms at 200 rad/s, the shipped bandwidth), identified 10 ms after the
    trip; the true force at the estimate's sample and the estimate."""
    from rtdaemon.core.isolation import ContactIdentifier, residual_lag_s

    thr = np.asarray(CFG.detection.thresholds_nm, dtype=float)
    lag = residual_lag_s("MESO", (200.0,), (45.0,), 7)
    assert np.allclose(lag, 0.01)
    ident = ContactIdentifier(
        estimator,
        thr,
        period_s=0.001,
        window_s=0.01,
        kind_window_s=0.06,
        kind_window_max_s=0.3,
        isolation_fraction=0.5,
        rules=KindRules(),
        regions_by_link={},
        residual_lag_s=lag if lag_s else None,
    )
    p, unit = _normal_force(estimator, 4, [0.045, 0.0, 0.3], [1.0, 0.0, 0.0], Q_GENERAL, 1.0)
    rate_n_s, onset_s = 20000.0, 0.05

    def force(t):
        return max(0.0, t - onset_s) * rate_n_s

    for c in range(90):
        t = c * 0.001
        ident.record(t, Q_GENERAL, np.zeros(7), unit * force(t - 0.01))
        if c == 70:
            ident.trip()
        if ident.tripped and ident.step() == 1:
            fields = ident.identify()
            # what the estimator makes of the true torque at the sample (its own point choice
            # along the forearm's one-parameter family, 8 % low here, is not the lag's)
            true = estimator.estimate(Q_GENERAL, unit * force(fields["at_s"]))
            return true.magnitude_n, fields["force_magnitude_n"]
    raise AssertionError("no identification")


def test_the_estimate_leads_the_residual_by_the_observers_lag(estimator):
    truth, with_lead = _ramp_identification(estimator, lag_s=True)
    assert abs(with_lead - truth) / truth < 0.01
    # without the lead: the force of 10 ms before, 200 N low of 600 N
    truth, raw = _ramp_identification(estimator, lag_s=False)
    assert raw < 0.75 * truth


def test_a_contact_before_the_third_joint_is_said_not_identifiable(estimator):
    q = np.array([0.3, 0.5, 0.2, 1.2, 0.3, 0.4, 0.1])
    surf = estimator.surfaces[2]
    estimator._kinematics(q)
    _, jp = estimator.point_jacobians(q, 2, surf.fine_points[:1])
    normal = np.asarray(estimator.data.oMi[2].rotation) @ surf.fine_normals[0]
    est = estimator.estimate(q, jp[0] @ (-60.0 * normal), links=[2])
    assert not est.force_identifiable
    assert "not identifiable" in est.note


# ---------------------------------------------------------------- the config


def _mapping():
    return yaml.safe_load((SHIPPED_CONFIG_DIR / "dcra7.yaml").read_text())


@pytest.mark.parametrize(
    "edit, key",
    [
        (
            lambda d: d["identification"]["body_regions"].append({"link": 9, "regions": ["face"]}),
            "identification.body_regions[7].link",
        ),
        (
            lambda d: d["identification"]["body_regions"][0].update(regions=["elbow"]),
            "identification.body_regions[0].regions[0]",
        ),
        (
            lambda d: d["identification"]["body_regions"].append({"link": 1, "regions": ["face"]}),
            "identification.body_regions[7].link",
        ),
        (lambda d: d["reaction"]["release"].update(clamp="drop"), "reaction.release.clamp"),
        (lambda d: d["reaction"].update(category=3), "reaction.category"),
        (
            lambda d: d["identification"].update(friction_coefficient=0.0),
            "identification.friction_coefficient",
        ),
        (
            lambda d: d["identification"].update(friction_coefficient="rubber"),
            "identification.friction_coefficient",
        ),
    ],
)
def test_bad_identification_or_reaction_names_the_key(edit, key):
    data = _mapping()
    edit(data)
    with pytest.raises(ConfigError) as err:
        config_from_mapping(data, source_path=str(SHIPPED_CONFIG_DIR / "dcra7.yaml"))
    assert err.value.key == key


def test_the_safe_default_releases_a_clamp_and_holds_after_an_impact():
    data = _mapping()
    del data["reaction"], data["identification"]
    cfg = config_from_mapping(data, source_path=str(SHIPPED_CONFIG_DIR / "dcra7.yaml"))
    assert cfg.reaction.release.clamp == "back_off"
    assert cfg.reaction.release.impact == "none"
    assert cfg.reaction.category == 1
    assert cfg.identification.body_regions == ()
    assert cfg.identification.friction_coefficient == 0.3


# ---------------------------------------------------------------- the drives' release


def _held(ctrl: PidGravityController, q: np.ndarray, cycles: int = 5) -> None:
    for _ in range(cycles):
        ctrl.update(q, np.zeros(7), q, np.zeros(7), 0.001)


def test_back_off_moves_the_held_reference_by_the_offset_then_holds():
    ctrl = PidGravityController.from_config(CFG)
    q = np.array([0.0, 0.5, 0.0, 1.3, 0.0, 0.0, 0.0])
    _held(ctrl, q)
    ctrl.brake(1)
    _held(ctrl, q)
    assert ctrl.mode is ControlMode.HOLDING
    dq = np.array([0.0, -0.02, 0.0, -0.05, 0.0, 0.0, 0.0])
    ctrl.release("back_off", dq, 0.1)
    ctrl.release("float")  # the first request wins
    _held(ctrl, q, 1)
    assert ctrl.mode is ControlMode.RELEASING
    _held(ctrl, q, 120)
    assert ctrl.mode is ControlMode.HOLDING
    q_ref, _ = ctrl.reference
    g = pin.computeGeneralizedGravity(ctrl.model, ctrl.data, q_ref)
    assert np.allclose(q_ref, q - g / ctrl.K + dq, atol=1e-9) or np.allclose(
        q_ref - (q - g / ctrl.K), dq, atol=1e-3
    )


def test_float_is_gravity_only_with_a_little_damping():
    ctrl = PidGravityController.from_config(CFG)
    q = np.array([0.0, 0.5, 0.0, 1.3, 0.0, 0.0, 0.0])
    _held(ctrl, q)
    ctrl.brake(0)
    ctrl.release("float")
    _held(ctrl, q, 2)
    assert ctrl.mode is ControlMode.FLOATING
    tau = ctrl.update(q, np.zeros(7), q + 0.1, np.zeros(7), 0.001).copy()
    g = pin.computeGeneralizedGravity(ctrl.model, ctrl.data, q + 0.1)
    assert np.allclose(tau, np.clip(g, -ctrl.peak_torque_nm, ctrl.peak_torque_nm))
    assert not math.isnan(float(tau.sum()))


def test_a_release_is_refused_without_what_it_needs():
    ctrl = PidGravityController.from_config(CFG)
    with pytest.raises(ValueError):
        ctrl.release("back_off")
    with pytest.raises(ValueError):
        ctrl.release("sideways")
    assert dataclasses.is_dataclass(CFG.reaction)
