"""dp_reference package."""
