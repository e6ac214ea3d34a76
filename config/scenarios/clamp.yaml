# Paper Sec. 6.2 (Fig. 13, 14): J4 moves at 10 deg/s and presses the forearm onto an elastomer
# on a force sensor (fixed block) close to the elbow: quasi-static clamping. The contact point
# is the forearm's underside 0.17 m from the J4 axis (tube radius 0.045 m); it meets the block
# with the forearm horizontal (J4 = 90 deg, t = 1.02 s) at 0.03 m/s (TCP 0.11 m/s). Lever arm
# 0.17 m: our J4 threshold of 8 Nm is reached at 8 / 0.17 = 47 N of clamping force (the paper:
# 48 N at its 15 Nm threshold, whose lever it does not give). Elastomer: assumed 30 N/mm (ISO/TS
# 15066 Table A.3, upper arm and elbow), damping assumed 100 N s/m; rigid support.
name: clamp
description: >-
  J4 at 10 deg/s clamps an elastomer block near the elbow (lever 0.17 m, 8 Nm = 47 N);
  quasi-static detection (paper Sec. 6.2).
duration_s: 1.6
initial_q_deg: [0.0, 0.0, 0.0, 82.0, 0.0, 0.0, 0.0]
trajectory:
  - {joint: 4, to_deg: 105.0, velocity_deg_s: 10.0, acceleration_deg_s2: 280.0, start_s: 0.2}
contacts:
  - kind: obstacle
    name: elastomer
    link: link4
    point_m: [0.045, 0.0, 0.17]
    shape: plane
    position_m: [0.17, 0.0, 0.805]
    normal: [0.0, 0.0, 1.0]
    stiffness_n_m: 30000.0
    damping_ns_m: 100.0
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: true
expect:
  detect: true
  link: 4
  max_delay_ms: 250.0
