"""The Bloch-periodic strip of the plane-wave absorption measurement (docs/absorption.md, 'The
plane-wave measurement'): a strip of the triangular lattice one lattice period wide along a boundary
face, whose sides are Bloch-periodic, u(x + P t) = u(x) exp(i q_t P), so that a plane wave of any
tangential wavenumber q_t (any incidence angle) is exact and laterally infinite.

The face is the left edge (face "x", outward normal -x, along a bond; period P = sqrt(3) D, 2 grains
per lattice spacing D of depth) or the bottom edge (face "y", normal -y, perpendicular to the bonds;
P = D, 1 grain per sqrt(3)/2 D). The boundary under test is built on that face by the code a scene
uses (`geometry.layer` for the graded layer, the dashpot coefficients of `physics.lattice`); the far
end is free. Units SI.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from taichigran.config.scene import Material
from taichigran.geometry import layer as layer_mod
from taichigran.geometry.packing import CONTACT_TOLERANCE, Packing, hexagonal
from taichigran.physics import absorber, lattice

FACES = ("x", "y")
TABLE1 = Material()            # Table 1 grains: the scene defaults


def grains(material: Material) -> tuple[float, float, float]:
    """(Kn (N/m), disk mass m (kg), diameter D (m)) of equal grains of `material`."""
    m = lattice.disk_mass(material.diameter, material.density, material.thickness)
    return material.normal_stiffness, m, material.diameter


def face_geometry(face: str):
    """Outward normal of the face, its tangent, the Bloch period along the tangent and the lattice
    spacing along the normal (both in units of D)."""
    if face == "x":      # left edge: normal -x (along a bond); period 2 rows = sqrt(3) D along y
        return np.array([-1.0, 0.0]), np.array([0.0, 1.0]), math.sqrt(3), 1.0
    return np.array([0.0, -1.0]), np.array([1.0, 0.0]), 1.0, math.sqrt(3) / 2   # bottom edge


def plane_wave(frequency: float, theta_deg: float, wave: str, face: str,
               material: Material = TABLE1) -> lattice.Wave | None:
    """The plane wave of branch `wave` (P or S) at `frequency` (Hz) running into `face` at theta_deg from
    its normal (`lattice.plane_wave`), or None where the lattice carries none."""
    normal, tangent, _, _ = face_geometry(face)
    return lattice.plane_wave(frequency, theta_deg, wave, normal, tangent, *grains(material))


@dataclass
class Strip:
    """A Bloch strip: `ext` (layer.Extended: region grains first), K [2N, 2N] complex stiffness
    (dof ux, uy per grain), K_region (region contacts only), mass [N] (kg), damping [N, 2] (kg/s),
    wall_k [N, 2] (N/m), xi [N] (m, depth into the region from the face)."""
    ext: object
    K: sp.csr_matrix
    K_region: sp.csr_matrix
    mass: np.ndarray
    damping: np.ndarray
    wall_k: np.ndarray
    xi: np.ndarray

    @property
    def n_region(self) -> int:
        return self.ext.n_region

    def energy(self, u: np.ndarray, v: np.ndarray) -> float:
        """Energy (J) of the region's grains and contacts, kinetic 1/2 m |v|^2 plus potential
        1/2 u^H K_region u, for the region's displacements u and velocities v [n_region, 2]."""
        uu = u.reshape(-1)
        pad = np.zeros(self.K_region.shape[0], complex)
        pad[: uu.size] = uu
        pot = 0.5 * np.real(np.vdot(pad, self.K_region @ pad))
        kin = 0.5 * np.sum(self.mass[: self.n_region, None] * np.abs(v) ** 2)
        return float(kin + pot)


def bloch_stiffness(p: Packing, k: float, shift: np.ndarray, phase: float, keep=None) -> sp.csr_matrix:
    """K of the contacts of `p` plus those to the images of its grains at +shift (factor
    exp(i phase)); only springs between grains in `keep` [N] (bool) if given."""
    xy = p.xy
    reach = 2 * p.radius.max() * (1 + CONTACT_TOLERANCE)
    img = cKDTree(xy + shift).query_ball_tree(cKDTree(xy), r=reach) if len(xy) else []
    wi = np.array([i for near in img for i in near], np.int64)              # i touches the image of j
    wj = np.array([j for j, near in enumerate(img) for _ in near], np.int64)
    i = np.concatenate([p.contacts[:, 0], wi])
    j = np.concatenate([p.contacts[:, 1], wj])
    bloch = np.concatenate([np.ones(len(p.contacts)), np.full(len(wi), np.exp(1j * phase))])
    d = np.concatenate([xy[p.contacts[:, 1]] - xy[p.contacts[:, 0]], xy[wj] + shift - xy[wi]])
    if keep is not None:
        ok = keep[i] & keep[j]
        i, j, bloch, d = i[ok], j[ok], bloch[ok], d[ok]
    return lattice.stiffness(len(xy), i, j, d, k, bloch=bloch)


def _region(face: str, cells: int, periods: int, D: float) -> Packing:
    """The modelled region: `cells` lattice spacings deep from the face, `periods` periods wide."""
    if face == "x":
        rows = 2 * periods                 # 2 rows a period
        return hexagonal((cells + 0.5 + 1e-6) * D, (1 + 1e-6) * D + (rows - 1) * math.sqrt(3) / 2 * D, D)
    return hexagonal((periods + 0.5 + 1e-6) * D, (1 + 1e-6) * D + (cells - 1) * math.sqrt(3) / 2 * D, D)


def _boundary(kind: str, ext, face: str, material: Material, mass: np.ndarray, layer_damping: float,
              layer_power: float):
    """damping [N, 2] (kg/s) and wall_k [N, 2] (N/m) of boundary `kind` on the face."""
    p, k = ext.packing, material.normal_stiffness
    damping = np.zeros((p.n, 2))
    wall_k = np.zeros((p.n, 2))
    gaps = p.edge_gaps()[:, 0 if face == "x" else 1]       # to the left or bottom edge
    ax = 0 if face == "x" else 1
    if kind == "rigid":
        wall_k[gaps <= CONTACT_TOLERANCE * p.radius, ax] = k
    elif kind in ("dashpot", "eq11"):
        outer = gaps <= p.radius * (1 + 1e-3)
        if kind == "dashpot":
            c_n = lattice.matched_coefficient(k, mass[0])
            c_t = c_n / math.sqrt(3)
        else:
            c_n = c_t = lattice.eq11_coefficient(material.diameter, material.density, k)
        damping[outer, ax] = c_n
        damping[outer, 1 - ax] = c_t
    elif kind == "layer":
        damping = layer_mod.damping(ext, mass, k, layer_damping, layer_power)[0]
    elif kind != "reference":
        raise ValueError(kind)
    return damping, wall_k


def strip(face: str, depth: float, kind: str, material: Material = TABLE1, q_t: float = 0.0, *,
          layer_grains: int = 0, layer_damping: float = absorber.DEFAULT_DAMPING,
          layer_power: float = absorber.DEFAULT_POWER, extension: int = 0, periods: int = 1) -> Strip:
    """A Bloch strip whose region reaches `depth` (m) from the face, with boundary `kind` on the face
    (rigid, dashpot, eq11, layer, or "reference": `extension` undamped lattice spacings beyond it),
    `periods` lattice periods wide (1 for the measurement; more to check the Bloch sides)."""
    D = material.diameter
    _, tangent, period_d, spacing_d = face_geometry(face)
    cells = max(int(math.ceil(depth / (spacing_d * D))) + 1, 4)
    side = "left" if face == "x" else "bottom"
    grow = {"layer": layer_grains, "reference": extension}.get(kind, 0)
    ext = layer_mod.extend(_region(face, cells, periods, D), grow, D, sides=(side,))
    p = ext.packing
    assert ext.n_region == (2 if face == "x" else 1) * cells * periods, "lattice periods of the strip"

    mass = np.full(p.n, grains(material)[1])
    shift = tangent * period_d * D * periods
    phase = q_t * period_d * D * periods
    K = bloch_stiffness(p, material.normal_stiffness, shift, phase)
    keep = np.arange(p.n) < ext.n_region
    K_region = bloch_stiffness(p, material.normal_stiffness, shift, phase, keep=keep)
    damping, wall_k = _boundary(kind, ext, face, material, mass, layer_damping, layer_power)
    face_line = ext.inner[0] if face == "x" else ext.inner[1]
    xi = (p.xy[:, 0] if face == "x" else p.xy[:, 1]) - face_line
    return Strip(ext=ext, K=K, K_region=K_region, mass=mass, damping=damping, wall_k=wall_k, xi=xi)
