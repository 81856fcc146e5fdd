# Parameters of node 'cloudpendulum_bridge' and their defaults, generated from the schema
# (dp_model.settings; regenerate: python -m dp_bringup.params_files).
# The user token is NOT a parameter: $CLOUDPENDULUM_TOKEN or token_file.
cloudpendulum_bridge:
  ros__parameters:
    # ---- dp_hardware_bridge.cloudpendulum.BridgeConfig
    experiment_type: "Pendubot"    # experiment booked; one of DoublePendulum, Acrobot, Pendubot
    cell_id: 203    # CloudPendulum cell; range [0, inf]
    experiment_time_s: 20.0    # booked experiment time (development: at most 60 s) [s]; range (0, inf]
    preparation_time_s: 0.0    # organisers' preparation before the experiment [s]; range [0, inf]
    record: true    # record a video (URL in the log and on /safety/status)
    initial_state: [0.0, 0.0]    # [q1, q2] the preparation moves to; [] = the server's default [rad]; length 0 or 2
    control_period_s: 0.0025    # loop period (400 Hz target) [s]; range (0, 0.5]
    command_timeout_periods: 4.0    # /command older than this (vs the current sample) -> zero torque [periods]; range (0, inf]
    answer_wait_periods: 0.6    # wait up to this part of a period for the /command answering the sample [periods]; range [0, 1]
    fixed_latency: true    # send at that deadline even if the answer came earlier: constant latency
    live_after_answers: 20    # warm-up: zero torque until this many samples in a row were answered in time; range [0, inf]
    live_timeout_s: 2.0    # ... or this long (warning), then /hardware/torque_live goes true [s]; range [0, inf]
    torque_limit_nm: 0.15    # every torque sent is clipped to this (platform limit) [N m]; range (0, 0.15]
    velocity_abort_rad_s: 40.0    # |hardware velocity| above this -> zero torque, stop [rad/s]; range (0, inf]
    stall_timeout_s: 2.0    # a request / loop gap longer than this -> the session is dead [s]; range (0, 2]
    end_margin_s: 0.05    # stop this long before the booked end [s]; range [0, inf]
    token_file: ""    # file holding the user token; "" = $CLOUDPENDULUM_TOKEN
    client_module: "cloudpendulumclient.client"    # module providing Client (tests, dry runs: dp_hardware_bridge.fake_client)
    allow_long_booking: false    # true only for organiser-approved bookings over 60 s
    # ---- dp_hardware_bridge.cloudpendulum_node.BridgeNodeConfig
    wait_for_graph_s: 60.0    # wait (at most) for the graph below before booking; 0 = book at once [s]; range [0, inf]
    require_subscribers: ["/joint_states"]    # topics that need a subscriber before booking
    require_publishers: ["/command"]    # topics that need a publisher before booking
    status_rate_hz: 10.0    # /safety/status heartbeat [Hz]; range (0, inf]
    publish_timing: true    # /bridge/timing, one Float64MultiArray per iteration
    shutdown_timeout_s: 3.0    # how long on_shutdown waits for the loop to stop [s]; range [0, inf]
    realtime_priority: 50    # SCHED_FIFO priority of the loop and executor threads; 0 = normal; range [0, 99]
    timer_slack_s: 1.0e-06    # the loop thread's timer slack (prctl, no privilege): how late its sleeps and timed waits may end; the kernel's default 50 us made each 70 us late (decision 0043); 0 = the default [s]; range [0, 0.001]
