# A forearm pressing a hand onto a table (quasi-static clamping): J4 moves the forearm down at
# 0.2 m/s of the contact point (37.8 deg/s at its 0.30 m lever) onto a hand lying on a rigid
# table. The contact point is the forearm's underside 0.30 m from the J4 axis (tube radius
# 0.045 m); it meets the hand at J4 = 74.5 deg (t = 0.60 s), moving 0.186 m/s into it. Hand:
# ISO/TS 15066:2016 Table A.3, hands and fingers: effective spring constant 75 N/mm; damping
# assumed as for the other tissues (damping ratio 0.2 on the hand's 0.6 kg effective mass:
# 2 * 0.2 * sqrt(75000 * 0.6) = 85 N s/m); the table is rigid, so the hand is trapped. The
# hand's quasi-static limit is 140 N (ISO/TS 15066 Table A.2): the config's body regions for
# link 4 include hand_finger. Without a release the drives hold the clamp after their stop.
name: clamp_hand
description: >-
  J4 presses the forearm onto a hand on a table at 0.2 m/s (hand 75 N/mm, rigid table):
  quasi-static clamping; the reaction must release it below the hand's 140 N.
duration_s: 1.6
initial_q_deg: [0.0, 28.6479, 0.0, 60.0, 0.0, 0.0, 0.0]
trajectory:
  - {joint: 4, to_deg: 100.0, velocity_deg_s: 37.8, acceleration_deg_s2: 280.0, start_s: 0.2}
contacts:
  - kind: obstacle
    name: hand
    link: link4
    point_m: [0.045, 0.0, 0.30]
    shape: plane
    position_m: [0.5456, 0.0, 0.6707]
    normal: [0.0, 0.0, 1.0]
    stiffness_n_m: 75000.0
    damping_ns_m: 85.0
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: true
expect:
  detect: true
  link: 4
  max_delay_ms: 50.0
