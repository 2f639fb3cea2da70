"""potentials role."""
