# planar2 (config/planar2.yaml) in free motion: both joints at 60 deg/s at once, a 300 deg/s^2
# start and stop; the daemon must raise no alarm (tests/loop/test_loop_n_joints.py).
name: planar2_free
description: planar2, both joints 60 deg/s at once; no alarm expected.
duration_s: 1.0
initial_q_deg: [-60.0, 30.0]
trajectory:
  - {joint: 1, to_deg: 20.0, velocity_deg_s: 60.0, acceleration_deg_s2: 300.0, start_s: 0.1}
  - {joint: 2, to_deg: 60.0, velocity_deg_s: 60.0, acceleration_deg_s2: 300.0, start_s: 0.1}
obey_stop: true
expect:
  detect: false
  link: null
  max_delay_ms: null
