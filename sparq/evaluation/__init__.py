"""Stage 8 of the pipeline: evaluation of the monitor and its baselines."""
