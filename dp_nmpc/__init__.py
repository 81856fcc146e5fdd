"""dp_nmpc package."""
