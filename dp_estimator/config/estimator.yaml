# dp-estimator defaults (mirror dp_estimator.estimator.EstimatorConfig); use with --params-file.
estimator:
  ros__parameters:
    method: kalman              # kalman (default, measured best) | seed (the spec's filter)
    w_pos: 0.70
    median_window: 3
    ema_alpha: 0.55
    params: cell203             # shipped parameter set name or YAML path (params_file wins)
    sigma_acc_rad_s2: [10.0, 30.0]
    sigma_q_rad: 0.002
    sigma_dq_hw_rad_s: 1.2
    hw_lag_s: 0.003
    max_substep_s: 0.005
    reset_innovation_rad: 0.5
    gap_s: 0.05
    max_abs_position_rad: 10000.0
    max_abs_velocity_rad_s: 100.0
    params_file: ""
