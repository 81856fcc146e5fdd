"""QoS profiles: best effort depth 1 in the control loop, reliable elsewhere, latched reference."""

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

#: /joint_states, /state, /nmpc/command, /command: the newest sample is the only one that matters.
CONTROL = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.BEST_EFFORT,
                     durability=DurabilityPolicy.VOLATILE)

#: Diagnostics, status, events: keep a few, deliver reliably.
RELIABLE = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)

#: /reference and /reference/info: a late subscriber still receives the last message.
LATCHED = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                     reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)

#: /clock as rclpy's time source expects it.
CLOCK = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                   reliability=ReliabilityPolicy.BEST_EFFORT,
                   durability=DurabilityPolicy.VOLATILE)

#: Topics whose publisher uses CONTROL QoS (recorders subscribe best effort to these).
CONTROL_TOPICS = ("/joint_states", "/state", "/nmpc/command", "/command")
