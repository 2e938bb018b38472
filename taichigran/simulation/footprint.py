"""What a run will take, known before anything is built: grains, steps, memory and disk (docs/benchmarks.md,
'Scale'; issue 11 item 5).

Grains from the [packing] keys alone: the triangular lattice's rows and columns
(`geometry.packing.lattice_rows`) less the vacancies, or (1 - porosity) W H / (pi R^2 (1 + s^2 / 3)) grains
of a random packing (R = D/2, radii R (1 + s xi)); the graded layer's grains; times the realisations.
Steps: duration / dt, dt = dt_safety x 2 / omega_max of the lattice (`physics.lattice`) of the smallest
grain, or [run] time_step. Memory, bytes per grain (S contact slots, z = contacts / grains, 3 for the
lattice; r = 4 or 8 bytes a real in the run's precision), as measured and modelled:
    model     153 + 40 S                NumPy: mass, inertia, radius; neighbour, normal, overlap per slot;
                                        the boundary arrays; the packing and its contacts
              + 24 S + 24 z + 64        compressed hertz packings: the springs k_n, k_t, k_g per slot and
                                        per contact, the wall stiffness and overlap per edge
    set-up    the larger of 56 z        the contact table while it is built (each contact once, then
                                        scattered both ways: `model.contact_table`)
              and 850 z r_k             omega_max by ARPACK (the sparse matrix, up to spectrum.EXACT_UP_TO;
                                        r_k = 2.25 with tangential springs), else 120 (Lanczos fields)
    state     4 S + r (7 + ...)         the Taichi fields of the time step (fields.ModelFields, state.State;
                                        + 3 r S for the per-slot springs of a compressed hertz packing)
    traces    3 x 2 r x steps per receiver (the field, and its copies when written), and 32 x steps
              for the energy series (state.Record.series: room for a sample every step)
    frames    6 r + 16 per grain: the one frame in memory (frames stream to disk, io.frames)
plus BASE for the interpreter, NumPy, SciPy and Taichi (not counted: the compression's Newton solves of
a hertz packing, which run once and are cached, geometry.pressed). The peak is BASE + model + the larger
of the set-up and the run (state, traces, a frame). Disk: frames.npz 16 bytes a grain and frame (float32 velocity and
displacement; 24 while the spool is copied in), traces.npz 16 bytes a receiver and step.
A run that would not fit in the free memory or disk is refused with one line naming the keys to change.
"""
from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from taichigran.errors import UserError
from taichigran.geometry.disorder import DEFAULT_RANDOM_POROSITY
from taichigran.geometry.packing import lattice_rows
from taichigran.physics import lattice as theory
from taichigran.simulation.spectrum import EXACT_PER_REALISATION, EXACT_UP_TO

BASE = 220e6                   # bytes: the interpreter with NumPy, SciPy and Taichi (measured: 199-218 MB)
RANDOM_SLOTS, RANDOM_CONTACTS = 7, 2.2      # contact slots and contacts a grain of a random packing
TABLE = 56                     # bytes a contact while the contact table is built (measured: 56)
PRESSED = 64                   # bytes a grain: a compressed packing's wall stiffness and overlap per edge
GB = 1e9


@dataclass
class Footprint:
    """A run's size before it runs: grains (all realisations), steps of dt (s), frames saved, and
    bytes of memory and of disk by part."""
    grains: int
    grains_per_realisation: int
    steps: int
    dt: float
    frames: int
    memory: dict = field(default_factory=dict)    # model, setup, state, traces, frame (bytes)
    disk: dict = field(default_factory=dict)      # frames.npz, traces.npz (bytes)

    @property
    def peak_memory(self) -> float:
        m = self.memory
        return BASE + m["model"] + max(m["setup"], m["state"] + m["traces"] + m["frame"])

    @property
    def disk_total(self) -> float:
        return sum(self.disk.values())


def estimate(scene) -> Footprint:
    """The footprint of `scene` as it will run (frame_interval as resolved: 0 saves none)."""
    n0, slots, contacts = _grains(scene)
    n = n0 * scene.run.realisations
    dt = scene.run.time_step or scene.run.dt_safety * 2 / _omega(scene)
    steps = max(1, int(math.ceil(scene.run.duration / dt)))
    fi = scene.output.frame_interval
    every = max(1, int(round(fi / dt))) if fi else 0
    frames = steps // every + 1 if every else 0
    r = 4 if scene.run.precision == "f32" else 8
    receivers = sum(len(g.positions) for g in scene.receivers) * scene.run.realisations
    exact = n0 <= EXACT_PER_REALISATION and n <= EXACT_UP_TO
    rotation = scene.material.shear_stiffness > 0
    spectrum = contacts * 850 * (2.25 if rotation else 1.0) if exact else 120.0
    per_contact = scene.material.contact_law == "hertz" and scene.packing.kind != "hexagonal"
    model = 153 + 40 * slots + ((24 * slots + 24 * contacts + PRESSED) if per_contact else 0)
    merge = model if scene.run.realisations > 1 else 0      # the realisations, then merged
    memory = {"model": n * model, "setup": n * (max(TABLE * contacts, spectrum) + merge),
              "state": n * (4 * slots + r * (7 + (2 * slots if slots != 6 else 0) + (6 if rotation else 0)
                                             + (4 if scene.boundary.kind != "free" else 0)
                                             + (3 * slots if per_contact else 0))),
              "traces": 3 * 2 * r * steps * max(receivers, 1) + 32 * steps,
              "frame": n * (6 * r + 16) if frames else 0.0}
    disk = {"frames.npz": 24.0 * n0 * frames, "traces.npz": 16.0 * steps * max(receivers, 1)}
    return Footprint(grains=n, grains_per_realisation=n0, steps=steps, dt=dt, frames=frames,
                     memory=memory, disk=disk)


def _grains(scene) -> tuple:
    """Grains a realisation, contact slots and contacts a grain, from the [packing] and [boundary] keys."""
    p, d = scene.packing, scene.material.diameter
    if p.kind == "hexagonal":
        cols = lattice_rows(p.width, p.height, d)
        n0 = sum(cols) * (1 - p.vacancy_fraction)
        slots, contacts, rows = 6, 3 * (1 - p.vacancy_fraction), len(cols)
        width_in_grains = max(cols)
    else:
        porosity = p.target_porosity if p.target_porosity is not None else (
            DEFAULT_RANDOM_POROSITY if p.kind == "random" else 1 - math.pi / (2 * math.sqrt(3)))
        n0 = (1 - porosity) * p.width * p.height / (math.pi * (d / 2) ** 2 * (1 + p.radius_spread ** 2 / 3))
        slots, contacts = RANDOM_SLOTS, RANDOM_CONTACTS
        rows, width_in_grains = p.height / (math.sqrt(3) / 2 * d), p.width / d
    if scene.boundary.kind == "layer":           # the layer's grains, all round (geometry.layer)
        grow = 2 * (scene.boundary.layer_grains or 0)
        n0 *= (width_in_grains + grow) * (rows + grow) / max(width_in_grains * rows, 1)
    return int(round(n0)), slots, contacts


def _omega(scene) -> float:
    """The highest angular frequency (rad/s) of the lattice of the smallest grain (rotation included)."""
    mat, p = scene.material, scene.packing
    r_min = mat.diameter / 2 * (1 - p.radius_spread)
    m = mat.density * math.pi * r_min ** 2 * mat.thickness
    return theory.omega_max(mat.normal_stiffness, m, mat.shear_stiffness)


def header(scene, f: Footprint) -> str:
    """What the run will take, in one line (printed before it is built)."""
    m = f.memory
    frames = (f"frames {m['frame'] / 1e6:.3g} MB (one at a time; {f.frames} to disk)" if f.frames
              else "no frames")
    return (f"about {f.grains:.3g} grains, {f.steps} steps of {f.dt:.3g} s; memory about "
            f"{f.peak_memory / GB:.2g} GB (model {m['model'] / 1e6:.3g} MB, set-up {m['setup'] / 1e6:.3g} MB, "
            f"state {m['state'] / 1e6:.3g} MB, traces {m['traces'] / 1e6:.3g} MB, {frames}); "
            f"disk about {f.disk_total / 1e6:.3g} MB")


def check(scene, f: Footprint, out: Path | None = None) -> None:
    """Refuse, in one line, a run that would not fit in the free memory, or its run folder `out` on the
    free disk; the line names the keys to change."""
    free = available_memory()
    if free is not None and f.peak_memory > free:
        biggest = max(("model", "setup", "state", "traces", "frame"), key=lambda k: f.memory[k])
        keys = ("[run] duration or the [[receivers]]" if biggest == "traces"
                else "[packing] width and height (or vacancy_fraction, [run] realisations)")
        raise UserError(f"{scene.path}: the run needs about {f.peak_memory / GB:.3g} GB of memory "
                        f"({f.grains:.3g} grains, {f.steps} steps; its {biggest} {f.memory[biggest] / GB:.3g} "
                        f"GB) and {free / GB:.3g} GB is free: make {keys} smaller")
    if out is None:
        return
    where = _existing(Path(out).absolute())
    room = shutil.disk_usage(where).free
    if f.disk_total > room:
        keys = ("[output] frame_interval larger (or 0: no frames), or [run] duration shorter"
                if f.disk["frames.npz"] > f.disk["traces.npz"] else "[run] duration shorter")
        raise UserError(f"{scene.path}: the run folder needs about {f.disk_total / GB:.3g} GB of disk "
                        f"({f.frames} frames of {f.grains_per_realisation:.3g} grains) and {where} has "
                        f"{room / GB:.3g} GB free: make {keys}")


def peak_memory() -> float:
    """Bytes of resident memory at this process's peak: VmHWM (Linux; ru_maxrss would also count the
    parent's at the fork), else ru_maxrss."""
    hwm = _proc_bytes("/proc/self/status", "VmHWM:")
    if hwm is not None:
        return hwm
    import resource

    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024


def available_memory() -> float | None:
    """Bytes of memory free for a new run (Linux: MemAvailable), or None where unknown."""
    free = _proc_bytes("/proc/meminfo", "MemAvailable:")
    if free is not None:
        return free
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _proc_bytes(path: str, key: str) -> float | None:
    """The value (kB) of the line `key` of a /proc file, in bytes; None where there is none."""
    try:
        with open(path) as fh:
            for line in fh:
                if line.startswith(key):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return None


def _existing(path: Path) -> Path:
    """The nearest folder of `path` (or above it) that exists."""
    while not path.exists() and path != path.parent:
        path = path.parent
    return path if path.is_dir() else path.parent
