# Parameters of node 'sim_plant' and their defaults, generated from the schema
# (dp_model.settings; regenerate: python -m dp_bringup.params_files).
sim_plant:
  ros__parameters:
    # ---- dp_hardware_bridge.sim_plant.SimPlantConfig
    params_file: ""    # plant model file ("" = dp_model/params/cell203.yaml)
    robot: "acrobot"    # acrobot (elbow driven) or pendubot (shoulder driven); one of acrobot, pendubot
    passive_assist_nm: 0.0    # development-only passive-joint assist [N m]; range [0, 0.005]
    initial_state: [0.0, 0.0, 0.0, 0.0]    # initial state q1, q2, dq1, dq2 [rad, rad/s]; length 4
    period_s: 0.0025    # control period [s]; range (0, inf]
    substeps: 5    # RK4 substeps per period; range [1, inf]
    quantisation_rad: 9.587379924285257e-05    # encoder quantisation (2 pi / 65536); 0 = off [rad]; range [0, inf]
    velocity_noise_rad_s: 0.05    # SD of white noise on the hardware velocity [rad/s]; range [0, inf]
    elbow_noise_factor: 1.0    # the elbow's velocity noise is this times velocity_noise_rad_s (cell 202's recordings: about 6, docs/decisions/0023-measured-velocity-noise.md); range [0, inf]
    velocity_lag_s: 0.003    # lag of the hardware velocity behind the true one (any lag, interpolated) [s]; range [0, inf]
    reading_age_max_s: 0.0    # each sample's positions and hardware velocity show the state a ~ U(0, this) before its stamp (the cell's last internal cycle; capped at the last step); 0 = off [s]; range [0, inf]
    measurement_latency_steps: 0    # samples carry values this many periods old [periods]; range [0, inf]
    command_latency_steps: 1    # the command answering sample k acts from period k + this [periods]; range [0, inf]
    jitter_s: 0.0    # SD of the actual period [s]; range [0, inf]
    torque_noise_nm: 0.0    # SD of white torque noise on the active joint per period_s (one draw a period, SD scaled by sqrt(period_s / h) on a step of h) [N m]; range [0, inf]
    torque_time_constant_s: 0.0    # first-order lag of the motor torque; 0 = instantaneous [s]; range [0, inf]
    jitter_replay: ""    # replayed sample steps: "" off, "cell202" (shipped real control run) or a .npy/.txt file of steps in s
    jitter_replay_scale: 1.0    # factor on the replayed steps' deviation from 2.5 ms; range [0, inf]
    jitter_replay_start: 0    # first replayed step (the sequence cycles); range [0, inf]
    seed: 0    # random seed of noise and jitter
    wrap_positions: true    # positions reported in [-pi, pi) as the hardware does
    velocity_limit_rad_s: 50.0    # platform safety exception above this |hardware velocity| [rad/s]; range (0, inf]
    torque_limit_nm: 0.15    # platform safety exception above this |measured torque| [N m]; range (0, inf]
    disturbances: "[]"    # JSON list of disturbances (see dp_hardware_bridge.sim_plant)
    # ---- dp_hardware_bridge.sim_node.SimNodeConfig
    lockstep: true    # publish /clock and advance on the answering /command (else real time)
    lockstep_timeout_s: 0.5    # wall time before a missed deadline [s]; range (0, inf]
    duration_s: 0.0    # simulated run length; 0 = forever [s]; range [0, inf]
    startup_republish_s: 0.05    # wall period of sample-0 republishing before the first command [s]; range (0, inf]
    stop_on_exception: true    # a safety exception ends the run (as on the platform)
    realtime_thread: true    # real-time mode: own loop thread (else an executor timer)
    realtime_priority: 0    # SCHED_FIFO priority of the loop and executor threads; 0 = normal; range [0, 99]
    realtime_gc: true    # real-time loop thread: GC frozen, young generations in idle time
