"""analyses role."""
