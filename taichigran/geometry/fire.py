"""Relaxation of a disk packing to mechanical equilibrium by FIRE (Bitzek et al. 2006), the last stage of
making a disordered packing (`geometry.disorder`; docs/microstructure.md, 'Disordered packings').

Units: lengths in the material diameter D, masses m_i = (R_i / R)^2 (R = D / 2), spring stiffness
k = 1, times in sqrt(m / k): the final geometry does not depend on Kn, so one packing serves any
stiffness. Forces are linear repulsive springs on overlaps, between disks and with rigid walls at the
box edges:

    F_i = sum_j max(0, s (r_i + r_j) - |x_j - x_i|) (x_i - x_j) / |x_j - x_i| + wall overlaps,

s the radius scale, grown from GROW_FROM to 1 during the first GROW_STEPS steps. Per FIRE step, with
P = F.v, |F| and |v| over all grains (semi-implicit Euler):

    P >= 0:  v <- (1 - alpha) v + alpha |v| F / |F| + dt F / m;  after N_min such steps dt grows, alpha falls
    P <  0:  v <- dt F / m;                                      dt shrinks, alpha is reset
    x <- x + dt v.

It stops when the largest net force on a grain is below `tolerance` times the mean contact force.
Neighbours come from a cell list and a Verlet list with a skin, rebuilt when a grain has moved half the
skin. The kernels are deterministic (no floating-point atomics, lists in a fixed order, sums per block
of grains then over the blocks in order), so a seed gives the same packing whatever the thread count.
Each kernel takes the `Fields` it works on.
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations as objects

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from taichigran.backend import init_taichi
from taichigran.progress import Progress

GROW_FROM = 0.6            # radii start at this fraction of their final value
GROW_STEPS = 2000          # FIRE steps over which the radii grow to their final value
TOLERANCE = 1e-6           # equilibrium: max |net force| < TOLERANCE x mean contact force
MAX_STEPS = 400_000
SKIN = 0.15                # Verlet skin, in diameters D
SLOTS = 16                 # neighbour-list slots per grain
BLOCK = 128                # grains per block of the deterministic reductions
# FIRE parameters (Bitzek et al. 2006); time steps in units of sqrt(m_min / k)
FIRE = {"dt0": 0.05, "dt_max": 0.35, "n_min": 5, "f_inc": 1.1, "f_dec": 0.5, "alpha0": 0.1,
        "f_alpha": 0.99}


@dataclass(frozen=True)
class Grid:
    """The walls x0, y0, x1, y1 and the cell list: ncx x ncy cells of csx x csy, each holding at most
    `cap` grains (lengths in D)."""
    x0: float
    y0: float
    x1: float
    y1: float
    ncx: int
    ncy: int
    csx: float
    csy: float
    cap: int


def grid(xy: np.ndarray, r: np.ndarray, box) -> Grid:
    """Cells at least 2 r_max + SKIN wide over the box, room in each for a dense packing's worth of grains
    or what the placement `xy` [N, 2] crowds into one (lengths in D)."""
    x0, y0, x1, y1 = box
    cell = 2 * float(r.max()) + SKIN
    ncx = max(int((x1 - x0) / cell), 1)
    ncy = max(int((y1 - y0) / cell), 1)
    csx, csy = (x1 - x0) / ncx, (y1 - y0) / ncy
    ix = np.clip(((xy - [x0, y0]) // [csx, csy]).astype(int), 0, [ncx - 1, ncy - 1])
    crowd = int(np.bincount(ix[:, 0] * ncy + ix[:, 1]).max())
    cap = max(int(math.ceil(csx * csy / (math.pi * float(r.min()) ** 2) * 1.3)), crowd) + 6
    return Grid(x0=x0, y0=y0, x1=x1, y1=y1, ncx=ncx, ncy=ncy, csx=csx, csy=csy, cap=cap)


@ti.data_oriented
@dataclass(eq=False)
class Fields:
    """The relaxation's Taichi fields, lengths in D: positions x, velocities v and forces f [N, 2], the
    positions at the last list build xref [N, 2], final radii r0 [N], inverse masses inv_m [N]; the Verlet
    list nl [N, SLOTS] with its lengths nc [N]; the cell list, counts cell_n [ncx, ncy] and members
    cell_i [ncx, ncy, cap]; overflow flags [2] (cells, lists); per-block partial sums part [nb, 5]."""
    grid: Grid
    n: int
    nb: int
    x: object
    v: object
    f: object
    xref: object
    r0: object
    inv_m: object
    nl: object
    nc: object
    cell_n: object
    cell_i: object
    flags: object
    part: object


def allocate(xy: np.ndarray, r: np.ndarray, mass: np.ndarray, g: Grid) -> Fields:
    """Fields for grains at xy [N, 2] with final radii r [N] (in D) and masses [N], at rest."""
    n = len(r)
    nb = (n + BLOCK - 1) // BLOCK
    vec = lambda: ti.Vector.field(2, ti.f64, shape=n)
    s = Fields(grid=g, n=n, nb=nb, x=vec(), v=vec(), f=vec(), xref=vec(), r0=ti.field(ti.f64, shape=n),
               inv_m=ti.field(ti.f64, shape=n), nl=ti.field(ti.i32, shape=(n, SLOTS)),
               nc=ti.field(ti.i32, shape=n), cell_n=ti.field(ti.i32, shape=(g.ncx, g.ncy)),
               cell_i=ti.field(ti.i32, shape=(g.ncx, g.ncy, g.cap)), flags=ti.field(ti.i32, shape=2),
               part=ti.field(ti.f64, shape=(nb, 5)))
    s.x.from_numpy(xy)
    s.r0.from_numpy(r)
    s.inv_m.from_numpy(1 / mass)
    s.v.fill(0)
    return s


# ----------------------------------------------------------------------------------------------
# Kernels


@ti.func
def cell_of(s: ti.template(), p):
    """The cell (cx, cy) holding the point p, clamped to the grid."""
    cx = ti.min(ti.max(ti.cast(ti.floor((p[0] - s.grid.x0) / s.grid.csx), ti.i32), 0), s.grid.ncx - 1)
    cy = ti.min(ti.max(ti.cast(ti.floor((p[1] - s.grid.y0) / s.grid.csy), ti.i32), 0), s.grid.ncy - 1)
    return cx, cy


@ti.kernel
def build_lists(s: ti.template(), scale: ti.f64):
    """The cell list, then each grain's Verlet list: the grains within (r_i + r_j) scale + SKIN."""
    for cx, cy in s.cell_n:
        s.cell_n[cx, cy] = 0
    ti.loop_config(serialize=True)               # deterministic order inside each cell
    for i in range(s.n):
        cx, cy = cell_of(s, s.x[i])
        k = s.cell_n[cx, cy]
        if k < s.grid.cap:
            s.cell_i[cx, cy, k] = i
        else:
            s.flags[0] = 1
        s.cell_n[cx, cy] = k + 1
    for i in range(s.n):
        cx, cy = cell_of(s, s.x[i])
        cnt = 0
        for dx, dy in ti.ndrange((-1, 2), (-1, 2)):
            ax, ay = cx + dx, cy + dy
            if 0 <= ax < s.grid.ncx and 0 <= ay < s.grid.ncy:
                for k in range(ti.min(s.cell_n[ax, ay], s.grid.cap)):
                    j = s.cell_i[ax, ay, k]
                    if j != i:
                        d = s.x[j] - s.x[i]
                        reach = (s.r0[i] + s.r0[j]) * scale + SKIN
                        if d.dot(d) < reach * reach:
                            if cnt < SLOTS:
                                s.nl[i, cnt] = j
                            else:
                                s.flags[1] = 1
                            cnt += 1
        s.nc[i] = ti.min(cnt, SLOTS)
        s.xref[i] = s.x[i]


@ti.kernel
def forces(s: ti.template(), scale: ti.f64) -> ti.types.vector(5, ti.f64):
    """f from the overlaps and the walls; returns (F.v, |F|^2, |v|^2, max |F_i|, max |x_i - xref_i|^2)."""
    # per block of BLOCK grains (in parallel), then the blocks in order: sums that do not depend on the
    # thread count
    for b in range(s.nb):
        acc = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], ti.f64)
        for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, s.n)):
            ri = s.r0[i] * scale
            fi = ti.Vector([0.0, 0.0], ti.f64)
            for k in range(s.nc[i]):
                j = s.nl[i, k]
                d = s.x[j] - s.x[i]
                dist = d.norm()
                ov = ri + s.r0[j] * scale - dist
                if ov > 0 and dist > 1e-12:
                    fi -= ov / dist * d
            p = s.x[i]
            fi[0] += ti.max(s.grid.x0 - (p[0] - ri), 0.0) - ti.max(p[0] + ri - s.grid.x1, 0.0)
            fi[1] += ti.max(s.grid.y0 - (p[1] - ri), 0.0) - ti.max(p[1] + ri - s.grid.y1, 0.0)
            s.f[i] = fi
            acc[0] += fi.dot(s.v[i])
            acc[1] += fi.dot(fi)
            acc[2] += s.v[i].dot(s.v[i])
            acc[3] = ti.max(acc[3], fi.norm())
            dd = p - s.xref[i]
            acc[4] = ti.max(acc[4], dd.dot(dd))
        for c in ti.static(range(5)):
            s.part[b, c] = acc[c]
    out = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], ti.f64)
    ti.loop_config(serialize=True)
    for b in range(s.nb):
        out[0] += s.part[b, 0]
        out[1] += s.part[b, 1]
        out[2] += s.part[b, 2]
        out[3] = ti.max(out[3], s.part[b, 3])
        out[4] = ti.max(out[4], s.part[b, 4])
    return out


@ti.kernel
def contact_stats(s: ti.template(), scale: ti.f64) -> ti.types.vector(2, ti.f64):
    """(number of overlapping pairs, sum of their overlaps), in block order."""
    for b in range(s.nb):
        cnt, tot = 0.0, 0.0
        for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, s.n)):
            for k in range(s.nc[i]):
                j = s.nl[i, k]
                ov = (s.r0[i] + s.r0[j]) * scale - (s.x[j] - s.x[i]).norm()
                if j > i and ov > 0:
                    cnt += 1.0
                    tot += ov
        s.part[b, 0] = cnt
        s.part[b, 1] = tot
    out = ti.Vector([0.0, 0.0], ti.f64)
    ti.loop_config(serialize=True)
    for b in range(s.nb):
        out[0] += s.part[b, 0]
        out[1] += s.part[b, 1]
    return out


@ti.kernel
def fire_step(s: ti.template(), dt: ti.f64, cv: ti.f64, cf: ti.f64):
    """v <- cv v + cf F + dt F / m, x <- x + dt v (the FIRE mixing and semi-implicit Euler)."""
    for i in range(s.n):
        vi = cv * s.v[i] + cf * s.f[i] + dt * s.inv_m[i] * s.f[i]
        s.v[i] = vi
        s.x[i] += dt * vi


# ----------------------------------------------------------------------------------------------
# The FIRE loop


class Control:
    """FIRE's time step and mixing (Bitzek et al. 2006; `FIRE`, time steps in sqrt(m_min / k))."""

    def __init__(self, m_min: float):
        c = FIRE
        self.dt = c["dt0"] * math.sqrt(m_min)
        self.dt_max = c["dt_max"] * math.sqrt(m_min)
        self.dt_min = 0.02 * self.dt
        self.alpha = c["alpha0"]
        self.since_negative = 0

    def update(self, power: float, f2: float, v2: float) -> tuple[float, float, float]:
        """(dt, cv, cf) of the next step, from the power F.v and |F|^2, |v|^2."""
        c = FIRE
        if power >= 0:
            cf = self.alpha * math.sqrt(v2 / f2) if f2 > 0 else 0.0
            cv = 1 - self.alpha
            self.since_negative += 1
            if self.since_negative > c["n_min"]:
                self.dt = min(self.dt * c["f_inc"], self.dt_max)
                self.alpha *= c["f_alpha"]
        else:
            cv, cf = 0.0, 0.0
            self.dt = max(self.dt * c["f_dec"], self.dt_min)
            self.alpha, self.since_negative = c["alpha0"], 0
        return self.dt, cv, cf


def _residual(s: Fields, scale: float, fmax: float) -> float:
    """Largest net force on a grain over the mean contact force."""
    contacts, ov_sum = (float(c) for c in contact_stats(s, scale))
    mean_f = ov_sum / contacts if contacts else 0.0
    return fmax / mean_f if mean_f > 0 else (0.0 if fmax == 0 else float("inf"))


def iterate(s: Fields, control: Control, report, *, tolerance: float, max_steps: int, grow_steps: int,
            grow_from: float) -> tuple[int, bool, float]:
    """The radius growth and FIRE steps until equilibrium; returns (steps, converged, residual)."""
    scale = grow_from if grow_steps > 0 else 1.0
    build_lists(s, scale)
    converged, residual, k = False, float("inf"), 0
    for k in range(1, max_steps + 1):
        if k <= grow_steps:
            scale = grow_from + (1 - grow_from) * k / grow_steps
        power, f2, v2, fmax, disp2 = (float(c) for c in forces(s, scale))
        if disp2 > (SKIN / 2) ** 2 * 0.9 or k <= grow_steps and k % 50 == 0:
            build_lists(s, scale)
            power, f2, v2, fmax, disp2 = (float(c) for c in forces(s, scale))
        if k > grow_steps and k % 20 == 0:
            residual = _residual(s, scale, fmax)
            report(k, None, f"residual force {residual:.1e} of the mean contact force")
            if fmax == 0.0 or residual < tolerance:
                converged = True
                break
        fire_step(s, *control.update(power, f2, v2))
    return k, converged, residual


def relax(xy0: np.ndarray, radius: np.ndarray, box, diameter: float, *, arch: str = "cpu",
          progress: bool = False, tolerance: float = TOLERANCE, max_steps: int = MAX_STEPS,
          grow_steps: int = GROW_STEPS, grow_from: float = GROW_FROM, label: str = "packing"):
    """Radius expansion then FIRE relaxation of disks `radius` [N] (m) from `xy0` [N, 2] (m) inside the
    walls `box`; returns (xy [N, 2] in m, steps, converged, residual max |F| / mean contact force)."""
    init_taichi(arch, "f64")
    D = diameter
    xy, r = xy0 / D, radius / D
    mass = (r / 0.5) ** 2                      # m_i = (R_i / R)^2
    s = allocate(xy, r, mass, grid(xy, r, tuple(b / D for b in box)))
    report = Progress(label, progress, unit="FIRE step")
    k, converged, residual = iterate(s, Control(float(mass.min())), report, tolerance=tolerance,
                                     max_steps=max_steps, grow_steps=grow_steps, grow_from=grow_from)
    fl = s.flags.to_numpy()
    if fl[0] or fl[1]:
        raise RuntimeError(f"packing generation: neighbour {'cell' if fl[0] else 'list'} overflow "
                           "(raise the capacity in taichigran.geometry.fire)")
    if report.said or not converged:
        report.say(f"{'relaxed' if converged else 'NOT relaxed'} after {k} FIRE steps (residual force "
                   f"{residual:.1e}), {report.elapsed():.1f} s", force=True)
    return s.x.to_numpy() * D, k, converged, float(residual)
