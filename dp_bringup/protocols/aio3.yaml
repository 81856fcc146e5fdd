# AI Olympics 3rd competition simulation protocol, after RealAIGym double_pendulum's
# GlobalPolicyTestingControllerV2: n resets evenly spaced at t_max / (n + 1) with a uniform
# +-1 s jitter each, positions uniform in [-pi, pi), a 0.2 s reset (here: held at rest for
# 0.2 s by the plant, then released at rest).  15 resets per 60 s, scaled to the trial length
# (a 300-s trial has 75).  Upstream also draws release velocities (x4 the position draw) that
# its PID only approaches; we release at rest, as the brief specifies positions only.
name: aio3
description: "AIO3 GlobalPolicyTestingControllerV2: 15 resets / 60 s (0.2 s), positions uniform in [-pi, pi), +-1 s jitter"
nominal_duration_s: 60.0
schedule:
  type: evenly_spaced_jitter  # t_i = i * duration / (n + 1) + uniform(-jitter_s, jitter_s), i = 1..n
  count: 15
  jitter_s: 1.0
kinds:
  reset:
    weight: 1.0
    hold_s: 0.2
    position_range: [-3.141592653589793, 3.141592653589793]
    velocity_range: [0.0, 0.0]
