# CloudPendulum cell 203, spec Table III (identified base parameters). d1 is reported as ~0.
parameters:
  P1: 6.50e-4
  P2: 1.75e-4
  P3: 1.84e-4
  P4: 9.07e-2
  P5: 3.16e-2
  P6: 2.06e-4
  b1: 2.81e-4
  b2: 1.04e-6
  cf1: 1.72e-3
  cf2: 3.91e-3
  d1: 0.0
  d2: 7.9e-7
units:
  P1: kg m^2
  P2: kg m^2
  P3: kg m^2
  P4: N m
  P5: N m
  P6: kg m^2
  b1: N m s/rad
  b2: N m s/rad
  cf1: N m
  cf2: N m
  d1: N m s^2/rad^2
  d2: N m s^2/rad^2
fixed:
  eps: 0.05
  v0: 0.5
provenance:
  cell: 203
  source: "spec Table III (Li et al., System Identification and acados-Based NMPC ...)"
  note: "d1 reported as approximately 0; set to 0.0"
