# Defaults of dp_sysid.fit.FitConfig. Stage 1 is the spec's method: 80-step re-anchored RK4
# simulation-error minimisation over the measured steps, IPOPT, trust-region fallback.
window_steps: 80          # steps per re-anchored window
min_tail_steps: 10        # a trajectory's last partial window is kept if it has this many steps
substeps: 1               # RK4 steps per measured step (1 = the spec and the validation metric)
rest_velocity_rad_s: 0.5  # skip windows whose shoulder speed stays below this (at rest: the stiff
                          # elbow Coulomb term makes RK4 at ~6 ms chatter; gradients meaningless)
extra_window_steps: []    # optional extra window lengths summed into the stage-1 objective
refine_window_steps: 300  # stage 2: refit from stage 1 with windows this long (0 = off)
angle_scale_deg: 1.0      # residual scale of wrapped angle errors, deg
velocity_scale_rad_s: 1.0 # residual scale of velocity errors, rad/s
solver: ipopt             # ipopt (Gauss-Newton Hessian) or trf (scipy least_squares)
fallback: true            # run trf when IPOPT does not converge
max_iter: 40
tol: 1.0e-9
lower_factor: 0.2         # inertia/gravity bounds: [lower_factor, upper_factor] x initial value
upper_factor: 5.0
friction_upper: [5.0e-3, 5.0e-3, 2.0e-2, 2.0e-2, 1.0e-4, 1.0e-4]  # b1 b2 cf1 cf2 d1 d2 upper bounds
starts: 1                 # extra starts perturb the initial values; best training cost wins
start_spread: 0.2         # relative spread of the extra starts
seed: 0
weak_vif: 50.0            # parameters with a Fisher variance-inflation factor above this are weak
print_level: 5            # IPOPT verbosity (0 = silent)
