"""Disordered packings: a triangular lattice with radius jitter (``kind = "jittered"``) and a
polydisperse random packing (``kind = "random"``), made the way DEM users make them, and the
``packing`` verb that draws a packing and prints its statistics.

Generation (this stage only; the wave solver keeps its fixed contact list):
1. radii R_i = R (1 + s xi_i), xi_i uniform in [-1, 1], R = D / 2 the material radius, s the
   ``radius_spread``; rescaled by one common factor so that the solid fraction sum(pi R_i^2) / (W H)
   is 1 - ``target_porosity`` exactly (jittered: the lattice's own porosity unless a target is given).
2. placement: random, uniform inside the box (random); the lattice sites (jittered).
3. radius expansion: radii grow from ``GROW_FROM`` times their final value to it during the first
   ``GROW_STEPS`` steps while the packing relaxes; rigid walls at the box edges confine it.
4. relaxation to mechanical equilibrium by FIRE (Bitzek et al. 2006) on linear repulsive springs
   (stiffness k = 1, masses m_i = (R_i / R)^2, lengths in units of D: the final geometry does not
   depend on Kn, so one packing serves any stiffness), neighbours from a cell list and a Verlet list
   with a skin, rebuilt when a grain has moved half the skin. Stops when the largest net force on a
   grain is below ``TOLERANCE`` times the mean contact force.
5. the contact network from the final overlaps (pairs with R_i + R_j - |x_j - x_i| > 0, and grains
   overlapping a wall). Rattlers (grains with fewer than two contacts, walls counted) are removed,
   repeatedly, since removing one can make another; their number is reported. ``vacancy_fraction``
   then removes grains at random (its own random stream, so all vacancy fractions of one seed share
   the relaxed packing and the cache holds that alone), and again the rattlers this makes: fine for
   the bonded law, whose
   rest state is the working point, but it unbalances a relaxed packing, so the scene parser refuses
   it with the contact law.

The rest overlaps feed the contact law (``model.build`` adds ``initial_overlap``); a packing's box is
the walls used during generation (grains overlap them by their rest wall overlap).

Porosity = 1 - sum(pi R_i^2) / area of the box (overlap lenses counted twice: they are < 1e-3 of a
grain's area at the forces used here). Mean coordination number z = 2 M / N over grain-grain contacts.

The kernels are deterministic (no floating-point atomics; neighbour lists in a fixed order), so the same
seed gives the same packing whatever the thread count. Packings are cached on disk by their parameters
under ``$TAICHIGRAN_CACHE`` (default ``~/.cache/taichigran/packings``; ``TAICHIGRAN_CACHE=off``
disables the cache).
"""
# no `from __future__ import annotations`: Taichi reads kernel annotations as objects

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from taichigran.backend import init_taichi
from taichigran.errors import UserError
from taichigran.geometry.packing import CONTACT_TOLERANCE, Packing, hexagonal
from taichigran.io.atomic import save_npz
from taichigran.progress import Progress

GENERATOR_VERSION = 3      # part of the cache key: bump when generation changes its output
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
JAM_COORDINATION = 2.5     # below this mean z (non-rattlers) the packing has no force network
DEFAULT_RANDOM_POROSITY = 0.15


@dataclass(frozen=True)
class DisorderedPacking(Packing):
    """A generated packing; `info` holds how it was made and its statistics (JSON-ready)."""
    info: dict = field(default_factory=dict, compare=False)


# ----------------------------------------------------------------------------------------------
# Statistics (any packing)


def wall_contacts(p: Packing) -> np.ndarray:
    """[N] number of box edges each grain overlaps or touches (within the model's tolerance)."""
    return np.count_nonzero(p.edge_gaps() <= CONTACT_TOLERANCE * p.radius[:, None], axis=1)


def statistics(p: Packing, normal_stiffness: float | None = None) -> dict:
    """Porosity, mean coordination, rattlers and size distribution of a packing (SI units)."""
    z = p.coordination()
    d = 2 * p.radius
    total = z + wall_contacts(p)
    out = {
        "grains": int(p.n),
        "contacts": int(len(p.contacts)),
        "porosity": disorder_porosity(p),
        "mean_coordination": float(2 * len(p.contacts) / max(p.n, 1)),
        "mean_coordination_with_walls": float(np.mean(total)) if p.n else 0.0,
        "rattlers_left": int(np.count_nonzero(total < 2)),
        "diameter": {"mean": float(d.mean()), "std": float(d.std()), "min": float(d.min()),
                     "max": float(d.max())},
        "mean_overlap_over_diameter": float(np.mean(p.overlap) / d.mean()) if len(p.overlap) else 0.0,
        "box": [float(b) for b in p.box],
    }
    if normal_stiffness is not None:
        out["mean_contact_force"] = float(normal_stiffness * np.mean(p.overlap)) if len(p.overlap) else 0.0
        out["residual_force_relative"] = residual_force(p)
    info = getattr(p, "info", None)
    if info:
        out["generation"] = info
    return out


def residual_force(p: Packing) -> float:
    """Largest net force on a grain from its rest overlaps (grains and walls), over the mean contact
    force (dimensionless; 0 for a lattice, whose rest state carries no force)."""
    if not len(p.contacts) or np.mean(p.overlap) < 1e-9 * np.mean(p.radius):
        return 0.0                         # no rest forces (a lattice touching at zero overlap)
    i, j = p.contacts.T
    dxy = p.xy[j] - p.xy[i]
    n = dxy / np.linalg.norm(dxy, axis=1)[:, None]
    f = np.zeros_like(p.xy)
    np.add.at(f, i, -p.overlap[:, None] * n)
    np.add.at(f, j, p.overlap[:, None] * n)
    gaps = p.edge_gaps()
    wall_ov = np.maximum(-gaps, 0.0)                  # left, bottom, right, top
    f[:, 0] += wall_ov[:, 0] - wall_ov[:, 2]
    f[:, 1] += wall_ov[:, 1] - wall_ov[:, 3]
    return float(np.max(np.linalg.norm(f, axis=1)) / np.mean(p.overlap))


def disorder_porosity(p: Packing) -> float:
    x0, y0, x1, y1 = p.box
    return float(1 - np.sum(np.pi * p.radius ** 2) / ((x1 - x0) * (y1 - y0)))


def format_statistics(s: dict) -> str:
    d = s["diameter"]
    lines = [f"{s['grains']} grains, {s['contacts']} contacts, porosity {s['porosity']:.4f}, "
             f"mean coordination {s['mean_coordination']:.3f} ({s['mean_coordination_with_walls']:.3f} "
             "with walls)",
             f"  diameter {d['mean'] * 1e3:.4g} mm mean, {d['std'] / d['mean'] * 100:.1f} % std, "
             f"{d['min'] * 1e3:.4g}-{d['max'] * 1e3:.4g} mm",
             f"  mean overlap {s['mean_overlap_over_diameter']:.2e} D"
             + (f", mean contact force {s['mean_contact_force']:.4g} N, residual force "
                f"{s['residual_force_relative']:.1e} of it" if "mean_contact_force" in s else "")]
    g = s.get("generation")
    if g:
        lines.append(f"  generated ({g['kind']}): target porosity {g['target_porosity']:.4f}, "
                     f"{g['rattlers_removed']} rattlers removed (< 2 contacts), "
                     f"{g['vacancies_removed']} vacancies, FIRE {g['steps']} steps, "
                     f"{'converged' if g['converged'] else 'NOT converged'}, {g['wall_time']:.2f} s"
                     + (" (cached)" if g.get("cached") else ""))
        if g["vacancies_removed"]:
            lines.append("  vacancies after relaxation unbalance the rest forces: a working point for the "
                         "bonded law only (the scene parser refuses them with the contact law)")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# Cache


def cache_dir() -> Path | None:
    env = os.environ.get("TAICHIGRAN_CACHE")
    if env is not None and env.strip().lower() in ("off", "0", "none", ""):
        return None
    return Path(env) if env else Path.home() / ".cache" / "taichigran" / "packings"


def cache_key(params: dict) -> str:
    text = json.dumps({"version": GENERATOR_VERSION, **params}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _save(path: Path, p: DisorderedPacking):
    save_npz(path, xy=p.xy, radius=p.radius, contacts=p.contacts, overlap=p.overlap,
             box=np.array(p.box), info=np.array(json.dumps(p.info)))


def _load(path: Path) -> DisorderedPacking | None:
    try:
        with np.load(path) as z:
            info = json.loads(str(z["info"]))
            info["cached"] = True
            return DisorderedPacking(xy=z["xy"], radius=z["radius"], contacts=z["contacts"],
                                     overlap=z["overlap"], box=tuple(float(b) for b in z["box"]),
                                     info=info)
    except (OSError, KeyError, ValueError):
        return None                        # unreadable: regenerate


# ----------------------------------------------------------------------------------------------
# Generation


def build(scene_packing, diameter: float, *, arch: str = "cpu", progress: bool = True,
          cache: bool = True) -> DisorderedPacking:
    """The jittered or random packing a scene's [packing] table asks for (cached on disk)."""
    p = scene_packing
    params = {"kind": p.kind, "width": p.width, "height": p.height, "diameter": diameter,
              "radius_spread": p.radius_spread, "target_porosity": p.target_porosity, "seed": p.seed}
    folder = cache_dir() if cache else None
    path = folder / f"{cache_key(params)}.npz" if folder else None    # the relaxed packing only:
    base = _load(path) if path is not None and path.is_file() else None  # vacancies are cheap
    if base is None:
        base = generate(**params, arch=arch, progress=progress)
        if path is not None:
            try:
                _save(path, base)
            except OSError as err:
                print(f"taichigran: packing cache not written ({err})", file=sys.stderr)
    return with_vacancies(base, p.vacancy_fraction, p.seed)


def with_vacancies(p: DisorderedPacking, fraction: float, seed: int) -> DisorderedPacking:
    """`p` with a `fraction` of its grains removed at random (its own random stream for `seed`), and
    the rattlers that this makes."""
    if fraction <= 0:
        return p
    keep = np.random.default_rng([seed, 2]).random(p.n) >= fraction
    xy, r, contacts, overlap, more = _network(p.xy[keep], p.radius[keep], p.box)
    info = {**p.info, "vacancy_fraction": fraction, "vacancies_removed": int(np.count_nonzero(~keep)),
            "rattlers_removed": p.info.get("rattlers_removed", 0) + more}
    out = DisorderedPacking(xy=xy, radius=r, contacts=contacts, overlap=overlap, box=p.box, info=info)
    info["residual_force_relative"] = residual_force(out)
    return out


def generate(kind: str, width: float, height: float, diameter: float, radius_spread: float = 0.0,
             target_porosity: float | None = None, vacancy_fraction: float = 0.0, seed: int = 1, *,
             arch: str = "cpu", progress: bool = False, tolerance: float = TOLERANCE,
             max_steps: int = MAX_STEPS) -> DisorderedPacking:
    """Generate a packing (no cache). Lengths in m; see the module docstring for the method."""
    base = _relaxed(kind, width, height, diameter, radius_spread, target_porosity, seed, arch=arch,
                    progress=progress, tolerance=tolerance, max_steps=max_steps)
    return with_vacancies(base, vacancy_fraction, seed)


def _relaxed(kind, width, height, diameter, radius_spread, target_porosity, seed, *, arch, progress,
             tolerance, max_steps) -> DisorderedPacking:
    t_start = time.perf_counter()
    rng = np.random.default_rng(seed)
    R = diameter / 2
    if kind == "jittered" and radius_spread == 0 and target_porosity is None:
        lattice = hexagonal(width, height, diameter)                # nothing to relax
        return DisorderedPacking(xy=lattice.xy, radius=lattice.radius, contacts=lattice.contacts,
                                 overlap=lattice.overlap, box=lattice.box, info={
                                     "kind": kind, "seed": seed, "radius_spread": 0.0,
                                     "target_porosity": float(disorder_porosity(lattice)),
                                     "vacancy_fraction": 0.0, "grains_generated": lattice.n,
                                     "rattlers_removed": 0, "vacancies_removed": 0, "steps": 0,
                                     "converged": True, "residual_force_relative": 0.0,
                                     "wall_time": time.perf_counter() - t_start,
                                     "generator_version": GENERATOR_VERSION, "arch": arch,
                                     "note": "radius_spread = 0: the triangular lattice itself"})
    if kind == "jittered":
        lattice = hexagonal(width, height, diameter)
        box = lattice.box
        xy0 = lattice.xy.copy()
        r = R * (1 + radius_spread * rng.uniform(-1, 1, lattice.n))
        area = (box[2] - box[0]) * (box[3] - box[1])
        target = (1 - lattice.n * np.pi * R ** 2 / area) if target_porosity is None else target_porosity
        r *= math.sqrt((1 - target) * area / np.sum(np.pi * r ** 2))
    elif kind == "random":
        box = (0.0, 0.0, float(width), float(height))
        area = width * height
        target = DEFAULT_RANDOM_POROSITY if target_porosity is None else target_porosity
        solid = (1 - target) * area
        mean_area = np.pi * R ** 2 * (1 + radius_spread ** 2 / 3)
        n_guess = int(solid / mean_area * 1.2) + 16
        r = R * (1 + radius_spread * rng.uniform(-1, 1, n_guess))
        n = int(np.searchsorted(np.cumsum(np.pi * r ** 2), solid)) + 1
        r = r[:n] * math.sqrt(solid / np.sum(np.pi * r[:n] ** 2))
        lo = np.array(box[:2]) + r[:, None]
        hi = np.array(box[2:]) - r[:, None]
        xy0 = lo + rng.random((n, 2)) * np.maximum(hi - lo, 0.0)
        # grains in rows of cells (memory order follows space: neighbours' data stay in cache)
        cell = np.floor(xy0 / (2 * R)).astype(np.int64)
        order = np.lexsort((cell[:, 0], cell[:, 1]))
        xy0, r = xy0[order], r[order]
    else:
        raise ValueError(f"unknown disordered packing kind {kind!r}")

    xy, steps, converged, residual = relax(xy0, r, box, diameter, arch=arch, progress=progress,
                                           tolerance=tolerance, max_steps=max_steps,
                                           label=f"{kind} packing ({len(r)} grains)")
    generated = len(r)
    xy, r, contacts, overlap, rattlers = _network(xy, r, box)
    x0, y0, x1, y1 = box
    info = {
        "kind": kind, "seed": seed, "radius_spread": radius_spread, "target_porosity": float(target),
        "vacancy_fraction": 0.0, "grains_generated": generated,
        "rattlers_removed": rattlers, "vacancies_removed": 0, "steps": steps,
        "converged": converged, "residual_force_relative": residual,
        "porosity_generated": float(target),
        "wall_time": time.perf_counter() - t_start, "generator_version": GENERATOR_VERSION,
        "arch": arch,
    }
    z_mean = 2 * len(contacts) / max(len(r), 1)
    if len(r) < 0.5 * generated or z_mean < JAM_COORDINATION:
        raise UserError(f"[packing] target_porosity = {target:g}: the {kind} packing does not jam (mean "
                        f"coordination {z_mean:.2f}, {len(r)} of {generated} grains in the force network);"
                        " frictionless disks jam below a porosity of about 0.16: lower it")
    info["residual_force_relative"] = residual_force(
        Packing(xy=xy, radius=r, contacts=contacts, overlap=overlap, box=box))
    return DisorderedPacking(xy=xy, radius=r, contacts=contacts, overlap=overlap,
                             box=(float(x0), float(y0), float(x1), float(y1)), info=info)


def _network(xy, r, box):
    """Contacts from the overlaps, rattlers removed repeatedly; returns xy, r, contacts, overlap and
    the number of rattlers removed."""
    from scipy.spatial import cKDTree

    removed = 0
    while True:
        if len(r) == 0:
            return xy, r, np.zeros((0, 2), np.int64), np.zeros(0), removed
        pairs = cKDTree(xy).query_pairs(r=2 * r.max(), output_type="ndarray")
        pairs = np.sort(pairs, axis=1) if len(pairs) else np.zeros((0, 2), np.int64)
        dist = np.linalg.norm(xy[pairs[:, 1]] - xy[pairs[:, 0]], axis=1)
        ov = r[pairs[:, 0]] + r[pairs[:, 1]] - dist
        touching = ov > 0
        pairs, ov = pairs[touching], ov[touching]
        x0, y0, x1, y1 = box
        walls = ((xy[:, 0] - r < x0).astype(int) + (xy[:, 1] - r < y0) + (xy[:, 0] + r > x1)
                 + (xy[:, 1] + r > y1))
        count = np.bincount(pairs.ravel(), minlength=len(r)) + walls
        rattler = count < 2
        if not np.any(rattler):
            order = np.lexsort((pairs[:, 1], pairs[:, 0]))
            return xy, r, pairs[order].astype(np.int64), ov[order], removed
        removed += int(np.count_nonzero(rattler))
        xy, r = xy[~rattler], r[~rattler]


def relax(xy0: np.ndarray, radius: np.ndarray, box, diameter: float, *, arch: str = "cpu",
          progress: bool = False, tolerance: float = TOLERANCE, max_steps: int = MAX_STEPS,
          grow_steps: int = GROW_STEPS, grow_from: float = GROW_FROM, label: str = "packing"):
    """Radius expansion then FIRE relaxation of disks `radius` [N] (m) from `xy0` [N, 2] (m) inside the
    walls `box`; returns (xy [N, 2] in m, steps, converged, residual max |F| / mean contact force)."""
    import taichi as ti

    init_taichi(arch, "f64")
    n = len(radius)
    D = diameter
    x0, y0, x1, y1 = (b / D for b in box)
    r_final = radius / D
    mass = (r_final / 0.5) ** 2                      # m_i = (R_i / R)^2
    m_min = float(mass.min())
    cell = 2 * float(r_final.max()) + SKIN
    ncx = max(int((x1 - x0) / cell), 1)
    ncy = max(int((y1 - y0) / cell), 1)
    csx, csy = (x1 - x0) / ncx, (y1 - y0) / ncy
    # cell capacity: a dense packing's worth, or what the random placement crowds into one cell
    ix = np.clip(((xy0 / D - [x0, y0]) // [csx, csy]).astype(int), 0, [ncx - 1, ncy - 1])
    crowd = int(np.bincount(ix[:, 0] * ncy + ix[:, 1]).max())
    cap = max(int(math.ceil(csx * csy / (math.pi * float(r_final.min()) ** 2) * 1.3)), crowd) + 6

    x = ti.Vector.field(2, ti.f64, shape=n)
    v = ti.Vector.field(2, ti.f64, shape=n)
    f = ti.Vector.field(2, ti.f64, shape=n)
    xref = ti.Vector.field(2, ti.f64, shape=n)
    r0 = ti.field(ti.f64, shape=n)
    inv_m = ti.field(ti.f64, shape=n)
    nl = ti.field(ti.i32, shape=(n, SLOTS))
    nc = ti.field(ti.i32, shape=n)
    cell_n = ti.field(ti.i32, shape=(ncx, ncy))
    cell_i = ti.field(ti.i32, shape=(ncx, ncy, cap))
    flags = ti.field(ti.i32, shape=2)                # cell overflow, list overflow
    nb = (n + BLOCK - 1) // BLOCK
    part = ti.field(ti.f64, shape=(nb, 5))           # per-block partial sums

    x.from_numpy(xy0 / D)
    r0.from_numpy(r_final)
    inv_m.from_numpy(1 / mass)
    v.fill(0)

    @ti.func
    def cell_of(p):
        cx = ti.min(ti.max(ti.cast(ti.floor((p[0] - x0) / csx), ti.i32), 0), ncx - 1)
        cy = ti.min(ti.max(ti.cast(ti.floor((p[1] - y0) / csy), ti.i32), 0), ncy - 1)
        return cx, cy

    @ti.kernel
    def build_lists(scale: ti.f64):
        for cx, cy in cell_n:
            cell_n[cx, cy] = 0
        ti.loop_config(serialize=True)               # deterministic order inside each cell
        for i in range(n):
            cx, cy = cell_of(x[i])
            k = cell_n[cx, cy]
            if k < cap:
                cell_i[cx, cy, k] = i
            else:
                flags[0] = 1
            cell_n[cx, cy] = k + 1
        for i in range(n):
            cx, cy = cell_of(x[i])
            cnt = 0
            for dx, dy in ti.ndrange((-1, 2), (-1, 2)):
                ax, ay = cx + dx, cy + dy
                if 0 <= ax < ncx and 0 <= ay < ncy:
                    for k in range(ti.min(cell_n[ax, ay], cap)):
                        j = cell_i[ax, ay, k]
                        if j != i:
                            d = x[j] - x[i]
                            reach = (r0[i] + r0[j]) * scale + SKIN
                            if d.dot(d) < reach * reach:
                                if cnt < SLOTS:
                                    nl[i, cnt] = j
                                else:
                                    flags[1] = 1
                                cnt += 1
            nc[i] = ti.min(cnt, SLOTS)
            xref[i] = x[i]

    @ti.kernel
    def forces(scale: ti.f64) -> ti.types.vector(5, ti.f64):
        # per block of BLOCK grains (in parallel): forces and partial power, |F|^2, |v|^2, max |F|,
        # max |x - xref|^2; then the blocks in order: sums that do not depend on the thread count
        for b in range(nb):
            acc = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], ti.f64)
            for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, n)):
                ri = r0[i] * scale
                fi = ti.Vector([0.0, 0.0], ti.f64)
                for k in range(nc[i]):
                    j = nl[i, k]
                    d = x[j] - x[i]
                    dist = d.norm()
                    ov = ri + r0[j] * scale - dist
                    if ov > 0 and dist > 1e-12:
                        fi -= ov / dist * d
                p = x[i]
                fi[0] += ti.max(x0 - (p[0] - ri), 0.0) - ti.max(p[0] + ri - x1, 0.0)
                fi[1] += ti.max(y0 - (p[1] - ri), 0.0) - ti.max(p[1] + ri - y1, 0.0)
                f[i] = fi
                acc[0] += fi.dot(v[i])
                acc[1] += fi.dot(fi)
                acc[2] += v[i].dot(v[i])
                acc[3] = ti.max(acc[3], fi.norm())
                dd = p - xref[i]
                acc[4] = ti.max(acc[4], dd.dot(dd))
            for c in ti.static(range(5)):
                part[b, c] = acc[c]
        out = ti.Vector([0.0, 0.0, 0.0, 0.0, 0.0], ti.f64)
        ti.loop_config(serialize=True)
        for b in range(nb):
            out[0] += part[b, 0]
            out[1] += part[b, 1]
            out[2] += part[b, 2]
            out[3] = ti.max(out[3], part[b, 3])
            out[4] = ti.max(out[4], part[b, 4])
        return out

    @ti.kernel
    def contact_stats(scale: ti.f64) -> ti.types.vector(2, ti.f64):
        """(number of overlapping pairs, sum of their overlaps), in block order."""
        for b in range(nb):
            cnt, tot = 0.0, 0.0
            for i in range(b * BLOCK, ti.min((b + 1) * BLOCK, n)):
                for k in range(nc[i]):
                    j = nl[i, k]
                    ov = (r0[i] + r0[j]) * scale - (x[j] - x[i]).norm()
                    if j > i and ov > 0:
                        cnt += 1.0
                        tot += ov
            part[b, 0] = cnt
            part[b, 1] = tot
        out = ti.Vector([0.0, 0.0], ti.f64)
        ti.loop_config(serialize=True)
        for b in range(nb):
            out[0] += part[b, 0]
            out[1] += part[b, 1]
        return out

    @ti.kernel
    def step(dt: ti.f64, cv: ti.f64, cf: ti.f64):
        for i in range(n):
            vi = cv * v[i] + cf * f[i] + dt * inv_m[i] * f[i]
            v[i] = vi
            x[i] += dt * vi

    # FIRE (Bitzek et al. 2006), semi-implicit Euler
    c = FIRE
    dt0 = c["dt0"] * math.sqrt(m_min)
    dt_max = c["dt_max"] * math.sqrt(m_min)
    dt_min = 0.02 * dt0
    n_min, f_inc, f_dec, alpha0, f_alpha = c["n_min"], c["f_inc"], c["f_dec"], c["alpha0"], c["f_alpha"]
    dt, alpha, since_neg = dt0, alpha0, 0
    scale = grow_from if grow_steps > 0 else 1.0
    build_lists(scale)
    converged, residual, k = False, float("inf"), 0
    report = Progress(label, progress, unit="FIRE step")
    for k in range(1, max_steps + 1):
        if k <= grow_steps:
            scale = grow_from + (1 - grow_from) * k / grow_steps
        power, f2, v2, fmax, disp2 = (float(c) for c in forces(scale))
        if disp2 > (SKIN / 2) ** 2 * 0.9 or k <= grow_steps and k % 50 == 0:
            build_lists(scale)
            power, f2, v2, fmax, disp2 = (float(c) for c in forces(scale))
        if k > grow_steps and k % 20 == 0:
            contacts, ov_sum = (float(c) for c in contact_stats(scale))
            mean_f = ov_sum / contacts if contacts else 0.0
            residual = fmax / mean_f if mean_f > 0 else (0.0 if fmax == 0 else float("inf"))
            report(k, None, f"residual force {residual:.1e} of the mean contact force")
            if fmax == 0.0 or residual < tolerance:
                converged = True
                break
        if power >= 0:
            cf = alpha * math.sqrt(v2 / f2) if f2 > 0 else 0.0
            cv = 1 - alpha
            since_neg += 1
            if since_neg > n_min:
                dt = min(dt * f_inc, dt_max)
                alpha *= f_alpha
        else:
            cv, cf = 0.0, 0.0
            dt = max(dt * f_dec, dt_min)
            alpha, since_neg = alpha0, 0
        step(dt, cv, cf)
    fl = flags.to_numpy()
    if fl[0] or fl[1]:
        raise RuntimeError(f"packing generation: neighbour {'cell' if fl[0] else 'list'} overflow "
                           "(raise the capacity in taichigran.disorder)")
    xy = x.to_numpy() * D
    if report.said or not converged:
        report.say(f"{'relaxed' if converged else 'NOT relaxed'} after {k} FIRE steps (residual force "
                   f"{residual:.1e}), {report.elapsed():.1f} s", force=True)
    return xy, k, converged, float(residual)
