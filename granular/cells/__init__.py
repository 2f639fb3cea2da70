"""cells role."""
