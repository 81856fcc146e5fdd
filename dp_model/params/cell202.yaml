parameters:
  P1: 0.0007466478088077695
  P2: 0.00014890108885156725
  P3: 0.0002159938295041677
  P4: 0.09641547326436756
  P5: 0.034003241726714116
  P6: 0.00021217563981785708
  b1: 0.0003204149098391196
  b2: 0.0001306337713322632
  cf1: 0.0022934864626495202
  cf2: 0.003149671767859492
  d1: 2.490000419333225e-10
  d2: 1.1266104422919006e-08
units:
  P1: kg m^2
  P2: kg m^2
  P3: kg m^2
  P6: kg m^2
  P4: N m
  P5: N m
  cf1: N m
  cf2: N m
  b1: N m s/rad
  b2: N m s/rad
  d1: N m s^2/rad^2
  d2: N m s^2/rad^2
fixed:
  eps: 0.05
  v0: 0.5
sha256: fb848b30a0038349ce706dbac89dc338d528d3f4d81e2b9add4da42e09f79c6f
provenance:
  cell: 202
  source: identified_params_202_fit_20260721-231023.json (the authors' 12-parameter
    fit of cell 202)
  repository: Sichen-L/cloudpendulum
  note: values copied unchanged from the source file (the spec authors' published
    fit); the benchmark's simulated cell 202 runs this plant
  created: 20260721-231023
  script: sysid_run3_fit.py
  data_files:
  - system_id_data_202_20260720-022553.npz
  - system_id_data_202_20260720-022553_hi.npz
  train_sets: 14
  validation:
    system_id_data_202_20260720-022553:free_q1=1.9:
      nominal_rmse_q1_q2_deg:
      - 14.4874
      - 30.3498
      identified_rmse_q1_q2_deg:
      - 4.015
      - 7.6694
    system_id_data_202_20260720-022553_hi:oid_hi_long_09:
      nominal_rmse_q1_q2_deg:
      - 17.4804
      - 19.1031
      identified_rmse_q1_q2_deg:
      - 2.6586
      - 6.9934
