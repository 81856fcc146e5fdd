# Parameters of node 'reference_server' and their defaults, generated from the schema
# (dp_model.settings; regenerate: python -m dp_bringup.params_files).
reference_server:
  ros__parameters:
    # ---- dp_reference.node.ReferenceServerConfig
    robot: "acrobot"    # robot of the shipped reference; one of acrobot, pendubot
    mode: "compliant"    # mode of the shipped reference; one of compliant, assisted
    reference_file: ""    # reference .npz; "" = the shipped {robot}_{mode}_cell203.npz
    params_file: ""    # parameter file the reference's sha256 must match; "" = no check
