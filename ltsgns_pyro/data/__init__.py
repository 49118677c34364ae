"""HDF5 datasets, data-set generation and point clouds (docs/spec.md §2)."""
