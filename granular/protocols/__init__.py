"""protocols role."""
