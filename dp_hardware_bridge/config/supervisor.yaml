# Parameters of node 'safety_supervisor' and their defaults, generated from the schema
# (dp_model.settings; regenerate: python -m dp_bringup.params_files).
safety_supervisor:
  ros__parameters:
    # ---- dp_hardware_bridge.supervisor.SupervisorConfig
    robot: "acrobot"    # acrobot (shoulder passive) or pendubot (elbow passive); one of acrobot, pendubot
    control_period_s: 0.0025    # control period (watchdog timer, freshness unit) [s]; range (0, inf]
    max_age_periods: 3.0    # state and command freshness [periods]; range (0, inf]; changeable at run time
    watchdog_periods: 2.0    # NMPC silent this long -> zero torque [periods]; range (0, inf]; changeable at run time
    torque_limit_nm: 0.13    # main-joint torque clip (capped at the platform's 0.15 N m) [N m]; range [0, inf]; changeable at run time
    allow_passive_assist: false    # development only: passive-joint torque up to assist_limit_nm instead of exactly 0
    assist_limit_nm: 0.005    # passive-joint clip when assist is allowed [N m]; range [0, 0.005]
    soft_velocity_rad_s: 40.0    # above this |dq|: brake (or zero torque) [rad/s]; range (0, inf]; changeable at run time
    trip_velocity_rad_s: 45.0    # above this |dq|: trip, zero torque until ~/reset (platform limit 50) [rad/s]; range (0, inf]; changeable at run time
    brake: true    # above the soft limit: brake (true) or zero torque (false); changeable at run time
    brake_gain_nm_s_rad: 0.002    # brake torque per active-joint velocity [N m s/rad]; range [0, inf]; changeable at run time
    brake_max_nm: 0.05    # brake torque bound [N m]; range [0, inf]; changeable at run time
    status_rate_hz: 10.0    # /safety/status heartbeat (steady clock) [Hz]; range (0, inf]
