# Acrobot (elbow driven) NMPC: only what differs from the defaults of dp_nmpc.config.NmpcConfig
# (the spec's weights, bounds and slack penalty; section "Online NMPC Formulation"). The
# prediction-model settings below are ours (see dp_nmpc/README.md). Why each value: the
# decision records in docs/decisions/.
nmpc:
  R: [0.1, 0.05]
  # The reference runs at 20 rad/s itself: at 20, deviations upward pay the slack (decision 0003).
  velocity_max_rad_s: 22.0
  # Multiple shooting keeps the linearisation on the previous iterate near the unstable upright;
  # a softer Coulomb kink for the Gauss-Newton step (plant 0.05) (decision 0004).
  model_coulomb_eps_rad_s: 0.1
  # The terminal weight is the cost-to-go of a time-varying LQR along the reference where the
  # horizon ends (upright: the LQR's); the upright LQR's alone misprices the swing (decision 0052).
  terminal_cost_hold: tvlqr
  shooting: multiple
# Recovery state machine (dp_nmpc/recovery.py, RecoveryConfig; SI units).
recovery:
  # Lost on the position error; a velocity error alone is the estimator's lag (decision 0006).
  track_vel_tol_rad_s: 25.0
  # A falling hold on cell 204 whips the elbow towards the platform's 50 rad/s (decision 0007).
  velocity_guard_rad_s: 35.0
  # The brake counter-pumps the elbow against the shoulder's swing; a soft elbow PD keeps it
  # from a limit cycle under loop delay and on low friction (decision 0005).
  counter_pump_amplitude_rad: 1.0
  counter_pump_kp_nm_rad: 0.015
  # Full torque against an elbow whip beyond this (decision 0008).
  full_brake_above_rad_s: 25.0
  # No command drives the main joint faster beyond 25 rad/s (the reference peaks at 20): a
  # command held through a platform stall must not pump energy into a whip (decision 0038).
  speed_cap_rad_s: 25.0
  # Restart from near hanging at rest; the RTI absorbs the offset (decision 0009).
  settle_pos_rad: 0.2
  settle_vel_rad_s: 0.6
  settle_time_s: 0.1
  # Hanging this long without coming to rest: torque noise keeps it moving; swing up anyway
  # (decision 0027).
  settle_timeout_s: 1.5
  # The hold gives up on the shoulder angle or after 1 s outside the upright box, never on the
  # elbow angle: catching a passive pulse swings the elbow far out and back (decision 0010).
  hold_q1_tol_rad: 1.2
  hold_q2_tol_rad: 3.2
  hold_stuck_s: 1.0
# Online identification and re-planning (dp_nmpc/adaptive.py): every setting at the default of
# dp_nmpc.commissioning.AdaptationConfig (decision 0012); an `adaptation:` section would hold only
# overrides. Whether it runs is chosen where the controller is built (--adapt).
# Identification before the first swing-up (dp_nmpc/startup.py, StartupConfig): excite, fit by
# inverse-dynamics least squares, re-scale the reference to the fit (decision 0022).
startup:
  enabled: true
  # Swing of the driven joint the excitation's amplitude adapts to: a fit within about 1 %
  # without often reaching the excitation's 25 rad/s guard, where it brakes (decisions 0022, 0029).
  target_rad: 0.9
