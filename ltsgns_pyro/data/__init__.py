"""HDF5 datasets, data-set generation and point clouds (SPEC §2)."""
