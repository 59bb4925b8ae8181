"""ldp-data: the data toolkit for Latent Diffusion Planning."""

__version__ = "0.1.0"
