"""taichigran: a Taichi DEM simulator of elastic waves in granular media (see README.md).

``taichigran.run(scene, **overrides)`` runs a scene and returns a ``Run`` (taichigran.pipeline.api;
docs/api.md). It is loaded on first use, so ``import taichigran`` stays cheap (no NumPy, no Taichi).
"""

import importlib as _importlib
import os as _os

from taichigran.version import __version__  # noqa: F401

# Taichi prints a banner on import; our stdout carries the run summary instead.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")

_API = ("run", "Run")


def __getattr__(name):
    if name in _API:
        return getattr(_importlib.import_module("taichigran.pipeline.api"), name)
    raise AttributeError(f"module 'taichigran' has no attribute {name!r}")


def __dir__():
    return sorted([*(k for k in globals() if not k.startswith("_")), "__version__", *_API])
