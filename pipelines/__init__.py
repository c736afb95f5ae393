"""The `tlocr` command: simulate, generate, train, optimise and query, tracked in MLflow."""
