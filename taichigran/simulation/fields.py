"""The Model's arrays as Taichi fields in the run's precision, laid out for the kernels of
`taichigran.simulation.kernels` (`ModelFields`), the offset patterns that stand for a lattice's
neighbour table (`offset_patterns`), and the wake table of the grains a run from rest must step
(`wake_table`, the share of grain-steps it steps: `stepped_share`). SI units."""
# no `from __future__ import annotations` here: Taichi reads annotations as objects

import numpy as np
import taichi as ti

from taichigran.simulation.kernels import WAKE, Scheme, ricker_table


class ModelFields:
    """The Model's arrays as fields in the run's precision, with the per-grain factors of the step:
    neighbour [N, S] i32 (empty slots point to the grain itself, normal 0 there), or where a few
    patterns of offsets cover every grain, pattern [N] u8 and offsets [P, S] i32, normal [N, S] vec2
    (unless compiled in), mass [N] kg, h_m = dt/m [N] s/kg (unless uniform), overlap [N, S] m (contact
    law; nonlinear Hertz: each slot's rest overlap), springs [N, S] vec3 (N/m: each slot's k_n, k_t,
    k_g, per_contact), radius [N] m (rotation, nonlinear Hertz), h_i = dt/I [N] and inertia [N] kg m^2
    (rotation), wall_k [N] vec2 N/m (walls; with the contact law or nonlinear Hertz also wall_edge_k and
    wall_overlap [N] vec4, N/m and m, per box edge),
    damping c [N] vec2 kg/s and a = c dt / 2m [N] vec2 (damped; c times `damping_scale`), source_flag [N]
    (several sources),
    receiver_grain [R + 1] (the grain of each trace row, one pad entry), wavelet [steps] (the source's r_n,
    `upload_wavelet`), wake [ceil(N / WAKE)] i32 (with a wake table: the first step each block of WAKE
    grains is stepped at, `wake_table`). Receivers sharing a grain share its trace:
    `receiver_grains` are the distinct grains, `receiver_index` the row of each receiver."""

    def __init__(self, model, scheme: Scheme, patterns=None, damping_scale: float = 1.0,
                 wake: "np.ndarray | None" = None):
        real, dt, n = scheme.real, scheme.dt, model.n
        self.receiver_grains, self.receiver_index = np.unique(model.receiver_ids, return_inverse=True)
        if scheme.patterned:
            self.pattern = _upload(patterns[0], ti.u8)
            self.offsets = _upload(patterns[1], ti.i32)
        else:
            self.neighbour = _upload(model.neighbour_or_self(), ti.i32)
        if not scheme.lattice:
            self.normal = _upload(model.normal, real, vector=True)
        self.mass = _upload(model.mass, real)
        if not scheme.uniform_mass:
            self.h_m = _upload(dt / model.mass, real)
        if scheme.contact_law or scheme.nonlinear:
            self.overlap = _upload(model.overlap, real)
        if scheme.per_contact:
            self.springs = _upload_vectors(model.slot_k, real)
        if scheme.rotation or scheme.nonlinear:
            self.radius = _upload(model.radius, real)
        if scheme.rotation:
            self.h_i = _upload(dt / model.inertia, real)
            self.inertia = _upload(model.inertia, real)
        if scheme.walls:
            self.wall_k = _upload(model.wall_k, real, vector=True)
            if scheme.contact_law or scheme.nonlinear:
                self.wall_edge_k = _upload_vectors(model.wall_edge_k, real)
                self.wall_overlap = _upload_vectors(model.wall_overlap, real)
        if scheme.damped:                       # times `damping_scale` (the correction's `damping_factor`)
            damping = model.damping * damping_scale
            self.damping = _upload(damping, real, vector=True)
            self.a = _upload(damping * dt / (2 * model.mass[:, None]), real, vector=True)
        if scheme.multi_source:
            flag = np.zeros(n, np.int32)
            flag[model.source_ids] = 1
            self.source_flag = _upload(flag, ti.i32)
        self.receiver_grain = _upload(np.append(self.receiver_grains, 0).astype(np.int32), ti.i32)
        self.wavelet = None
        if scheme.wake:
            self.wake = _upload(wake, ti.i32)

    def upload_wavelet(self, scheme: Scheme, steps: int, table: "np.ndarray | None" = None):
        """wavelet [steps]: the source's r_n at each step (dimensionless; the force is r_n times
        amplitude and direction): `table`, or the Ricker r(t_n - delay) computed in the run's
        precision exactly as the pass computed it before the table existed."""
        self.wavelet = ti.field(scheme.real, shape=max(steps, 1))
        if table is None:
            ricker_table(scheme, self)
        else:
            self.wavelet.from_numpy(np.asarray(table, np.float32 if scheme.real == ti.f32 else np.float64))


def offset_patterns(model, most: int = 255):
    """The neighbour table as i + offsets[pattern[i], s]: (pattern [N] u8, offsets [P, S] i32), or
    None when more than `most` patterns would be needed. A triangular lattice needs about a dozen
    (inside, even and odd rows; edges; corners), whatever its size and realisations, so the pass
    reads one byte a grain instead of the table's 4 S (docs/benchmarks.md, 'Memory bandwidth')."""
    if not model.lattice:
        return None
    offsets = model.neighbour_or_self().astype(np.int64) - np.arange(model.n)[:, None]
    key = offsets @ (np.int64(1000003) ** np.arange(offsets.shape[1], dtype=np.int64))   # wraps: checked below
    _, first, pattern = np.unique(key, return_index=True, return_inverse=True)
    if len(first) > most or not np.array_equal(offsets[first][pattern.ravel()], offsets):
        return None
    return pattern.ravel().astype(np.uint8), offsets[first].astype(np.int32)


def wake_table(model, steps: int) -> np.ndarray:
    """[ceil(N / WAKE)] i32: for each block of WAKE consecutive grains, the first step of a run from rest
    that can move one of them (at most `steps`: none before the run's end). A step carries motion one
    contact further (each grain's force reads only its neighbours), so a grain h contacts from the
    nearest source grain is exactly at rest, u = v = 0 to the last bit, before step h: stepping it
    would add exact zeros, so the kernels may skip it (`kernels.awake`), the same bits. This
    holds where rest is force-free, F(0) = 0 on every grain: springs linear in u, and the contact law
    about its non-negative rest overlaps. The nonlinear Hertz law's prestressed contacts balance only
    to the packing's relaxation: there every block is stepped from step 0 (all zeros)."""
    blocks = -(-model.n // WAKE)
    at_rest_force_free = not model.nonlinear and np.all(model.overlap >= 0) and np.all(model.wall_overlap >= 0)
    if not at_rest_force_free:
        return np.zeros(blocks, np.int32)
    hop = np.full(blocks * WAKE, steps, np.int32)        # contacts from a source, `steps`: beyond reach
    last = np.zeros(model.n, np.int32)                   # scratch: which entry of a ring wrote a grain last
    frontier = np.union1d(model.source_ids, [model.source_id])
    hop[frontier] = 0
    for h in range(1, steps):                            # breadth first, one ring of contacts a step
        reached = model.neighbour[frontier].ravel()
        reached = reached[reached >= 0]
        reached = reached[hop[reached] == steps]
        if not len(reached):
            break
        hop[reached] = h
        ring = np.arange(len(reached), dtype=np.int32)
        last[reached] = ring
        frontier = reached[last[reached] == ring]       # each grain once, without a sort
    return hop.reshape(blocks, WAKE).min(axis=1)


def stepped_share(wake: np.ndarray, n: int, steps: int) -> float:
    """The share of a run's n x `steps` grain-steps that its wake table (`wake_table`) steps."""
    sizes = np.minimum(WAKE, n - WAKE * np.arange(len(wake)))
    return float(np.sum(sizes * (steps - wake.astype(np.int64)))) / (n * steps) if steps > 0 else 1.0


def _upload_vectors(array: np.ndarray, dtype):
    """A field of vectors holding `array` [..., k] (per box edge [N, 4], per slot's springs [N, S, 3])."""
    f = ti.Vector.field(array.shape[-1], dtype, shape=array.shape[:-1])
    f.from_numpy(array.astype(np.float32 if dtype == ti.f32 else np.float64))
    return f


def _upload(array: np.ndarray, dtype, *, vector: bool = False):
    """A field of `dtype` holding `array` (the last axis, of length 2, as vectors when `vector`)."""
    if dtype in (ti.f32, ti.f64):
        array = array.astype(np.float32 if dtype == ti.f32 else np.float64)
    if vector:
        f = ti.Vector.field(2, dtype, shape=array.shape[:-1])
    else:
        f = ti.field(dtype, shape=array.shape)
    f.from_numpy(array)
    return f


def index_reach(model, patterns=None, rows: int = 1 << 20) -> int:
    """The largest |j - i| over the contacts (i, j) of `model` (its `offset_patterns`, where given):
    how far apart in memory a grain's neighbours lie (`simulation.strips`); in blocks of `rows` grains."""
    if patterns is not None:
        return int(np.abs(patterns[1]).max(initial=0))
    nb, reach = model.neighbour, 0
    for lo in range(0, model.n, rows):
        block = nb[lo: lo + rows]
        i = np.arange(lo, lo + len(block))[:, None]
        reach = max(reach, int(np.abs(np.where(block >= 0, block, i) - i).max(initial=0)))
    return reach
