"""taichigran: a Taichi DEM simulator of elastic waves in granular media (see README.md)."""

import os as _os

from taichigran.version import __version__  # noqa: F401

# Taichi prints a banner on import; our stdout carries the run summary instead.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")
