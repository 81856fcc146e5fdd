# Acrobot (elbow driven) NMPC: only what differs from the defaults of dp_nmpc.config.NmpcConfig
# (the spec's weights, bounds and slack penalty; section "Online NMPC Formulation"). The
# prediction-model settings below are ours (see dp_nmpc/README.md).
nmpc:
  R: [0.1, 0.05]
  # Soft velocity bound 22 rad/s, not the spec's 20: the reference itself runs at 20 rad/s
  # (its OCP bound is active), so at 20 any tracking deviation upward pays the slack penalty
  # against the tracking cost in the final approach. Measured (cell-203 plant and sensor settings,
  # 16 seeds, `benchmarks/swingup_robustness.py --robot acrobot --cases 203 --seeds 16`):
  # 13/16 first swing-ups upright at 20 rad/s, 15/16 at 21, 22 and 24.
  velocity_max_rad_s: 22.0
  # Prediction model and shooting, chosen by closed-loop measurement against SimPlant with the
  # estimator in the loop (see dp_nmpc/README.md): single shooting re-simulates 0.36 s of the
  # open-loop-unstable upright from the estimated state, so a 0.01 rad/s velocity error already
  # makes the rolled-out tail (and its linearisation) diverge in the final approach; multiple
  # shooting keeps the linearisation on the previous iterate. Coulomb smoothing 0.1 rad/s (plant
  # 0.05) softens the friction kink the Gauss-Newton step sees when velocities cross zero.
  model_coulomb_eps_rad_s: 0.1
  terminal_cost_hold: lqr_always
  shooting: multiple
# Recovery state machine (dp_nmpc/recovery.py, RecoveryConfig; SI units). The brake
# counter-pumps: the elbow's PD tracks q2* = -a (2/pi) atan(dq1 / v), which removes the passive
# shoulder's swing energy (measured on cells 201-204 from 3 release states: at rest after 2.9 s
# on average instead of 7.0 s with plain elbow damping; tests/test_recovery.py checks the gain).
recovery:
  # Tracking is lost on the position error; a velocity error alone up to 25 rad/s is the
  # estimator's lag in fast elbow passages with a few updates of loop delay (measured on the
  # cell-204 settings: 12 rad/s aborted swing-ups whose position error was 0.02-0.09 rad).
  track_vel_tol_rad_s: 25.0
  # In SWING_UP / HOLD, |dq| beyond this brakes (default 40). A falling hold on cell 204 whips the
  # elbow: true peak 46.2 rad/s with the guard at 40 (benchmark, default protocol, 16 trials),
  # 46.9 rad/s with it at 35 (guard tripped at an estimated 36.6 rad/s; the 3-update loop delay
  # and the fall's own acceleration add the rest). No exception in either; the margin to the
  # platform's 50 rad/s is thin on that cell.
  velocity_guard_rad_s: 35.0
  counter_pump_amplitude_rad: 1.0
  # Above 25 rad/s on the elbow the brake opposes it with full torque (a reset released near
  # upright made the elbow whip to 48.4 rad/s under the counter-pumping PD alone).
  full_brake_above_rad_s: 25.0
  # Swing-up restarts from "near hanging at rest" (wrapped |q| < 0.2 rad, |dq| < 0.6 rad/s for
  # 0.1 s) instead of exactly at rest (0.1 rad, 0.3 rad/s, 0.3 s): the RTI absorbs the offset in
  # the first nodes. Measured (benchmark trials, default protocol, cell 203, 8 x 120 s): 71.7 %
  # -> 75.5 % mean uptime, no exceptions. Looser (0.3 rad, 1 rad/s, 50 ms) gave 76.4 % but its
  # retries lose the tracking more often (the jump preset then needs a third swing-up).
  settle_pos_rad: 0.2
  settle_vel_rad_s: 0.6
  settle_time_s: 0.1
  # The hold gives up on the shoulder angle (|q1 - pi| > 1.2 rad) or after 1 s outside the
  # organisers' upright box (0.2 rad), not on the elbow angle (3.2 > pi: never). Catching the
  # protocol's passive pulse swings the elbow out past 0.6 rad and back; the default tolerances
  # (0.5 / 0.6 rad) braked there. After most small pushes the hold's RTI settles instead into
  # a bent-elbow balance near (0.34, 1.6) rad and stays: the 1-s timer brakes it. Measured:
  # benchmarks/hold_rejection.py 1/22 -> 6/22 disturbances rejected (both pulses); benchmark
  # (default protocol, 16 trials, --seed 0, same disturbances) mean uptime 222.2 -> 239.4 s,
  # pulse recovery median 6.25 -> 0.73 s, push 5.77 -> 6.61 s; no exception, peak |dq| 34.2.
  hold_q1_tol_rad: 1.2
  hold_q2_tol_rad: 3.2
  hold_stuck_s: 1.0
# Online identification and re-planning (dp_nmpc/adaptive.py): every setting at the default of
# dp_nmpc.commissioning.AdaptationConfig; an `adaptation:` section would hold only overrides.
# Whether it runs is chosen where the controller is built (--adapt).
