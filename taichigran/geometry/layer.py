"""The graded damping layer (``[boundary] kind = "layer"``): grains added outside the modelled region,
mass-proportional damping that grows smoothly into the layer, and the matched dashpot on the last
grains. NumPy only (docs/model.md, 'Graded damping layer'; measured in docs/absorption.md).

The layer continues the triangular lattice of the packing by `grains` columns (spacing D) to the left
and right and `grains` rows (spacing sqrt(3)/2 D) below and above, corners included. The grains of the
modelled region keep their index (they come first), position and contacts; the layer's grains are
appended. Per layer grain, with d_s its depth beyond side s in lattice spacings (0 on the region's
outermost grains, `grains` on the last ones) and L = `grains`:

    gamma = gamma_max sum_s (d_s / L)^p          (1/s; two sides add up in the corners)
    damping = gamma m along x and y              (kg/s, the solver's diagonal dashpot [N, 2])
    + c = sqrt(Kn m) along the normal, c / sqrt(3) along the tangent on the outermost grains

Any other packing (jittered, random, with vacancies or not) is continued by its own mirror images
(`mirrored`): the region reflected across each edge of its box, and again across the images' far edges,
out to `grains` mean diameters D beyond the box, corners included. The band is the region's own kind of
packing (size distribution, porosity, coordination, fabric and vacancies by construction); the region
keeps its grains, indices, contacts and rest overlaps; a grain that touched a wall now touches its own
image across that edge, with the wall's rest overlap (half their overlap, the rest force it had on the
wall). Depths are then in D on both axes, from the box edges moved in by R = D/2.

gamma_max is given in units of sqrt(Kn / m) (`damping`); the defaults follow the source frequency
(`physics.absorber.defaults`: 60 grains and 0.2 for a 400 kHz source with Table 1 grains). The solver
integrates the damping semi-implicitly in velocity, stable for any gamma; the ramp (p = 2) keeps the
reflection off its own gradient small.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from taichigran.geometry.packing import CONTACT_TOLERANCE, Packing, touching_pairs
from taichigran.physics import lattice
from taichigran.physics.absorber import DEFAULT_DAMPING, DEFAULT_POWER

SIDES = ("left", "bottom", "right", "top")


@dataclass(frozen=True)
class Lattice:
    """The triangular lattice of a hexagonal packing: x = x0 + (j % 2) D / 2 + i D, y = y0 + j dy."""
    x0: float
    y0: float
    diameter: float

    @property
    def dy(self) -> float:
        return math.sqrt(3) / 2 * self.diameter

    def indices(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        j = np.rint((xy[:, 1] - self.y0) / self.dy).astype(np.int64)
        i = np.rint((xy[:, 0] - self.x0 - (j % 2) * self.diameter / 2) / self.diameter).astype(np.int64)
        return i, j

    def xy(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        return np.column_stack([self.x0 + (j % 2) * self.diameter / 2 + i * self.diameter,
                                self.y0 + j * self.dy])


def lattice_of(packing: Packing, diameter: float) -> Lattice:
    """The lattice a hexagonal packing lies on; ValueError if its grains are not on one."""
    r = diameter / 2
    if not np.allclose(packing.radius, r, rtol=1e-9):
        raise ValueError("a damping layer needs equal grains on a triangular lattice")
    lat = Lattice(x0=packing.box[0] + r, y0=packing.box[1] + r, diameter=diameter)
    i, j = lat.indices(packing.xy)
    if not np.allclose(lat.xy(i, j), packing.xy, atol=1e-6 * diameter):
        raise ValueError("a damping layer needs the grains on a triangular lattice (hexagonal packing)")
    return lat


@dataclass(frozen=True)
class Extended:
    """A packing grown by a layer: `packing` (region grains first), `n_region` of them, the lines the
    depth is counted from `inner` (x_min, y_min, x_max, y_max, m: the region's outermost grain centres),
    the depth unit along x and y `spacing` (m), the layer's thickness in those units and its sides."""
    packing: Packing
    n_region: int
    inner: tuple
    spacing: tuple
    grains: int
    sides: tuple


def _region_sites(width: float, height: float, diameter: float):
    """Row range and per-parity column ranges of `packing.hexagonal(width, height, diameter)`."""
    r, dy = diameter / 2, math.sqrt(3) / 2 * diameter
    rows = int(np.floor((height - diameter) / dy * (1 + 1e-12))) + 1
    cols = [int(np.floor((width - r - (r + par * r)) / diameter * (1 + 1e-12))) + 1 for par in (0, 1)]
    return (0, rows - 1), [(0, cols[0] - 1), (0, cols[1] - 1)]


def extend(packing: Packing, grains: int, diameter: float, sides: tuple = SIDES,
           region: tuple | None = None) -> Extended:
    """Grow `packing` by a layer `grains` deep on each of `sides`: the triangular lattice continued
    (`continued`) when its grains lie on one, else its mirror images (`mirrored`)."""
    if on_lattice(packing, diameter, region):
        return continued(packing, grains, diameter, sides, region)
    return mirrored(packing, grains, diameter, sides)


def on_lattice(packing: Packing, diameter: float, region: tuple | None = None) -> bool:
    """Whether the grains are equal disks on a triangular lattice (that of `packing.hexagonal` when
    the scene's `region` (width, height) is given)."""
    if not np.allclose(packing.radius, diameter / 2, rtol=1e-9):
        return False
    if region is None:
        try:
            lattice_of(packing, diameter)
        except ValueError:
            return False
        return True
    lat = Lattice(x0=diameter / 2, y0=diameter / 2, diameter=diameter)
    return bool(np.allclose(lat.xy(*lat.indices(packing.xy)), packing.xy, atol=1e-6 * diameter))


def continued(packing: Packing, grains: int, diameter: float, sides: tuple = SIDES,
              region: tuple | None = None) -> Extended:
    """Grow a hexagonal `packing` by `grains` lattice columns/rows on each of `sides` (left, bottom,
    right, top). Existing grains keep index and position; new ones (no vacancies) are appended; the
    box is the new outer edge. Rows outside the region span the region's columns, plus the left/right
    layers where those are grown too (corners). `region` = (width, height) (m) of the scene's
    hexagonal packing gives the lattice sites exactly, vacancies or not; without it they are taken
    from the grains present."""
    n = int(grains)
    grow = {s: (n if s in sides else 0) for s in SIDES}
    if region is not None:
        lat = Lattice(x0=diameter / 2, y0=diameter / 2, diameter=diameter)   # packing.hexagonal's
        i, j = lat.indices(packing.xy)
        if not np.allclose(lat.xy(i, j), packing.xy, atol=1e-6 * diameter):
            raise ValueError("a damping layer needs the grains on a triangular lattice (hexagonal packing)")
        (j_lo, j_hi), col_range = _region_sites(region[0], region[1], diameter)
    else:
        lat = lattice_of(packing, diameter)
        i, j = lat.indices(packing.xy)
        j_lo, j_hi = int(j.min()), int(j.max())
        col_range = []
        for par in (0, 1):
            same = i[(j % 2) == par] if np.any((j % 2) == par) else i
            col_range.append((int(same.min()), int(same.max())))
    new = []
    for row in range(j_lo - grow["bottom"], j_hi + grow["top"] + 1):
        i_lo, i_hi = col_range[row % 2]
        cols = np.arange(i_lo - grow["left"], i_hi + grow["right"] + 1)
        if j_lo <= row <= j_hi:
            cols = cols[(cols < i_lo) | (cols > i_hi)]
        new.append(np.column_stack([cols, np.full(len(cols), row)]))
    new = np.concatenate(new) if new else np.zeros((0, 2), np.int64)
    xy = np.concatenate([packing.xy, lat.xy(new[:, 0], new[:, 1])])
    radius = np.full(len(xy), diameter / 2)
    contacts, overlap = touching_pairs(xy, radius)
    r = diameter / 2
    box = (float(np.min(xy[:, 0]) - r), float(np.min(xy[:, 1]) - r),
           float(np.max(xy[:, 0]) + r), float(np.max(xy[:, 1]) + r))
    sites = lat.xy(np.array([col_range[j_lo % 2][0], col_range[(j_lo + 1) % 2][0],
                             col_range[j_lo % 2][1], col_range[(j_lo + 1) % 2][1]]),
                   np.array([j_lo, j_lo + 1, j_lo, j_lo + 1]))
    inner = (float(sites[:, 0].min()), lat.xy(np.array([0]), np.array([j_lo]))[0, 1],
             float(sites[:, 0].max()), lat.xy(np.array([0]), np.array([j_hi]))[0, 1])
    return Extended(Packing(xy=xy, radius=radius, contacts=contacts, overlap=overlap, box=box),
                    n_region=packing.n, inner=inner, spacing=(lat.diameter, lat.dy), grains=n,
                    sides=tuple(sides))


# ----------------------------------------------------------------------------------------------
# Any packing: the band of its mirror images


def _fold(x: np.ndarray, lo: float, hi: float, tile: int) -> np.ndarray:
    """Coordinate of x in [lo, hi] in the mirror tile `tile` (0 the region, 1 its image across hi,
    -1 across lo, 2 the image of 1 across its far edge, ...)."""
    width = hi - lo
    return x + tile * width if tile % 2 == 0 else (lo + hi - x) + tile * width


def _tiles(lo: float, hi: float, below: float, above: float) -> range:
    """Mirror tiles that reach `below` under lo and `above` over hi."""
    width = hi - lo
    return range(-int(math.ceil(below / width)), int(math.ceil(above / width)) + 1)


def _images(packing: Packing, outer: tuple, grow: dict):
    """The region's mirror images with centres inside `outer` (region first): xy [N, 2] (m), the
    region grain each is the image of [N], and its tile number [N] (0 the region)."""
    x0, y0, x1, y1 = packing.box
    xy, source, tile = [packing.xy], [np.arange(packing.n)], [np.zeros(packing.n, np.int64)]
    others = [(a, b) for a in _tiles(x0, x1, grow["left"], grow["right"])
              for b in _tiles(y0, y1, grow["bottom"], grow["top"]) if (a, b) != (0, 0)]
    for number, (a, b) in enumerate(others, start=1):
        im = np.column_stack([_fold(packing.xy[:, 0], x0, x1, a), _fold(packing.xy[:, 1], y0, y1, b)])
        inside = ((im[:, 0] >= outer[0]) & (im[:, 0] <= outer[2])
                  & (im[:, 1] >= outer[1]) & (im[:, 1] <= outer[3]))
        xy.append(im[inside])
        source.append(np.nonzero(inside)[0])
        tile.append(np.full(np.count_nonzero(inside), number))
    return np.concatenate(xy), np.concatenate(source), np.concatenate(tile)


def _mirror_contacts(packing: Packing, xy: np.ndarray, radius: np.ndarray, source: np.ndarray,
                     tile: np.ndarray):
    """Contacts of the mirrored packing [M, 2] and rest overlaps [M] (m): inside each tile the
    region's own (images of its contacts and overlaps); across tiles the grains touching (gap below
    CONTACT_TOLERANCE, the walls' rule) with half their overlap, a grain's wall overlap."""
    inside, ov_inside = [], []
    for t in np.unique(tile):
        g = np.full(packing.n, -1)
        members = np.nonzero(tile == t)[0]
        g[source[members]] = members
        pair = g[packing.contacts]
        both = np.all(pair >= 0, axis=1)
        inside.append(pair[both])
        ov_inside.append(packing.overlap[both])
    pairs = cKDTree(xy).query_pairs(r=2 * radius.max() * (1 + CONTACT_TOLERANCE), output_type="ndarray")
    pairs = pairs[tile[pairs[:, 0]] != tile[pairs[:, 1]]] if len(pairs) else np.zeros((0, 2), np.int64)
    dist = np.linalg.norm(xy[pairs[:, 1]] - xy[pairs[:, 0]], axis=1)
    reach = radius[pairs[:, 0]] + radius[pairs[:, 1]]
    touching = dist <= reach * (1 + CONTACT_TOLERANCE)
    contacts = np.sort(np.concatenate(inside + [pairs[touching]]), axis=1)
    overlap = np.concatenate(ov_inside + [np.maximum(reach[touching] - dist[touching], 0.0) / 2])
    return contacts, overlap


def _without_rattlers(n_region: int, xy, radius, contacts, overlap):
    """Remove band grains (index >= n_region) with fewer than two contacts, repeatedly (the band's
    cut edge); the region is never touched. Returns xy, radius, contacts (i < j, sorted), overlap."""
    keep = np.ones(len(radius), bool)
    while True:
        live = keep[contacts[:, 0]] & keep[contacts[:, 1]]
        count = np.bincount(contacts[live].ravel(), minlength=len(radius))
        rattler = keep & (count < 2)
        rattler[:n_region] = False
        if not rattler.any():
            break
        keep &= ~rattler
    index = np.cumsum(keep) - 1
    contacts, overlap = index[contacts[live]], overlap[live]
    order = np.lexsort((contacts[:, 1], contacts[:, 0]))
    return xy[keep], radius[keep], contacts[order], overlap[order]


def mirrored(packing: Packing, grains: int, diameter: float, sides: tuple = SIDES) -> Extended:
    """Grow any `packing` by its mirror images, `grains` mean diameters D beyond each of `sides` of
    its box (module docstring). The region's grains come first, unchanged, with their contacts."""
    x0, y0, x1, y1 = packing.box
    grow = {s: (grains * diameter if s in sides else 0.0) for s in SIDES}
    outer = (x0 - grow["left"], y0 - grow["bottom"], x1 + grow["right"], y1 + grow["top"])
    xy, source, tile = _images(packing, outer, grow)
    radius = packing.radius[source]
    contacts, overlap = _mirror_contacts(packing, xy, radius, source, tile)
    xy, radius, contacts, overlap = _without_rattlers(packing.n, xy, radius, contacts, overlap)
    r = diameter / 2
    return Extended(Packing(xy=xy, radius=radius, contacts=contacts, overlap=overlap, box=outer),
                    n_region=packing.n, inner=(x0 + r, y0 + r, x1 - r, y1 - r),
                    spacing=(diameter, diameter), grains=int(grains), sides=tuple(sides))


def depth(ext: Extended) -> np.ndarray:
    """[N, 4] depth of each grain beyond the region's left, bottom, right, top outermost grain
    centres, in `ext.spacing` (the lattice's D along x, sqrt(3)/2 D along y; D for a mirrored band);
    0 inside; only grown sides."""
    xy, (x_lo, y_lo, x_hi, y_hi) = ext.packing.xy, ext.inner
    sx, sy = ext.spacing
    d = np.stack([(x_lo - xy[:, 0]) / sx, (y_lo - xy[:, 1]) / sy,
                  (xy[:, 0] - x_hi) / sx, (xy[:, 1] - y_hi) / sy], axis=1)
    d = np.clip(d, 0.0, None)
    for e, s in enumerate(SIDES):
        if s not in ext.sides:
            d[:, e] = 0.0
    d[: ext.n_region] = 0.0
    return d


def damping(ext: Extended, mass: np.ndarray, k_n: float, gamma_max: float = DEFAULT_DAMPING,
            power: float = DEFAULT_POWER, end_dashpot: bool = True) -> tuple[np.ndarray, np.ndarray, float]:
    """Per-grain dashpots [N, 2] (kg/s) of the layer, the boundary flags [N] (1 on layer grains)
    and the end dashpot's normal coefficient c = sqrt(Kn m) (kg/s). gamma_max in sqrt(Kn / m)."""
    m0 = float(np.median(mass))
    g_max = gamma_max * math.sqrt(k_n / m0)                       # 1/s
    d = depth(ext)
    L = max(ext.grains, 1)
    gamma = g_max * np.sum(np.clip(d / L, 0.0, 1.0) ** power, axis=1)
    out = np.repeat((gamma * mass)[:, None], 2, axis=1)
    c_n = lattice.matched_coefficient(k_n, m0)
    if end_dashpot:
        gaps = ext.packing.edge_gaps()
        r = ext.packing.radius
        for e, (side, ax) in enumerate(zip(SIDES, (0, 1, 0, 1))):
            if side not in ext.sides:
                continue
            outer = gaps[:, e] <= r * (1 + 1e-3)
            out[outer, ax] += c_n
            out[outer, 1 - ax] += c_n / math.sqrt(3)
    flags = np.zeros(ext.packing.n, np.int8)
    flags[ext.n_region:] = 1
    return out, flags, c_n
