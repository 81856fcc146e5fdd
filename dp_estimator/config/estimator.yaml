# Parameters of node 'estimator' and their defaults, generated from the schema
# (dp_model.settings; regenerate: python -m dp_bringup.params_files).
estimator:
  ros__parameters:
    # ---- dp_estimator.estimator.EstimatorConfig
    method: "kalman"    # velocity estimator: kalman (EKF on dp_model), fused (Kalman at low speed, kinematic at high speed), kinematic or seed (the spec's filter); one of fused, kinematic, kalman, seed
    fuse_speed_rad_s: [2.0, 5.0]    # fused: Kalman velocity below the first |dq|, kinematic above the second, linear between; kalman: the speeds of sigma_acc_fast_factor's schedule [rad/s]; range [0, inf]; length 2
    kin_sigma_jerk: 3000.0    # kinematic: white jerk [rad/s^3 per sqrt(Hz)]; range (0, inf]
    kin_sigma_q_rad: 0.005    # kinematic: position noise (quantisation, stale samples) [rad]; range (0, inf]
    kin_sigma_t_s: 0.0    # kinematic: sample-time error, adds kin_sigma_t_s * |dq| to the position noise [s]; range [0, inf]
    kin_sigma_age_s: 0.001    # kinematic: SD of a reading's age, one per sample for both joints (positions and hardware velocities show the state that much earlier): correlated noise along the motion [s]; range [0, inf]
    kin_sigma_dq_hw_rad_s: 1.0    # kinematic: hardware velocity noise [rad/s]; range (0, inf]
    kin_hw_lag_s: 0.0015    # kinematic: hardware velocity lag (initial value when estimated; the regression's prior) [s]; range [0, inf]
    kin_sigma_lag0_s: 0.0005    # kinematic: > 0: the lag is a filter state, its initial SD [s]; range [0, inf]
    kin_lag_rate: 5.0e-05    # kinematic: random walk of the lag [s/sqrt(s)]; range [0, inf]
    lag_source: "filter"    # filter: each filter estimates the lag as a state (the kin_* and kalman lag settings); regression: one slow regression of the hardware velocity on the positions' (dp_estimator.lag_regression, prior kin_hw_lag_s) gives both filters their lag (decision 0054); one of filter, regression
    w_pos: 0.7    # seed: complementary weight of the position difference; range [0, 1]; changeable at run time
    median_window: 3    # seed: median window [samples]; range [1, inf]
    ema_alpha: 0.55    # seed: EMA weight of the newest value; range (0, 1]; changeable at run time
    params: "cell203"    # kalman: model, a shipped parameter set name or a YAML path
    sigma_acc_rad_s2: [5.0, 10.0]    # kalman: model error as white acceleration (shoulder, elbow) [rad/s^2]; range (0, inf]; length 2; changeable at run time
    sigma_acc_fast_factor: 4.0    # kalman: the white acceleration is sigma_acc_rad_s2 times this where the joint's |dq| is above fuse_speed_rad_s[1], linear in |dq| from 1 below fuse_speed_rad_s[0] (the model's error grows with speed; 1: constant); range (0, inf]; changeable at run time
    sigma_q_rad: 0.002    # kalman: position measurement noise SD [rad]; range (0, inf]; changeable at run time
    sigma_t_s: 0.0    # kalman: sample-time error, adds sigma_t_s * |dq| to the position SD [s]; range [0, inf]
    sigma_age_s: 0.001    # kalman: SD of a reading's age, one per sample for both joints: correlated noise along the motion (step 0 of dp_estimator.tuning measures it, as kin_sigma_age_s) [s]; range [0, inf]; changeable at run time
    sigma_dq_hw_rad_s: 1.2    # kalman: hardware velocity measurement noise SD [rad/s]; range (0, inf]; changeable at run time
    hw_lag_s: 0.003    # kalman: lag of the hardware velocity behind the true one (the initial value when estimate_lag) [s]; range [0, inf]
    estimate_lag: true    # kalman: hw_lag_s as a filter state (random walk), not a constant
    sigma_lag_rate: 0.0003    # kalman: random walk of the lag [s/sqrt(s)]; range [0, inf]
    sigma_lag0_s: 0.002    # kalman: initial SD of the lag [s]; range [0, inf]
    max_lag_s: 0.01    # kalman: the lag estimate is kept in [0, max_lag_s] [s]; range (0, inf]
    max_substep_s: 0.005    # kalman: RK4 substep bound of the prediction (lowered to what the model's friction stiffness allows) [s]; range (0, inf]
    reset_innovation_rad: 0.5    # kalman: a larger position innovation re-initialises the filter [rad]; range (0, inf]; changeable at run time
    gate_sigma: 8.0    # kalman: position innovations beyond this many SDs are not trusted [SD]; range (0, inf]; changeable at run time
    max_gated: 3    # kalman: more untrusted steps in a row re-initialise the filter [steps]; range [0, inf]; changeable at run time
    adapt_dq_hw_noise: true    # measure the hardware velocity's white noise online and widen its measurement SD where it exceeds dq_hw_noise_ref_rad_s
    dq_hw_noise_ref_rad_s: [0.05, 0.34]    # hardware-velocity noise the SDs above were chosen at (shoulder, elbow): a measured noise k times larger widens the SDs k times [rad/s]; range (0, inf]; length 2
    noise_window: 800    # samples of the online noise measurement (a running median) [samples]; range [20, inf]
    codegen: true    # the filter steps compiled with the system C compiler (the same results, 3-5x faster in the control loop); false: CasADi's virtual machine
    measurement_delay_samples: 0    # a sample's values are those of the sample this many before it: they are filtered at that sample's stamp (set by the controller's startup identification; decision 0028) [samples]; range [0, 16]; changeable at run time
    gap_s: 0.05    # longer steps re-initialise the velocity from the hardware [s]; range (0, inf]
    max_abs_position_rad: 10000.0    # |q_raw| above this: sample rejected [rad]; range (0, inf]; changeable at run time
    max_abs_velocity_rad_s: 100.0    # |dq_hw| above this: sample rejected [rad/s]; range (0, inf]; changeable at run time
    # ---- dp_estimator.node.EstimatorNodeConfig
    params_file: ""    # model file of the Kalman prediction; wins over 'params' ("" = use 'params')
    torque_source: "effort"    # torque over a step: the sample's measured effort, or the last /command; one of effort, command; changeable at run time
    follow_controller_model: true    # predict with the model the NMPC adopted online (/controller/model)
