# The dcra7 as built: how a real arm of this kind differs from its CAD model (config/dcra7.yaml
# and dcra7.urdf, which the daemon uses). Loaded by a scenario's `plant: {base: as_built}`
# (sim_bus/plant_spec.py has the schema and ranges); the scenario's own keys override these.
# No payload here: the scenarios add theirs. Every value is an assumption of the size stated
# beside it; where a published figure guided it, it is named (rounded, from the literature as
# remembered, not re-measured here).

# Link masses: CAD omits cables, screws, glue, paint and connectors, so real links come out
# heavier by a few %. Dynamic identifications of cobots report CAD-vs-identified link masses
# differing by a few % up to ~10 % (e.g. Gaz et al., "Dynamic identification of the Franka
# Emika Panda robot...", IEEE RA-L 2019). Assumed +3..+8 %, most on the wrist and the
# flange adapter (link 7), where cables and the tool connector sit.
link_mass_scale: [1.04, 1.05, 1.03, 1.06, 1.04, 1.05, 1.08]

# Rotational inertias about the CoM: the same extra material, off-axis (cables on the
# outside): a few % (assumed).
link_inertia_scale: [1.05, 1.06, 1.04, 1.07, 1.05, 1.06, 1.08]

# CoM offsets in each link frame: millimetres (assumed; harness routed along one side,
# motor and electronics placement tolerances). Signs mixed so no joint sees them all add.
link_com_offset_m:
  - [0.002, -0.001, 0.003]
  - [0.003, 0.002, -0.002]
  - [-0.002, 0.001, 0.002]
  - [0.002, -0.002, 0.003]
  - [-0.001, 0.001, 0.002]
  - [0.001, -0.001, 0.001]
  - [0.000, 0.001, 0.002]

# Link-side friction, after the strain gauge: output bearing, seals and the cable harness
# crossing the joint. The Panda's identified friction (Gaz et al. 2019, from its link-side
# torque sensors, i.e. exactly this part) is of the order of 0.3-1 Nm per joint, at
# 87/12 Nm rated joints; dcra7's j1/j2 (150 Nm) have bigger bearings and seals: assumed
# ~1 Nm on j1/j2, ~0.6 Nm on j3/j4, 0.25 Nm on the wrist.
friction:
  coulomb_nm: [1.0, 1.0, 0.6, 0.6, 0.25, 0.25, 0.25]
  # viscous part of seals and grease at the output: assumed 0.5 / 0.3 / 0.1 N m s/rad, i.e.
  # +0.5 Nm on j1 at 1 rad/s (half its Coulomb level).
  viscous_nms_rad: [0.5, 0.5, 0.3, 0.3, 0.1, 0.1, 0.1]
  # breakaway above the Coulomb level (Stribeck): ~30 % more at standstill (assumed, the
  # usual size in identified Stribeck curves), fading within ~0.05 rad/s.
  stribeck_nm: [0.3, 0.3, 0.2, 0.2, 0.08, 0.08, 0.08]
  stribeck_velocity_rad_s: 0.05
  # load-dependent bearing friction: ~1 % of the transmitted torque for the big crossed-roller
  # output bearings, 0.5 % on the wrist (assumed; harmonic-drive output bearings show a
  # load-dependent part of this order).
  load_coefficient: [0.01, 0.01, 0.01, 0.01, 0.005, 0.005, 0.005]

# Strain gauges after the zero-torque tare at power-up: a residual offset of ~0.1-0.2 % of
# full scale (300 / 160 / 60 Nm: 0.3-0.5 / 0.2 / 0.06 Nm; assumed, the tare's repeatability
# with the arm's own gravity only approximately known), a calibration gain error of 0.5-1 %
# (typical strain-gauge torque sensor accuracy class), and a thermal zero drift while the
# joint warms up: ~0.02 % FS/K at ~1 K/min in the first minutes (assumed: the usual datasheet
# zero drift of strain-gauge transducers) = 0.06 / 0.03 / 0.01 Nm/min.
torque_sensor:
  offset_nm: [0.4, -0.3, 0.2, -0.2, 0.06, -0.05, 0.05]
  gain_error: [0.008, -0.006, 0.01, 0.007, -0.005, 0.008, 0.006]
  drift_nm_per_min: [0.06, 0.06, 0.03, 0.03, 0.01, 0.01, 0.01]
  noise_nm: 0.05                 # the config's sim.torque_noise_nm (assumed 16-bit DAQ level)

# 19-bit motor encoders (2^19 counts per motor revolution), as config/dcra7.yaml assumes.
encoder:
  counts_per_rev: 524288

# A healthy CAN FD bus retransmits a frame hit by an error, so frames are lost to the daemon
# only when the retry misses the cycle's collection window: assumed 1e-5 per frame (at 8
# frames per 1 ms cycle, one lost frame every ~12 s; the daemon tolerates 3 missing cycles).
lost_frames:
  probability: 1.0e-5
  seed: 7
