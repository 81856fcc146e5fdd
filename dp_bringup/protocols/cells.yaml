# Simulated cells of the benchmark.  The controller always runs the shipped cell-203 model;
# the plant of each cell differs.  params: "shipped" (dp_model/params/cell203.yaml),
# "shipped:NAME" (dp_model/params/NAME.yaml) or a path relative to the repository (a JSON fit
# with P1..P6, b1, b2, cf1, cf2, d1, d2, or a YAML parameter file).  scale: factors for
# inertias (P1, P2, P3, P6), gravity terms (P4, P5) and friction (b, cf, d).
# plant: SimPlantConfig fields (sensor noise, latencies, jitter).
cells:
  201:
    params: shipped
    scale: {inertia: 1.10, gravity: 0.90, friction: 2.0}
    plant: {velocity_noise_rad_s: 0.08, measurement_latency_steps: 1, command_latency_steps: 1, jitter_s: 1.0e-4}
  202:
    params: shipped:cell202        # the authors' published fit of cell 202 (see its provenance)
    plant: {velocity_noise_rad_s: 0.06, measurement_latency_steps: 0, command_latency_steps: 2, jitter_s: 5.0e-5}
  203:
    params: shipped
    plant: {velocity_noise_rad_s: 0.05, measurement_latency_steps: 0, command_latency_steps: 1, jitter_s: 0.0}
  204:
    params: shipped
    scale: {inertia: 0.90, gravity: 1.10, friction: 2.0}
    plant: {velocity_noise_rad_s: 0.10, measurement_latency_steps: 1, command_latency_steps: 2, jitter_s: 2.0e-4}
