"""The model's highest angular frequency omega_max (rad/s), which sets the critical time step 2 / omega_max
(docs/model.md, 'Highest frequency and critical step').

omega_max^2 is the largest eigenvalue of A = M^-1/2 K M^-1/2: K the linearised stiffness
(`Model.stiffness_matrix`), M the grain masses and, with tangential springs, their moments of inertia.

- Models of up to EXACT_PER_REALISATION grains a realisation and EXACT_UP_TO in all: `Model.omega_max`,
  ARPACK on the sparse matrix, as ever (every bundled scene, the 64-realisation ones included, keeps its
  time step to the last bit).
- Larger ones: Lanczos on a Taichi pass that applies A grain by grain over the neighbour table, as the
  time step gathers its forces (no matrix: memory and time linear in grains, on any arch):
      q_1 (`start_vector`), w = A q_k - beta_{k-1} q_{k-1}, alpha_k = q_k.w, w -= alpha_k q_k,
      beta_k = |w|, q_{k+1} = w / beta_k;
  the largest eigenvalue theta of the tridiagonal (alpha, beta) is the estimate, stopped by ARPACK's
  rule, the residual of its Ritz pair, beta_k |y_k|, below TOLERANCE theta, with a tolerance of 3e-4
  where Model.omega_max has ARPACK's 1e-3: on 4e3-2e4-grain lattices (vacancies, shear springs) 55-105
  iterations, within 7e-6 of the converged eigenvalue, where ARPACK at 1e-3 is up to 1.3e-4 below it
  (docs/benchmarks.md, 'Scale'). The vectors are f32, their sums f64, taken per block of grains in a
  fixed order: the same bits on any number of threads. Like ARPACK, it approaches from below.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import math

import numpy as np
import taichi as ti
from scipy.linalg import eigh_tridiagonal

from taichigran.backend import init_taichi

EXACT_PER_REALISATION = 50_000  # grains: ARPACK (Model.omega_max) up to here a realisation ...
EXACT_UP_TO = 400_000            # ... and here in all (the bundled scenes: 5 725 and 365 966 at most)
TOLERANCE = 3e-4               # residual / Ritz value (ARPACK's tol in Model.omega_max: 1e-3)
MAX_ITERATIONS = 400
CHECK_EVERY = 5                # iterations between looks at the tridiagonal
BLOCKS = 1024                  # fixed partial sums: the same bits on any thread count
REAL = ti.f32                  # the vectors and the pass; the sums in f64


def omega_max(model, arch: str = "cpu") -> float:
    """Highest angular frequency of the undamped model (rad/s)."""
    if model.grains_per_realisation <= EXACT_PER_REALISATION and model.n <= EXACT_UP_TO:
        return model.omega_max()
    return math.sqrt(lanczos(Operator(model, arch)))


def lanczos(op, tol: float = TOLERANCE, max_iterations: int = MAX_ITERATIONS) -> float:
    """The largest eigenvalue of the symmetric operator `op` (1/s^2) by Lanczos from a seeded random start."""
    op.start(op.first)
    alpha, beta, b, theta = [], [], 0.0, 0.0
    for k in range(1, max_iterations + 1):
        qw, ww, qq = op.apply_minus(b)     # w = A q - b q_prev: q.w, w.w, q.q
        a = qw
        b = math.sqrt(max(ww - 2 * a * qw + a * a * qq, 0.0))   # |w - a q|
        alpha.append(a)
        beta.append(b)
        if k % CHECK_EVERY == 0 or b == 0.0:
            theta, residual = top_ritz(alpha, beta)
            if residual <= tol * theta:
                break
        op.advance(a, b)                   # q_prev = q, q = (w - a q) / b
    return theta


def top_ritz(alpha: list, beta: list) -> tuple:
    """The largest eigenvalue theta of the Lanczos tridiagonal and its residual beta_k |y_k|."""
    k = len(alpha)
    lam, vec = eigh_tridiagonal(np.array(alpha), np.array(beta[:-1]), select="i",
                                select_range=(k - 1, k - 1))
    return float(lam[0]), abs(beta[-1] * float(vec[-1, 0]))


class Operator:
    """A = M^-1/2 K M^-1/2 of a model as Taichi fields (f32; sums in f64): neighbour [N, S] (empty slots:
    the grain itself), normal [N, S] vec2 (compiled in for a lattice), 1/sqrt(m) [N] (1/sqrt(kg)),
    wall_k [N] vec2 (N/m) and, with rotation, radius [N] (m) and 1/sqrt(I) [N]; the Lanczos vectors
    q, q_prev, w [N] vec2 (and their rotation parts [N])."""

    def __init__(self, model, arch: str = "cpu"):
        init_taichi(arch, "f64")
        n, slots = model.n, model.neighbour.shape[1]
        self.n, self.rotation = n, model.rotation
        self.lattice = bool(model.lattice and slots == 6)
        self.k_n, self.k_s, self.slots = float(model.k_n), float(model.k_s), slots
        self.walls = model.walls
        self.block = -(-n // BLOCKS)
        self.neighbour = _field(model.neighbour_or_self(), ti.i32)
        self.normal = _field(model.normal, REAL, vector=True) if not self.lattice else None
        self.uniform = bool(np.all(model.mass == model.mass[0]) and np.all(model.inertia == model.inertia[0]))
        self.ism0, self.isi0 = float(1 / np.sqrt(model.mass[0])), float(1 / np.sqrt(model.inertia[0]))
        self.ism = _field(1 / np.sqrt(model.mass), REAL) if not self.uniform else None
        self.wall_k = _field(model.wall_k, REAL, vector=True) if self.walls else None
        self.q, self.q_prev, self.w = (ti.Vector.field(2, REAL, shape=n) for _ in range(3))
        if self.rotation:
            self.radius = _field(model.radius, REAL)
            self.isi = _field(1 / np.sqrt(model.inertia), REAL) if not self.uniform else None
            self.qr, self.qr_prev, self.wr = (ti.field(REAL, shape=n) for _ in range(3))
        self.partial = ti.Vector.field(3, ti.f64, shape=BLOCKS)
        self.first = start_vector(model, self.lattice and self.uniform)

    def start(self, x: np.ndarray):
        """q = x / |x| (ux, uy per grain, then the rotations)."""
        x = x / np.linalg.norm(x)
        self.q.from_numpy(x[: 2 * self.n].reshape(-1, 2).astype(np.float32))
        if self.rotation:
            self.qr.from_numpy(x[2 * self.n:].astype(np.float32))

    def apply_minus(self, b: float) -> tuple:
        """w = A q - b q_prev; returns q.w, w.w and q.q."""
        _apply_minus(self, b)
        return tuple(float(x) for x in self.partial.to_numpy().sum(axis=0))

    def advance(self, a: float, b: float):
        """q_prev = q, q = (w - a q) / b."""
        _advance(self, a, b)

    def matvec(self, x: np.ndarray) -> np.ndarray:
        """A x for x [dof] (ux, uy per grain, then the rotations): the pass, for tests."""
        self.q.from_numpy(x[: 2 * self.n].reshape(-1, 2).astype(np.float32))
        if self.rotation:
            self.qr.from_numpy(x[2 * self.n:].astype(np.float32))
        _apply_minus(self, 0.0)
        w = self.w.to_numpy().reshape(-1)
        return np.concatenate([w, self.wr.to_numpy()]) if self.rotation else w


def start_vector(model, lattice: bool) -> np.ndarray:
    """Lanczos's first vector [dof], seed 0: random; for a triangular lattice of equal grains, the modes
    at the top of its spectrum with random amplitudes, plus 1 % of the random vector (every mode in
    it): the three M-point waves (u along q, |q| = 2 pi / (sqrt(3) D), q normal to a bond: omega^2 =
    6 Kn / m, physics.lattice) and, with rotation, all grains spinning alike (24 Ks / m). From there
    Lanczos stops up to 3 times sooner on a lattice without vacancies (docs/benchmarks.md, 'Scale')."""
    rng = np.random.default_rng(0)
    n, rotation = model.n, model.rotation
    noise = rng.standard_normal(2 * n + (n if rotation else 0))
    if not lattice:
        return noise
    xy = model.packing.xy / (2 * float(model.radius[0]))                    # in diameters
    top = np.zeros_like(noise)
    for angle in np.radians([30.0, 90.0, 150.0]):
        e = np.array([math.cos(angle), math.sin(angle)])
        wave = np.cos(xy @ (2 * math.pi / math.sqrt(3) * e))
        top[0:2 * n:2] += wave * e[0] * rng.standard_normal()
        top[1:2 * n:2] += wave * e[1] * rng.standard_normal()
    if rotation:
        top[2 * n:] = rng.standard_normal() * np.sqrt(2 * np.mean(top[:2 * n] ** 2))
    return top / np.linalg.norm(top) + 0.01 * noise / np.linalg.norm(noise)


def _field(array: np.ndarray, dtype, *, vector: bool = False):
    array = array.astype(np.float32) if dtype == REAL else array
    f = ti.Vector.field(2, dtype, shape=array.shape[:-1]) if vector else ti.field(dtype, shape=array.shape)
    f.from_numpy(array)
    return f


LATTICE_NORMALS = tuple((math.cos(s * math.pi / 3), math.sin(s * math.pi / 3)) for s in range(6))


@ti.func
def _inv_sqrt(op: ti.template(), per_grain: ti.template(), equal: ti.template(), i: ti.i32):
    """1 / sqrt(m_i) (or of I_i): the field `per_grain`, or the constant `equal` when they are all equal."""
    x = ti.cast(equal, REAL)
    if ti.static(not op.uniform):
        x = per_grain[i]
    return x


@ti.func
def _a_times_q(op: ti.template(), i: ti.i32):
    """(A q)_i: minus the spring forces on grain i at displacements u = q / sqrt(m), theta = q_r / sqrt(I),
    over sqrt(m_i) (and minus the torque over sqrt(I_i))."""
    ui = op.q[i] * _inv_sqrt(op, op.ism, op.ism0, i)
    k_n, k_s = ti.cast(op.k_n, REAL), ti.cast(op.k_s, REAL)
    f = ti.Vector([0.0, 0.0], dt=REAL)
    tau = ti.cast(0.0, REAL)
    for s in ti.static(range(op.slots)):
        j = op.neighbour[i, s]
        n0 = ti.Vector([0.0, 0.0], dt=REAL)
        if ti.static(op.lattice):
            n0 = ti.Vector(LATTICE_NORMALS[s], dt=REAL)
        else:
            n0 = op.normal[i, s]
        du = op.q[j] * _inv_sqrt(op, op.ism, op.ism0, j) - ui
        f += k_n * n0.dot(du) * n0
        if ti.static(op.rotation):
            if j != i:                     # an empty slot has no tangential spring
                t0 = ti.Vector([-n0[1], n0[0]], dt=REAL)
                turn_i = op.radius[i] * op.qr[i] * _inv_sqrt(op, op.isi, op.isi0, i)    # R theta (m)
                turn_j = op.radius[j] * op.qr[j] * _inv_sqrt(op, op.isi, op.isi0, j)
                slip = t0.dot(du) - turn_i - turn_j
                f += k_s * slip * t0
                tau += op.radius[i] * k_s * slip
    if ti.static(op.walls):
        f -= op.wall_k[i] * ui
    aq_r = ti.cast(0.0, REAL)
    if ti.static(op.rotation):
        aq_r = -tau * _inv_sqrt(op, op.isi, op.isi0, i)
    return -f * _inv_sqrt(op, op.ism, op.ism0, i), aq_r


@ti.kernel
def _apply_minus(op: ti.template(), b: ti.f64):
    """w = A q - b q_prev; partial[k] = (q.w, w.w, q.q) over block k of grains."""
    for k in range(BLOCKS):
        acc = ti.Vector([0.0, 0.0, 0.0], dt=ti.f64)
        for i in range(k * op.block, ti.min((k + 1) * op.block, op.n)):
            aq, aq_r = _a_times_q(op, i)
            w = aq - ti.cast(b, REAL) * op.q_prev[i]
            op.w[i] = w
            qi = op.q[i]
            acc += ti.Vector([qi.dot(w), w.dot(w), qi.dot(qi)], dt=ti.f64)
            if ti.static(op.rotation):
                wr = aq_r - ti.cast(b, REAL) * op.qr_prev[i]
                op.wr[i] = wr
                qr = op.qr[i]
                acc += ti.Vector([qr * wr, wr * wr, qr * qr], dt=ti.f64)
        op.partial[k] = acc


@ti.kernel
def _advance(op: ti.template(), a: ti.f64, b: ti.f64):
    """q_prev = q, q = (w - a q) / b."""
    for i in range(op.n):
        qi = op.q[i]
        op.q_prev[i] = qi
        op.q[i] = (op.w[i] - ti.cast(a, REAL) * qi) / ti.cast(b, REAL)
        if ti.static(op.rotation):
            qr = op.qr[i]
            op.qr_prev[i] = qr
            op.qr[i] = (op.wr[i] - ti.cast(a, REAL) * qr) / ti.cast(b, REAL)
