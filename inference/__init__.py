"""Generic inference for Pyro models: GMM guide with SEMTRUX updates, SVI and NUTS comparisons (SPEC §6)."""
