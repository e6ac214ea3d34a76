# dcra7 on EtherCAT (bus and ethercat sections; everything else as dcra7.yaml).
# dcra7: a 7-joint collaborative arm like the paper's DCRA (Sec. 5): spherical shoulder and
# wrist, 1.2 m reach, 7 kg payload, strain gauges in every joint. Geometry and masses are in
# dcra7.urdf with their reasons. Values the paper gives are marked "paper"; all others are
# assumed, with the reason beside them.
robot:
  name: dcra7
  urdf: dcra7.urdf
  gravity_m_s2: [0.0, 0.0, -9.81]
  payload_kg: 0.0            # the experiments run without payload (or robot.payload: below)
  # A payload at start-up, instead of payload_kg (a run-time PAYLOAD frame or `rtdaemon
  # payload` replaces it):  payload: {mass_kg: 2.0, com_m: [0, 0, 0.08],
  #                                   inertia_kgm2: [0.004, 0.004, 0.002]}
  rated_payload_kg: 7.0      # the DCRA's rated payload; heavier requests are refused
  payload_max_com_m: 0.3     # a gripper and its part sit within 0.3 m of the flange

# B, D, K link-side (reflected through the gear). Joint 4 and joint 6 are the paper's values
# (Sec. 4 takes them from DCRA [37]). The others are scaled from these by peak torque:
# j1/j2 (150 Nm) get about twice j4's (80 Nm) rotor inertia and stiffness, as a harmonic drive
# one size up has; j3 shares j4's drive size, j5/j7 share j6's.
# Gear ratio 100 everywhere (assumed, typical harmonic drive): the motor encoder frame carries
# +/-327 rad/s motor side, so the link velocity limit of 3.0 rad/s stays inside the codec.
# Friction is motor-side (before the strain gauge), so the observers never see it directly;
# assumed at ~2 % (Coulomb) of peak torque for harmonic drives.
joints:
  - {name: j1, gear_ratio: 100.0, motor_inertia_kgm2: 7.0,   motor_damping_nms_rad: 0.02,
     stiffness_nm_rad: 60000.0, coulomb_friction_nm: 3.0, viscous_friction_nms_rad: 0.5,
     peak_torque_nm: 150.0, torque_sensor_range_nm: 300.0, max_velocity_rad_s: 2.0,
     position_min_rad: -2.9, position_max_rad: 2.9}      # peak torque: paper (15 Nm = 10 %)
  - {name: j2, gear_ratio: 100.0, motor_inertia_kgm2: 7.0,   motor_damping_nms_rad: 0.02,
     stiffness_nm_rad: 60000.0, coulomb_friction_nm: 3.0, viscous_friction_nms_rad: 0.5,
     peak_torque_nm: 150.0, torque_sensor_range_nm: 300.0, max_velocity_rad_s: 2.0,
     position_min_rad: -2.0, position_max_rad: 2.0}      # peak torque: paper
  - {name: j3, gear_ratio: 100.0, motor_inertia_kgm2: 3.701, motor_damping_nms_rad: 0.01,
     stiffness_nm_rad: 32700.0, coulomb_friction_nm: 1.5, viscous_friction_nms_rad: 0.3,
     peak_torque_nm: 80.0,  torque_sensor_range_nm: 160.0, max_velocity_rad_s: 2.0,
     position_min_rad: -2.9, position_max_rad: 2.9}
  - {name: j4, gear_ratio: 100.0, motor_inertia_kgm2: 3.701, motor_damping_nms_rad: 0.01,
     stiffness_nm_rad: 32700.0, coulomb_friction_nm: 1.5, viscous_friction_nms_rad: 0.3,
     peak_torque_nm: 80.0,  torque_sensor_range_nm: 160.0, max_velocity_rad_s: 2.0,
     position_min_rad: -2.6, position_max_rad: 2.6}      # B, D, K, peak: paper
  - {name: j5, gear_ratio: 100.0, motor_inertia_kgm2: 0.26,  motor_damping_nms_rad: 0.01,
     stiffness_nm_rad: 16000.0, coulomb_friction_nm: 0.5, viscous_friction_nms_rad: 0.1,
     peak_torque_nm: 30.0,  torque_sensor_range_nm: 60.0,  max_velocity_rad_s: 3.0,
     position_min_rad: -2.9, position_max_rad: 2.9}
  - {name: j6, gear_ratio: 100.0, motor_inertia_kgm2: 0.26,  motor_damping_nms_rad: 0.01,
     stiffness_nm_rad: 16000.0, coulomb_friction_nm: 0.5, viscous_friction_nms_rad: 0.1,
     peak_torque_nm: 30.0,  torque_sensor_range_nm: 60.0,  max_velocity_rad_s: 3.0,
     position_min_rad: -2.0, position_max_rad: 2.0}      # B, D, K: paper
  - {name: j7, gear_ratio: 100.0, motor_inertia_kgm2: 0.26,  motor_damping_nms_rad: 0.01,
     stiffness_nm_rad: 16000.0, coulomb_friction_nm: 0.5, viscous_friction_nms_rad: 0.1,
     peak_torque_nm: 30.0,  torque_sensor_range_nm: 60.0,  max_velocity_rad_s: 3.0,
     position_min_rad: -2.9, position_max_rad: 2.9}

observer:
  primary: MESO
  shadow: GM
  omega_o_rad_s: 200.0       # paper Sec. 5.1: all seven joints
  gm_gain_1_s: 45.0
  discretization: exact

detection:
  # Calibrated for the as-built arm (config/plants/dcra7_as_built.yaml: 4-8 % link mass errors,
  # link friction, gauge offset/gain/drift) with up to 0.7 kg (10 % of rated) unannounced at
  # the flange: `rtdaemon calibrate` at margin 1.5 over the first ten 30 s chunks of
  # `python benchmarks/detection_tradeoff.py` (seeded all-joint motion up to the velocity
  # limits, payloads picked up and put down), rounded up to 0.01; checked on the other ten and
  # on the contact set (README, "Calibration and the detection trade-off"). The paper's fixed
  # 15 / 15 / 8 Nm on j1 / j2 / j4 (10 % of peak, Sec. 6.1) false-alarm on that arm (939 per
  # hour of such motion): j2 and j4 carry the unannounced payload's gravity and the mass errors
  # of everything above them. Collision (STOP) level per joint:
  #   thresholds_nm + velocity_gain |qd| + min(acceleration_gain |qdd filtered|, term_max)
  thresholds_nm: [7.33, 23.72, 8.43, 16.58, 2.84, 5.02, 1.11]
  isolation_fraction: 0.5
  velocity_gain_nms_rad: [2.18, 0.0, 3.42, 0.0, 0.0, 0.0, 0.0]
  acceleration_gain_nms2_rad: [1.61, 1.13, 0.0, 0.0, 0.044, 0.0, 0.0]
  acceleration_filter_hz: 20.0
  acceleration_term_max_nm: [13.46, 5.94, 0.0, 0.0, 0.21, 0.0, 0.0]
  # Above this fraction of the collision level: a `contact` event and a reduced-speed request
  # (no stop). 0.8: above the largest free-motion residual of the calibration runs (at most
  # 1 / 1.5 = 0.67 of the level), so free motion does not slow the arm.
  contact_fraction: 0.8

identification:
  # After a collision trip (rtdaemon/core/isolation.py): link, point and force decided 10 ms
  # later (the outer joints' residuals rise after the first one crosses), the kind once the
  # arm rests (60 ms at the earliest, 300 ms at the latest).
  window_s: 0.010
  kind_window_s: 0.060
  kind_window_max_s: 0.300
  # The ISO/TS 15066 body regions each link may meet (rtdaemon/core/body_regions.py): an
  # example for a table-top cell where the operator stands beside the arm; the cell's own risk
  # assessment decides these. The most restrictive region of a link sets its limits.
  body_regions:
    - {link: 1, regions: [pelvis, abdomen, thigh_knee]}
    - {link: 2, regions: [pelvis, abdomen, chest]}
    - {link: 3, regions: [upper_arm_elbow, lower_arm_wrist, hand_finger, chest]}
    - {link: 4, regions: [upper_arm_elbow, lower_arm_wrist, hand_finger, chest]}
    - {link: 5, regions: [lower_arm_wrist, hand_finger]}
    - {link: 6, regions: [lower_arm_wrist, hand_finger]}
    - {link: 7, regions: [lower_arm_wrist, hand_finger]}

reaction:
  # The STOP asks IEC 60204-1 category 1 at the trip (drivers.tables.encode_reaction); once the
  # kind is known, a clamp is released: back off 5 cm (no point of the arm farther) over
  # 0.2 s, along the external torque the drives measure. A clamp's force must be under the
  # region's quasi-static limit within 0.5 s of the stop (checked by tests/identification).
  category: 1
  release: {impact: none, clamp: back_off, push: none}
  back_off_m: 0.05
  release_time_s: 0.2
  release_limit_s: 0.5

compensation:
  # Link-side friction (after the strain gauge, so the gauge does not see it), subtracted
  # from the model's torque: tau_f = (Fc + Fs exp(-(qd/vs)^2)) tanh(qd/eps) + Fv qd
  # (rtdaemon/core/friction.py), identified by the same `rtdaemon calibrate` run. On a real
  # arm, calibrate from its own free-motion runs (README).
  friction:
    coulomb_nm: [1.126, 1.326, 0.685, 0.569, 0.255, 0.256, 0.239]
    stribeck_nm: [0.789, 1.706, 0.472, 0.958, 0.120, 0.0, 0.173]
    stribeck_velocity_rad_s: 0.02
    viscous_nms_rad: [0.522, 0.717, 0.256, 0.472, 0.121, 0.109, 0.115]
    smoothing_velocity_rad_s: 0.01

cycle:
  period_s: 0.001            # 1 kHz; the paper's EtherCAT runs at 250 us (see README, bench)
  clock: lockstep
  collect_deadline_fraction: 0.6

bus:
  # The daemon as EtherCAT master (rtdaemon.fieldbus.ethercat, pysoem): bus.channel is the
  # network interface of the EtherCAT line, a NIC of its own on a robot PC (README, EtherCAT).
  # Here the master's end of a veth pair whose other end (ethercat.sim_channel) the simulated
  # line answers on (python -m sim_bus); the tests create both inside `unshare -n`.
  profile: ethercat
  channel: ecat0
  # the raw bus log records each cycle's process images as CAN FD frames (64-byte records;
  # rtdaemon.fieldbus.ethercat.images_from_log reads them back)
  fd: true

ethercat:
  sim_channel: ecat1
  # the simulated subdevices' SII/0x1018 identity (sim_bus.ecat.network); a real line's here
  drive_identity: [0x00000E7C, 0x00402007, 0x00010000]
  daq_identity: [0x00000E7C, 0x0000DA07, 0x00010000]
  position_increments_per_rev: 524288   # the 19-bit motor encoder of sim.encoder_counts_per_rev
  quick_stop_option_code: 6              # quick stop ramp, then stay in Quick Stop Active
  quick_stop_confirm_cycles: 5           # the drives confirm within 5 cycles or it is a fault
  receive_timeout_us: 2000

audit:
  directory: runs
  flight_recorder_cycles: 2000

faults:
  # Timing bounds (lateness, deadline misses, missing frames, stale data, start-up and drive
  # heartbeat timeouts) come from a named profile, values and reasons in rtdaemon/config.py
  # FAULT_PROFILES: `standard` on a robot; `noisy_host` only for test rigs on a shared VM.
  # The integrity bounds (duplicate frames, second sender, CRC, counter, length) are fixed
  # everywhere and cannot be set here.
  profile: standard

sim:
  substep_s: 0.00005         # RK4; the stiffest mode (j7 link on its spring) is 4100-5400 rad/s:
                             # omega h = 0.27, 7.5e-4 Nm torque error vs h = 6 us (0.04 Nm at 100 us)
  encoder_noise_rad: 2.75e-7 # the paper's 2.75e-5 bound is link-side; through a 1:100 gear a
                             # motor encoder of the same quality gives 1/100 of it at the link
  encoder_counts_per_rev: 524288   # 19-bit motor encoder (assumed)
  torque_noise_nm: 0.05      # strain gauge noise bound (assumed)
  kp_nm_rad: [16000.0, 16000.0, 7500.0, 7500.0, 430.0, 430.0, 430.0]
  ki_nm_rad_s: [80000.0, 80000.0, 37500.0, 37500.0, 2150.0, 2150.0, 2150.0]
  kd_nms_rad: [1400.0, 1400.0, 600.0, 600.0, 24.0, 24.0, 24.0]
  seed: 1
