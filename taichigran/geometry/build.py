"""The packing a scene's ``[packing]`` table asks for: the triangular lattice, or a disordered packing."""
from __future__ import annotations

from taichigran.errors import UserError
from taichigran.geometry import disorder
from taichigran.geometry.packing import Packing, hexagonal


def build_packing(scene_packing, diameter: float, *, progress: bool = True, cache: bool = True,
                  where: str | None = None) -> Packing:
    """Grains and contacts for `scene_packing` (a ``config.scene.Packing``); lengths in m. A packing
    that cannot be made (one too porous to jam) is a one-line error naming `where` (the scene file)."""
    p = scene_packing
    if p.kind == "hexagonal":
        return hexagonal(p.width, p.height, diameter, p.vacancy_fraction, p.seed)
    if p.kind not in ("jittered", "random"):
        raise ValueError(f"unknown packing kind {p.kind!r}")
    try:
        return disorder.build(p, diameter, progress=progress, cache=cache)
    except UserError as err:
        raise UserError(f"{where}: {err}" if where else str(err)) from None
