"""SQP-RTI NMPC in CasADi: condensed Gauss-Newton QP, compiled preparation, DAQP feedback."""

from .config import NmpcConfig, load_config
from .interface import Controller, ControllerBase, Diagnostics, Mode, RunRecord, Status
from .rti import RtiController

__all__ = ["Controller", "ControllerBase", "Diagnostics", "Mode", "NmpcConfig", "RtiController",
           "RunRecord", "Status", "load_config"]
