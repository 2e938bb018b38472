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

It stops when the largest net force on a grain is below `tolerance` times the mean contact force, or,
when asked (`Control`'s `no_force_below`: random packings, UNJAMMED = 5e-7 D, the contact tolerance),
when the mean contact overlap falls below it: then the contacts carry no force and the packing does
not jam (equal disks at a porosity of 0.15 order and unjam; `disorder` refuses such a packing in one
line). Not for jittered lattices, whose overlaps are of the order of their radius spread times D.

On the device (the kernels in `geometry.fire_kernels`): the cell list and the Verlet lists (skin
SKIN) are rebuilt only when a contact may be missing from them (twice the largest displacement since
the last build, plus the radii's growth since, above 0.95 SKIN); each grain gathers its force from
its list; the convergence test (then the packing is frozen), FIRE's dt and mixing, and the move. A GPU
takes one launch a step (`step`, the rebuild in it); the CPU one launch for all the steps up to the
host's next look or rebuild, one task a worker taking the steps' forces, control, moves and check as
items in order (`_steps`: a parallel loop a phase woke the pool's threads three times a step, and a
second core gave nothing), the lists rebuilt between launches. The host looks every CHECK steps
(progress with an ETA, stop). Deterministic: no floating-point atomics, each grain sums its own
neighbours in list order, a cell's members sorted by index after an integer-atomic fill, sums per
block of BLOCK grains then over the blocks in order; so a seed gives the same packing, bit for bit,
whatever the thread count.
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations as objects

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from taichigran.backend import CPU_ARCHS, cpu_workers, init_taichi, running
from taichigran.geometry.fire_kernels import (
    ALPHA,
    BLOCK,
    CTL,
    DT,
    DT_MAX,
    DT_MIN,
    FIRE,
    NO_FORCE,
    NO_FORCE_BELOW,
    R_MAX,
    RELAXED,
    RESIDUAL,
    SINCE,
    SKIN,
    SLOTS,
    STEPS,
    STOPPED,
    SUMS,
    SYNC,
    TAKEN,
    _forces,
    _step,
    _steps,
    refresh,
)
from taichigran.progress import Progress

GROW_FROM = 0.6            # radii start at this fraction of their final value
GROW_STEPS = 2000          # FIRE steps over which the radii grow to their final value
TOLERANCE = 1e-6           # equilibrium: max |net force| < TOLERANCE x mean contact force
MAX_STEPS = 400_000
CHECK = 50                 # steps between the host's looks at the device (progress, stop)
SERIAL_BELOW = 4_000       # fewer grains relax on one CPU thread (handing items over costs more than it splits)
ITEM = 4                   # blocks a work item of the CPU's launches (`Fields.item`), at least;
ITEMS_A_WORKER = 8         # a phase is this many items a worker
STEPS_PER_ROOT = 200       # the ETA's guess: about this many steps times sqrt(N) (measured 140-190)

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
    list nl [N, SLOTS + 1] (the last slot scratch) with its lengths nc [N]; the cell list, counts
    cell_n [ncx ncy] and members cell_i [ncx ncy, cap] (cell cx ncy + cy); flags [4] (cell overflow,
    list overflow, rebuild now, rebuilds so far); per-block partial sums part [nb, 7] and largest
    squared displacements since the last build partd [nb]; the totals sums [7] and the FIRE state
    ctl [CTL]; the CPU's launches of many steps (`_steps`) hand over through sync [SYNC, 16] (a counter a
    cache line) and read step k's radius scale from scales [grow steps + 2] (`iterate` fills it)."""
    grid: Grid
    cpu: bool                                   # launches of many steps (`_steps`); a GPU: one a step
    serial: bool                                # one CPU thread: the rebuild's loops on the launching one
    workers: int                                # the CPU's launches of many steps: a task each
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
    sync: object
    scales: object = None

    @property
    def item(self) -> int:
        """Blocks a work item of the CPU's launches (`fire_kernels._steps`): ITEMS_A_WORKER items a
        worker in each phase, ITEM blocks at least. Items group blocks only: the arithmetic is the
        same whatever their size. Larger items hand over less: 1e5 grains on two threads 66.8 s with
        this rule's 16 items a phase, 65-66 s with 25 or 13, 74 s with 49, 79 s with 195 (4 blocks an
        item before; docs/benchmarks.md)."""
        return max(ITEM, -(-self.nb // (ITEMS_A_WORKER * self.workers)))


def allocate(xy: np.ndarray, r: np.ndarray, mass: np.ndarray, g: Grid) -> Fields:
    """Fields for grains at xy [N, 2] with final radii r [N] (in D) and masses [N], at rest; the lists
    are built at the first `refresh` (or `build_lists`)."""
    n = len(r)
    nb = (n + BLOCK - 1) // BLOCK
    ncell = g.ncx * g.ncy
    vec = lambda: ti.Vector.field(2, ti.f64, shape=n)
    arch, threads = running()
    cpu = arch in CPU_ARCHS
    s = Fields(grid=g, cpu=cpu, serial=cpu and threads == 1, workers=cpu_workers() if cpu else 1,
               n=n, nb=nb, ncell=ncell,
               x=vec(), v=vec(), f=vec(), xref=vec(),
               r0=ti.field(ti.f64, shape=n), inv_m=ti.field(ti.f64, shape=n),
               nl=ti.field(ti.i32, shape=(n, SLOTS + 1)), nc=ti.field(ti.i32, shape=n),
               cell_n=ti.field(ti.i32, shape=ncell), cell_i=ti.field(ti.i32, shape=(ncell, g.cap)),
               flags=ti.field(ti.i32, shape=4), part=ti.field(ti.f64, shape=(nb, SUMS)),
               partd=ti.field(ti.f64, shape=nb), sums=ti.field(ti.f64, shape=SUMS),
               ctl=ti.field(ti.f64, shape=CTL), sync=ti.field(ti.i32, shape=(SYNC, 16)))
    s.x.from_numpy(np.ascontiguousarray(xy, dtype=np.float64))
    s.r0.from_numpy(np.ascontiguousarray(r, dtype=np.float64))
    s.inv_m.from_numpy(np.ascontiguousarray(1 / mass, dtype=np.float64))
    s.v.fill(0)
    s.flags[2] = 1                              # no lists yet
    s.ctl[R_MAX] = float(np.max(r))
    return s


def step(s: Fields, scale: float, tolerance: float, may_stop: bool):
    """One FIRE step at radius scale `scale` in one launch, the lists rebuilt in it when a contact may
    be missing from them (a GPU's loop: no read-back a step; the CPU's launches take many, `_steps`)."""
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
    sqrt(m_min / k)); the device's controller (`fire_update`) carries it on. `no_force_below` (D): stop
    once the mean contact overlap falls below it (the packing does not jam; 0: never)."""

    def __init__(self, m_min: float, no_force_below: float = 0.0):
        self.no_force_below = no_force_below
        c = FIRE
        self.dt = c["dt0"] * math.sqrt(m_min)
        self.dt_max = c["dt_max"] * math.sqrt(m_min)
        self.dt_min = 0.02 * self.dt
        self.alpha = c["alpha0"]
        self.since_negative = 0

    def load(self, s: Fields):
        """Start the device's controller in `s` from this state, running and with no steps counted
        (a `Fields` relaxed before relaxes again)."""
        for key, value in ((DT, self.dt), (ALPHA, self.alpha), (SINCE, self.since_negative),
                           (DT_MAX, self.dt_max), (DT_MIN, self.dt_min), (STOPPED, 0), (STEPS, 0),
                           (NO_FORCE_BELOW, self.no_force_below)):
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
    def scale_of(k):
        return grow_from + (1 - grow_from) * k / grow_steps if k <= grow_steps else 1.0

    s.scales = ti.field(ti.f64, shape=grow_steps + 2)
    s.scales.from_numpy(np.array([grow_from] + [scale_of(k) for k in range(1, grow_steps + 2)]))  # k >= 1
    k = 1
    while k <= max_steps:
        look = min(k + CHECK - 1 - (k - 1) % CHECK, max_steps)     # the host looks after this step
        if s.cpu:                              # launches up to the look, new lists between them
            if s.flags[2]:
                refresh(s, scale_of(k))
            _steps(s, k, look - k + 1, tolerance, grow_steps)
            k += int(s.sync[TAKEN, 0])
        else:
            step(s, scale_of(k), tolerance, k > grow_steps)
            k += 1
        if k > look or (s.cpu and s.ctl[STOPPED]):  # a GPU reads back at the looks only
            ctl = s.ctl.to_numpy()
            _check_flags(s)
            report(look, expected if expected and look < expected else None,
                   f"residual force {ctl[RESIDUAL]:.1e} of the mean contact force")
            if ctl[STOPPED]:
                break
    ctl = s.ctl.to_numpy()
    return int(ctl[STEPS]), int(ctl[STOPPED]) == RELAXED, float(ctl[RESIDUAL])


def relax(xy0: np.ndarray, radius: np.ndarray, box, diameter: float, *, arch: str = "cpu",
          progress: bool = False, tolerance: float = TOLERANCE, max_steps: int = MAX_STEPS,
          grow_steps: int = GROW_STEPS, grow_from: float = GROW_FROM, label: str = "packing",
          no_force_below: float = 0.0):
    """Radius expansion then FIRE relaxation of disks `radius` [N] (m) from `xy0` [N, 2] (m) inside the
    walls `box`, stopped early if the mean contact overlap falls below `no_force_below` (D; `Control`);
    returns (xy [N, 2] in m, steps, converged, residual max |F| / mean contact force)."""
    init_taichi(arch, "f64", threads=1 if arch == "cpu" and len(radius) < SERIAL_BELOW else None)
    D = diameter
    xy, r = xy0 / D, radius / D
    mass = (r / 0.5) ** 2                      # m_i = (R_i / R)^2
    s = allocate(xy, r, mass, grid(xy, r, tuple(b / D for b in box)))
    report = Progress(label, progress, unit="FIRE step")
    k, converged, residual = iterate(s, Control(float(mass.min()), no_force_below), report, tolerance=tolerance,
                                     max_steps=max_steps, grow_steps=grow_steps, grow_from=grow_from,
                                     expected=int(STEPS_PER_ROOT * math.sqrt(len(radius))))
    _check_flags(s)
    if int(s.ctl[STOPPED]) == NO_FORCE:        # the caller says what to change (`disorder`)
        report.say(f"stopped after {k} FIRE steps: the contacts carry no force, {report.elapsed():.1f} s")
    elif report.said or not converged:
        report.say(f"{'relaxed' if converged else 'NOT relaxed'} after {k} FIRE steps (residual force "
                   f"{residual:.1e}), {report.elapsed():.1f} s", force=True)
    return s.x.to_numpy() * D, k, converged, float(residual)
