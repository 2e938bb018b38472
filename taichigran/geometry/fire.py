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

On the device, three launches a step and no transfer (`step`): `refresh` rebuilds the cell list and
the Verlet lists (skin SKIN) only when a contact may be missing from them (twice the largest
displacement since the last build, plus the radii's growth since, above 0.95 SKIN); `_forces` gathers
each grain's force from its list; `_fire` tests convergence (then freezes the packing), updates FIRE's
dt and mixing (`fire_update`) and moves the grains. The host looks every CHECK steps (progress, stop).
Deterministic: no floating-point atomics, each grain sums its own neighbours in list order, a cell's
members sorted by index after an integer-atomic fill, sums per block of BLOCK grains then over the
blocks in order; so a seed gives the same packing, bit for bit, whatever the thread count.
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
CHECK = 50                 # steps between the host's looks at the device (progress, stop)
SERIAL_BELOW = 20_000      # fewer grains relax on one CPU thread (a launch waking a second costs more)
STEPS_PER_ROOT = 200       # the ETA's guess: about this many steps times sqrt(N) (measured 140-190)
# FIRE parameters (Bitzek et al. 2006); time steps in units of sqrt(m_min / k)
FIRE = {"dt0": 0.05, "dt_max": 0.5, "n_min": 5, "f_inc": 1.1, "f_dec": 0.5, "alpha0": 0.1,
        "f_alpha": 0.99}
# columns of the per-block partial sums `part` and of their totals `sums`
POWER, F2, V2, FMAX, DISP2, CONTACTS, OVERLAP = range(7)
SUMS = 7
# entries of the device-side FIRE state `ctl`
DT, ALPHA, SINCE, CV, CF, DT_MAX, DT_MIN, STOPPED, STEPS, RESIDUAL, SCALE_BUILT, R_MAX = range(12)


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
    list nl [N, SLOTS] with its lengths nc [N]; the cell list, counts cell_n [ncx ncy] and members
    cell_i [ncx ncy, cap] (cell cx ncy + cy); flags [4] (cell overflow, list overflow, rebuild now,
    rebuilds so far); per-block partial sums part [nb, 7] and largest squared displacements since the
    last build partd [nb]; the totals sums [7] and the FIRE state ctl [12]."""
    grid: Grid
    n: int
    nb: int
    ncell: int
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
    partd: object
    sums: object
    ctl: object


def allocate(xy: np.ndarray, r: np.ndarray, mass: np.ndarray, g: Grid) -> Fields:
    """Fields for grains at xy [N, 2] with final radii r [N] (in D) and masses [N], at rest; the lists
    are built at the first `refresh` (or `build_lists`)."""
    n = len(r)
    nb = (n + BLOCK - 1) // BLOCK
    ncell = g.ncx * g.ncy
    vec = lambda: ti.Vector.field(2, ti.f64, shape=n)
    s = Fields(grid=g, n=n, nb=nb, ncell=ncell, x=vec(), v=vec(), f=vec(), xref=vec(),
               r0=ti.field(ti.f64, shape=n), inv_m=ti.field(ti.f64, shape=n),
               nl=ti.field(ti.i32, shape=(n, SLOTS + 1)), nc=ti.field(ti.i32, shape=n),
               cell_n=ti.field(ti.i32, shape=ncell), cell_i=ti.field(ti.i32, shape=(ncell, g.cap)),
               flags=ti.field(ti.i32, shape=4), part=ti.field(ti.f64, shape=(nb, SUMS)),
               partd=ti.field(ti.f64, shape=nb), sums=ti.field(ti.f64, shape=SUMS),
               ctl=ti.field(ti.f64, shape=12))
    s.x.from_numpy(np.ascontiguousarray(xy, dtype=np.float64))
    s.r0.from_numpy(np.ascontiguousarray(r, dtype=np.float64))
    s.inv_m.from_numpy(np.ascontiguousarray(1 / mass, dtype=np.float64))
    s.v.fill(0)
    s.flags[2] = 1                              # no lists yet
    s.ctl[R_MAX] = float(np.max(r))
    return s


# ----------------------------------------------------------------------------------------------
# Kernels


@ti.func
def cell_of(s: ti.template(), p):
    """The cell cx ncy + cy holding the point p, clamped to the grid."""
    cx = ti.min(ti.max(ti.cast(ti.floor((p[0] - s.grid.x0) / s.grid.csx), ti.i32), 0), s.grid.ncx - 1)
    cy = ti.min(ti.max(ti.cast(ti.floor((p[1] - s.grid.y0) / s.grid.csy), ti.i32), 0), s.grid.ncy - 1)
    return cx, cy


@ti.func
def sort_cell(s: ti.template(), c):
    """Insertion sort of cell c's members by index (the integer-atomic fill leaves them in any order)."""
    m = ti.min(s.cell_n[c], s.grid.cap)
    for a in range(1, m):
        key = s.cell_i[c, a]
        b = a - 1
        while b >= 0:
            if s.cell_i[c, b] <= key:
                break
            s.cell_i[c, b + 1] = s.cell_i[c, b]
            b -= 1
        s.cell_i[c, b + 1] = key


@ti.func
def verlet_list(s: ti.template(), i, scale):
    """Grain i's list: the grains within (r_i + r_j) scale + SKIN, cells and members in order. No
    branch on the distance: each candidate is written to the next free slot, which only a grain in
    reach keeps (slot SLOTS is scratch; more than SLOTS in reach is an overflow)."""
    cx, cy = cell_of(s, s.x[i])
    xi, ri = s.x[i], s.r0[i]
    cnt = 0
    for dx, dy in ti.ndrange((-1, 2), (-1, 2)):
        ax, ay = cx + dx, cy + dy
        if 0 <= ax < s.grid.ncx and 0 <= ay < s.grid.ncy:
            c = ax * s.grid.ncy + ay
            for k in range(ti.min(s.cell_n[c], s.grid.cap)):
                j = s.cell_i[c, k]
                d = s.x[j] - xi
                reach = (ri + s.r0[j]) * scale + SKIN
                s.nl[i, ti.min(cnt, SLOTS)] = j
                cnt += ti.select((d.dot(d) < reach * reach) & (j != i), 1, 0)
    if cnt > SLOTS:
        s.flags[1] = 1
    s.nc[i] = ti.min(cnt, SLOTS)
    s.xref[i] = xi


@ti.func
def rebuild_wanted(s: ti.template(), scale):
    """Set flags[2] if a contact may be missing from the lists (serial: the blocks' largest
    displacements in order)."""
    d2 = 0.0
    for b in range(s.nb):
        d2 = ti.max(d2, s.partd[b])
    if 2 * ti.sqrt(d2) + 2 * s.ctl[R_MAX] * (scale - s.ctl[SCALE_BUILT]) > 0.95 * SKIN:
        s.flags[2] = 1


@ti.func
def fill_cell(s: ti.template(), i):
    """Grain i into its cell (an integer atomic: the same set whatever the order)."""
    cx, cy = cell_of(s, s.x[i])
    k = ti.atomic_add(s.cell_n[cx * s.grid.ncy + cy], 1)
    if k < s.grid.cap:
        s.cell_i[cx * s.grid.ncy + cy, k] = i
    else:
        s.flags[0] = 1


@ti.func
def built(s: ti.template(), scale):
    """Serial: record a build (its radius scale, the count) and lower the request."""
    if s.flags[2]:
        s.ctl[SCALE_BUILT] = scale
        s.flags[3] += 1
    s.flags[2] = 0


@ti.func
def grain_force(s: ti.template(), i, scale):
    """Grain i's force from its list's overlaps and the walls, its contacts and their overlap sum
    (no branch on the overlap: a list entry out of contact adds zeros)."""
    ri, xi = s.r0[i] * scale, s.x[i]
    fi = ti.Vector([0.0, 0.0], ti.f64)
    cnt, ovs = 0.0, 0.0
    for k in range(s.nc[i]):
        j = s.nl[i, k]
        d = s.x[j] - xi
        dist = ti.max(ti.sqrt(d.dot(d)), 1e-12)
        ov = ti.max(ri + s.r0[j] * scale - dist, 0.0)
        fi -= ov / dist * d
        cnt += ti.select(ov > 0, 1.0, 0.0)
        ovs += ov
    fi[0] += ti.max(s.grid.x0 - (xi[0] - ri), 0.0) - ti.max(xi[0] + ri - s.grid.x1, 0.0)
    fi[1] += ti.max(s.grid.y0 - (xi[1] - ri), 0.0) - ti.max(xi[1] + ri - s.grid.y1, 0.0)
    return fi, cnt, ovs


@ti.func
def block_forces(s: ti.template(), b, scale):
    """f of block b's grains and its partial sums `part`: F.v, |F|^2, |v|^2, max |F_i|,
    max |x_i - xref_i|^2, contacts (each pair twice) and their overlaps."""
    acc = ti.Vector([0.0] * SUMS, ti.f64)
    for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, s.n)):
        fi, cnt, ovs = grain_force(s, i, scale)
        s.f[i] = fi
        vi, dd = s.v[i], s.x[i] - s.xref[i]
        acc[POWER] += fi.dot(vi)
        acc[F2] += fi.dot(fi)
        acc[V2] += vi.dot(vi)
        acc[FMAX] = ti.max(acc[FMAX], fi.dot(fi))
        acc[DISP2] = ti.max(acc[DISP2], dd.dot(dd))
        acc[CONTACTS] += cnt
        acc[OVERLAP] += ovs
    for c in ti.static(range(SUMS)):
        s.part[b, c] = acc[c]


@ti.func
def totals(s: ti.template()):
    """Serial: `sums` from the blocks' partial sums, in block order (max |F_i| from its square)."""
    out = ti.Vector([0.0] * SUMS, ti.f64)
    for b in range(s.nb):
        for c in ti.static(range(SUMS)):
            if ti.static(c in (FMAX, DISP2)):
                out[c] = ti.max(out[c], s.part[b, c])
            else:
                out[c] += s.part[b, c]
    out[FMAX] = ti.sqrt(out[FMAX])
    for c in ti.static(range(SUMS)):
        s.sums[c] = out[c]


@ti.func
def fire_update(s: ti.template(), power, f2, v2):
    """FIRE's dt and mixing (cv, cf) of the next step into `ctl`, from F.v, |F|^2 and |v|^2."""
    if power >= 0:
        s.ctl[CF] = s.ctl[ALPHA] * ti.sqrt(v2 / f2) if f2 > 0 else 0.0
        s.ctl[CV] = 1 - s.ctl[ALPHA]
        s.ctl[SINCE] += 1
        if s.ctl[SINCE] > FIRE["n_min"]:
            s.ctl[DT] = ti.min(s.ctl[DT] * FIRE["f_inc"], s.ctl[DT_MAX])
            s.ctl[ALPHA] *= FIRE["f_alpha"]
    else:
        s.ctl[CV] = 0.0
        s.ctl[CF] = 0.0
        s.ctl[DT] = ti.max(s.ctl[DT] * FIRE["f_dec"], s.ctl[DT_MIN])
        s.ctl[ALPHA] = FIRE["alpha0"]
        s.ctl[SINCE] = 0.0


@ti.func
def control(s: ti.template(), tolerance, may_stop):
    """Serial: the convergence test (stop: freeze the packing), else FIRE's update."""
    if s.ctl[STOPPED] == 0:
        fmax, mean_f = s.sums[FMAX], 0.0
        if s.sums[CONTACTS] > 0:
            mean_f = s.sums[OVERLAP] / s.sums[CONTACTS]
        residual = 0.0
        if fmax > 0:
            residual = fmax / mean_f if mean_f > 0 else ti.math.inf
        s.ctl[RESIDUAL] = residual
        s.ctl[STEPS] += 1
        if may_stop and residual < tolerance:
            s.ctl[STOPPED] = 1
        else:
            fire_update(s, s.sums[POWER], s.sums[F2], s.sums[V2])


@ti.func
def block_move(s: ti.template(), b):
    """v <- cv v + cf F + dt F / m, x <- x + dt v for block b's grains, and their largest squared
    displacement since the last list build."""
    dt, cv, cf = s.ctl[DT], s.ctl[CV], s.ctl[CF]
    d2 = s.partd[b]
    for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, s.n)):
        vi = cv * s.v[i] + (cf + dt * s.inv_m[i]) * s.f[i]
        s.v[i] = vi
        xi = s.x[i] + dt * vi
        s.x[i] = xi
        dd = xi - s.xref[i]
        d2 = ti.max(d2, dd.dot(dd))
    s.partd[b] = d2


@ti.kernel
def _step(s: ti.template(), scale: ti.f64, tolerance: ti.f64, may_stop: ti.i32):
    """One FIRE step in one launch: the lists if a contact may be missing from them (`refresh`), the
    forces and their sums (`_forces`), the control and the move (`_fire`)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        rebuild_wanted(s, scale)
    for c in range(s.ncell * s.flags[2]):
        s.cell_n[c] = 0
    for i in range(s.n * s.flags[2]):
        fill_cell(s, i)
    for c in range(s.ncell * s.flags[2]):
        sort_cell(s, c)
    for i in range(s.n * s.flags[2]):
        verlet_list(s, i, scale)
    for b in range(s.nb * s.flags[2]):
        s.partd[b] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        built(s, scale)
    for b in range(s.nb):
        block_forces(s, b, scale)
    ti.loop_config(serialize=True)
    for _ in range(1):
        totals(s)
        control(s, tolerance, may_stop)
    for b in range(s.nb):
        if s.ctl[STOPPED] == 0:
            block_move(s, b)


@ti.kernel
def refresh(s: ti.template(), scale: ti.f64):
    """Rebuild the cell and Verlet lists if flags[2] asks for it or a contact may be missing from them."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        rebuild_wanted(s, scale)
    for c in range(s.ncell * s.flags[2]):
        s.cell_n[c] = 0
    for i in range(s.n * s.flags[2]):
        fill_cell(s, i)
    for c in range(s.ncell * s.flags[2]):
        sort_cell(s, c)
    for i in range(s.n * s.flags[2]):
        verlet_list(s, i, scale)
    for b in range(s.nb * s.flags[2]):
        s.partd[b] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        built(s, scale)


@ti.kernel
def _forces(s: ti.template(), scale: ti.f64):
    """f from the overlaps and the walls, then their totals `sums` (`block_forces`)."""
    for b in range(s.nb):                        # per block in parallel, then the blocks in order
        block_forces(s, b, scale)
    ti.loop_config(serialize=True)
    for _ in range(1):
        totals(s)


@ti.kernel
def _fire(s: ti.template(), tolerance: ti.f64, may_stop: ti.i32):
    """The convergence test and FIRE update (`control`), then the move (`block_move`)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        control(s, tolerance, may_stop)
    for b in range(s.nb):
        if s.ctl[STOPPED] == 0:
            block_move(s, b)


def step(s: Fields, scale: float, tolerance: float, may_stop: bool):
    """One FIRE step on the device, one launch and no transfer: lists if needed, forces, control,
    move."""
    _step(s, scale, tolerance, int(may_stop))


def build_lists(s: Fields, scale: float):
    """The cell list, then each grain's Verlet list: the grains within (r_i + r_j) scale + SKIN."""
    s.flags[2] = 1
    refresh(s, scale)


def forces(s: Fields, scale: float) -> np.ndarray:
    """f from the overlaps and the walls; returns (F.v, |F|^2, |v|^2, max |F_i|, max |x_i - xref_i|^2)."""
    _forces(s, scale)
    return s.sums.to_numpy()[:5]


# ----------------------------------------------------------------------------------------------
# The FIRE loop


class Control:
    """The starting state of FIRE's time step and mixing (Bitzek et al. 2006; `FIRE`, time steps in
    sqrt(m_min / k)); the device's controller (`fire_update`) carries it on."""

    def __init__(self, m_min: float):
        c = FIRE
        self.dt = c["dt0"] * math.sqrt(m_min)
        self.dt_max = c["dt_max"] * math.sqrt(m_min)
        self.dt_min = 0.02 * self.dt
        self.alpha = c["alpha0"]
        self.since_negative = 0

    def load(self, s: Fields):
        """Start the device's controller in `s` from this state."""
        for key, value in ((DT, self.dt), (ALPHA, self.alpha), (SINCE, self.since_negative),
                           (DT_MAX, self.dt_max), (DT_MIN, self.dt_min)):
            s.ctl[key] = value


def _check_flags(s: Fields):
    fl = s.flags.to_numpy()
    if fl[0] or fl[1]:
        raise RuntimeError(f"packing generation: neighbour {'cell' if fl[0] else 'list'} overflow "
                           "(raise the capacity in taichigran.geometry.fire)")


def iterate(s: Fields, control: Control, report, *, tolerance: float, max_steps: int, grow_steps: int,
            grow_from: float, expected: int | None = None) -> tuple[int, bool, float]:
    """The radius growth and FIRE steps until equilibrium; returns (steps, converged, residual).
    `report(step, expected or None, text)` every CHECK steps."""
    control.load(s)
    s.flags[2] = 1
    for k in range(1, max_steps + 1):
        scale = grow_from + (1 - grow_from) * k / grow_steps if k <= grow_steps else 1.0
        step(s, scale, tolerance, k > grow_steps)
        if k % CHECK == 0 or k == max_steps:
            ctl = s.ctl.to_numpy()
            _check_flags(s)
            report(k, expected if expected and k < expected else None,
                   f"residual force {ctl[RESIDUAL]:.1e} of the mean contact force")
            if ctl[STOPPED]:
                break
    ctl = s.ctl.to_numpy()
    return int(ctl[STEPS]), bool(ctl[STOPPED]), float(ctl[RESIDUAL])


def relax(xy0: np.ndarray, radius: np.ndarray, box, diameter: float, *, arch: str = "cpu",
          progress: bool = False, tolerance: float = TOLERANCE, max_steps: int = MAX_STEPS,
          grow_steps: int = GROW_STEPS, grow_from: float = GROW_FROM, label: str = "packing"):
    """Radius expansion then FIRE relaxation of disks `radius` [N] (m) from `xy0` [N, 2] (m) inside the
    walls `box`; returns (xy [N, 2] in m, steps, converged, residual max |F| / mean contact force)."""
    init_taichi(arch, "f64", threads=1 if arch == "cpu" and len(radius) < SERIAL_BELOW else None)
    D = diameter
    xy, r = xy0 / D, radius / D
    mass = (r / 0.5) ** 2                      # m_i = (R_i / R)^2
    s = allocate(xy, r, mass, grid(xy, r, tuple(b / D for b in box)))
    report = Progress(label, progress, unit="FIRE step")
    k, converged, residual = iterate(s, Control(float(mass.min())), report, tolerance=tolerance,
                                     max_steps=max_steps, grow_steps=grow_steps, grow_from=grow_from,
                                     expected=int(STEPS_PER_ROOT * math.sqrt(len(radius))))
    _check_flags(s)
    if report.said or not converged:
        report.say(f"{'relaxed' if converged else 'NOT relaxed'} after {k} FIRE steps (residual force "
                   f"{residual:.1e}), {report.elapsed():.1f} s", force=True)
    return s.x.to_numpy() * D, k, converged, float(residual)
