# Paper Sec. 6.1, second test (Fig. 10b, 12): J2 and J4 stretch the arm out from a bent
# posture (40 / 80 deg/s) and the end effector hits a relaxed human forearm at a TCP speed of
# 0.5 m/s; J4 and then J2 perceive it. This is the stretch of free_motion.yaml with the wrist
# bent (J6 = -75 deg, assumed) so the flange meets the forearm nearly head-on (its velocity
# 19 deg off the tool axis) and the contact force, along the tool axis, passes through the
# wrist centre: J5-J7 see nothing, J4 (lever 0.48 m) and J2 (0.29 m) do, J1 and J3 do not
# (the force lies in the arm's plane). Impact at t = 0.52 s, J2 = -10 deg, J4 = 96 deg.
# Forearm constants as impact_fast.yaml.
name: impact_outstretched
description: >-
  J2/J4 stretch out at 40/80 deg/s, end effector hits a relaxed human forearm at TCP 0.5 m/s;
  J4 then J2 respond (paper Sec. 6.1, Fig. 12).
duration_s: 1.2
initial_q_deg: [0.0, -20.0, 0.0, 110.0, 0.0, -75.0, 0.0]
trajectory:
  - {joint: 2, to_deg: 35.0, velocity_deg_s: 40.0, acceleration_deg_s2: 280.0, start_s: 0.2}
  - {joint: 4, to_deg: 0.0, velocity_deg_s: 80.0, acceleration_deg_s2: 280.0, start_s: 0.2}
contacts:
  - kind: obstacle
    name: forearm
    link: flange
    point_m: [0.0, 0.0, 0.0]
    shape: plane
    position_m: [0.4306, 0.0, 1.0258]     # the TCP at t = 0.52 s
    normal: [-0.1869, 0.0, -0.9824]        # minus the tool axis there
    stiffness_n_m: 15000.0
    damping_ns_m: 69.0
    body_mass_kg: 2.0
    mount_stiffness_n_m: 200.0
    mount_damping_ns_m: 30.0
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: true
expect:
  detect: true
  link: 4
  max_delay_ms: 60.0
