"""The policy: layers, the variational model and its config, loss, augmentation, normalization,
the stroke clock, the planner and its hand rules."""
