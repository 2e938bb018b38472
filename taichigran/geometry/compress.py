"""Disordered packings compressed to a confining pressure with Hertz contacts, and the long-wave moduli of
the linearised packing (docs/contacts.md, 'Disordered packings under pressure'). NumPy/SciPy only.

The start is a relaxed jittered or random packing (`geometry.disorder.generate`: FIRE, linear springs,
frictionless, rigid walls). Its box is then scaled about its centre by (1 - strain) and, at each
strain, the grains are moved to the minimum of the Hertz energy (frictionless, rigid frictionless
walls; grain-wall contacts with R* = R and the rigid wall's E* = 2 G / (1 - nu)) by damped Newton steps
on the analytic Hessian, the contacts found afresh at every step, until the largest net force on a grain
is below TOLERANCE x the mean contact force. The strain is servo-controlled (secant on log p) until
the walls' mean pressure is the target to PRESSURE_TOLERANCE: contacts close as it rises. Where the
secant does not get there in MAX_SERVO strains (a loose packing whose walls lose contact, then an
overshoot), the strain is bracketed and halved instead; a compression that still fails is an error,
never a packing.

Units inside: lengths in the mean diameter D, forces in E* D^2 (E* of two grains), so the Hertz
energy of a contact is 8/15 sqrt(R*) delta^(5/2) and its force 4/3 sqrt(R*) delta^(3/2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from taichigran.physics import hertz
from taichigran.physics import lattice as theory

TOLERANCE = 1e-7              # equilibrium: max |net force| / mean contact force
EXACT_BELOW = 1e-2            # residual below which Newton takes the exact Hessian (prestress included)
PRESSURE_TOLERANCE = 1e-4     # servo: |p / target - 1|
MAX_NEWTON = 200
MAX_SERVO = 40
WALL_E = 2.0                  # E* of a grain on a rigid wall, in units of E* of two grains


@dataclass(frozen=True)
class Compressed:
    """A packing at rest under pressure (SI): xy [N, 2] m, radius [N] m, box, the grain contacts
    [M, 2], their overlaps [M] m and forces [M] N, the wall overlaps [N, 4] m (left, bottom, right,
    top), the walls' pressure (Pa) and the residual force (max |net force| / mean contact force)."""
    xy: np.ndarray
    radius: np.ndarray
    box: tuple
    contacts: np.ndarray
    overlap: np.ndarray
    force: np.ndarray
    wall_overlap: np.ndarray
    pressure: float
    residual: float
    strain: float


def _contacts(xy, r):
    pairs = cKDTree(xy).query_pairs(2 * r.max(), output_type="ndarray")
    pairs = np.sort(pairs, axis=1) if len(pairs) else np.zeros((0, 2), np.int64)
    d = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    dist = np.linalg.norm(d, axis=1)
    ov = r[pairs[:, 0]] + r[pairs[:, 1]] - dist
    keep = ov > 0
    return pairs[keep], d[keep], dist[keep], ov[keep]


def _walls(xy, r, box):
    """[N, 4] wall overlaps (left, bottom, right, top), lengths in D."""
    x0, y0, x1, y1 = box
    gaps = np.stack([xy[:, 0] - r - x0, xy[:, 1] - r - y0, x1 - xy[:, 0] - r, y1 - xy[:, 1] - r], axis=1)
    return np.maximum(-gaps, 0.0)


def _energy(xy, r, box) -> float:
    """The Hertz energy of grains and walls (E* D^3)."""
    pairs, _, _, ov = _contacts(xy, r)
    r_eff = r[pairs[:, 0]] * r[pairs[:, 1]] / (r[pairs[:, 0]] + r[pairs[:, 1]])
    wov = _walls(xy, r, box)
    return float(np.sum(8 / 15 * np.sqrt(r_eff) * ov ** 2.5)
                 + np.sum(WALL_E * 8 / 15 * np.sqrt(r[:, None]) * wov ** 2.5))


def _state(xy, r, box, exact: bool = True):
    """Net force [N, 2], the Hessian (sparse [2N, 2N]; not `exact`: without its negative prestress
    part, positive semi-definite, so that a step far from the minimum goes downhill) and the contact
    data, in D and E* D^2."""
    pairs, d, dist, ov = _contacts(xy, r)
    i, j = pairs.T if len(pairs) else (np.zeros(0, int), np.zeros(0, int))
    r_eff = r[i] * r[j] / (r[i] + r[j])
    f = 4 / 3 * np.sqrt(r_eff) * ov ** 1.5
    k = 2 * np.sqrt(r_eff * ov)
    n = d / dist[:, None]
    force = np.zeros_like(xy)
    np.add.at(force, i, -f[:, None] * n)
    np.add.at(force, j, f[:, None] * n)
    wov = _walls(xy, r, box)
    fw = WALL_E * 4 / 3 * np.sqrt(r[:, None]) * wov ** 1.5
    kw = WALL_E * 2 * np.sqrt(r[:, None] * wov)
    force[:, 0] += fw[:, 0] - fw[:, 2]
    force[:, 1] += fw[:, 1] - fw[:, 3]
    hess = theory.stiffness(len(r), i, j, d, k, k_g=-f / dist if exact else None,
                            diagonal=np.stack([kw[:, 0] + kw[:, 2], kw[:, 1] + kw[:, 3]], axis=1).ravel())
    return force, hess, (pairs, ov, f, wov, fw)


def relax(xy, r, box, tolerance: float = TOLERANCE):
    """Newton steps to the Hertz energy minimum in `box` (lengths in D); returns xy and the residual."""
    xy = xy.copy()
    energy, residual = _energy(xy, r, box), np.inf
    for _ in range(MAX_NEWTON):
        force, hess, (_, _, f, _, fw) = _state(xy, r, box, exact=residual < EXACT_BELOW)
        scale = np.mean(np.concatenate([f, fw[fw > 0]])) if len(f) else 1.0
        residual = float(np.max(np.linalg.norm(force, axis=1)) / scale)
        if residual < tolerance:
            break
        shift = 1e-6 * float(hess.diagonal().mean())
        step = spla.spsolve((hess + shift * sp.identity(hess.shape[0])).tocsc(), force.ravel()).reshape(-1, 2)
        step *= min(1.0, 0.02 / max(float(np.max(np.abs(step))), 1e-300))     # at most 0.02 D a step
        for _ in range(30):                # backtrack until the energy falls
            trial = xy + step
            new = _energy(trial, r, box)
            if new <= energy:
                break
            step *= 0.5
        xy, energy = trial, new
    return xy, residual


def _pressure(xy, r, box) -> float:
    """The walls' mean pressure (2D stress, E* D units: force per length D)."""
    x0, y0, x1, y1 = box
    fw = WALL_E * 4 / 3 * np.sqrt(r[:, None]) * _walls(xy, r, box) ** 1.5
    return float((fw[:, 0].sum() + fw[:, 2].sum()) / (2 * (y1 - y0))
                 + (fw[:, 1].sum() + fw[:, 3].sum()) / (2 * (x1 - x0))) / 2


def _scaled(box, strain):
    x0, y0, x1, y1 = box
    cx, cy, s = (x0 + x1) / 2, (y0 + y1) / 2, 1 - strain
    return (cx + s * (x0 - cx), cy + s * (y0 - cy), cx + s * (x1 - cx), cy + s * (y1 - cy))


def compress(xy, radius, box, pressure: float, thickness: float, shear_modulus: float, poisson_ratio: float,
             *, start_strain: float = 0.0) -> Compressed:
    """The packing (xy [N, 2], radius [N], box; m) at rest with its walls at `pressure` (Pa, on a layer
    of `thickness` m), by the servo above."""
    D = 2 * float(np.mean(radius))
    e_eff = hertz.effective_modulus(shear_modulus, poisson_ratio)
    target = pressure * thickness / (e_eff * D)          # 2D stress in E* D
    x, r, b0 = xy / D, radius / D, tuple(v / D for v in box)
    centre = np.array([(b0[0] + b0[2]) / 2, (b0[1] + b0[3]) / 2])
    history = [(0.0, None, x)]
    strain = start_strain + _affine_guess(x, r, b0, target)
    for _ in range(MAX_SERVO):
        x, residual, p, b = _at(strain, history[-1], r, b0, centre)
        history.append((strain, p, x))
        history = [h for h in history if h[1] is not None]
        if _reached(p, target):
            break
        strain = _next_strain(history, target)
    else:                                  # the secant wandered (walls lost, then overshot): bracket it
        x, residual, p, b, strain = _bisect(history, target, r, b0, centre)
    return _result(x, r, b, D, e_eff, p * e_eff * D / thickness, residual, strain)


def _reached(p, target) -> bool:
    return p > 0 and abs(p / target - 1) < PRESSURE_TOLERANCE


def _at(strain, start, r, b0, centre):
    """(x, residual, pressure, box) at equilibrium at `strain`, from the state `start` (strain, p, x)
    scaled affinely to it."""
    b = _scaled(b0, strain)
    s = (1 - strain) / (1 - start[0])
    x = centre + (start[2] - centre) * s
    x, residual = relax(x, r, b)
    return x, residual, _pressure(x, r, b), b


def _bisect(history, target, r, b0, centre):
    """The strain between the largest below the target pressure and the smallest above it, halved
    (from the state below, scaled) until the walls carry the target; the states of `history` as the
    first bracket, the strain raised from the highest tried until a state lies above. RuntimeError
    where MAX_SERVO more steps do not reach it."""
    tried = list(history)
    for _ in range(2 * MAX_SERVO):
        below = max((h for h in tried if h[1] < target), key=lambda h: h[0], default=None)
        above = min((h for h in tried if h[1] >= target), key=lambda h: h[0], default=None)
        start = below or min(tried, key=lambda h: h[0])
        strain = (below[0] + above[0]) / 2 if below and above else max(h[0] for h in tried) + 2e-3
        if any(abs(strain - h[0]) < 1e-12 for h in tried):      # no bracket left to halve
            break
        x, residual, p, b = _at(strain, start, r, b0, centre)
        if _reached(p, target):
            return x, residual, p, b, strain
        tried.append((strain, p, x))
    raise RuntimeError(f"compression: the walls did not reach the pressure (target {target:.4g} E* D) "
                       f"at strains {min(h[0] for h in tried):.4g} to {max(h[0] for h in tried):.4g}")


def _affine_guess(x, r, box, target) -> float:
    """The strain that would bring the contacts' mean overlap to the lattice's at `target` if the
    packing deformed affinely (an overlap grows by about the strain times D)."""
    ov = _contacts(x, r)[3]
    want = float(hertz.overlap_of_force(target / np.sqrt(3), 0.25, 1.0))   # lattice: f0 = p L / sqrt 3
    return want - (float(np.mean(ov)) if len(ov) else 0.0)


def _next_strain(history, target):
    """Secant on p^(2/3) against strain (nearly linear: the overlaps grow with the strain and
    p ~ overlap^(3/2)); from one state, the affine guess; halfway back when the walls lost contact."""
    s2, p2, x2 = history[-1]
    loaded = [(s, p) for s, p, _ in history if p > 0]
    if p2 <= 0:
        return (s2 + max(s for s, _ in loaded)) / 2 if loaded else s2 + 1e-3
    if len(loaded) < 2:
        return s2 + 0.5 * (float(hertz.overlap_of_force(target / np.sqrt(3), 0.25, 1.0))
                           - float(hertz.overlap_of_force(p2 / np.sqrt(3), 0.25, 1.0)))
    (s1, p1), (s2, p2) = loaded[-2], loaded[-1]
    y1, y2, yt = p1 ** (2 / 3), p2 ** (2 / 3), target ** (2 / 3)
    if y1 == y2:
        return s2 + 1e-5
    return float(s2 + (s2 - s1) / (y2 - y1) * (yt - y2))


def _result(x, r, b, D, e_eff, pressure, residual, strain) -> Compressed:
    _, _, (pairs, ov, f, wov, _) = _state(x, r, b)
    return Compressed(xy=x * D, radius=r * D, box=tuple(v * D for v in b), contacts=pairs, overlap=ov * D,
                      force=f * e_eff * D ** 2, wall_overlap=wov * D, pressure=pressure, residual=residual,
                      strain=strain)


# ----------------------------------------------------------------------------------------------
# The linearised packing and its long-wave moduli


def springs(c: Compressed, shear_modulus: float, poisson_ratio: float) -> dict:
    """Each grain contact's k_n, k_t (Mindlin) and k_g = -f0 / L (N/m) from its overlap and force, and
    each grain's wall stiffness k_w [N, 4] (N/m; R* = R, the rigid wall's E* = 2 G / (1 - nu))."""
    i, j = c.contacts.T
    r_eff = c.radius[i] * c.radius[j] / (c.radius[i] + c.radius[j])
    e_eff = hertz.effective_modulus(shear_modulus, poisson_ratio)
    g_eff = hertz.effective_shear(shear_modulus, poisson_ratio)
    length = np.linalg.norm(c.xy[j] - c.xy[i], axis=1)
    return {"k_n": 2 * e_eff * np.sqrt(r_eff * c.overlap), "k_t": 8 * g_eff * np.sqrt(r_eff * c.overlap),
            "k_g": -c.force / length,
            "k_w": WALL_E * 2 * e_eff * np.sqrt(c.radius[:, None] * c.wall_overlap)}


def _bearing(c: Compressed) -> np.ndarray:
    """Grains in the force network: rattlers (fewer than 2 contacts, walls included) removed repeatedly."""
    keep = np.ones(len(c.radius), bool)
    walls = np.count_nonzero(c.wall_overlap > 0, axis=1)
    while True:
        live = keep[c.contacts[:, 0]] & keep[c.contacts[:, 1]]
        count = np.bincount(c.contacts[live].ravel(), minlength=len(keep)) + walls
        drop = keep & (count < 2)
        if not drop.any():
            return keep
        keep &= ~drop


def moduli(c: Compressed, thickness: float, shear_modulus: float, poisson_ratio: float, density: float) -> dict:
    """The long-wave P modulus M = lambda + 2 mu and shear modulus mu (Pa) of the linearised packing
    (normal, Mindlin and prestress springs, grains rotating), from two static loadings: the x walls and
    then the y walls moved in by 1e-3 of the contacts' mean overlap, the grains relaxing (non-affinely)
    in K u = f; stress from the walls' force changes, strain from the mean displacement of the grains
    on each wall (no wall compliance), M and lambda by least squares over
    P_x = M e_x + lambda e_y, P_y = lambda e_x + M e_y. Speeds with the density of all grains;
    coordination Z of the force network (rattlers left out)."""
    keep = _bearing(c)
    idx = -np.ones(len(keep), int)
    idx[keep] = np.arange(np.count_nonzero(keep))
    live = keep[c.contacts[:, 0]] & keep[c.contacts[:, 1]]
    s = springs(c, shear_modulus, poisson_ratio)
    i, j = idx[c.contacts[live, 0]], idx[c.contacts[live, 1]]
    xy, r, kw = c.xy[keep], c.radius[keep], s["k_w"][keep]
    k = theory.stiffness(len(r), i, j, xy[j] - xy[i], s["k_n"][live], k_s=s["k_t"][live], radius=r,
                         k_g=s["k_g"][live],
                         diagonal=np.stack([kw[:, 0] + kw[:, 2], kw[:, 1] + kw[:, 3]], axis=1).ravel()).tocsc()
    # a grain held by walls alone turns freely (frictionless walls): a 1e-10 shift keeps K invertible
    lu = spla.splu((k + 1e-10 * float(k.diagonal().mean()) * sp.identity(k.shape[0])).tocsc())
    x0, y0, x1, y1 = c.box
    size = (y1 - y0, x1 - x0)              # the length each pair of walls pushes on (x walls: height)
    a = 1e-3 * float(np.mean(c.overlap))
    rows, rhs = [], []
    for axis in (0, 1):
        f = np.zeros(3 * len(r))
        lo, hi = kw[:, axis], kw[:, axis + 2]
        f[axis: 2 * len(r): 2] = (lo - hi) * a          # walls moved in by a on both sides
        u = lu.solve(f)[: 2 * len(r)].reshape(-1, 2)
        e = [_strain(u, kw, ax, xy) for ax in (0, 1)]
        p = [(np.sum(kw[:, ax + 2] * (u[:, ax] + a * (ax == axis))) + np.sum(kw[:, ax] * (a * (ax == axis) - u[:, ax])))
             / (2 * size[ax] * thickness) for ax in (0, 1)]
        rows += [[e[0], e[1]], [e[1], e[0]]]
        rhs += [p[0], p[1]]
    rows, rhs = np.array(rows), np.array(rhs)
    ok = np.all(np.isfinite(rows), axis=1) & np.isfinite(rhs)     # a wall with no grain in the network
    (m_mod, lam), *_ = np.linalg.lstsq(rows[ok], rhs[ok], rcond=None)
    mu = (m_mod - lam) / 2
    rho = density * np.sum(np.pi * c.radius ** 2) / ((x1 - x0) * (y1 - y0))
    return {"M": float(m_mod), "lambda": float(lam), "mu": float(mu), "density": float(rho),
            "vp": float(np.sqrt(m_mod / rho)), "vs": float(np.sqrt(max(mu, 0.0) / rho)),
            "coordination": float(2 * np.count_nonzero(live) / max(np.count_nonzero(keep), 1)),
            "rattlers": int(np.count_nonzero(~keep)), "grains": int(len(keep))}


def _strain(u, kw, axis, xy) -> float:
    """Compressive strain along `axis` from the mean displacement of the grains on its two walls."""
    lo, hi = kw[:, axis] > 0, kw[:, axis + 2] > 0
    if not lo.any() or not hi.any():
        return float("nan")
    span = xy[hi, axis].mean() - xy[lo, axis].mean()
    return float((u[lo, axis].mean() - u[hi, axis].mean()) / span)
