# Acrobot (elbow driven) NMPC. Weights, bounds and slack penalty: spec, section "Online NMPC
# Formulation". The prediction-model settings below are ours (see dp_nmpc/README.md).
nmpc:
  horizon: 18
  node_dt_s: 0.02
  Q: [120.0, 50.0, 2.0, 2.0]
  Qf: [3000.0, 1200.0, 80.0, 80.0]
  R: [0.1, 0.05]
  slack_Z: 1.0e+5
  slack_z: 1.0e+3
  velocity_max_rad_s: 20.0
  main_torque_limit_nm: 0.13
  slew_rate_nm_s: []
  model_coulomb_eps_rad_s: 0.05
  rk4_substeps: 8
  terminal_cost_hold: lqr_always
  reference_timing: interpolate
  shooting: single
  soft_rows: 6
