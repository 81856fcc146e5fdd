"""dp_hardware_bridge package."""
