"""Model-based layer: robot and scene models, action spaces, limit and collision checks."""
