"""Private numba kernels.  Public, validating wrappers live in the role packages."""
