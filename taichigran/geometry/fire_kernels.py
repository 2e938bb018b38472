"""The kernels of the FIRE relaxation (`geometry.fire`, which holds the fields and the host's loop):
the cell and Verlet lists, the forces and their deterministic sums, FIRE's controller and the move,
`_step`, a whole FIRE step in one launch, its lists rebuilt in it (a GPU's), and `_steps`, the CPU's
launches of many steps (`refresh` before one when the lists need rebuilding).

Lengths in D, k = 1 (`geometry.fire`). Deterministic: no floating-point atomics, each grain sums its
own neighbours in list order, a cell's members sorted by index after an integer-atomic fill, sums per
block of BLOCK grains then over the blocks in order.
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations as objects

import taichi as ti

from taichigran.backend import CPU_TASK

SKIN = 0.15                # Verlet skin, in diameters D
SLOTS = 16                 # neighbour-list slots per grain
BLOCK = 128                # grains per block of the deterministic reductions
# FIRE parameters (Bitzek et al. 2006); time steps in units of sqrt(m_min / k)
FIRE = {"dt0": 0.05, "dt_max": 0.5, "n_min": 5, "f_inc": 1.1, "f_dec": 0.5, "alpha0": 0.1,
        "f_alpha": 0.99}
UNJAMMED = 5e-7            # D: a random packing whose mean contact overlap falls below this (1e-6 of R,
                           # the contact tolerance) carries no force: it does not jam (`control`)
RELAXED, NO_FORCE = 1, 2   # ctl[STOPPED]: relaxed, or stopped unjammed (0: running)
# columns of the per-block partial sums `part` and of their totals `sums`
POWER, F2, V2, FMAX, DISP2, CONTACTS, OVERLAP = range(7)
SUMS = 7
# entries of the device-side FIRE state `ctl`
DT, ALPHA, SINCE, CV, CF, DT_MAX, DT_MIN, STOPPED, STEPS, RESIDUAL, SCALE_BUILT, R_MAX, NO_FORCE_BELOW = range(13)
CTL = 13
# rows of `sync`, the CPU's launches of many steps (`_steps`), each counter on a cache line of its own:
# items taken, force items done, steps controlled, move items done, steps checked, stop, steps taken
CLAIMED, FORCED, CONTROLLED, MOVED, CHECKED, STOP, TAKEN = range(7)
SYNC = 7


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
def rebuild_due(s: ti.template(), scale) -> ti.i32:
    """Whether a contact may be missing from the lists at radius scale `scale` (serial: the blocks'
    largest displacements in order)."""
    d2 = 0.0
    for b in range(s.nb):
        d2 = ti.max(d2, s.partd[b])
    return 2 * ti.sqrt(d2) + 2 * s.ctl[R_MAX] * (scale - s.ctl[SCALE_BUILT]) > 0.95 * SKIN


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
def block_forces(s: ti.template(), b, scale, disp: ti.template() = False):
    """f of block b's grains and its partial sums `part`: F.v, |F|^2, |v|^2, max |F_i|,
    with `disp` max |x_i - xref_i|^2 (else 0: the move keeps its own, `partd`), contacts (each pair
    twice) and their overlaps."""
    acc = ti.Vector([0.0] * SUMS, ti.f64)
    for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, s.n)):
        fi, cnt, ovs = grain_force(s, i, scale)
        s.f[i] = fi
        vi = s.v[i]
        acc[POWER] += fi.dot(vi)
        acc[F2] += fi.dot(fi)
        acc[V2] += vi.dot(vi)
        acc[FMAX] = ti.max(acc[FMAX], fi.dot(fi))
        if ti.static(disp):
            dd = s.x[i] - s.xref[i]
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
    """Serial: the convergence test (stop: freeze the packing), the test whether the contacts still
    carry a force, a mean overlap of at least ctl[NO_FORCE_BELOW] (stop: the packing does not jam; 0: no
    such test), else FIRE's update."""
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
            s.ctl[STOPPED] = RELAXED
        elif may_stop and mean_f < s.ctl[NO_FORCE_BELOW]:
            s.ctl[STOPPED] = NO_FORCE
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


@ti.func
def rebuild_lists(s: ti.template(), scale):
    """`refresh`'s tasks (each loop a parallel task of its own, or with `s.serial` on the launching
    thread): whether to rebuild, then, when asked, the cell and Verlet lists."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        if rebuild_due(s, scale):
            s.flags[2] = 1
    ti.loop_config(serialize=s.serial)
    for c in range(s.ncell * s.flags[2]):
        s.cell_n[c] = 0
    ti.loop_config(serialize=s.serial)
    for i in range(s.n * s.flags[2]):
        fill_cell(s, i)
    ti.loop_config(serialize=s.serial)
    for c in range(s.ncell * s.flags[2]):
        sort_cell(s, c)
    ti.loop_config(serialize=s.serial)
    for i in range(s.n * s.flags[2]):
        verlet_list(s, i, scale)
    ti.loop_config(serialize=s.serial)
    for b in range(s.nb * s.flags[2]):
        s.partd[b] = 0.0
    ti.loop_config(serialize=True)
    for _ in range(1):
        built(s, scale)


@ti.kernel
def _step(s: ti.template(), scale: ti.f64, tolerance: ti.f64, may_stop: ti.i32):
    """One FIRE step in one launch (a GPU's loop, `fire.step`): the lists rebuilt first if a contact
    may be missing from them (`rebuild_lists`), the forces and their sums (`_forces`), the control and
    the move (`_fire`)."""
    rebuild_lists(s, scale)
    ti.loop_config(serialize=s.serial)
    for b in range(s.nb):
        block_forces(s, b, scale)
    ti.loop_config(serialize=True)
    for _ in range(1):
        totals(s)
        control(s, tolerance, may_stop)
    ti.loop_config(serialize=s.serial)
    for b in range(s.nb):
        if s.ctl[STOPPED] == 0:
            block_move(s, b)


@ti.func
def wait_for(s: ti.template(), counter, target) -> ti.i32:
    """Spin until sync[counter] reaches `target` or the launch stops; returns whether it stopped."""
    while ti.atomic_add(s.sync[counter, 0], 0) < target and ti.atomic_add(s.sync[STOP, 0], 0) == 0:
        pass
    return ti.atomic_add(s.sync[STOP, 0], 0)


@ti.kernel
def _steps(s: ti.template(), k0: ti.i32, count: ti.i32, tolerance: ti.f64, grow_steps: ti.i32):
    """FIRE steps k0 ... k0 + count - 1 on the CPU in one launch, one task a worker (`s.workers`), the
    lists up to date. Each step is 2 ni + 2 items, taken in order from a counter: ni items of s.item
    blocks' forces, the control (the blocks' sums in order and `control`, as `_step` does), ni items
    of s.item blocks' moves, and the check whether the next step needs new lists. An item waits for the
    items before it that it needs (the control for the forces, a move for the control, the check for
    the moves, the next forces for the check), all taken earlier by running workers: no deadlock, and
    one worker alone takes them in order. The launch stops when the packing is relaxed or the next
    step needs new lists (flags[2], for the host's `refresh`). Step k's radius scale:
    scales[min(k, grow_steps + 1)]; sync[TAKEN, 0]: the steps it took to the end (a step whose
    control stops the relaxation moves nothing and is not counted: `ctl[STEPS]` counts it)."""
    ti.loop_config(serialize=True)
    for c in range(SYNC):
        s.sync[c, 0] = 0
    for w in range(s.workers * CPU_TASK):      # one task a worker (`backend.CPU_TASK`)
        while w % CPU_TASK == 0:
            item = ti.atomic_add(s.sync[CLAIMED, 0], 1)
            ni = (s.nb + s.item - 1) // s.item
            per = 2 * ni + 2
            if item >= count * per:
                break
            j, r = item // per, item % per
            k = k0 + j
            if r < ni:                                 # blocks' forces, once step j - 1 is checked
                if wait_for(s, CHECKED, j):
                    break
                for b in range(r * s.item, ti.min(r * s.item + s.item, s.nb)):
                    block_forces(s, b, s.scales[ti.min(k, grow_steps + 1)])
                ti.atomic_add(s.sync[FORCED, 0], 1)
            elif r == ni:                              # the control, once every block has its forces
                if wait_for(s, FORCED, (j + 1) * ni):
                    break
                totals(s)
                control(s, tolerance, k > grow_steps)
                if s.ctl[STOPPED] != 0:
                    ti.atomic_add(s.sync[STOP, 0], 1)
                ti.atomic_add(s.sync[CONTROLLED, 0], 1)
            elif r <= 2 * ni:                          # blocks' moves, once the control is done
                if wait_for(s, CONTROLLED, j + 1):
                    break
                for b in range((r - ni - 1) * s.item, ti.min((r - ni) * s.item, s.nb)):
                    block_move(s, b)
                ti.atomic_add(s.sync[MOVED, 0], 1)
            else:                                      # the check, once every block has moved
                if wait_for(s, MOVED, (j + 1) * ni):
                    break
                s.sync[TAKEN, 0] = j + 1
                if rebuild_due(s, s.scales[ti.min(k + 1, grow_steps + 1)]):
                    s.flags[2] = 1
                    ti.atomic_add(s.sync[STOP, 0], 1)
                ti.atomic_add(s.sync[CHECKED, 0], 1)


@ti.kernel
def refresh(s: ti.template(), scale: ti.f64):
    """Rebuild the cell and Verlet lists if flags[2] asks for it or a contact may be missing from them."""
    rebuild_lists(s, scale)


@ti.kernel
def _forces(s: ti.template(), scale: ti.f64):
    """f from the overlaps and the walls, then their totals `sums` (`block_forces`)."""
    ti.loop_config(serialize=s.serial)
    for b in range(s.nb):                        # per block in parallel, then the blocks in order
        block_forces(s, b, scale, True)
    ti.loop_config(serialize=True)
    for _ in range(1):
        totals(s)


@ti.kernel
def _fire(s: ti.template(), tolerance: ti.f64, may_stop: ti.i32):
    """The convergence test and FIRE update (`control`), then the move (`block_move`)."""
    ti.loop_config(serialize=True)
    for _ in range(1):
        control(s, tolerance, may_stop)
    ti.loop_config(serialize=s.serial)
    for b in range(s.nb):
        if s.ctl[STOPPED] == 0:
            block_move(s, b)
