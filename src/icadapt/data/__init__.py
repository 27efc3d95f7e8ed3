"""Demonstration data: the HDF5 episode store, expert collection and training windows."""
