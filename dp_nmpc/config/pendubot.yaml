# Pendubot (shoulder driven) NMPC: only what differs from the defaults of dp_nmpc.config.NmpcConfig
# (the spec's weights, bounds and slack penalty; section "Online NMPC Formulation"). The slew
# limit is the spec's; the prediction-model settings below are ours, chosen by closed-loop
# measurement against SimPlant (see dp_nmpc/README.md).
nmpc:
  slew_rate_nm_s: [20.0, 100.0]
  # Prediction model: Coulomb smoothing 0.5 rad/s (the plant keeps 0.05) so the Gauss-Newton
  # linearisation does not see the passive joint as locked; 2 RK4 substeps per 20 ms node are
  # then stable.  LQR cost-to-go as terminal weight once the horizon ends in the upright hold.
  model_coulomb_eps_rad_s: 0.5
  rk4_substeps: 2
  # Dither in the upright hold against the passive elbow's Coulomb friction (measured: without
  # it a +-5 % inertia/gravity mismatch leaves the pendulum stuck 0.02-0.04 rad off upright).
  hold_dither_nm: 0.02
# Recovery state machine (dp_nmpc/recovery.py, RecoveryConfig; SI units).
recovery:
  # Tracking is lost on the position error; a velocity error alone up to 25 rad/s is the
  # estimator's lag in fast elbow passages with a few updates of loop delay (measured on the
  # cell-204 settings: 12 rad/s aborted swing-ups whose position error was 0.02-0.09 rad).
  track_vel_tol_rad_s: 25.0
  # Swing-up restarts from "near hanging at rest" (wrapped |q| < 0.3 rad, |dq| < 1 rad/s for
  # 50 ms) instead of exactly at rest: the RTI absorbs the offset in the first nodes. Measured
  # (benchmark trials, default protocol, cell 203, 4 x 120 s): 86.7 % -> 87.9 % mean uptime,
  # no exceptions (issue 9 note).
  settle_pos_rad: 0.3
  settle_vel_rad_s: 1.0
  settle_time_s: 0.05
# Online identification and re-planning (dp_nmpc/adaptive.py): every setting at the default of
# dp_nmpc.commissioning.AdaptationConfig; an `adaptation:` section would hold only overrides.
# Whether it runs is chosen where the controller is built (--adapt).
