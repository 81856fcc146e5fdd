# Defaults of `dp-sysid fit` (load_fit_config; the fields of dp_sysid.config.FitConfig, whose own
# defaults are these except link1_length_m: null there).
# Stage 1 is the spec's method: 80-step re-anchored RK4 simulation-error minimisation over the
# measured steps, all 12 parameters, IPOPT (bounds, scaling, Gauss-Newton Hessian), trf fallback.
# Stage 2 refines from the stage-1 result with full open-loop rollouts of the training data,
# once with each solver of `refine_solvers`. Both stages add the link-1 length prior (below).
# The result is the candidate with the lowest TRAINING score (see `select`); the validation
# bags given to `dp-sysid fit --valid` are only reported, never used by the fit.
window_steps: 80          # measured steps per re-anchored window (stage 1)
free_anchors: false       # false: each window starts at the measured state (the spec). true: each
                          # window's initial state is estimated too, with the measured one as a
                          # residual (variable projection, dp_sysid.objective.Objective): removes
                          # the drift a noisy start velocity causes (errors in variables)
anchor_iterations: 2      # free anchors: Gauss-Newton iterations on the initial states per cost
                          # evaluation (warm-started; more gave the same fit, slower: decision 0017)
min_tail_steps: 10        # a trajectory's last partial window is kept if it has this many steps
max_substep_s: 0.0025     # measured steps longer than this are split into equal RK4 substeps
                          # (same torque; residuals only at the end of the measured step). The
                          # elbow's smoothed Coulomb term has d tau/d dq / M ~ 1000 1/s, RK4 is
                          # unstable above h ~ 2.8 ms there; 0 = one RK4 step per measured step
velocity_lag_s: 0.003     # the hardware velocity lags the true one by about 3 ms (measured on the
                          # cell-202 recordings, see dp_hardware_bridge.sim_plant): the fit uses
                          # dq advanced by this (interpolated to t + lag); 0 = as recorded
rest_velocity_rad_s: 0.5  # stage 1 skips windows whose shoulder speed stays below this (hanging
                          # at rest: only static friction, which the model does not have)
angle_scale_deg: 1.0      # residual scale of wrapped angle errors, deg
velocity_scale_rad_s: 1.0 # residual scale of velocity errors in stage 1, rad/s
refine_window_steps: 100000   # stage 2 window length (longer than any trajectory: one window per
                              # trajectory = its full rollout from the first sample); 0 = off
refine_velocity_scale_rad_s: .inf  # stage 2 velocity residual scale (.inf = angles only, like
                                   # the rollout RMSE)
refine_weighting: trajectory  # stage 2: each trajectory weighs alike (sample: each transition)
refine_objective: mse     # mse: least squares; rmse: IRLS rounds minimising the mean RMSE
refine_rounds: 3          # IRLS rounds (refine_objective: rmse)
refine_max_iter: 30       # IPOPT iterations of stage 2 (per IRLS round)
refine_max_substep_s: 0.0025
refine_solvers: [ipopt, trf]  # stage 2 runs once per solver from the stage-1 result; each result
                              # is a candidate for `select`: the full-rollout objective has shallow
                              # local minima near the stage-1 result (decision 0018)
solver: ipopt             # ipopt or trf (scipy least_squares)
fallback: true            # run trf when IPOPT fails (error status or no decrease)
max_iter: 100             # IPOPT iterations of stage 1
tol: 1.0e-8               # IPOPT tol
ftol_rel: 1.0e-6          # IPOPT also stops when the cost changes less than this (relative)
                          # for 4 iterations (acceptable_obj_change_tol)
lower_factor: 0.2         # inertia/gravity bounds: [lower_factor, upper_factor] x initial value
upper_factor: 5.0
friction_upper: [5.0e-3, 5.0e-3, 2.0e-2, 2.0e-2, 1.0e-4, 1.0e-4]  # b1 b2 cf1 cf2 d1 d2 upper bounds
starts: 1                 # extra starts perturb the initial values (log-normal, start_spread)
start_spread: 0.2
seed: 0
select: train_rollout     # train_rollout: lowest mean full-rollout angle RMSE over the training
                          # trajectories and both joints (the validation metric on training
                          # data); cost: lowest stage-1 cost
weak_vif: 50.0            # parameters with a Fisher variance-inflation factor above this are weak
link1_length_m: 0.05      # Gaussian prior on the shoulder-to-elbow axis distance l1 = g P2 / P5
                          # (exact for the base-parameter model: P2 = l1 m2 r2, P5 = g m2 r2), in
                          # both stages: one residual (g P2 / P5 - l1) / link1_length_sd_m. 0.05 m
                          # is the CloudPendulum's link length (organisers' tutorials
                          # cloudpendulum/dp_sysid and dp_fwd_inv_dynamics: length [0.05, 0.05]).
                          # Without it P2 is fixed by the fastest data only (decision 0019).
                          # null: no prior
link1_length_sd_m: 0.0005 # 0.5 mm: the prior is much tighter than the data along P2 (decision 0019)
print_level: 5            # IPOPT verbosity (0 = silent)
