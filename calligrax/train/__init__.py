"""Training: config, dataset, optimizer, the jitted step, offline report, checkpoints, the run."""
