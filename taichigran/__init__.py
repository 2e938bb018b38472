"""taichigran: a Taichi DEM simulator of elastic waves in granular media (see README.md)."""

__version__ = "0.1.0"
