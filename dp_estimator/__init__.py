"""dp_estimator package."""
