"""The sweep file: a parameter grid over scene keys (TOML; paths relative to it)::

    name = "sweep_porosity"            # default: the file's stem
    scene = "porous.toml"              # the base scene: a path, or a bundled scene name
    out = "runs/sweep_porosity"        # default runs/<name> (relative to the working directory)
    fit = true                         # fit every point (taichigran.analysis.fit_run), default true
    models = ["free", "lattice"]       # optional: fit every point with each model (the scene's [fit]
                                       # options otherwise): the first into fit.json, each other into
                                       # fit_<model>.json; the table has a row per model
    [grid]                             # TABLE.KEY = [values]; the cartesian product is run
    "packing.vacancy_fraction" = [0.0, 0.1]
    "source.frequency" = [200e3, 400e3]
    [set]                              # fixed overrides for every point (optional)
    "run.duration" = 60e-6

``[grid.packing] vacancy_fraction = [...]`` is the same as the quoted dotted key. ``load`` checks the
file through ``config.validate.Table`` and parses the scene of every point, so a bad key or value fails
in one line that names the sweep file, before anything runs.
"""
from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path

from taichigran.config import scene as scene_mod
from taichigran.config.fit import MODELS
from taichigran.config.validate import Table, read_toml, toml_value
from taichigran.errors import UserError

TOP_KEYS = ("name", "scene", "out", "fit", "models", "grid", "set")


@dataclass(frozen=True)
class Sweep:
    name: str
    path: str                     # the sweep file
    scene: str                    # the base scene file (resolved)
    out: Path
    fit: bool
    grid: tuple                   # ((key, (values...)), ...) in file order
    fixed: dict                   # key -> value
    models: tuple = ()            # [fit] models to fit each point with (config.fit.MODELS); () the scene's

    def fit_files(self) -> dict:
        """{file stem: model or None (the scene's [fit] model)} of the fits each point gets."""
        if not self.fit:
            return {}
        if not self.models:
            return {"fit": None}
        return {("fit" if k == 0 else f"fit_{m}"): m for k, m in enumerate(self.models)}

    def points(self) -> list[dict]:
        """The grid points in order: a dict key -> value each."""
        keys = [k for k, _ in self.grid]
        return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in self.grid))]


def load(path) -> Sweep:
    """Read and check a sweep file: every point's scene is parsed, so a bad key or value fails here, in
    one line, before anything runs."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{path}: is a folder, not a sweep file (a TOML file with scene and [grid])")
    if not path.is_file():
        raise UserError(f"{path}: no such sweep file")
    raw, where = read_toml(path), str(path)
    top = Table(raw, where, "", TOP_KEYS)
    name = top.string("name", path.stem)
    scene = top.string("scene", None)
    if scene is None:
        top.fail("scene", "required, the base scene file (a path or a bundled name)")
    local = path.parent / scene
    scene_path = str(local if local.is_file() else scene_mod.resolve(scene))
    out = top.string("out", str(Path("runs") / name), what="a folder name")
    fit = top.boolean("fit", True)
    models = _models(top)
    grid, fixed = _grid(top)
    sweep = Sweep(name=name, path=where, scene=scene_path, out=Path(out), fit=fit,
                  grid=tuple((k, tuple(v)) for k, v in grid.items()), fixed=fixed, models=models)
    _check_scenes(sweep)
    return sweep


def _models(top: Table) -> tuple:
    """The `models` list: fit models (config.fit.MODELS), each once; () where absent."""
    raw = top.raw.get("models")
    if raw is None:
        return ()
    allowed = ", ".join(f'"{m}"' for m in MODELS)
    if not isinstance(raw, list) or not raw or not all(isinstance(m, str) for m in raw):
        top.fail("models", f"must be a non-empty list of fit models, each one of {allowed}")
    for m in raw:
        if m not in MODELS:
            top.fail("models", f"{m!r} is not a fit model; allowed: {allowed}")
    if len(set(raw)) != len(raw):
        top.fail("models", "repeated models")
    if not top.raw.get("fit", True):
        top.fail("models", "given with fit = false; drop one")
    return tuple(raw)


def _grid(top: Table) -> tuple[dict, dict]:
    """[grid] (key -> list of values) and [set] (key -> value), both as dotted scene keys."""
    raw = top.raw
    if not isinstance(raw.get("grid"), dict) or not raw["grid"]:
        top.fail("[grid]", "required, a table TABLE.KEY = [values, ...]")
    t = Table(raw["grid"], top.where, "grid", tuple(raw["grid"]))
    grid = _dotted(t)
    if not isinstance(raw.get("set", {}), dict):
        top.fail("[set]", "must be a table TABLE.KEY = value")
    fixed = _dotted(Table(raw.get("set", {}), top.where, "set", tuple(raw.get("set", {}))))
    for key, values in grid.items():
        if not isinstance(values, list):
            t.fail(key, f"must be a list of values, got {toml_value(values)}")
        if not values:
            t.fail(key, "empty list; give at least one value")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            t.fail(key, "repeated values")
        if key in fixed:
            t.fail(key, "also in [set]; keep one")
    return grid, fixed


def _dotted(t: Table) -> dict:
    """The table `t` with ``[grid.TABLE] KEY = v`` flattened to ``"TABLE.KEY" = v``; every key must name
    a scene table."""
    out = {}
    for key, value in t.raw.items():
        if isinstance(value, dict):                   # [grid.packing] vacancy_fraction = [...]
            for sub, v in value.items():
                if isinstance(v, dict):
                    t.fail(f"{key}.{sub}", "expected TABLE.KEY = value")
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    for key in out:
        if key.count(".") != 1 or key.split(".")[0] not in scene_mod.TABLES:
            t.fail(key, f"expected a scene key TABLE.KEY with TABLE one of {', '.join(scene_mod.TABLES)}")
    return out


def _check_scenes(sweep: Sweep) -> None:
    """Parse the scene of each grid value, then of each point, naming the key a scene error comes from."""
    for key, values in sweep.grid:
        for v in values:
            try:
                scene_mod.load(sweep.scene, {**sweep.fixed, key: v})
            except UserError as err:
                raise UserError(f"{sweep.path}: [grid] {key} = {toml_value(v)}: {err}") from None
    for point in sweep.points():
        try:
            scene_mod.load(sweep.scene, {**sweep.fixed, **point})
        except UserError as err:
            raise UserError(f"{sweep.path}: point {toml_value(point)}: {err}") from None
