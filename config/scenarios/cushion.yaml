# Paper Sec. 5 (Fig. 5-7): J1 back and forth at 280 deg/s^2 and 60 deg/s, the robot hits a
# cushion a person holds into its path, once in the cruise phase (J1 = 0 deg, t = 0.89 s) and
# once in the acceleration phase of the return move (J1 = 27 deg, t = 1.76 s); no reaction.
# The posture is assumed (the paper shows it only in a photo): the arm outstretched at J2 = 40
# deg, TCP 0.771 m from the J1 axis and on the J3/J5/J7 axes, so the force (tangential) loads
# J1 only, the joint the paper evaluates; the flange meets the cushion at ~0.81 m/s in cruise
# and ~0.55 m/s in the acceleration phase. Cushion: assumed 5 N/mm foam, 3 kg (cushion and the
# hands holding it) on the soft mount of relaxed arms; each is withdrawn shortly after its
# impact (the person steps back), as the robot, not reacting, keeps moving (sim_bus/contact.py).
name: cushion
description: >-
  J1 back and forth (280 deg/s^2, 60 deg/s); two impacts on a hand-held cushion, cruise and
  acceleration phase; no reaction (paper Sec. 5).
duration_s: 2.2
initial_q_deg: [-30.0, 40.0, 0.0, 0.0, 0.0, 0.0, 0.0]
trajectory:
  - {joint: 1, to_deg: 30.0, velocity_deg_s: 60.0, acceleration_deg_s2: 280.0, start_s: 0.3,
     back_and_forth: true, dwell_s: 0.1}
contacts:
  - kind: obstacle
    name: cushion_cruise
    link: flange
    point_m: [0.0, 0.0, 0.0]
    shape: plane
    position_m: [0.7713, 0.0, 1.2193]     # the flange's path at J1 = 0 deg
    normal: [0.0, -1.0, 0.0]               # facing the approaching flange (+y motion)
    stiffness_n_m: 5000.0
    damping_ns_m: 49.0                     # damping ratio 0.2 on the 3 kg body
    body_mass_kg: 3.0
    mount_stiffness_n_m: 200.0
    mount_damping_ns_m: 30.0
    start_s: 0.5
    end_s: 1.0
  - kind: obstacle
    name: cushion_acceleration
    link: flange
    point_m: [0.0, 0.0, 0.0]
    shape: plane
    position_m: [0.6871, 0.3505, 1.2193]  # the flange's path at J1 = 27.03 deg
    normal: [-0.4544, 0.8908, 0.0]         # facing the returning flange
    stiffness_n_m: 5000.0
    damping_ns_m: 49.0
    body_mass_kg: 3.0
    mount_stiffness_n_m: 200.0
    mount_damping_ns_m: 30.0
    start_s: 1.65                          # held in after the forward move has passed
    end_s: 1.9
plant: {base: as_built}   # the arm as built (config/plants), not the daemon's exact model
obey_stop: false
expect:
  detect: true
  link: 1
  max_delay_ms: 60.0
