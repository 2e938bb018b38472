"""Scene files: TOML, SI units (m, s, kg, N), parsed into frozen dataclasses with every default filled.

A scene names the grains (``[material]``, Table 1 of the paper), how they are packed (``[packing]``),
the boundary (``[boundary]``), the Ricker point source (``[source]``), the receivers
(``[[receivers]]``: a point or a ring of ``count`` receivers, Receiver 1 on +x then clockwise as in
Fig. 3), the run (``[run]``), what is saved (``[output]``) and, optionally, the mean-free-path fit
(``[fit]``). Unknown keys, wrong types and impossible values raise ``UserError`` with one line that
names the file, the key and what is allowed. Defaults live here and nowhere else.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from taichigran.config import materials
from taichigran.config.fit import parse_fit_table
from taichigran.config.validate import Table, read_toml, toml_value
from taichigran.errors import UserError
from taichigran.physics import absorber

PACKING_KINDS = ("hexagonal", "jittered", "random")   # jittered, random: taichigran.geometry.disorder
BOUNDARY_KINDS = ("rigid", "absorbing", "layer", "free")
DASHPOTS = ("matched", "eq11")
CONTACT_LAWS = ("bonded", "contact", "hertz")   # hertz: linearised at [packing] pressure (config/materials.py)
WAVELETS = ("ricker",)
PRECISIONS = ("f32", "f64")
ARCHS = ("cpu", "gpu", "cuda", "vulkan")
TIME_DISPERSION = ("correct", "none")
# [run] defaults that depend on the scene (docs/time_dispersion.md, 'The default time step'): the exact
# time-dispersion correction unless contacts may open, and then the largest dt_safety that keeps the
# bundled scenes of each boundary kind within 0.5 % trace error (the plain scheme: 0.1, 4.9 %).
TIME_DISPERSION_DEFAULT = {"bonded": "correct", "contact": "none", "hertz": "correct"}
DT_SAFETY_DEFAULT = {"none": 0.1, "rigid": 0.9, "free": 0.9, "layer": 0.9, "absorbing": 0.35}


@dataclass(frozen=True)
class Material:
    """Grains (Table 1). Mass of a disk: m = density * pi * R^2 * thickness."""
    diameter: float = 0.70e-3          # m
    density: float = 2650.0            # kg/m^3
    normal_stiffness: float = 3.0e9    # N/m
    shear_stiffness: float = 0.0       # N/m; > 0 adds tangential springs and grain rotation
    thickness: float = 1.0             # m, disk thickness (PFC2D convention)
    contact_law: str = "bonded"        # bonded: springs that also pull; contact: compression only
    initial_overlap: float = 1.0e-8    # m, pre-compression of each contact (contact law only)
    preset: str = "table1"             # table1 (these defaults), glass, lunar: config/materials.py
    shear_modulus: float | None = None  # Pa, of the grains' solid (hertz)
    poisson_ratio: float | None = None  # of the grains' solid (hertz)
    friction: float | None = None      # Coulomb coefficient: recorded (the linearised contacts stick)
    nonlinear: bool = False            # hertz, disordered packings: the Hertz law itself in the time loop
    working_overlap: float | None = None  # m, hertz: each contact's rest overlap (resolved, not a key)
    geometric_stiffness: float = 0.0   # N/m, hertz: prestress stiffness -f0 / L (resolved, not a key)


@dataclass(frozen=True)
class Packing:
    kind: str = "hexagonal"
    width: float = 30.0e-3             # m
    height: float = 10.8e-3            # m
    vacancy_fraction: float = 0.0      # fraction of grains removed at random
    seed: int = 1
    radius_spread: float = 0.0         # jittered, random: radii R (1 + s xi), xi uniform in [-1, 1]
    target_porosity: float | None = None  # jittered, random: 1 - solid fraction of the generated
    #                                    packing (default: jittered the lattice's, random 0.15)
    pressure: float | None = None      # Pa, confining pressure (contact_law = "hertz" only)


@dataclass(frozen=True)
class Boundary:
    """rigid: walls (grain-wall springs of stiffness Kn) at the packing's outer edges.
    absorbing: the impedance-matched dashpot of Eq. 11 on the outermost grains.
    layer: a graded damping layer of `layer_grains` grains added outside width x height, for any packing
    (taichigran.geometry.layer: the lattice continued, or the packing's own mirror images):
    gamma = layer_damping sqrt(Kn/m) (d/L)^layer_power, then the matched dashpot.
    free: nothing."""
    kind: str = "rigid"
    dashpot: str = "matched"           # matched: c = sqrt(Kn m) with the disk mass; eq11: as printed
    layer_grains: int | None = None    # layer only; default from the source frequency (physics/absorber.py)
    layer_damping: float | None = None  # layer only: gamma_max / sqrt(Kn / m); default physics/absorber.py
    layer_power: float = 2.0           # layer only: ramp exponent p


@dataclass(frozen=True)
class Source:
    """Ricker wavelet force on the grain nearest `position`: F(t) = amplitude r(t - delay) direction."""
    wavelet: str = "ricker"
    frequency: float = 400e3           # Hz, centre frequency
    amplitude: float = 1.0             # N
    position: tuple = (15.0e-3, 5.4e-3)  # m
    direction: tuple = (1.0, 0.0)      # unit vector (normalised on parsing)
    delay: float | None = None         # s; default 1.2 / frequency


@dataclass(frozen=True)
class ReceiverGroup:
    """Either one point (`position`) or a ring (`center`, `radius`, `count`)."""
    name: str
    positions: tuple                   # ((x, y), ...) in m, the requested positions
    ring: dict | None = None           # {center, radius, count} when given as a ring


@dataclass(frozen=True)
class Run:
    duration: float = 100e-6           # s
    dt_safety: float | None = None     # of the critical step; default DT_SAFETY_DEFAULT (by scene)
    precision: str = "f64"
    arch: str = "cpu"
    steps_per_launch: int = 8          # time steps fused into one kernel launch on a GPU (the CPU: strips)
    realisations: int = 1              # independent packings (seed, seed + 1, ...) run together
    time_step: float | None = None     # s; a fixed step instead of dt_safety x the critical step
    time_dispersion: str | None = None  # correct: exact transforms around the run (docs/time_dispersion.md),
    #                                    none: the plain scheme; default TIME_DISPERSION_DEFAULT (by scene)
    checkpoint_interval: float = 300.0  # s of wall time between checkpoints (docs/checkpoints.md); 0: none


@dataclass(frozen=True)
class Output:
    frame_interval: float | None = None   # s between wavefield frames; default duration / 100 (a movie); 0: none
    energy_samples: int = 200             # energy budget samples through the run


@dataclass(frozen=True)
class Scene:
    name: str
    material: Material
    packing: Packing
    boundary: Boundary
    source: Source
    receivers: tuple                   # (ReceiverGroup, ...)
    run: Run
    output: Output
    notes: tuple = ()                  # what the file left to the defaults that decides the run (`defaulted`)
    fit: Any = None                    # parsed [fit] table (config.fit.FitConfig), or None
    path: str | None = None            # where the scene was read from
    frames_asked: bool = False         # [output] frame_interval set by the scene (or --set), not defaulted

    def to_dict(self) -> dict:
        """The resolved scene (all defaults filled), JSON-ready, units in `units`."""
        d = {
            "name": self.name,
            "units": "SI: m, s, kg, N, Hz",
            "material": dataclasses.asdict(self.material),
            "packing": dataclasses.asdict(self.packing),
            "boundary": dataclasses.asdict(self.boundary),
            "source": dataclasses.asdict(self.source),
            "receivers": [
                {"name": g.name, "positions": [list(p) for p in g.positions], "ring": g.ring}
                for g in self.receivers
            ],
            "run": dataclasses.asdict(self.run),
            "output": dataclasses.asdict(self.output),
        }
        d["source"]["position"] = list(self.source.position)
        d["source"]["direction"] = list(self.source.direction)
        if self.fit is not None:
            d["fit"] = dataclasses.asdict(self.fit) if dataclasses.is_dataclass(self.fit) else self.fit
        return d


# ----------------------------------------------------------------------------------------------
# Finding and reading scene files


def bundled_scenes() -> list[str]:
    return sorted(p.name for p in resources.files("taichigran.scenes").iterdir()
                  if p.name.endswith(".toml"))


def resolve(name_or_path: str | Path) -> Path:
    """A path as given, else ``scenes/NAME`` under the working directory, else a bundled scene."""
    p = Path(name_or_path)
    candidates = [p, Path("scenes") / p]
    if p.suffix != ".toml":
        candidates += [p.with_suffix(".toml"), Path("scenes") / p.with_suffix(".toml")]
    for c in candidates:
        if c.is_file():
            return c
    if len(p.parts) == 1:
        name = p.name if p.suffix == ".toml" else p.name + ".toml"
        bundled = resources.files("taichigran.scenes") / name
        if bundled.is_file():
            with resources.as_file(bundled) as real:
                return Path(real)
    if p.is_dir():
        raise UserError(f"{name_or_path}: is a folder, not a scene file (a TOML file; bundled scenes: "
                        f"{', '.join(bundled_scenes())})")
    raise UserError(f"{name_or_path}: no such scene file (bundled scenes: {', '.join(bundled_scenes())})")


def load(name_or_path: str | Path, overrides: dict | None = None) -> Scene:
    """Read, validate and resolve a scene. `overrides` maps 'table.key' to a value (e.g. from the CLI)."""
    path = resolve(name_or_path)
    raw = read_toml(path)
    for dotted, value in (overrides or {}).items():
        if dotted.count(".") != 1:
            raise UserError(f"--set {dotted}: expected TABLE.KEY, e.g. run.duration")
        table, key = dotted.split(".")
        if table not in TABLES or not isinstance(raw.setdefault(table, {}), dict):
            raise UserError(f"--set {dotted}: {table!r} is not a table that --set can change; "
                            f"tables: {', '.join(TABLES)} (edit [[receivers]] in the scene file)")
        raw[table][key] = value
    return parse(raw, where=str(path))


TABLES = ("material", "packing", "boundary", "source", "run", "output", "fit")
TOP_KEYS = ("name", "material", "packing", "boundary", "source", "receivers", "run", "output", "fit")


def parse(raw: dict, where: str = "<scene>") -> Scene:
    """Validate the scene `raw` (as read from the file `where`) table by table, filling every default."""
    top = Table(raw, where, "", TOP_KEYS)
    name = scene_name(top.string("name", Path(where).stem), where)
    material = materials.parse(raw, where, Material, CONTACT_LAWS)
    packing = _packing(raw, where, material)
    if material.contact_law == "hertz":
        material = dataclasses.replace(material, **materials.hertz_values(material, packing, where))
    boundary = _boundary(raw, where, packing)
    materials.check_boundary(material, boundary.kind, where)
    source, boundary = _source(raw, where, packing, boundary, material)
    receivers = _receivers(raw.get("receivers", []), where, packing, source)
    run = _run(raw, where, material, boundary)
    t = _table(raw, where, "output", Output)
    output = Output(frame_interval=t.number("frame_interval", run.duration / 100, nonnegative=True),
                    energy_samples=t.integer("energy_samples", Output.energy_samples, minimum=2))
    fit = None
    if "fit" in raw:
        fit = parse_fit_table(raw["fit"], where)
        if not receivers:
            raise UserError(f"{where}: [fit] needs at least one [[receivers]] entry to fit")
    return Scene(notes=defaulted(raw, where, packing, source, receivers, run),
                 name=name, material=material, packing=packing, boundary=boundary, source=source,
                 receivers=receivers, run=run, output=output, fit=fit, path=where,
                 frames_asked="frame_interval" in raw.get("output", {}))


def defaulted(raw: dict, where: str, packing, source, receivers, run) -> tuple:
    """What a scene file leaves to the defaults that decides what is simulated, one line each (the verbs
    say it on stderr): no [packing] or [source] table, no [[receivers]], no [run] duration."""
    x, y = source.position
    missing = {"packing": f"a {packing.kind} packing of {packing.width * 1e3:g} x {packing.height * 1e3:g} mm",
               "source": f"a {source.frequency / 1e3:g} kHz Ricker wavelet of {source.amplitude:g} N at the "
                         f"centre, ({x * 1e3:g}, {y * 1e3:g}) mm, along +x"}
    notes = [f"no [{table}]: {what} (the default)" for table, what in missing.items() if table not in raw]
    if not receivers:
        notes.append("no [[receivers]]: no traces are recorded (energy and frames only, nothing to fit)")
    if "duration" not in (raw.get("run") or {}):
        notes.append(f"no [run] duration: {run.duration * 1e6:g} us (the default)")
    return tuple(f"{where}: {n}" for n in notes)


def scene_name(name: str, where: str) -> str:
    """The scene's name, the folder name of its run (runs/<name>): a name, never a path. Separators,
    '..', '.' and a leading '.' (hidden folders, and the staging folders of a run being written) are
    refused."""
    if any(c in name for c in "/\\\0") or name.startswith("."):
        raise UserError(f"{where}: name: {toml_value(name)} names the run folder (runs/<name>), not a path: no "
                        "'/' or '\\', no '..' and no leading '.'; give a plain name (and --out DIR for "
                        "another place)")
    return name


def _table(raw: dict, where: str, name: str, cls) -> Table:
    """The table `name` of `raw`, its allowed keys the fields of the dataclass `cls`."""
    return Table(raw.get(name, {}), where, name, tuple(f.name for f in dataclasses.fields(cls)))


def _packing(raw, where, material: Material) -> Packing:
    t, d = _table(raw, where, "packing", Packing), Packing()
    packing = Packing(
        kind=t.choice("kind", d.kind, PACKING_KINDS),
        width=t.number("width", d.width, positive=True),
        height=t.number("height", d.height, positive=True),
        vacancy_fraction=t.number("vacancy_fraction", d.vacancy_fraction, nonnegative=True, maximum=0.9),
        seed=t.integer("seed", d.seed, minimum=0),
        radius_spread=t.number("radius_spread", d.radius_spread, nonnegative=True, maximum=0.5),
        target_porosity=t.number("target_porosity", d.target_porosity, positive=True, maximum=0.5),
        pressure=t.number("pressure", d.pressure, positive=True),
    )
    if packing.pressure is not None and material.contact_law != "hertz":
        t.fail("pressure", 'applies to contact_law = "hertz" only')
    for key, size in (("width", packing.width), ("height", packing.height)):
        if size < 2 * material.diameter:
            t.fail(key, f"must hold at least two grains (>= {2 * material.diameter:g} m), got {size:g}")
    if material.nonlinear and packing.kind == "hexagonal":
        raise UserError(f'{where}: [material] nonlinear: applies to a jittered or random packing under '
                        'pressure (kind = "jittered" or "random"), whose contacts each have their own working point')
    if packing.kind == "hexagonal":
        for key in ("radius_spread", "target_porosity"):
            if getattr(packing, key) != getattr(d, key):
                t.fail(key, 'applies to kind = "jittered" or "random" (hexagonal: use vacancy_fraction)')
    elif packing.vacancy_fraction > 0 and material.contact_law == "contact":
        t.fail("vacancy_fraction", f"must be 0 for a relaxed {packing.kind} packing with the contact law "
                                   "(removing grains unbalances its rest forces); set target_porosity")
    return packing


def _boundary(raw, where, packing: Packing) -> Boundary:
    t, d = _table(raw, where, "boundary", Boundary), Boundary()
    boundary = Boundary(kind=t.choice("kind", d.kind, BOUNDARY_KINDS),
                        dashpot=t.choice("dashpot", d.dashpot, DASHPOTS),
                        layer_grains=t.integer("layer_grains", d.layer_grains, minimum=1),
                        layer_damping=t.number("layer_damping", d.layer_damping, nonnegative=True),
                        layer_power=t.number("layer_power", d.layer_power, positive=True))
    if boundary.kind != "layer":
        for key in ("layer_grains", "layer_damping", "layer_power"):
            if key in t.raw:
                t.fail(key, f"applies to kind = \"layer\" only (kind is {toml_value(boundary.kind)})")
    elif boundary.layer_grains is not None and boundary.layer_grains > 400:
        t.fail("layer_grains", f"must be <= 400, got {boundary.layer_grains}")
    return boundary


def _source(raw, where, packing: Packing, boundary: Boundary, material: Material):
    """The source, and the boundary with the layer defaults that depend on its frequency."""
    t, d = _table(raw, where, "source", Source), Source()
    centre = (packing.width / 2, packing.height / 2)
    source = Source(
        wavelet=t.choice("wavelet", d.wavelet, WAVELETS),
        frequency=t.number("frequency", d.frequency, positive=True),
        amplitude=t.number("amplitude", d.amplitude),
        position=t.vector("position", centre),
        direction=t.vector("direction", d.direction, unit=True),
        delay=t.number("delay", None, nonnegative=True),
    )
    if source.amplitude == 0:
        t.fail("amplitude", "must not be 0: a source of 0 N sets nothing moving (a negative amplitude flips "
                            "the pulse)")
    if source.delay is None:
        source = dataclasses.replace(source, delay=1.2 / source.frequency)
    _inside(t, "position", source.position, packing)
    if boundary.kind == "layer":
        grains, damping, _ = absorber.resolve(boundary, source.frequency, material)
        boundary = dataclasses.replace(boundary, layer_grains=grains, layer_damping=damping)
    return source, boundary


def _run(raw, where, material: Material, boundary: Boundary) -> Run:
    t, d = _table(raw, where, "run", Run), Run()
    mode = t.choice("time_dispersion", "none" if material.nonlinear else TIME_DISPERSION_DEFAULT[material.contact_law],
                    TIME_DISPERSION)        # the transforms are exact for a linear model only
    run = Run(
        duration=t.number("duration", d.duration, positive=True),
        dt_safety=t.number("dt_safety", DT_SAFETY_DEFAULT["none" if mode == "none" else boundary.kind],
                           positive=True),
        precision=t.choice("precision", d.precision, PRECISIONS),
        arch=t.choice("arch", d.arch, ARCHS),
        steps_per_launch=t.integer("steps_per_launch", d.steps_per_launch, minimum=1),
        realisations=t.integer("realisations", d.realisations, minimum=1),
        time_step=t.number("time_step", None, positive=True),
        time_dispersion=mode,
        checkpoint_interval=t.number("checkpoint_interval", d.checkpoint_interval, nonnegative=True),
    )
    if run.steps_per_launch > 64:
        t.fail("steps_per_launch", f"must be <= 64 (compile time grows with it), got {run.steps_per_launch}")
    return run


def _inside(t: Table, key: str, xy, packing: Packing):
    x, y = xy
    if not (0.0 <= x <= packing.width and 0.0 <= y <= packing.height):
        t.fail(key, f"({x:g}, {y:g}) m lies outside the packing [0, {packing.width:g}] x "
                    f"[0, {packing.height:g}] m")


def _receivers(raw, where: str, packing: Packing, source: Source) -> tuple:
    if isinstance(raw, dict):
        raw = [raw]
    if not isinstance(raw, list):
        raise UserError(f"{where}: receivers: must be an array of tables [[receivers]]")
    groups = []
    for k, entry in enumerate(raw):
        t = Table(entry, where, f"receivers #{k + 1}", ("name", "position", "ring"))
        has_pos, has_ring = "position" in entry, "ring" in entry
        if has_pos == has_ring:
            t.fail("", "needs exactly one of `position = [x, y]` or a `ring` table")
        if has_pos:
            xy = t.vector("position", None)
            _inside(t, "position", xy, packing)
            groups.append(ReceiverGroup(name=t.string("name", f"receiver {k + 1}"), positions=(xy,)))
            continue
        r = Table(entry["ring"], where, f"receivers #{k + 1} ring", ("center", "radius", "count"))
        centre = r.vector("center", source.position)
        radius = r.number("radius", None, positive=True)
        if radius is None:
            r.fail("radius", "is required (m)")
        count = r.integer("count", 8, minimum=1)
        # Receiver 1 on +x, then clockwise (Fig. 3)
        positions = tuple((centre[0] + radius * math.cos(-2 * math.pi * q / count),
                           centre[1] + radius * math.sin(-2 * math.pi * q / count)) for q in range(count))
        for xy in positions:
            _inside(r, "radius", xy, packing)
        groups.append(ReceiverGroup(name=t.string("name", f"ring {radius * 1e3:g} mm"), positions=positions,
                                    ring={"center": list(centre), "radius": radius, "count": count}))
    return tuple(groups)
