"""dp_sysid: identification bags, excitation design, re-anchored RK4 fitting, validation (no rclpy)."""

from .bags import read_trajectories, read_trajectory, write_trajectory
from .config import FitConfig, load_fit_config
from .trajectory import SysidError, Trajectory, check_trajectory

__all__ = ["FitConfig", "SysidError", "Trajectory", "check_trajectory", "load_fit_config",
           "read_trajectories", "read_trajectory", "write_trajectory"]
