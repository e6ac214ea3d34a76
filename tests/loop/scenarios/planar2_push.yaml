# planar2 (config/planar2.yaml): J1 moving at 60 deg/s when an external 30 Nm step acts on J2
# at 0.6 s (nearly four times its 8 Nm threshold): detected, link 2 named,
# STOP in the crossing cycle (tests/loop/test_loop_n_joints.py).
name: planar2_push
description: planar2, J1 at 60 deg/s, a 30 Nm external step on J2 at 0.6 s; detected on link 2.
duration_s: 1.0
initial_q_deg: [-60.0, 30.0]
trajectory:
  - {joint: 1, to_deg: 20.0, velocity_deg_s: 60.0, acceleration_deg_s2: 300.0, start_s: 0.1}
contacts:
  - {kind: step, name: push, joint: 2, start_s: 0.6, end_s: 0.9, amplitude_nm: 30.0}
obey_stop: true
expect:
  detect: true
  link: 2
  max_delay_ms: 50.0
