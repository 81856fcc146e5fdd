"""Default topic names and joint names of the graph (ARCHITECTURE.md, "Topics")."""

JOINT_NAMES: tuple[str, str] = ("shoulder", "elbow")

JOINT_STATES = "/joint_states"        # sensor_msgs/JointState, raw measurement
STATE = "/state"                      # sensor_msgs/JointState, unwrapped q + filtered dq
REFERENCE = "/reference"              # trajectory_msgs/JointTrajectory, transient-local
REFERENCE_INFO = "/reference/info"    # std_msgs/String (JSON provenance), transient-local
NMPC_COMMAND = "/nmpc/command"        # sensor_msgs/JointState (effort)
NMPC_DIAGNOSTICS = "/nmpc/diagnostics"  # std_msgs/Float64MultiArray (layout in conversions)
COMMAND = "/command"                  # sensor_msgs/JointState (effort), the only torque sent
SAFETY_STATUS = "/safety/status"      # std_msgs/String (JSON)
CLOCK = "/clock"                      # rosgraph_msgs/Clock
PLANT_EVENTS = "/plant/events"        # std_msgs/String (JSON): disturbances, exceptions
CONTROLLER_MODE = "/controller/mode"  # std_msgs/String (JSON): swing-up / hold / recovery
TORQUE_LIVE = "/hardware/torque_live"  # std_msgs/Bool, latched: the bridge forwards /command
CONTROLLER_MODEL = "/controller/model"  # std_msgs/String (JSON), latched: model adopted online

ALL = (JOINT_STATES, STATE, REFERENCE, REFERENCE_INFO, NMPC_COMMAND, NMPC_DIAGNOSTICS,
       COMMAND, SAFETY_STATUS, CLOCK, PLANT_EVENTS, CONTROLLER_MODE, TORQUE_LIVE, CONTROLLER_MODEL)
