# Organizer-style disturbance protocol (issue 9, "default"): 10 disturbances per 300 s at
# uniformly random times at least 15 s apart, each one of a reset, a push or a pulse.
# Counts scale with the trial length (round(count * duration / nominal_duration_s), >= 1);
# gaps, hold times and amplitudes do not.  Units: s, rad, rad/s, N m.
name: default
description: "10 disturbances / 300 s, >= 15 s apart: reset (1 s hold), push (<= 3 rad/s), passive pulse (15 mN m, 0.1 s)"
nominal_duration_s: 300.0
schedule:
  type: random_min_gap        # times uniform in [window_start_s, duration - window_end_margin_s), >= min_gap_s apart
  count: 10
  min_gap_s: 15.0
  window_start_s: 15.0        # the first one no earlier than this (the initial swing-up takes ~3 s)
  window_end_margin_s: 0.0
kinds:                        # one chosen per event with these weights
  reset:                      # whole pendulum to a random state, held at rest by the organizer's PID
    weight: 1.0
    hold_s: 1.0
    position_range: [-3.141592653589793, 3.141592653589793]   # uniform, both joints
    velocity_range: [0.0, 0.0]                                 # released at rest
  push:                       # velocity jump on one joint (chosen uniformly), random sign
    weight: 1.0
    joints: [0, 1]
    magnitude_range_rad_s: [0.0, 3.0]
  pulse:                      # passive-joint torque pulse, random sign (spec: disturbance tests)
    weight: 1.0
    joint: passive
    torque_nm: 0.015
    duration_s: 0.1
