"""HDF5 datasets, meta-learning tasks, point clouds and meshio export (SPEC §2)."""
