"""Reading and writing granular's HDF5 run files."""
