"""optimizers role."""
