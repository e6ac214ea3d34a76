"""The simulator tests' shared scenario (imported by name: tests/sim_bus/conftest.py puts this
folder on the path, as tests/faults does for its rig)."""

#: J1 cruising at 75 deg/s from t = 0.05 s on, no contact: the daemon stays ARMED, no STOP.
MOVING = {
    "name": "moving",
    "description": "J1 turns",
    "duration_s": 1.0,
    "initial_q_deg": [-30, 35, 0, 0, 0, 0, 0],
    "trajectory": [
        {"joint": 1, "to_deg": 60, "velocity_deg_s": 75, "acceleration_deg_s2": 560, "start_s": 0.0}
    ],
    "obey_stop": True,
    "expect": {"detect": False},
}
