"""The `packing` verb: build (or load from the cache) a scene's packing, its statistics and its picture."""
from __future__ import annotations

from pathlib import Path

from taichigran.geometry.build import build_packing
from taichigran.geometry.disorder import format_statistics, statistics
from taichigran.io.paths import check_image
from taichigran.viz.figures import packing_figure


def inspect_packing(scene, out: Path | None = None, *, cache: bool = True) -> tuple[str, Path]:
    """Statistics of `scene`'s packing as text, and its drawing at `out` (default
    runs/<scene name>/packing.png); no waves are run."""
    out = check_image(out if out is not None else Path("runs") / scene.name / "packing.png", "packing --out")
    packing = build_packing(scene.packing, scene.material.diameter, progress=True, cache=cache, where=scene.path)
    stats = statistics(packing, scene.material.normal_stiffness)
    packing_figure(packing, out, normal_stiffness=scene.material.normal_stiffness,
                   title=f"{scene.name}: {scene.packing.kind}, porosity {stats['porosity']:.3f}, "
                         f"z = {stats['mean_coordination']:.2f}")
    return f"{scene.name}: " + format_statistics(stats), out
