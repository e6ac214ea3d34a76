# Paper Sec. 6.1, Fig. 8/9: the dynamic-impact trajectory in free space, which the paper ran
# first to set its thresholds: J2 and J4 stretch the arm out from a bent posture (40 / 80 deg/s,
# t = 0.2-1.9 s), then J1 rotates at 75 deg/s (t = 1.95-3.15 s). Accelerations 280 deg/s^2
# (the paper's Sec. 5 value; Sec. 6.1 gives none). No contact: at 15/15/8 Nm on J1/J2/J4 and
# 10 % of peak torque elsewhere no alarm may be raised.
name: free_motion
description: >-
  The Sec. 6.1 J1/J2/J4 trajectory (75/40/80 deg/s) without contact: no alarm allowed.
duration_s: 3.3
initial_q_deg: [-30.0, -20.0, 0.0, 110.0, 0.0, 0.0, 0.0]
trajectory:
  - {joint: 2, to_deg: 34.95, velocity_deg_s: 40.0, acceleration_deg_s2: 280.0, start_s: 0.2}
  - {joint: 4, to_deg: 0.0, velocity_deg_s: 80.0, acceleration_deg_s2: 280.0, start_s: 0.2}
  - {joint: 1, to_deg: 40.0, velocity_deg_s: 75.0, acceleration_deg_s2: 280.0, start_s: 1.95}
contacts: []
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: true
expect:
  detect: false
  link: null
