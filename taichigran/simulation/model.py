"""The model: everything that does not change during a run, laid out for the kernels (NumPy arrays;
`fields.ModelFields` copies them into Taichi fields; what a step changes is the `state.State`).
Built from a scene and its packing (`build_model`: the contact table, then the boundary).

Per grain i (N grains): `mass` [N] (kg), `inertia` [N] (kg m^2, disks: m R^2 / 2), `radius` [N] (m),
`wall_k` [N, 2] (N/m, stiffness of the rigid walls a grain touches, along x and y), `damping` [N, 2]
(kg/s, boundary dashpots along x and y), `boundary` [N] (0 interior, 1 absorbing, 2 rigid wall).
Per grain and box edge (left, bottom, right, top): `wall_edge_k` [N, 4] (N/m, the wall contact's
stiffness, 0 where the grain does not touch that edge) and `wall_overlap` [N, 4] (m, the wall contact's
working-point overlap, contact law only: the one that balances the grain's rest preload, `wall_preload`).
Per contact slot (i, s), S slots per grain, padded with -1: `neighbour` [N, S], `normal` [N, S, 2]
(unit vector from i to the neighbour at rest), `overlap` [N, S] (m, rest overlap, contact law only).
With contact_law = "hertz" the springs are those of the working point (config/materials.py) and every
contact adds the prestress stiffness `k_g` (N/m) on its transverse stretch (docs/contacts.md); on a
jittered or random packing (compressed, `geometry.pressed`) each contact has its own: `contact_k`
[M, 3] (N/m: k_n, k_t, k_g per contact of `packing.contacts`) and the same per slot `slot_k` [N, S, 3]
(0 in empty slots), the scalars k_n, k_s then their means (k_g 0) and the walls the grains' own.
Each contact appears twice, once from each side: forces are gathered per grain, without atomics.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from taichigran.geometry import layer as layer_mod
from taichigran.geometry.disorder import DisorderedPacking
from taichigran.geometry.packing import CONTACT_TOLERANCE, Packing
from taichigran.geometry.pressed import PressedPacking, pressed
from taichigran.physics import lattice as theory


@dataclass
class Model:
    packing: Packing
    mass: np.ndarray
    inertia: np.ndarray
    radius: np.ndarray
    neighbour: np.ndarray
    normal: np.ndarray
    overlap: np.ndarray
    wall_k: np.ndarray
    damping: np.ndarray
    boundary: np.ndarray
    k_n: float
    k_s: float
    contact_law: str
    source_id: int
    receiver_ids: np.ndarray
    dashpot_coefficient: float          # kg/s, normal dashpot of an absorbing boundary grain (0 if none)
    source_ids: np.ndarray = None       # [n_sources] grains driven by the source (one per realisation)
    realisation: np.ndarray = None      # [N] which realisation each grain belongs to
    grains_per_realisation: int = 0
    lattice: bool = False               # slot s = lattice direction s x 60 degrees (normals known)
    offsets: np.ndarray = None          # [R, 2] m, where each realisation was moved to (0 for r = 0)
    wall_edge_k: np.ndarray = None      # [N, 4] N/m, wall contact per edge (left, bottom, right, top)
    wall_overlap: np.ndarray = None     # [N, 4] m, its working-point overlap (contact law)
    k_g: float = 0.0                    # N/m, prestress stiffness -f0 / L of every contact (hertz)
    contact_k: np.ndarray = None        # [M, 3] N/m, per-contact k_n, k_t, k_g (compressed hertz packings)
    slot_k: np.ndarray = None           # [N, S, 3] N/m, the same per slot (0 in empty slots)
    compression: list = None            # per realisation: how its packing was compressed (geometry.pressed)
    nonlinear: bool = False             # the Hertz law itself in the time loop (per-contact packings)

    def __post_init__(self):
        if self.wall_edge_k is None:
            self.wall_edge_k = np.zeros((self.n, 4))
        if self.wall_overlap is None:
            self.wall_overlap = np.zeros((self.n, 4))
        if self.source_ids is None:
            self.source_ids = np.array([self.source_id], np.int64)
        if self.realisation is None:
            self.realisation = np.zeros(self.n, np.int64)
        if not self.grains_per_realisation:
            self.grains_per_realisation = self.n
        if self.offsets is None:
            self.offsets = np.zeros((1, 2))

    @property
    def n(self) -> int:
        return len(self.mass)

    @property
    def n_contacts(self) -> int:
        return len(self.packing.contacts)

    @property
    def rotation(self) -> bool:
        """Rotational state exists only when tangential springs do."""
        return self.k_s > 0

    @property
    def per_contact(self) -> bool:
        """Every contact has its own springs (`contact_k`, `slot_k`)."""
        return self.contact_k is not None

    @property
    def damped(self) -> bool:
        return bool(np.any(self.damping > 0))

    @property
    def walls(self) -> bool:
        return bool(np.any(self.wall_k > 0))

    def neighbour_or_self(self) -> np.ndarray:
        """[N, S] int32 neighbour table with empty slots pointing to the grain itself: the step skips
        such a slot (`kernels.contact_force`), and gathers over the table (the paired lattice force,
        `spectrum`) read a zero displacement difference there."""
        nb = self.neighbour.astype(np.int32)
        empty = nb < 0
        nb[empty] = np.nonzero(empty)[0]
        return nb

    def stiffness_matrix(self) -> sp.csr_matrix:
        """Linearised stiffness K (dof: ux, uy per grain, then theta per grain when rotating), so that
        the internal force is -K u and the potential energy 1/2 u.K u (`physics.lattice.stiffness`)."""
        i, j = self.packing.contacts.T
        k_n, k_s, k_g = self.contact_k.T if self.per_contact else (self.k_n, self.k_s, self.k_g or None)
        return theory.stiffness(self.n, i, j, self.packing.xy[j] - self.packing.xy[i], k_n,
                                k_s=k_s if self.rotation else None, radius=self.radius,
                                diagonal=self.wall_k.ravel(), k_g=k_g)

    def mass_vector(self) -> np.ndarray:
        m = np.repeat(self.mass, 2)
        return np.concatenate([m, self.inertia]) if self.rotation else m

    def omega_max(self) -> float:
        """Highest angular frequency of the undamped model, from the largest eigenvalue of
        M^-1/2 K M^-1/2 (Lanczos); the critical time step is 2 / omega_max."""
        k = self.stiffness_matrix()
        s = sp.diags(1 / np.sqrt(self.mass_vector()))
        a = (s @ k @ s).tocsr()
        if a.shape[0] <= 400:
            return math.sqrt(max(np.linalg.eigvalsh(a.toarray())[-1], 0.0))
        try:
            lam = spla.eigsh(a, k=1, which="LA", tol=1e-3, return_eigenvectors=False,
                             v0=np.random.default_rng(0).standard_normal(a.shape[0]))[0]
        except spla.ArpackNoConvergence:   # Gershgorin's bound: safe, slightly pessimistic
            lam = float(np.max(abs(a).sum(axis=1)))
        return math.sqrt(max(lam, 0.0))


def merge(models: list) -> Model:
    """Several realisations as one disjoint model, side by side along x (4 D apart), so that one
    kernel launch advances all of them. Grain indices of realisation r follow those of r - 1."""
    if len(models) == 1:
        return models[0]
    slots = max(m.neighbour.shape[1] for m in models)
    offsets = np.cumsum([0] + [m.n for m in models[:-1]])
    shift, xy, shifts = 0.0, [], []
    for m in models:
        x0, _, x1, _ = m.packing.box
        xy.append(m.packing.xy + [shift, 0.0])
        shifts.append([shift, 0.0])
        shift += (x1 - x0) + 4 * float(m.radius.max()) * 2

    def pad(a, fill):
        out = np.full((a.shape[0], slots) + a.shape[2:], fill, a.dtype)
        out[:, : a.shape[1]] = a
        return out

    neighbour = np.concatenate([np.where(pad(m.neighbour, -1) >= 0, pad(m.neighbour, -1) + o, -1)
                                for m, o in zip(models, offsets)]).astype(np.int32)
    cat = lambda name: np.concatenate([getattr(m, name) for m in models])
    first = models[0]
    arrays = {"xy": np.concatenate(xy), "radius": cat("radius"),
              "contacts": np.concatenate([m.packing.contacts + o for m, o in zip(models, offsets)]),
              "overlap": np.concatenate([m.packing.overlap for m in models]), "box": first.packing.box}
    made = [getattr(m.packing, "info", None) or {} for m in models]
    if all("converged" in i for i in made):    # relaxed packings: relaxed all, the most FIRE steps
        packing = DisorderedPacking(**arrays, info={**made[0], "converged": all(i["converged"] for i in made),
                                                    "steps": max(i["steps"] for i in made)})
    else:
        packing = Packing(**arrays)
    return Model(packing=packing, mass=cat("mass"), inertia=cat("inertia"), radius=cat("radius"),
                 neighbour=neighbour, normal=np.concatenate([pad(m.normal, 0.0) for m in models]),
                 overlap=np.concatenate([pad(m.overlap, 0.0) for m in models]),
                 wall_k=cat("wall_k"), damping=cat("damping"), boundary=cat("boundary"),
                 wall_edge_k=cat("wall_edge_k"), wall_overlap=cat("wall_overlap"),
                 k_n=first.k_n, k_s=first.k_s, contact_law=first.contact_law, k_g=first.k_g,
                 contact_k=cat("contact_k") if first.per_contact else None,
                 slot_k=np.concatenate([pad(m.slot_k, 0.0) for m in models]) if first.per_contact else None,
                 source_id=first.source_id,
                 receiver_ids=np.concatenate([m.receiver_ids + o for m, o in zip(models, offsets)]),
                 dashpot_coefficient=first.dashpot_coefficient,
                 source_ids=np.array([m.source_id + o for m, o in zip(models, offsets)], np.int64),
                 realisation=np.concatenate([np.full(m.n, r) for r, m in enumerate(models)]),
                 grains_per_realisation=first.n, lattice=all(m.lattice for m in models),
                 offsets=np.array(shifts),
                 compression=[c for m in models for c in m.compression] if first.compression else None,
                 nonlinear=first.nonlinear)


def _outermost(packing: Packing, edge: int) -> np.ndarray:
    """Mask of the lattice grains exposed to an edge (0 left, 1 bottom, 2 right, 3 top): the
    outermost grain of each row for the left and right edges; for the bottom and top, the grains
    with no grain further out in their column (x = k R) or the two beside it. For a full lattice
    that is the edge's row of touching grains (and the first grain of each row, both parities, at
    the sides); where vacancies removed edge grains, the grains behind them take their place."""
    x, y, r = packing.xy[:, 0], packing.xy[:, 1], float(np.median(packing.radius))
    sign = 1.0 if edge in (0, 1) else -1.0                      # outermost = smallest x or y
    if edge in (0, 2):                                          # rows: y = R + j sqrt(3) R
        line = np.rint(y / (np.sqrt(3) * r)).astype(np.int64)
        order = np.lexsort((sign * x, line))
        first = np.ones(len(order), bool)
        first[1:] = line[order][1:] != line[order][:-1]
        mask = np.zeros(len(x), bool)
        mask[order[first]] = True
        return mask
    col = np.rint(x / r).astype(np.int64)                       # columns: x = k R
    col -= col.min() - 1
    out = np.full(col.max() + 2, np.inf)
    np.minimum.at(out, col, sign * y)
    shadow = np.minimum(np.minimum(out[col - 1], out[col]), out[col + 1])
    return sign * y <= shadow + 1e-6 * r


def build_model(scene, packing: Packing) -> Model:
    """The model of `scene` on `packing` (extended by the graded layer when the boundary is one)."""
    layer_ext = None
    if scene.boundary.kind == "layer":     # grains added outside the region (geometry.layer)
        layer_ext = layer_mod.extend(packing, scene.boundary.layer_grains, scene.material.diameter,
                                     region=(scene.packing.width, scene.packing.height))
        packing = layer_ext.packing
    mat = scene.material
    if mat.contact_law == "hertz" and scene.packing.kind != "hexagonal" and not isinstance(packing, PressedPacking):
        packing = pressed(packing, mat, scene.packing.pressure)      # compressed, springs per contact
    radius = packing.radius
    mass = mat.density * np.pi * radius ** 2 * mat.thickness
    initial = mat.initial_overlap if mat.contact_law == "contact" else 0.0
    neighbour, normal, overlap, lattice = contact_table(packing, initial)
    wall_edge_k, damping, boundary, c_n = _boundary(scene, packing, mass, lattice, layer_ext)
    springs = {"k_n": mat.normal_stiffness, "k_s": mat.shear_stiffness, "k_g": mat.geometric_stiffness}
    if isinstance(packing, PressedPacking):    # each contact its own springs, each wall contact its own
        springs, lattice, wall_edge_k, boundary = _per_contact(packing, neighbour)
    wall_overlap = np.zeros_like(wall_edge_k)
    if mat.contact_law == "contact":
        wall_overlap = np.where(wall_edge_k > 0, wall_preload(normal, overlap), 0.0)
    if mat.nonlinear:                          # the Hertz law about each wall contact's own overlap
        wall_overlap = packing.wall_overlap.copy()
    source_id = packing.nearest(scene.source.position)
    receiver_ids = np.array([packing.nearest(p) for g in scene.receivers for p in g.positions], np.int64)
    return Model(packing=packing, mass=mass, inertia=0.5 * mass * radius ** 2, radius=radius,
                 neighbour=neighbour, normal=normal, overlap=overlap,
                 wall_k=wall_edge_k[:, :2] + wall_edge_k[:, 2:], damping=damping,
                 boundary=boundary, contact_law=mat.contact_law, source_id=source_id,
                 receiver_ids=receiver_ids, dashpot_coefficient=c_n, lattice=lattice, wall_edge_k=wall_edge_k,
                 wall_overlap=wall_overlap, compression=[packing.info] if isinstance(packing, PressedPacking)
                 else None, nonlinear=mat.nonlinear, **springs)


def _per_contact(packing: PressedPacking, neighbour: np.ndarray):
    """The Model's springs of a compressed packing (its contacts' own, per contact and per slot; the
    scalars their means, no scalar prestress), not a lattice, and its walls: wall_edge_k [N, 4] the
    wall contacts' own stiffness, boundary 2 on the grains that touch a wall."""
    k = packing.springs
    springs = {"contact_k": k, "slot_k": slot_values(neighbour, packing.contacts, k),
               "k_n": float(np.mean(k[:, 0])), "k_s": float(np.mean(k[:, 1])), "k_g": 0.0}
    boundary = np.where(np.any(packing.wall_k > 0, axis=1), 2, 0).astype(np.int8)
    return springs, False, packing.wall_k.copy(), boundary


WALL_NORMALS = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])   # grain to left ... top


def wall_preload(normal: np.ndarray, overlap: np.ndarray) -> np.ndarray:
    """[N, 4] the wall overlap (m) that balances each grain's rest preload against each box edge:
    its contacts push it with Kn sum_s overlap_s (-n_s) (N), the wall of edge e pushes back with
    Kn delta_e (-n_e), so delta_e = max(0, -sum_s overlap_s n_s . n_e), n_e the edge's normal from the
    grain (`WALL_NORMALS`). A lattice grain on the bottom wall: sqrt(3) x the contacts' overlap, on
    the left wall 2 x; a relaxed packing: its wall overlap. Walls are frictionless: only the normal
    part is balanced."""
    push = -np.einsum("ns,nsk->nk", overlap, normal)               # [N, 2] m, preload per Kn
    return np.maximum(push @ WALL_NORMALS.T, 0.0)


def slot_values(neighbour: np.ndarray, contacts: np.ndarray, values: np.ndarray) -> np.ndarray:
    """[N, S, k] the per-contact `values` [M, k] of `contacts` [M, 2] in both slots of the neighbour
    table [N, S] that hold the contact (0 in empty slots)."""
    n, slots = neighbour.shape
    key = np.where(neighbour >= 0, np.arange(n, dtype=np.int64)[:, None] * n + neighbour, -1).ravel()
    order = np.argsort(key)
    out = np.zeros((n * slots, values.shape[1]))
    for a, b in (contacts.T, contacts.T[::-1]):
        out[order[np.searchsorted(key[order], a.astype(np.int64) * n + b)]] = values
    return out.reshape(n, slots, values.shape[1])


def contact_table(packing: Packing, initial_overlap: float = 0.0):
    """Each contact from both sides, per grain: neighbour [N, S] (-1: empty slot), normal [N, S, 2]
    (unit, from the grain to its neighbour), overlap [N, S] (m, rest overlap plus `initial_overlap`),
    and whether the packing is a triangular lattice (with vacancies or not): then slot s holds the
    neighbour in direction s x 60 degrees, so the kernels know every normal at compile time."""
    n, (i, j) = packing.n, packing.contacts.T
    d = packing.xy[j] - packing.xy[i]
    d /= np.linalg.norm(d, axis=1)[:, None]            # unit normals i -> j; j -> i is their negative
    at, slots, lattice = _slots(d, i, j, n)             # flat indices (grain, slot) of i -> j, j -> i
    neighbour = np.full(n * slots, -1, np.int32)
    normal = np.zeros((n * slots, 2))
    overlap = np.zeros(n * slots)
    rest = packing.overlap + initial_overlap
    for way, (other, unit) in enumerate(((j, d), (i, -d))):
        neighbour[at[way]] = other
        normal[at[way]] = unit
        overlap[at[way]] = rest
    return neighbour.reshape(n, slots), normal.reshape(n, slots, 2), overlap.reshape(n, slots), lattice


def _slots(d: np.ndarray, i: np.ndarray, j: np.ndarray, n: int):
    """Where each contact (i, j) [M] with unit normal d [M, 2] sits in the table, both ways round: (the
    flat indices grain S + slot of i -> j and of j -> i [2, M], S, whether a triangular lattice). A
    lattice: every angle a multiple of 60 degrees (to 1e-9; tested on i -> j, j -> i being its negative)
    and one neighbour per direction and grain; the slot is the direction round(angle / 60 deg) mod 6
    (the way back: + 3). Else the slots in the order of the contact list, per grain."""
    angle = np.arctan2(d[:, 1], d[:, 0]) / (np.pi / 3)
    nearest = np.rint(angle)
    code = nearest.astype(np.int64) % 6
    at = np.stack([i * 6 + code, j * 6 + (code + 3) % 6])
    if len(code) and np.all(np.abs(angle - nearest) <= 1e-9) and np.bincount(at.ravel(), minlength=6 * n).max() == 1:
        return at, 6, True
    both = np.concatenate([i, j])
    order = np.argsort(both, kind="stable")
    counts = np.bincount(both, minlength=n)
    slots = max(int(counts.max()) if len(counts) else 0, 1)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    at = np.empty(len(both), np.int64)
    at[order] = both[order] * slots + np.arange(len(both)) - start[both[order]]
    return at.reshape(2, -1), slots, False


def _boundary(scene, packing: Packing, mass: np.ndarray, lattice: bool, layer_ext):
    """wall_edge_k [N, 4] (N/m, per edge: left, bottom, right, top), damping [N, 2] (kg/s), boundary
    [N] (0 interior, 1 absorbing, 2 rigid wall) and the normal dashpot coefficient c_n (kg/s, 0 if
    none) of the scene's boundary kind (docs/model.md, 'Rigid boundary', 'Absorbing boundary')."""
    mat, n, radius = scene.material, packing.n, packing.radius
    gaps = packing.edge_gaps()             # to the left, bottom, right, top edges of the box
    wall_k = np.zeros((n, 4))              # per edge
    damping = np.zeros((n, 2))
    boundary = np.zeros(n, np.int8)
    axis_of_edge = (0, 1, 0, 1)            # the normal of the left/right edges is x, of bottom/top y
    c_n = 0.0
    kind = scene.boundary.kind
    if kind == "rigid":                    # walls: grain-wall springs Kn on the grains touching them
        for e in range(4):
            touch = gaps[:, e] <= CONTACT_TOLERANCE * radius
            wall_k[touch, e] = mat.normal_stiffness
            boundary[touch] = 2
    elif kind == "absorbing":              # Eq. 11 dashpots on the outermost grains of every row/column
        m0 = float(np.median(mass))
        if scene.boundary.dashpot == "matched":
            c_n = theory.matched_coefficient(mat.normal_stiffness, m0)
            c_t = c_n / math.sqrt(3)       # Lysmer-Kuhlemeyer: tangential/normal = vS/vP
        else:                              # Eq. 11 as printed, on the whole velocity vector
            c_n = c_t = theory.eq11_coefficient(mat.diameter, mat.density, mat.normal_stiffness)
        for e, ax in enumerate(axis_of_edge):
            outer = _outermost(packing, e) if lattice else gaps[:, e] <= radius * (1 + 1e-3)
            damping[outer, ax] += c_n
            damping[outer, 1 - ax] += c_t
            boundary[outer] = 1
    elif kind == "layer":                  # graded mass-proportional damping, matched dashpot at its end
        damping, boundary, c_n = layer_mod.damping(layer_ext, mass, mat.normal_stiffness,
                                                   scene.boundary.layer_damping, scene.boundary.layer_power)
    return wall_k, damping, boundary, c_n
