"""dp_bringup package."""
