# dp-estimator defaults (mirror dp_estimator.estimator.EstimatorConfig); use with --params-file.
estimator:
  ros__parameters:
    method: fused               # fused (default) | kinematic | kalman | seed (the spec's filter)
    fuse_speed_rad_s: [2.0, 5.0]  # fused: Kalman below the first |dq|, kinematic above the second
    kin_sigma_jerk: 3000.0      # kinematic filter (dp_estimator.kinematic), chosen by
    kin_sigma_q_rad: 0.01       #   dp_estimator.tuning (benchmarks/estimator_real.py)
    kin_sigma_t_s: 0.0005
    kin_sigma_dq_hw_rad_s: 1.0
    kin_hw_lag_s: 0.0015        # initial hardware-velocity lag; estimated online
    kin_sigma_lag0_s: 0.0005
    kin_lag_rate: 0.00005
    w_pos: 0.70
    median_window: 3
    ema_alpha: 0.55
    params: cell203             # shipped parameter set name or YAML path (params_file wins)
    sigma_acc_rad_s2: [10.0, 30.0]
    sigma_q_rad: 0.002
    sigma_t_s: 0.0
    sigma_dq_hw_rad_s: 1.2
    hw_lag_s: 0.003             # initial hardware-velocity lag; estimated online
    estimate_lag: true
    sigma_lag_rate: 0.0003
    sigma_lag0_s: 0.002
    max_lag_s: 0.01
    max_substep_s: 0.005
    reset_innovation_rad: 0.5
    gap_s: 0.05
    max_abs_position_rad: 10000.0
    max_abs_velocity_rad_s: 100.0
    params_file: ""
