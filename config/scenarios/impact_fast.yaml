# Paper Sec. 6.1, first test (Fig. 10a, 11): J1 rotates at 75 deg/s and the end effector hits a
# relaxed, unclamped human forearm at a TCP speed of 0.9 m/s; the daemon must stop the arm.
# Posture: the arm outstretched (J4 = 0) at J2 = 34.95 deg, so the TCP is 0.688 m from the J1
# axis (0.9 m/s / 75 deg/s) and lies on the J3, J5 and J7 axes; the forearm faces the flange's
# path at J1 = 10 deg (cruise). The force is then tangential, parallel to the J2, J4 and J6
# axes: only J1 feels it, as in the paper. This is the J1 move of free_motion.yaml.
# Forearm: ISO/TS 15066 Table A.3 lower-arm effective mass 2 kg; stiffness 15 N/mm, softer
# than the Table's 40 N/mm so the peak stays below the paper's measured 120 N (40 N/mm gives
# ~174 N); soft mount of a relaxed arm (all in sim_bus/contact.py).
name: impact_fast
description: >-
  J1 at 75 deg/s, end effector hits a relaxed human forearm at TCP 0.9 m/s; only J1 responds
  (paper Sec. 6.1, Fig. 11).
duration_s: 1.5
initial_q_deg: [-30.0, 34.95, 0.0, 0.0, 0.0, 0.0, 0.0]
trajectory:
  - {joint: 1, to_deg: 40.0, velocity_deg_s: 75.0, acceleration_deg_s2: 280.0, start_s: 0.2}
contacts:
  - kind: obstacle
    name: forearm
    link: flange
    point_m: [0.0, 0.0, 0.0]
    shape: plane
    position_m: [0.67783, 0.11952, 1.28298]   # the TCP's path at J1 = 10 deg
    normal: [0.17365, -0.98481, 0.0]           # against the tangential motion
    stiffness_n_m: 15000.0
    damping_ns_m: 69.0                         # damping ratio 0.2 on the 2 kg body
    body_mass_kg: 2.0
    mount_stiffness_n_m: 200.0
    mount_damping_ns_m: 30.0
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: true
expect:
  detect: true
  link: 1
  max_delay_ms: 60.0
