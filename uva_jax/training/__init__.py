"""Training: optimizer, EMA, sharded train step, checkpoints, trainer loops."""
