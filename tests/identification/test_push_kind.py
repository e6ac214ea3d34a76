"""A person guiding the arm: a joint torque that builds slowly while the drives hold the
posture (a ramp profile on J4, 25 N m/s) trips the collision level, and the daemon names it a
push (the force persists, the arm rests, the point was not driven into it, the rise was slow);
the reaction for a push (shipped: none) is asked, nothing is released."""

from rtdaemon.config import SHIPPED_CONFIG_DIR, load_config
from rtdaemon.tools.simulate import simulate
from sim_bus.scenario import scenario_from_mapping

CFG = load_config(SHIPPED_CONFIG_DIR / "dcra7.yaml")


def test_a_slow_push_on_a_resting_arm_is_a_push(tmp_path):
    sc = scenario_from_mapping(
        {
            "name": "push_j4",
            "description": "a person pushes the forearm: J4 torque ramps to 40 N m over 1.6 s",
            "duration_s": 1.6,
            "initial_q_deg": [0.0, 30.0, 0.0, 70.0, 0.0, 40.0, 0.0],
            "trajectory": [],
            "contacts": [
                {
                    "kind": "ramp",
                    "name": "hand",
                    "joint": 4,
                    "start_s": 0.2,
                    "end_s": 1.8,
                    "amplitude_nm": 40.0,
                }
            ],
            "plant": {"base": "as_built"},
            "obey_stop": True,
            "expect": {"detect": True, "link": 4, "max_delay_ms": 1500.0},
        },
        CFG,
    )
    e = simulate(CFG, sc, audit_parent=tmp_path, report=False)
    assert e["detected_cycle"] is not None
    ident = e["identification"]
    assert ident["kind"] == "push", ident["kind_rule"]
    assert e["truth"]["kind"] == "push"
    assert e["reaction"]["release"] is None  # reaction.release.push: none
