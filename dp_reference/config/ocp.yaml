# Offline swing-up OCP (spec "Offline Trajectory Generation"). Keys are the fields of
# dp_reference.ocp.OcpConfig; times in s, torques in N m, velocities in rad/s.
duration_s: 3.0            # spec T; with --duration unset, the T grid below is searched from here
dt_s: 0.02                 # spec node spacing (N = T / dt = 150)
hold_s: 3.0                # upright hold appended after the swing-up (X = x*, U = 0)
dq_max_rad_s: 20.0         # |dq_i| <= 20 on every node
main_torque_nm: 0.13       # driven joint bound
assist_torque_nm: 0.005    # passive-joint bound in 'assisted' mode (development only)
terminal_weight: 50.0      # 50 |X_N - x*|^2
r_ref_acrobot: [5.0, 1.0]  # diag R_ref
r_ref_pendubot: [1.0, 1.0]
rk4_substeps: 8            # RK4 steps per 20 ms node: 1 (the spec) is unstable where the smoothed
                           # Coulomb term is stiff (|dq| < 0.1 rad/s); 8 keeps h*lambda > -2.79
seed_substeps: 1           # generate-defaults: solve with 1 substep first and seed the 8-substep OCP
duration_grid_s: [3.0, 3.2, 3.4, 3.6, 3.8, 4.0, 4.5, 5.0, 5.5, 6.0]   # multiples of dt
# Warm starts tried in order at each T until one converges (see ocp.WARM_STARTS).
warm_starts: [linear, relaxed, friction, homotopy]
relaxed_terminal_weight: 50.0   # stage 1 of 'relaxed': terminal constraints dropped, cost kept
relaxed_max_iter: 1000
homotopy_passive_nm: [0.005, 0.0025, 0.001, 0.0003]  # passive bound continuation, then compliant
friction_homotopy: [0.0, 0.3, 0.5, 0.7, 0.85, 1.0]   # Coulomb cf scale continuation (1 = identified)
homotopy_max_iter: 800     # per intermediate homotopy step (only the last solve must converge)
max_iter: 1500
warm_mu_init: 1.0e-4       # IPOPT start from a warm guess: small barrier ...
warm_obj_scaling: 1000.0   # ... and the O(1e-3) cost scaled to O(1)
tol: 1.0e-8
constr_viol_tol: 1.0e-10
print_level: 5
