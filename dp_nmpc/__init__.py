"""SQP-RTI NMPC in CasADi: condensed Gauss-Newton QP, compiled preparation, DAQP feedback."""

from .config import NmpcConfig, load_config
from .rti import STATUS_NAN_STATE, STATUS_OK, STATUS_QP_FAILED, RtiController

__all__ = ["NmpcConfig", "load_config", "RtiController", "STATUS_OK", "STATUS_QP_FAILED",
           "STATUS_NAN_STATE"]
