"""The working point of a disordered `contact_law = "hertz"` scene: its relaxed packing (jittered or
random, `geometry.disorder`) compressed to `[packing] pressure` by `geometry.compress`, with every
contact's linearised springs (docs/contacts.md, 'Disordered packings as wave scenes'). NumPy only.

The compression takes minutes for a few thousand grains (Newton on the Hertz energy at each strain of
the servo), so its result is cached beside the relaxed packings (`disorder.cache_dir`), keyed by the
relaxed packing's own arrays and the values the compression depends on. Grains left without any
contact (grain or wall) are dropped: they would stand still in the wave step.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from taichigran.errors import UserError
from taichigran.geometry import compress, disorder
from taichigran.geometry.packing import Packing

VERSION = 1                # part of the cache key: bump when the compression changes its output
REACHED = 1e-3             # the walls' pressure within this of the target, or the packing is refused


@dataclass(frozen=True)
class PressedPacking(Packing):
    """A packing at rest under pressure: the Packing's fields (overlap: each contact's Hertz overlap)
    and per contact its springs `springs` [M, 3] (N/m: normal k_n, tangential k_t, prestress k_g =
    -f0 / L), per grain and box edge its wall stiffness `wall_k` [N, 4] (N/m, left, bottom, right,
    top) and wall overlap `wall_overlap` [N, 4] (m); `info`: pressure reached, residual, strain."""
    springs: np.ndarray = None
    wall_k: np.ndarray = None
    wall_overlap: np.ndarray = None
    info: dict = field(default_factory=dict, compare=False)


def pressed(packing: Packing, material, pressure: float, *, cache: bool = True) -> PressedPacking:
    """`packing` compressed to `pressure` (Pa) with the Hertz-Mindlin grains of `material`
    (config.scene.Material: shear_modulus, poisson_ratio, thickness), cached on disk."""
    folder = disorder.cache_dir() if cache else None
    path = folder / f"pressed-{_key(packing, material, pressure)}.npz" if folder else None
    try:
        out = disorder.cached(path, PressedPacking, lambda: _compressed(packing, material, pressure),
                              "compressed packing")
    except RuntimeError as err:            # compress: no strain brings the walls to the pressure
        raise UserError(f"[packing] pressure: {err}; try another seed or pressure") from None
    reached = out.info.get("pressure", 0.0)
    if not (out.n and abs(reached / pressure - 1) < REACHED):    # a servo that failed: never a packing
        raise UserError(f"[packing] pressure: the compression of this packing ({len(packing.radius)} grains) did "
                        f"not reach {pressure:g} Pa (the walls carry {reached:.4g} Pa, {out.n} grains in contact): "
                        "the packing is too loose there; try another seed or pressure")
    return out


def _compressed(packing: Packing, material, pressure: float) -> PressedPacking:
    g, nu = material.shear_modulus, material.poisson_ratio
    c = compress.compress(packing.xy, packing.radius, packing.box, pressure, material.thickness, g, nu)
    s = compress.springs(c, g, nu)
    touched = np.bincount(c.contacts.ravel(), minlength=len(c.radius)) + np.count_nonzero(c.wall_overlap > 0, axis=1)
    keep = touched > 0
    index = np.cumsum(keep) - 1
    info = {"pressure_target": pressure, "pressure": c.pressure, "residual_force_relative": c.residual,
            "strain": c.strain, "grains_without_contact_removed": int(np.count_nonzero(~keep)),
            "mean_overlap": float(np.mean(c.overlap)) if len(c.overlap) else 0.0}
    return PressedPacking(xy=c.xy[keep], radius=c.radius[keep], contacts=index[c.contacts], overlap=c.overlap,
                          box=c.box, springs=np.stack([s["k_n"], s["k_t"], s["k_g"]], axis=1),
                          wall_k=s["k_w"][keep], wall_overlap=c.wall_overlap[keep], info=info)


def _key(packing: Packing, material, pressure: float) -> str:
    h = hashlib.sha256()
    for a in (packing.xy, packing.radius, np.array(packing.box)):
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
    h.update(json.dumps({"version": VERSION, "compress": [compress.TOLERANCE, compress.PRESSURE_TOLERANCE],
                         "pressure": pressure, "thickness": material.thickness, "g": material.shear_modulus,
                         "nu": material.poisson_ratio}, sort_keys=True).encode())
    return h.hexdigest()[:24]


def as_compressed(p: PressedPacking) -> compress.Compressed:
    """`p` as `compress.Compressed` (its rest forces f0 = -k_g L), for `compress.moduli`."""
    length = np.linalg.norm(p.xy[p.contacts[:, 1]] - p.xy[p.contacts[:, 0]], axis=1)
    return compress.Compressed(xy=p.xy, radius=p.radius, box=p.box, contacts=p.contacts, overlap=p.overlap,
                               force=-p.springs[:, 2] * length, wall_overlap=p.wall_overlap,
                               pressure=p.info["pressure"], residual=p.info["residual_force_relative"],
                               strain=p.info["strain"])
