"""clothreg: wrinkle-accurate cloth registration with a diffusion shape prior."""

__version__ = "0.1.0"
