"""Ground-truth FEM simulator: scenes made of declared effects (SPEC §1)."""
