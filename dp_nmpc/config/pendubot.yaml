# Pendubot (shoulder driven) NMPC weights: spec, section "Online NMPC Formulation".
nmpc:
  horizon: 18
  node_dt_s: 0.02
  Q: [120.0, 50.0, 2.0, 2.0]
  Qf: [3000.0, 1200.0, 80.0, 80.0]
  R: [0.05, 0.1]
  slack_Z: 1.0e+5
  slack_z: 1.0e+3
  velocity_max_rad_s: 20.0
  main_torque_limit_nm: 0.13
  slew_rate_nm_s: [20.0, 100.0]
