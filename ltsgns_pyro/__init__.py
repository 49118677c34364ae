"""LTS-GNS on Pyro: Latent Task-Specific Graph Network Simulators (see ../shared/SPEC.md)."""

__version__ = "0.1.0"
