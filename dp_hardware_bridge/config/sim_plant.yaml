# Shipped defaults of the simulated CloudPendulum cell (node `sim_plant`, `dp-sim-plant`).
# Use as `--ros-args --params-file <this file>`; SimPlantConfig and SimNodeConfig mirror these.
# Units: SI (s, rad, rad/s, N m).
sim_plant:
  ros__parameters:
    # ---- plant (SimPlantConfig)
    params_file: ""                  # "" = dp_model/params/cell203.yaml
    robot: acrobot                   # acrobot: elbow driven; pendubot: shoulder driven
    passive_assist_nm: 0.0           # development-only passive-joint assist, <= 0.005
    initial_state: [0.0, 0.0, 0.0, 0.0]   # q1, q2 [rad], dq1, dq2 [rad/s]
    period_s: 0.0025                 # control period (400 Hz)
    substeps: 5                      # RK4 substeps per period
    quantisation_rad: 9.587379924285257e-05   # 2 pi / 65536 (encoder); 0 = off
    velocity_noise_rad_s: 0.05       # std of white noise on the hardware velocity
    velocity_lag_s: 0.003            # lag of the hardware velocity (cell-202 data: ~3 ms)
    measurement_latency_steps: 0     # samples carry values this many periods old
    command_latency_steps: 1         # command answering sample k acts from period k+1
    jitter_s: 0.0                    # std of the actual period
    seed: 0
    wrap_positions: true             # positions reported in [-pi, pi) as the hardware does
    velocity_limit_rad_s: 50.0       # platform safety exception
    torque_limit_nm: 0.15            # platform safety exception (measured torque)
    disturbances: "[]"               # JSON list, see dp_hardware_bridge.sim_plant
    # ---- node (SimNodeConfig)
    lockstep: true                   # publish /clock, advance on the answering /command
    lockstep_timeout_s: 0.5          # wall time before a missed deadline
    duration_s: 0.0                  # simulated run length; 0 = forever
    startup_republish_s: 0.05        # wall period of sample-0 republishing before the 1st command
    stop_on_exception: true          # a safety exception ends the run (as on the platform)
