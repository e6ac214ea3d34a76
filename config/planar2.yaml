# planar2: the paper's Sec. 4 simulation robot (eq. 32-33, Fig. 1).
# Every value here is the paper's unless a comment says it is assumed.
robot:
  name: planar2
  urdf: planar2.urdf          # 0.4 m rods, point masses 3.1 / 2.1 kg at the rod ends
  gravity_m_s2: [0.0, -9.81, 0.0]   # the arm turns about z; -y is down: a vertical plane
  # Assumed (the paper gives none): 2.1 kg, the second link's own point mass. At the rod end
  # it adds 16.5 Nm on J1 (own gravity 28.6, peak 150 Nm) and 8.2 Nm on J2 (8.2, peak 80 Nm).
  rated_payload_kg: 2.1

# Actuators (eq. 2): the paper takes them from DCRA's joint 4 and joint 6 [37].
# B, D and K are link-side (reflected through the gear); the gear ratio only scales the
# encoder, and the paper's simulation has none (ratio 1).
joints:
  - name: j1
    gear_ratio: 1.0
    motor_inertia_kgm2: 3.701
    motor_damping_nms_rad: 0.01
    stiffness_nm_rad: 32700.0
    coulomb_friction_nm: 0.0        # the paper's model has only the damping D
    viscous_friction_nms_rad: 0.0
    peak_torque_nm: 150.0           # assumed: DCRA-like shoulder drive
    torque_sensor_range_nm: 300.0   # assumed: 2 x peak
    max_velocity_rad_s: 5.0         # assumed: not a constraint in the simulation
    position_min_rad: -3.1416
    position_max_rad: 3.1416
  - name: j2
    gear_ratio: 1.0
    motor_inertia_kgm2: 0.26
    motor_damping_nms_rad: 0.01
    stiffness_nm_rad: 16000.0
    coulomb_friction_nm: 0.0
    viscous_friction_nms_rad: 0.0
    peak_torque_nm: 80.0            # assumed
    torque_sensor_range_nm: 160.0   # assumed: 2 x peak
    max_velocity_rad_s: 5.0
    position_min_rad: -3.1416
    position_max_rad: 3.1416

observer:
  primary: MESO
  shadow: GM
  omega_o_rad_s: 200.0    # Sec. 4: RESO and MESO, both joints
  gm_gain_1_s: 45.0       # Sec. 4: GM, tuned by the paper to a similar noise level
  discretization: exact

detection:
  thresholds_nm: [15.0, 8.0]   # assumed: 10 % of the assumed peak torques
  # The collision level follows the state (rtdaemon/core/thresholds.py): thresholds_nm
  # + velocity_gain * |qd| + min(acceleration_gain * |qdd filtered|, acceleration_term_max).
  # Zero gains: the fixed thresholds above, as measured in the README (`rtdaemon calibrate`
  # proposes values for an arm whose model is not exact).
  velocity_gain_nms_rad: [0.0, 0.0]
  acceleration_gain_nms2_rad: [0.0, 0.0]
  acceleration_filter_hz: 20.0
  acceleration_term_max_nm: [0.0, 0.0]
  # Above this fraction of the collision level: a `contact` event and a reduced-speed request
  # (no stop); 1.0 would mean no separate contact level.
  contact_fraction: 0.6

compensation:
  # Link-side friction (after the strain gauge, so the gauge does not see it), subtracted
  # from the model's torque: tau_f = (Fc + Fs exp(-(qd/vs)^2)) tanh(qd/eps) + Fv qd
  # (rtdaemon/core/friction.py). Zero: not compensated, as the simulated arm has none.
  friction:
    coulomb_nm: [0.0, 0.0]
    stribeck_nm: [0.0, 0.0]
    stribeck_velocity_rad_s: 0.1
    viscous_nms_rad: [0.0, 0.0]
    smoothing_velocity_rad_s: 0.01

cycle:
  period_s: 0.001         # assumed 1 kHz observer rate (the paper does not state Simulink's step)

bus:
  # The frame set of these two joints, generated from this file:
  # `rtdaemon frameset config/planar2.yaml --out config/planar2.dbc` (write it again after
  # changing the joints; loading checks it carries them).
  dbc: planar2.dbc

faults:
  # Timing bounds (lateness, deadline misses, missing frames, stale data, start-up and drive
  # heartbeat timeouts) come from a named profile, values and reasons in rtdaemon/config.py
  # FAULT_PROFILES: `standard` on a robot; `noisy_host` only for test rigs on a shared VM.
  # The integrity bounds (duplicate frames, second sender, CRC, counter, length) are fixed
  # everywhere and cannot be set here.
  profile: standard

sim:
  substep_s: 0.0001       # RK4; the stiffest mode (j2 link on its spring) is ~530 rad/s: omega h = 0.05;
                          # halving it changes q by < 1e-8 rad after 0.5 s (tests/sim_bus)
  encoder_noise_rad: 2.75e-5   # Sec. 4: uniform motor-position noise bound
  encoder_counts_per_rev: 0    # the paper's simulation adds noise only, no quantization
  torque_noise_nm: 0.0
  kp_nm_rad: [10000.0, 1100.0]  # assumed PID gains (the paper gives none): see sim_bus/controller.py
  ki_nm_rad_s: [50000.0, 5500.0]
  kd_nms_rad: [550.0, 60.0]
  seed: 1
