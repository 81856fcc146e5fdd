# Shipped defaults of the CloudPendulum hardware bridge (node `cloudpendulum_bridge`,
# `dp-cloudpendulum-bridge`). Use as `--ros-args --params-file <this file>`; BridgeConfig and
# BridgeNodeConfig (dp_hardware_bridge.cloudpendulum / .cloudpendulum_node) mirror these.
# Units: SI (s, rad, rad/s, N m). The user token is NOT a parameter: $CLOUDPENDULUM_TOKEN or token_file.
cloudpendulum_bridge:
  ros__parameters:
    # ---- booking (BridgeConfig)
    experiment_type: Pendubot        # DoublePendulum | Acrobot | Pendubot
    cell_id: 203
    experiment_time_s: 20.0          # development bookings are at most 60 s
    preparation_time_s: 0.0          # organisers' preparation before the experiment
    record: true                     # record a video (URL in the log and on /safety/status)
    initial_state: [0.0, 0.0]        # [q1, q2] rad the preparation moves to; [] = server default
    allow_long_booking: false        # true only for organiser-approved bookings over 60 s
    # ---- loop
    control_period_s: 0.0025         # 400 Hz target
    command_timeout_periods: 4.0     # /command older than this (vs the current sample) -> zero torque
    answer_wait_periods: 0.6         # wait up to this part of a period for the /command answering the sample
    fixed_latency: true              # send at that deadline even if the answer came earlier: constant latency
    live_after_answers: 20           # warm-up: zero torque until this many samples in a row were answered in time
    live_timeout_s: 2.0              # ... or this long (warning), then /hardware/torque_live goes true
    end_margin_s: 0.05               # stop this long before the booked end
    # ---- local safety (independent of dp-safety-supervisor)
    torque_limit_nm: 0.15            # every torque sent is clipped to this (platform limit)
    velocity_abort_rad_s: 40.0       # |hardware velocity| above this -> zero torque, stop (spec's pilots)
    stall_timeout_s: 2.0             # a request / loop gap longer than this -> the session is dead
    # ---- credentials and client
    token_file: ""                   # file holding the user token; "" = $CLOUDPENDULUM_TOKEN
    client_module: cloudpendulumclient.client   # tests / dry runs: dp_hardware_bridge.fake_client
    # ---- node (BridgeNodeConfig)
    wait_for_graph_s: 60.0           # wait (at most) for the graph below before booking; 0 = book at once
    require_subscribers: ["/joint_states"]
    require_publishers: ["/command"]
    status_rate_hz: 10.0             # /safety/status heartbeat
    publish_timing: true             # /bridge/timing, one Float64MultiArray per iteration
    shutdown_timeout_s: 3.0          # how long on_shutdown waits for the loop to stop
    realtime_priority: 50            # SCHED_FIFO priority of the loop and executor threads; 0 = normal
