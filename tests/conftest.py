"""Shared fixtures: an isolated in-process ROS context, paths to shared data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
CELL202 = SHARED / "data" / "cloudpendulum" / "cell202"

# Nodes sharing a Context talk without discovery; nothing leaves the machine.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "OFF"
os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))


@pytest.fixture
def ros():
    """A fresh rclpy Context for in-process executor tests."""
    import rclpy
    from rclpy.context import Context

    ctx = Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def need_cell202() -> Path:
    """The cell-202 recordings, or skip with the reason."""
    if not CELL202.is_dir():
        pytest.skip(f"real CloudPendulum data not found at {CELL202} (shared/ is absent)")
    return CELL202
