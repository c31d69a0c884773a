"""The bundled world model: features and residual targets, training data, the residual MLP, its training."""
