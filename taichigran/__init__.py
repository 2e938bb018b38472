"""taichigran: a Taichi DEM simulator of elastic waves in granular media (see README.md)."""

__version__ = "0.1.0"

import os as _os

# Taichi prints a banner on import; our stdout carries the run summary instead.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")
