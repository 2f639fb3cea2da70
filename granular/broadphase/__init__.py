"""broadphase role."""
