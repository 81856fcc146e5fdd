"""dp_sysid package."""
