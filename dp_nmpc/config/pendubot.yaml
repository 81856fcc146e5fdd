# Pendubot (shoulder driven) NMPC: only what differs from the defaults of dp_nmpc.config.NmpcConfig
# (the spec's weights, bounds and slack penalty; section "Online NMPC Formulation"). The slew
# limit is the spec's; the prediction-model settings below are ours, chosen by closed-loop
# runs against SimPlant (see dp_nmpc/README.md). Why each value: docs/decisions/.
nmpc:
  slew_rate_nm_s: [20.0, 100.0]
  # Prediction model: Coulomb smoothing 0.5 rad/s (the plant keeps 0.05) so the Gauss-Newton
  # linearisation does not see the passive joint as locked; 2 RK4 substeps per 20 ms node are
  # then stable.  LQR cost-to-go as terminal weight once the horizon ends in the upright hold.
  model_coulomb_eps_rad_s: 0.5
  rk4_substeps: 2
  # In a burst of platform stalls (a step > 20 ms in the last 0.4 s) send the plan's torque
  # averaged over a 30-ms hold: the platform may hold it through the next stall (decision 0056).
  stall_hedge_s: 0.03
  # No dither in the upright hold (the default hold_dither_nm 0): with the identification before
  # the swing-up it costs more final-state successes than it gains (decision 0011, update).
# Recovery state machine (dp_nmpc/recovery.py, RecoveryConfig; SI units).
recovery:
  # Lost on the position error; a velocity error alone is the estimator's lag (decision 0006).
  track_vel_tol_rad_s: 25.0
  # Restart from near hanging at rest; the RTI absorbs the offset (decision 0009).
  settle_pos_rad: 0.3
  settle_vel_rad_s: 1.0
  settle_time_s: 0.05
  # Hanging this long without coming to rest: torque noise keeps it moving; swing up anyway
  # (decision 0027).
  settle_timeout_s: 1.5
  # No command drives the main joint faster beyond 25 rad/s (the reference peaks at 20): a
  # command held through a platform stall must not pump energy into a whip (decision 0038).
  speed_cap_rad_s: 25.0
# Online identification and re-planning (dp_nmpc/adaptive.py): every setting at the default of
# dp_nmpc.commissioning.AdaptationConfig (decision 0012); an `adaptation:` section would hold only
# overrides. Whether it runs is chosen where the controller is built (--adapt).
# Identification before the first swing-up (dp_nmpc/startup.py, StartupConfig): excite, fit by
# inverse-dynamics least squares, re-scale the reference to the fit (decision 0022).
startup:
  enabled: true
  # Swing of the driven joint the excitation's amplitude adapts to: a fit within about 1 %
  # without often reaching the excitation's 25 rad/s guard, where it brakes (decisions 0022, 0029).
  target_rad: 0.45
