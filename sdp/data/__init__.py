"""Demonstration data: robomimic-format HDF5 I/O and windowed training datasets."""
