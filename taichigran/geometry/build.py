"""The packing a scene's ``[packing]`` table asks for: the triangular lattice, or a disordered packing."""
from __future__ import annotations

from taichigran.geometry import disorder
from taichigran.geometry.packing import Packing, hexagonal


def build_packing(scene_packing, diameter: float, *, progress: bool = True, cache: bool = True) -> Packing:
    """Grains and contacts for `scene_packing` (a ``config.scene.Packing``); lengths in m."""
    p = scene_packing
    if p.kind == "hexagonal":
        return hexagonal(p.width, p.height, diameter, p.vacancy_fraction, p.seed)
    if p.kind in ("jittered", "random"):
        return disorder.build(p, diameter, progress=progress, cache=cache)
    raise ValueError(f"unknown packing kind {p.kind!r}")
