# dp-safety-supervisor defaults (mirror dp_hardware_bridge.supervisor.SupervisorConfig).
safety_supervisor:
  ros__parameters:
    robot: acrobot                 # acrobot (shoulder passive) | pendubot (elbow passive)
    control_period_s: 0.0025
    max_age_periods: 3.0           # state and command freshness
    watchdog_periods: 2.0          # NMPC silent this long -> zero torque
    torque_limit_nm: 0.13          # main joint (platform 0.15)
    allow_passive_assist: false    # development only; then |tau_passive| <= assist_limit_nm
    assist_limit_nm: 0.005
    soft_velocity_rad_s: 40.0
    trip_velocity_rad_s: 45.0      # latches until ~/reset (platform limit 50)
    brake: true
    brake_gain_nm_s_rad: 0.002
    brake_max_nm: 0.05
    status_rate_hz: 10.0
