"""`python -m taichigran sweep SWEEP.toml`: a parameter grid over scene keys, each point a run folder,
collected into one table (CSV and JSON) and charts of the fitted mean free path against porosity and
coordination number, one series per source frequency.

A sweep file (TOML; paths relative to it)::

    name = "sweep_porosity"            # default: the file's stem
    scene = "porous.toml"              # the base scene: a path, or a bundled scene name
    out = "runs/sweep_porosity"        # default runs/<name> (relative to the working directory)
    fit = true                         # fit every point (taichigran.fitting), default true
    [grid]                             # TABLE.KEY = [values]; the cartesian product is run
    "packing.vacancy_fraction" = [0.0, 0.1]
    "source.frequency" = [200e3, 400e3]
    [set]                              # fixed overrides for every point (optional)
    "run.duration" = 60e-6

(``[grid.packing] vacancy_fraction = [...]`` is the same as the quoted dotted key.) Points live in
``OUT/points/NNN_key=value_.../`` (a run folder each, plus ``packing.json``: the packing statistics of
each realisation). A point is finished when its summary.json and fit.json exist (summary.json alone
when the fit is off); a rerun skips finished points and only fits a point whose run finished but whose
fit did not. Results: ``OUT/table.csv`` and ``OUT/table.json`` (one row per point and receiver group,
plus the joint fit of all groups; porosity and coordination averaged over the realisations; l with its
interval, the transport velocity v the fit used and v l, which a diffusive envelope constrains better
than l alone), ``OUT/sweep.png``.

Execution: a local process pool (``--workers N``, default one per core; Taichi state is per process, so
each worker runs its points one after another on cores / N threads), or an existing Dask distributed
cluster (``--scheduler ADDRESS``; workers need this package and a file system shared with the client).
Packings are generated (and cached, taichigran.disorder) first, one task per distinct packing, so that
two points never build the same packing at once.
"""
from __future__ import annotations

import csv
import importlib.util
import io as _io
import itertools
import json
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

from taichigran.analysis.fit_run import fit_run
from taichigran.config import scene as scene_mod
from taichigran.errors import UserError
from taichigran.geometry import disorder
from taichigran.geometry.build import build_packing
from taichigran.io.atomic import save_figure, save_json, save_text
from taichigran.pipeline.run_scene import run_scene

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

TOP_KEYS = ("name", "scene", "out", "fit", "grid", "set")
SCENE_TABLES = ("material", "packing", "boundary", "source", "run", "output", "fit")


@dataclass(frozen=True)
class Sweep:
    name: str
    path: str                     # the sweep file
    scene: str                    # the base scene file (resolved)
    out: Path
    fit: bool
    grid: tuple                   # ((key, (values...)), ...) in file order
    fixed: dict                   # key -> value

    def points(self) -> list[dict]:
        """The grid points in order: a dict key -> value each."""
        keys = [k for k, _ in self.grid]
        return [dict(zip(keys, combo)) for combo in itertools.product(*(v for _, v in self.grid))]


def _flatten(table: dict, where: str, what: str) -> dict:
    out = {}
    for key, value in table.items():
        if isinstance(value, dict):                   # [grid.packing] vacancy_fraction = [...]
            for sub, v in value.items():
                if isinstance(v, dict):
                    raise UserError(f"{where}: [{what}] {key}.{sub}: expected TABLE.KEY = value")
                out[f"{key}.{sub}"] = v
        else:
            out[key] = value
    for key in out:
        if key.count(".") != 1 or key.split(".")[0] not in SCENE_TABLES:
            raise UserError(f"{where}: [{what}] {key}: expected a scene key TABLE.KEY with TABLE one of "
                            f"{', '.join(SCENE_TABLES)}")
    return out


def load(path) -> Sweep:
    """Read and check a sweep file: every point's scene is parsed, so a bad key or value fails here, in
    one line, before anything runs."""

    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such sweep file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as err:
        raise UserError(f"{path}: not a valid TOML file ({err})") from None
    where = str(path)
    unknown = sorted(set(raw) - set(TOP_KEYS))
    if unknown:
        raise UserError(f"{where}: {unknown[0]}: unknown key; allowed: {', '.join(TOP_KEYS)}")
    name = raw.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise UserError(f"{where}: name: must be a non-empty string, got {name!r}")
    if not isinstance(raw.get("scene"), str):
        raise UserError(f"{where}: scene: required, the base scene file (a path or a bundled name)")
    local = path.parent / raw["scene"]
    scene_path = str(local if local.is_file() else scene_mod.resolve(raw["scene"]))
    out = raw.get("out", str(Path("runs") / name))
    if not isinstance(out, str) or not out:
        raise UserError(f"{where}: out: must be a folder name, got {out!r}")
    fit = raw.get("fit", True)
    if not isinstance(fit, bool):
        raise UserError(f"{where}: fit: must be true or false, got {fit!r}")
    if not isinstance(raw.get("grid"), dict) or not raw["grid"]:
        raise UserError(f"{where}: [grid]: required, a table TABLE.KEY = [values, ...]")
    grid = _flatten(raw["grid"], where, "grid")
    fixed = _flatten(raw.get("set", {}), where, "set") if isinstance(raw.get("set", {}), dict) else None
    if fixed is None:
        raise UserError(f"{where}: [set]: must be a table TABLE.KEY = value")
    for key, values in grid.items():
        if not isinstance(values, list):
            raise UserError(f"{where}: [grid] {key}: must be a list of values, got {values!r}")
        if not values:
            raise UserError(f"{where}: [grid] {key}: empty list; give at least one value")
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise UserError(f"{where}: [grid] {key}: repeated values")
        if key in fixed:
            raise UserError(f"{where}: [grid] {key}: also in [set]; keep one")
    sweep = Sweep(name=name, path=where, scene=scene_path, out=Path(out), fit=fit,
                  grid=tuple((k, tuple(v)) for k, v in grid.items()), fixed=fixed)
    for key, values in sweep.grid:                   # name the key that a scene error comes from
        for v in values:
            try:
                scene_mod.load(scene_path, {**fixed, key: v})
            except UserError as err:
                raise UserError(f"{where}: [grid] {key} = {v!r}: {err}") from None
    for point in sweep.points():
        try:
            scene_mod.load(scene_path, {**fixed, **point})
        except UserError as err:
            raise UserError(f"{where}: point {point}: {err}") from None
    return sweep


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("/", "_").replace(" ", "")


def point_label(index: int, point: dict) -> str:
    return f"{index:03d}_" + "_".join(f"{k.split('.')[1]}={_fmt(v)}" for k, v in point.items())


# ----------------------------------------------------------------------------------------------
# Tasks (top-level functions: they travel to worker processes and Dask workers)


def packing_task(task: dict) -> dict:
    """Build (and cache) the packings of one point: every realisation; returns their statistics."""

    scene = scene_mod.load(task["scene"], task["overrides"])
    stats = []
    for r in range(scene.run.realisations):
        p = replace(scene.packing, seed=scene.packing.seed + r)
        packing = build_packing(p, scene.material.diameter)
        stats.append(disorder.statistics(packing, scene.material.normal_stiffness))
    return {"realisations": stats}


def prebuild_task(task: dict) -> None:
    """packing_task for the packing phase: a failure is left for the point to report."""
    try:
        packing_task(task)
    except Exception:  # the point's own task reports it, with its label
        pass


def point_task(task: dict) -> dict:
    """Run one point (unless finished), fit it; a failure is returned, not raised, so that one bad
    point does not stop the sweep."""
    t0 = time.perf_counter()
    try:
        return _point(task)
    except Exception as err:  # noqa: BLE001 - reported per point, the sweep goes on
        msg = " ".join(f"{type(err).__name__}: {err}".split())
        return {"label": task["label"], "status": "failed", "error": msg,
                "wall_time": time.perf_counter() - t0}


def _point(task: dict) -> dict:
    out = Path(task["out"])
    fit_on = task["fit"] and importlib.util.find_spec("taichigran.analysis.fit_run") is not None
    summary_file, fit_file = out / "summary.json", out / "fit.json"
    status = "skipped"
    t0 = time.perf_counter()
    if not (out / "packing.json").is_file():
        save_json(out / "packing.json", packing_task(task))
    if not summary_file.is_file():

        scene = scene_mod.load(task["scene"], task["overrides"])
        run_scene(scene, out, render=False, fit=False, progress=False, threads=task.get("threads"))
        status = "ran"
    if fit_on and not fit_file.is_file():
        fit_run(out)
        status = "ran" if status == "ran" else "fitted"
    return {"label": task["label"], "status": status, "wall_time": time.perf_counter() - t0}


def finished(out: Path, fit: bool) -> bool:
    fit_on = fit and importlib.util.find_spec("taichigran.analysis.fit_run") is not None
    return (out / "summary.json").is_file() and (not fit_on or (out / "fit.json").is_file())


# ----------------------------------------------------------------------------------------------
# Running


def run_sweep(sweep: Sweep | str | Path, *, workers: int | None = None, scheduler=None,
              progress: bool = True) -> dict:
    """Run (or resume) a sweep; returns {'rows', 'ran', 'skipped', 'wall_time', 'out'} and writes the
    table and chart. workers: local processes (None: one per core; 0: this process, one point after
    another). scheduler: a Dask distributed scheduler address (or a dask.distributed Client)."""
    if not isinstance(sweep, Sweep):
        sweep = load(sweep)
    t0 = time.perf_counter()
    out = sweep.out
    fit_note = None
    if sweep.fit and importlib.util.find_spec("taichigran.analysis.fit_run") is None:
        fit_note = "taichigran.fitting is not installed: points are run but not fitted"
        _say(progress, f"{sweep.name}: {fit_note}")
    points = sweep.points()
    cores = os.cpu_count() or 1
    if scheduler is None:
        n_workers = cores if workers is None else workers
    else:
        n_workers = None
    n_proc = max(1, min(n_workers or 1, len(points)))
    threads = max(1, cores // n_proc) if scheduler is None else None
    tasks = []
    for k, point in enumerate(points):
        label = point_label(k, point)
        tasks.append({"label": label, "index": k, "point": point, "scene": sweep.scene,
                      "overrides": {**sweep.fixed, **point}, "out": str((out / "points" / label).resolve()),
                      "fit": sweep.fit, "threads": threads})
    save_json(out / "sweep.json", {"name": sweep.name, "sweep_file": sweep.path, "scene": sweep.scene,
                                   "grid": {k: list(v) for k, v in sweep.grid}, "set": sweep.fixed,
                                   "fit": sweep.fit, "points": [{"label": t["label"], **t["point"]}
                                                                for t in tasks]})
    todo = [t for t in tasks if not finished(Path(t["out"]), sweep.fit)]
    skipped = len(tasks) - len(todo)
    _say(progress, f"{sweep.name}: {len(tasks)} points, {skipped} already finished, {len(todo)} to run "
                   + (f"on {scheduler if isinstance(scheduler, str) else 'a Dask cluster'}"
                      if scheduler is not None else
                      "in this process" if workers == 0 else f"on {n_proc} worker processes"))
    # one packing task per distinct packing, before the runs
    seen, pack_tasks = set(), []
    for t in todo:
        if (Path(t["out"]) / "packing.json").is_file():
            continue
        s = scene_mod.load(t["scene"], t["overrides"])
        relaxed = replace(s.packing, vacancy_fraction=0.0)         # vacancies: cheap, on top
        key = json.dumps([relaxed.__dict__, s.material.diameter, s.run.realisations], sort_keys=True,
                         default=str)
        if key not in seen:
            seen.add(key)
            pack_tasks.append(t)
    ran, failed = 0, []
    if todo:
        results = _execute(pack_tasks, todo, scheduler=scheduler, workers=workers, n_proc=n_proc,
                           progress=progress, name=sweep.name)
        ran = sum(r["status"] in ("ran", "fitted") for r in results)
        failed = sorted((r["label"], r["error"]) for r in results if r["status"] == "failed")
    table = collect(sweep, tasks)
    wall = time.perf_counter() - t0
    notes = ([fit_note] if fit_note else []) + [f"{label} failed: {err}" for label, err in failed]
    save_json(out / "table.json", {"name": sweep.name, "columns": table["columns"], "rows": table["rows"],
                                   "notes": notes, "units": "SI: m, Hz, m/s; mean_free_path l, l_low, l_high "
                                   "(interval) in m; velocity: the fit's transport velocity; v_times_l "
                                   "(m^2/s): what a diffusive envelope constrains best"})
    save_text(out / "table.csv", table["csv"])
    chart = None
    if any(r.get("mean_free_path") is not None for r in table["rows"]):
        chart = plot(sweep, table["rows"], out / "sweep.png")
    _say(progress, f"{sweep.name}: {ran} points run, {skipped} skipped, {len(failed)} failed, "
                   f"{wall:.1f} s; wrote "
                   f"{out / 'table.csv'}" + (f" and {chart}" if chart else ""))
    return {"rows": table["rows"], "columns": table["columns"], "ran": ran, "skipped": skipped,
            "failed": failed, "wall_time": wall, "out": out, "notes": notes}


def _say(enabled, line):
    if enabled:
        print(line, file=sys.stderr, flush=True)


def _execute(pack_tasks, tasks, *, scheduler, workers, n_proc, progress, name):
    total, results = len(tasks), []
    t0 = time.perf_counter()

    def report(r):
        results.append(r)
        _say(progress, f"{name}: point {len(results)}/{total} {r['label']} {r['status']} "
                       f"({r['wall_time']:.1f} s, {time.perf_counter() - t0:.0f} s in all)"
                       + (f": {r['error']}" if r.get("error") else ""))

    if scheduler is not None:
        from dask.distributed import Client, as_completed

        client = scheduler if isinstance(scheduler, Client) else Client(scheduler)
        try:
            for f in as_completed(client.map(prebuild_task, pack_tasks, pure=False)):
                f.result()
            for f in as_completed(client.map(point_task, tasks, pure=False)):
                report(f.result())
        finally:
            if client is not scheduler:
                client.close()
        return results
    if workers == 0:
        for t in pack_tasks:
            prebuild_task(t)
        for t in tasks:
            report(point_task(t))
        return results
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor
    from concurrent.futures import as_completed as done

    with ProcessPoolExecutor(max_workers=n_proc, mp_context=multiprocessing.get_context("spawn")) as pool:
        for f in done([pool.submit(prebuild_task, t) for t in pack_tasks]):
            f.result()
        for f in done([pool.submit(point_task, t) for t in tasks]):
            report(f.result())
    return results


# ----------------------------------------------------------------------------------------------
# Table and chart


def collect(sweep: Sweep, tasks: list) -> dict:
    """One row per point and fitted group (and the joint fit); points not finished have no l."""
    grid_keys = [k for k, _ in sweep.grid]
    rows = []
    for t in tasks:
        folder = Path(t["out"])
        base = {"point": t["label"], **{k: t["point"][k] for k in grid_keys}}
        pk = _read(folder / "packing.json") or {}
        reals = pk.get("realisations", [])
        if reals:
            mean = lambda key: sum(r[key] for r in reals) / len(reals)
            base.update(porosity=mean("porosity"), mean_coordination=mean("mean_coordination"),
                        grains=mean("grains"), realisations=len(reals),
                        rattlers_removed=sum(r.get("generation", {}).get("rattlers_removed", 0)
                                             for r in reals),
                        porosity_spread=max(r["porosity"] for r in reals) - min(r["porosity"] for r in reals))
        summ = _read(folder / "summary.json") or {}
        scene = summ.get("scene", {})
        if "source.frequency" not in base:
            base["frequency"] = scene.get("source", {}).get("frequency")
        fit = _read(folder / "fit.json")
        entries = []
        if fit:
            for g in fit.get("groups", []):
                entries.append({"group": g.get("name"), "distance": g.get("distance"),
                                "mean_free_path": g.get("mean_free_path"),
                                "l_low": (g.get("interval") or [None, None])[0],
                                "l_high": (g.get("interval") or [None, None])[1],
                                "velocity": g.get("velocity"), "misfit": g.get("misfit"),
                                "flags": " ".join((g.get("result") or {}).get("flags", [])),
                                "warnings": len(g.get("warnings", []))})
            j = fit.get("joint")
            if j:
                ok = j.get("ok", j.get("mean_free_path") is not None) and not j.get("at_bound", False)
                interval = j.get("interval") or [None, None]
                entries.append({"group": "joint", "distance": None,
                                "mean_free_path": j.get("mean_free_path") if ok else None,
                                "l_low": interval[0] if ok else None, "l_high": interval[1] if ok else None,
                                "velocity": j.get("velocity"), "misfit": j.get("misfit"),
                                "flags": " ".join(j.get("flags", [])),
                                "warnings": len(j.get("warnings", []))})
        if not entries:
            entries = [{"group": None, "distance": None, "mean_free_path": None, "l_low": None,
                        "l_high": None, "velocity": None, "misfit": None, "flags": None, "warnings": None}]
        for e in entries:
            v, l = e.get("velocity"), e.get("mean_free_path")
            e["v_times_l"] = v * l if v is not None and l is not None else None     # m^2/s
            rows.append({**base, **e, "status": "done" if finished(folder, sweep.fit) else "missing"})
    columns = list(dict.fromkeys(k for r in rows for k in r))
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else _csv(r.get(k))) for k in columns})
    return {"rows": rows, "columns": columns, "csv": buf.getvalue()}


def _csv(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def plot(sweep: Sweep, rows: list, path: Path) -> Path:
    """Mean free path (with its interval) against porosity and coordination, per frequency; the joint
    fit of all receiver groups where there is one, else each group."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    import numpy as np


    joint = any(r["group"] == "joint" for r in rows)
    use = [r for r in rows if (r["group"] == "joint") == joint and r.get("porosity") is not None]
    other = [k for k, _ in sweep.grid if k not in ("source.frequency",) and k.split(".")[0] != "packing"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), layout="constrained", sharey=True)
    series, any_loose = {}, False
    for r in use:
        key = (r.get("source.frequency", r.get("frequency")),) + (() if joint else (r["group"],)) + tuple(r.get(k) for k in other)
        series.setdefault(key, []).append(r)
    for (key, rs), colour in zip(sorted(series.items(), key=lambda kv: str(kv[0])),
                                 plt.cm.tab10(np.arange(len(series)) % 10)):
        label = f"{key[0] / 1e3:g} kHz" if key[0] else "?"
        if not joint:
            label += f", {key[1]}"
        label += "".join(f", {k.split('.')[1]} {v}" for k, v in zip(other, key[-len(other):] if other else ()))
        for ax, xkey in zip(axes, ("porosity", "mean_coordination")):
            ok = sorted((r for r in rs if r["mean_free_path"] is not None), key=lambda r: r[xkey])
            if not ok:
                continue
            x = np.array([r[xkey] for r in ok])
            y = np.array([r["mean_free_path"] for r in ok]) * 1e3
            lo = np.array([r["l_low"] or r["mean_free_path"] for r in ok]) * 1e3
            hi = np.array([r["l_high"] or r["mean_free_path"] for r in ok]) * 1e3
            loose = np.array([("interval_open" in (r.get("flags") or "")) or hi_ / max(lo_, 1e-30) > 10
                              for r, lo_, hi_ in zip(ok, lo, hi)])
            shown_hi = np.minimum(hi, 10 * y)              # open intervals: an arrow at 10 l
            ax.plot(x, y, "-", color=colour, alpha=0.6)
            ax.errorbar(x[~loose], y[~loose], yerr=[y[~loose] - lo[~loose], shown_hi[~loose] - y[~loose]],
                        fmt="o", color=colour, capsize=3, label=label)
            if loose.any():
                any_loose = True
                ax.errorbar(x[loose], y[loose], yerr=[y[loose] - lo[loose], shown_hi[loose] - y[loose]],
                            fmt="o", mfc="white", color=colour, capsize=3, uplims=False,
                            label=f"{label}: interval open / > x10 (poorly constrained)")
    ax_note = "open markers: interval open or wider than x10 (shown to 10 l)"
    axes[0].set_xlabel("porosity")
    axes[1].set_xlabel("mean coordination number z")
    axes[0].set_ylabel("scattering mean free path l (mm)")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    if any_loose:
        axes[1].text(0.02, 0.02, ax_note, transform=axes[1].transAxes, fontsize=7, color="0.3")
    axes[0].legend(fontsize=8)
    fig.suptitle(f"{sweep.name}: RTE mean free path" + (" (joint fit of all receiver groups)" if joint
                                                         else "") + ", bars: interval from the misfit profile",
                 fontsize=10)
    save_figure(fig, path, dpi=130)
    plt.close(fig)
    return Path(path)


def format_table(result: dict, max_rows: int = 60) -> str:
    cols = [c for c in result["columns"] if c not in ("warnings", "status", "velocity", "misfit")]
    lines = ["  ".join(cols)]
    for r in result["rows"][:max_rows]:
        lines.append("  ".join("-" if r.get(c) is None else (f"{r[c]:.4g}" if isinstance(r[c], float)
                                                             else str(r[c])) for c in cols))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# CLI



def sweep_file(path, *, out=None, workers=None, scheduler=None, progress=True) -> tuple[dict, str]:
    """Run the sweep file `path` (the `sweep` verb): returns the result and its printed table."""
    sweep = load(path)
    if out is not None:
        sweep = replace(sweep, out=Path(out))
    if workers is not None and workers < 0:
        raise UserError(f"--workers {workers}: must be >= 0")
    if scheduler is not None:
        if importlib.util.find_spec("distributed") is None:
            raise UserError("--scheduler needs Dask distributed: pip install 'taichigran[cluster]'")
        if workers is not None:
            raise UserError("--workers and --scheduler exclude each other (the cluster has its workers)")
    result = run_sweep(sweep, workers=workers, scheduler=scheduler, progress=progress)
    text = (format_table(result) + "\n"
            + f"{sweep.name}: {result['ran']} points run, {result['skipped']} skipped, "
            f"{len(result['failed'])} failed, "
            f"{result['wall_time']:.1f} s; wrote {sweep.out}/table.csv, table.json"
            + (", sweep.png" if (sweep.out / "sweep.png").is_file() else ""))
    return result, text
