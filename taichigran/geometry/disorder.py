"""Disordered packings: a triangular lattice with radius jitter (``kind = "jittered"``) and a
polydisperse random packing (``kind = "random"``), made the way DEM users make them, and the
``packing`` verb that draws a packing and prints its statistics.

Generation (this stage only; the wave solver keeps its fixed contact list):
1. radii R_i = R (1 + s xi_i), xi_i uniform in [-1, 1], R = D / 2 the material radius, s the
   ``radius_spread``; rescaled by one common factor so that the solid fraction sum(pi R_i^2) / (W H)
   is 1 - ``target_porosity`` exactly (jittered: the lattice's own porosity unless a target is given).
2. placement: random, uniform inside the box (random); the lattice sites (jittered).
3. radius expansion: radii grow from ``fire.GROW_FROM`` times their final value to it during the first
   ``fire.GROW_STEPS`` steps while the packing relaxes; rigid walls at the box edges confine it.
4. relaxation to mechanical equilibrium by FIRE (Bitzek et al. 2006) on linear repulsive springs
   (`geometry.fire`: lengths in D, so one packing serves any stiffness), until the largest net force on
   a grain is below ``fire.TOLERANCE`` times the mean contact force.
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

The relaxation is deterministic, so the same seed gives the same packing whatever the thread count
(docs/microstructure.md, 'Disordered packings'). Packings are cached on disk by their parameters
under ``$TAICHIGRAN_CACHE`` (default ``~/.cache/taichigran/packings``; ``TAICHIGRAN_CACHE=off``
disables the cache).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from taichigran.errors import UserError
from taichigran.geometry.fire import MAX_STEPS, TOLERANCE, relax
from taichigran.geometry.fire_kernels import UNJAMMED
from taichigran.geometry.packing import CONTACT_TOLERANCE, Packing, hexagonal
from taichigran.io.atomic import save_npz

GENERATOR_VERSION = 4      # part of the cache key: bump when generation changes its output
JAM_COORDINATION = 2.5     # below this mean z (non-rattlers) the packing has no force network
NO_FORCE = 10 * UNJAMMED   # D: nor (random) below this mean contact overlap (FIRE stops at UNJAMMED)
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


def rest_forces(p: Packing, walls: bool = True) -> np.ndarray:
    """[N, 2] net force on each grain from the rest overlaps of its contacts (and of the box edges it
    overlaps, with `walls`), per unit stiffness (m): sum_c overlap_c (-n_c), n_c towards the other."""
    i, j = p.contacts.T
    dxy = p.xy[j] - p.xy[i]
    n = dxy / np.linalg.norm(dxy, axis=1)[:, None]
    f = np.zeros_like(p.xy)
    np.add.at(f, i, -p.overlap[:, None] * n)
    np.add.at(f, j, p.overlap[:, None] * n)
    if walls:
        wall_ov = np.maximum(-p.edge_gaps(), 0.0)          # left, bottom, right, top
        f[:, 0] += wall_ov[:, 0] - wall_ov[:, 2]
        f[:, 1] += wall_ov[:, 1] - wall_ov[:, 3]
    return f


def residual_force(p: Packing) -> float:
    """Largest net force on a grain from its rest overlaps (grains and walls), over the mean contact
    force (dimensionless; 0 for a lattice, whose rest state carries no force)."""
    if not len(p.contacts) or np.mean(p.overlap) < 1e-9 * np.mean(p.radius):
        return 0.0                         # no rest forces (a lattice touching at zero overlap)
    return float(np.max(np.linalg.norm(rest_forces(p), axis=1)) / np.mean(p.overlap))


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


def cached(path: Path | None, cls, make, what: str):
    """The packing of class `cls` (a Packing with `info`) stored at `path`, or `make()` written there;
    a cache that cannot be read is made again, one that cannot be written is a warning (the packing
    itself is still returned). Stored as an npz of the dataclass's arrays, `info` as JSON."""
    out = _load(path, cls) if path is not None and path.is_file() else None
    if out is None:
        out = make()
        if path is not None:
            try:
                _save(path, out)
            except OSError as err:
                print(f"taichigran: {what} cache not written ({err})", file=sys.stderr)
    return out


def _save(path: Path, p):
    arrays = {f.name: np.asarray(getattr(p, f.name)) for f in fields(p) if f.name != "info"}
    save_npz(path, **arrays, info=np.array(json.dumps(p.info)))


def _load(path: Path, cls):
    try:
        with np.load(path) as z:
            kw = {f.name: z[f.name] for f in fields(cls) if f.name != "info"}
            kw["box"] = tuple(float(b) for b in kw["box"])
            return cls(**kw, info={**json.loads(str(z["info"])), "cached": True})
    except (OSError, KeyError, ValueError):
        return None                        # unreadable: made again


# ----------------------------------------------------------------------------------------------
# Generation


def build(scene_packing, diameter: float, *, arch: str = "cpu", progress: bool = True,
          cache: bool = True) -> DisorderedPacking:
    """The jittered or random packing a scene's [packing] table asks for (cached on disk)."""
    p = scene_packing
    params = {"kind": p.kind, "width": p.width, "height": p.height, "diameter": diameter,
              "radius_spread": p.radius_spread, "target_porosity": p.target_porosity, "seed": p.seed}
    folder = cache_dir() if cache else None
    path = folder / f"{cache_key(params)}.npz" if folder else None
    # the relaxed packing only is cached: vacancies are cheap
    base = cached(path, DisorderedPacking, lambda: generate(**params, arch=arch, progress=progress), "packing")
    if base.info.get("cached") and base.info.get("steps"):     # relaxed, and cached before the check
        check_jammed(p.kind, base.info["target_porosity"], base.info["grains_generated"], base.n,
                     base.contacts, base.overlap, diameter)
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


def _lattice_itself(kind, width, height, diameter, seed, arch, t_start) -> DisorderedPacking:
    """The jittered packing without jitter: the triangular lattice itself, nothing to relax."""
    lattice = hexagonal(width, height, diameter)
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


def _placement(kind, width, height, diameter, radius_spread, target_porosity, rng):
    """Steps 1-2: radii at the target porosity and their starting positions; returns (xy0 [N, 2] m,
    r [N] m, box, target porosity)."""
    R = diameter / 2
    if kind == "jittered":
        lattice = hexagonal(width, height, diameter)
        box = lattice.box
        r = R * (1 + radius_spread * rng.uniform(-1, 1, lattice.n))
        area = (box[2] - box[0]) * (box[3] - box[1])
        target = (1 - lattice.n * np.pi * R ** 2 / area) if target_porosity is None else target_porosity
        r *= math.sqrt((1 - target) * area / np.sum(np.pi * r ** 2))
        return lattice.xy.copy(), r, box, target
    if kind != "random":
        raise ValueError(f"unknown disordered packing kind {kind!r}")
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
    return xy0[order], r[order], box, target


def _relaxed(kind, width, height, diameter, radius_spread, target_porosity, seed, *, arch, progress,
             tolerance, max_steps) -> DisorderedPacking:
    """Steps 1-5 but vacancies: place, relax (`fire.relax`), take the contact network."""
    t_start = time.perf_counter()
    if kind == "jittered" and radius_spread == 0 and target_porosity is None:
        return _lattice_itself(kind, width, height, diameter, seed, arch, t_start)
    rng = np.random.default_rng(seed)
    xy0, r, box, target = _placement(kind, width, height, diameter, radius_spread, target_porosity, rng)
    xy, steps, converged, residual = relax(xy0, r, box, diameter, arch=arch, progress=progress,
                                           tolerance=tolerance, max_steps=max_steps,
                                           label=f"{kind} packing ({len(r)} grains)",
                                           no_force_below=UNJAMMED if kind == "random" else 0.0)
    generated = len(r)
    xy, r, contacts, overlap, rattlers = _network(xy, r, box)
    check_jammed(kind, target, generated, len(r), contacts, overlap, diameter)
    info = {
        "kind": kind, "seed": seed, "radius_spread": radius_spread, "target_porosity": float(target),
        "vacancy_fraction": 0.0, "grains_generated": generated,
        "rattlers_removed": rattlers, "vacancies_removed": 0, "steps": steps,
        "converged": converged, "residual_force_relative": residual,
        "porosity_generated": float(target),
        "wall_time": time.perf_counter() - t_start, "generator_version": GENERATOR_VERSION,
        "arch": arch,
    }
    info["residual_force_relative"] = residual_force(
        Packing(xy=xy, radius=r, contacts=contacts, overlap=overlap, box=box))
    x0, y0, x1, y1 = box
    return DisorderedPacking(xy=xy, radius=r, contacts=contacts, overlap=overlap,
                             box=(float(x0), float(y0), float(x1), float(y1)), info=info)


def check_jammed(kind, target, generated: int, n: int, contacts, overlap, diameter: float):
    """A relaxed packing's force network, or one line saying it has none: fewer than half the grains in
    it, a mean coordination below JAM_COORDINATION, or (random packings) contacts that carry no force,
    a mean overlap below NO_FORCE D (FIRE stops below `fire_kernels.UNJAMMED`; equal disks at a porosity of
    0.15 order rather than jam). A jittered lattice's overlaps are of the order of its radius spread
    times D, as small as that may be: the overlap test is not for it."""
    z_mean = 2 * len(contacts) / max(n, 1)
    mean_overlap = float(np.mean(overlap)) / diameter if len(overlap) else 0.0
    why = [f"{n} of {generated} grains in the force network" if n < 0.5 * generated else "",
           f"mean coordination {z_mean:.2f} < {JAM_COORDINATION:g}" if z_mean < JAM_COORDINATION else "",
           f"mean overlap {mean_overlap:.1e} D < {NO_FORCE:g} D: the contacts carry no force"
           if kind == "random" and mean_overlap < NO_FORCE else ""]
    if any(why):
        raise UserError(f"[packing] target_porosity = {target:g}: the {kind} packing does not jam ("
                        + "; ".join(w for w in why if w) + "); frictionless disks jam below a porosity of "
                        "about 0.16 (equal ones, radius_spread = 0, may order instead): lower target_porosity"
                        " or raise radius_spread")


def _network(xy, r, box):
    """Contacts from the overlaps, rattlers removed repeatedly; returns xy, r, contacts, overlap and
    the number of rattlers removed."""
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
