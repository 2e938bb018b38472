"""Packings: grain rest positions and radii, the contact network of grains touching at rest, and the
grains on the domain's edges. NumPy only.

The triangular (hexagonal) packing of the paper (Fig. 2): rows of touching disks of diameter D,
spacing D along x, rows sqrt(3)/2 D apart, odd rows shifted by D/2; the first grain of an even row
touches x = 0 and the first row touches y = 0. Random vacancies (porosity) are removed with a seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

CONTACT_TOLERANCE = 1e-6   # relative gap below which two grains (or a grain and a wall) touch


@dataclass(frozen=True)
class Packing:
    """xy [N, 2] (m) rest positions; radius [N] (m); contacts [M, 2] grain index pairs (i < j);
    overlap [M] (m) rest overlap R_i + R_j - |x_j - x_i| (0 for a lattice); box (x0, y0, x1, y1) (m):
    the domain, whose edges touch the outermost grains."""
    xy: np.ndarray
    radius: np.ndarray
    contacts: np.ndarray
    overlap: np.ndarray
    box: tuple

    @property
    def n(self) -> int:
        return len(self.radius)

    def nearest(self, point) -> int:
        """Index of the grain whose centre is nearest `point` (m)."""
        return int(np.argmin(np.sum((self.xy - np.asarray(point)) ** 2, axis=1)))

    def edge_gaps(self) -> np.ndarray:
        """[N, 4] gap (m) between each grain's surface and the left, bottom, right, top edge of the box."""
        x0, y0, x1, y1 = self.box
        x, y, r = self.xy[:, 0], self.xy[:, 1], self.radius
        return np.stack([x - r - x0, y - r - y0, x1 - x - r, y1 - y - r], axis=1)

    def coordination(self) -> np.ndarray:
        """Number of contacts per grain [N]."""
        return np.bincount(self.contacts.ravel(), minlength=self.n)


def hexagonal(width: float, height: float, diameter: float, vacancy_fraction: float = 0.0,
              seed: int = 1) -> Packing:
    """Triangular packing of equal disks filling [0, width] x [0, height] (m). Its contacts are the
    lattice's nearest neighbours (`lattice_pairs`), the pairs `touching_pairs` would find, in O(N)."""
    r = diameter / 2
    dy = np.sqrt(3) / 2 * diameter
    cols = lattice_rows(width, height, diameter)
    xy = []
    for j, count in enumerate(cols):
        x_first = r + (diameter / 2 if j % 2 else 0.0)
        x = x_first + diameter * np.arange(count)
        xy.append(np.column_stack([x, np.full(count, r + j * dy)]))
    xy = np.concatenate(xy)
    pairs = lattice_pairs(np.array(cols))
    if vacancy_fraction > 0:
        rng = np.random.default_rng(seed)
        keep = rng.random(len(xy)) >= vacancy_fraction
        xy = xy[keep]
        new_index = np.cumsum(keep) - 1
        pairs = new_index[pairs[np.all(keep[pairs], axis=1)]]
    radius = np.full(len(xy), r)
    contacts, overlap = _touching(xy, radius, pairs)
    box = (0.0, 0.0, float(np.max(xy[:, 0] + radius)), float(np.max(xy[:, 1] + radius)))
    return Packing(xy=xy, radius=radius, contacts=contacts, overlap=overlap, box=box)


def lattice_rows(width: float, height: float, diameter: float) -> list[int]:
    """Grains in each row of `hexagonal`'s lattice (before vacancies): its size, known before it is built."""
    r, dy = diameter / 2, np.sqrt(3) / 2 * diameter
    rows = int(np.floor((height - diameter) / dy * (1 + 1e-12))) + 1
    return [int(np.floor((width - r - (r + (diameter / 2 if j % 2 else 0.0))) / diameter * (1 + 1e-12))) + 1
            for j in range(rows)]


def lattice_pairs(cols: np.ndarray) -> np.ndarray:
    """The nearest-neighbour pairs (i < j) [M, 2], sorted, of `hexagonal`'s lattice with cols[j] grains
    in row j (numbered row by row): grain c of row j touches c + 1 in its row and, in row j + 1 (odd
    rows shifted by D/2), c - 1 and c from an even row, c and c + 1 from an odd one."""
    start = np.concatenate([[0], np.cumsum(cols)])
    row = np.repeat(np.arange(len(cols)), cols)
    c = np.arange(start[-1]) - start[row]
    above = np.minimum(row + 1, len(cols) - 1)
    up_cols = np.where(row + 1 < len(cols), cols[above], 0)
    left = c - 1 + row % 2                       # the upper-left neighbour's column in row j + 1
    # the right, upper-left and upper-right neighbours, where they exist
    j = np.stack([start[row] + c + 1, start[above] + left, start[above] + left + 1], axis=1)
    ok = np.stack([c + 1 < cols[row], (left >= 0) & (left < up_cols), left + 1 < up_cols], axis=1)
    i = np.broadcast_to(np.arange(start[-1])[:, None], j.shape)
    return np.column_stack([i[ok], j[ok]])


def touching_pairs(xy: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of grains in contact at rest (gap below CONTACT_TOLERANCE of the radii), with overlaps."""
    tree = cKDTree(xy)
    pairs = tree.query_pairs(r=2 * radius.max() * (1 + CONTACT_TOLERANCE), output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros((0, 2), np.int64), np.zeros(0)
    contacts, overlap = _touching(xy, radius, np.sort(pairs, axis=1))
    order = np.lexsort((contacts[:, 1], contacts[:, 0]))
    return contacts[order], overlap[order]


def _touching(xy: np.ndarray, radius: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The candidate `pairs` (i < j) that touch, and their rest overlaps R_i + R_j - |x_j - x_i| (m)."""
    dist = np.linalg.norm(xy[pairs[:, 1]] - xy[pairs[:, 0]], axis=1)
    reach = radius[pairs[:, 0]] + radius[pairs[:, 1]]
    touching = dist <= reach * (1 + CONTACT_TOLERANCE)
    return pairs[touching], np.maximum(reach[touching] - dist[touching], 0.0)
