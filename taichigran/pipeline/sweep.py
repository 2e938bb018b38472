"""`python -m taichigran sweep SWEEP.toml`: a parameter grid over scene keys, each point a run folder,
collected into one table (CSV and JSON) and charts of the fitted mean free path against porosity and
coordination number, one series per source frequency.

The sweep file (its keys, and how it is checked) is described in ``taichigran.config.sweep``. Points
live in ``OUT/points/NNN_key=value_.../`` (a run folder each, plus ``packing.json``: the packing
statistics of each realisation). A point is finished when its summary.json and fit.json exist
(summary.json alone when the fit is off); a rerun skips finished points and only fits a point whose
run finished but whose fit did not. Results: ``OUT/table.csv`` and ``OUT/table.json`` (one row per
point and receiver group, plus the joint fit of all groups; porosity and coordination averaged over the
realisations; l with its interval, the transport velocity v the fit used and v l, which a diffusive
envelope constrains better than l alone), ``OUT/sweep.png`` (``taichigran.viz.sweep_chart``).

Execution: a local process pool (``--workers N``, default one per core; Taichi state is per process, so
each worker runs its points one after another on cores / N threads), or an existing Dask distributed
cluster (``--scheduler ADDRESS``; workers need this package and a file system shared with the client).
Packings are generated (and cached, taichigran.geometry.disorder) first, one task per distinct packing,
so that two points never build the same packing at once.
"""
from __future__ import annotations

import csv
import importlib.util
import io as _io
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

from taichigran.analysis.fit_run import fit_run
from taichigran.config import scene as scene_mod
from taichigran.config.sweep import Sweep, load
from taichigran.errors import UserError
from taichigran.geometry import disorder
from taichigran.geometry.build import build_packing
from taichigran.io.atomic import save_json, save_text
from taichigran.pipeline.run_scene import run_scene
from taichigran.viz.fit_plot import plot_fit
from taichigran.viz.sweep_chart import sweep_chart

TABLE_UNITS = ("SI: m, Hz, m/s; mean_free_path l, l_low, l_high (interval) in m; velocity: the fit's "
               "transport velocity; v_times_l (m^2/s): what a diffusive envelope constrains best")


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
    status = "skipped"
    t0 = time.perf_counter()
    if not (out / "packing.json").is_file():
        save_json(out / "packing.json", packing_task(task))
    if not (out / "summary.json").is_file():
        scene = scene_mod.load(task["scene"], task["overrides"])
        run_scene(scene, out, render=False, fit=False, progress=False, threads=task.get("threads"))
        status = "ran"
    if task["fit"] and not (out / "fit.json").is_file():
        fit_run(out, plot=plot_fit)
        status = "ran" if status == "ran" else "fitted"
    return {"label": task["label"], "status": status, "wall_time": time.perf_counter() - t0}


def finished(out: Path, fit: bool) -> bool:
    return (out / "summary.json").is_file() and (not fit or (out / "fit.json").is_file())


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
    n_proc, threads = _pool(len(sweep.points()), workers, scheduler)
    tasks = point_tasks(sweep, threads)
    _write_plan(sweep, tasks)
    todo = [t for t in tasks if not finished(Path(t["out"]), sweep.fit)]
    skipped = len(tasks) - len(todo)
    where = (f"on {scheduler if isinstance(scheduler, str) else 'a Dask cluster'}" if scheduler is not None
             else "in this process" if workers == 0 else f"on {n_proc} worker processes")
    _say(progress, f"{sweep.name}: {len(tasks)} points, {skipped} already finished, {len(todo)} to run {where}")
    ran, failed = 0, []
    if todo:
        results = _execute(packing_tasks(todo), todo, scheduler=scheduler, workers=workers, n_proc=n_proc,
                           progress=progress, name=sweep.name)
        ran = sum(r["status"] in ("ran", "fitted") for r in results)
        failed = sorted((r["label"], r["error"]) for r in results if r["status"] == "failed")
    table = collect(sweep, tasks)
    wall = time.perf_counter() - t0
    notes = [f"{label} failed: {err}" for label, err in failed]
    chart = _write_results(sweep, table, notes)
    _say(progress, f"{sweep.name}: {ran} points run, {skipped} skipped, {len(failed)} failed, {wall:.1f} s; "
                   f"wrote {sweep.out / 'table.csv'}" + (f" and {chart}" if chart else ""))
    return {"rows": table["rows"], "columns": table["columns"], "ran": ran, "skipped": skipped,
            "failed": failed, "wall_time": wall, "out": sweep.out, "notes": notes}


def _pool(n_points: int, workers: int | None, scheduler) -> tuple[int, int | None]:
    """Worker processes (at most one per point) and threads per worker (cores / processes); a Dask
    cluster chooses its own threads."""
    cores = os.cpu_count() or 1
    n_workers = None if scheduler is not None else cores if workers is None else workers
    n_proc = max(1, min(n_workers or 1, n_points))
    return n_proc, (max(1, cores // n_proc) if scheduler is None else None)


def point_tasks(sweep: Sweep, threads: int | None) -> list[dict]:
    """One task per grid point: its label, overrides and run folder OUT/points/<label>."""
    tasks = []
    for k, point in enumerate(sweep.points()):
        label = point_label(k, point)
        tasks.append({"label": label, "index": k, "point": point, "scene": sweep.scene,
                      "overrides": {**sweep.fixed, **point},
                      "out": str((sweep.out / "points" / label).resolve()), "fit": sweep.fit,
                      "threads": threads})
    return tasks


def packing_tasks(todo: list) -> list[dict]:
    """One task per distinct packing among the points still to run (vacancies are cheap, on top)."""
    seen, tasks = set(), []
    for t in todo:
        if (Path(t["out"]) / "packing.json").is_file():
            continue
        s = scene_mod.load(t["scene"], t["overrides"])
        relaxed = replace(s.packing, vacancy_fraction=0.0)
        key = json.dumps([relaxed.__dict__, s.material.diameter, s.run.realisations], sort_keys=True,
                         default=str)
        if key not in seen:
            seen.add(key)
            tasks.append(t)
    return tasks


def _write_plan(sweep: Sweep, tasks: list) -> None:
    """OUT/sweep.json: the sweep as resolved, and its points."""
    save_json(sweep.out / "sweep.json", {
        "name": sweep.name, "sweep_file": sweep.path, "scene": sweep.scene,
        "grid": {k: list(v) for k, v in sweep.grid}, "set": sweep.fixed, "fit": sweep.fit,
        "points": [{"label": t["label"], **t["point"]} for t in tasks]})


def _write_results(sweep: Sweep, table: dict, notes: list) -> Path | None:
    """OUT/table.json, OUT/table.csv and (when a point has a mean free path) OUT/sweep.png."""
    save_json(sweep.out / "table.json", {"name": sweep.name, "columns": table["columns"],
                                         "rows": table["rows"], "notes": notes, "units": TABLE_UNITS})
    save_text(sweep.out / "table.csv", table["csv"])
    if any(r.get("mean_free_path") is not None for r in table["rows"]):
        return sweep_chart(sweep, table["rows"], sweep.out / "sweep.png")
    return None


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
# The table


def collect(sweep: Sweep, tasks: list) -> dict:
    """One row per point and fitted group (and the joint fit); points not finished have no l."""
    grid_keys = [k for k, _ in sweep.grid]
    rows = []
    for t in tasks:
        folder = Path(t["out"])
        base = {"point": t["label"], **{k: t["point"][k] for k in grid_keys},
                **_packing_columns(_read(folder / "packing.json") or {})}
        if "source.frequency" not in base:
            scene = (_read(folder / "summary.json") or {}).get("scene", {})
            base["frequency"] = scene.get("source", {}).get("frequency")
        status = "done" if finished(folder, sweep.fit) else "missing"
        for e in _fit_entries(_read(folder / "fit.json")):
            v, l = e.get("velocity"), e.get("mean_free_path")
            e["v_times_l"] = v * l if v is not None and l is not None else None     # m^2/s
            rows.append({**base, **e, "status": status})
    columns = list(dict.fromkeys(k for r in rows for k in r))
    return {"rows": rows, "columns": columns, "csv": _csv_text(rows, columns)}


def _packing_columns(pk: dict) -> dict:
    """Porosity, coordination, grains averaged over the realisations of packing.json; rattlers summed."""
    reals = pk.get("realisations", [])
    if not reals:
        return {}
    mean = lambda key: sum(r[key] for r in reals) / len(reals)
    return dict(porosity=mean("porosity"), mean_coordination=mean("mean_coordination"),
                grains=mean("grains"), realisations=len(reals),
                rattlers_removed=sum(r.get("generation", {}).get("rattlers_removed", 0) for r in reals),
                porosity_spread=max(r["porosity"] for r in reals) - min(r["porosity"] for r in reals))


def _fit_entries(fit: dict | None) -> list[dict]:
    """The columns of each fitted receiver group and of the joint fit (an empty row without a fit)."""
    entries = []
    for g in (fit or {}).get("groups", []):
        interval = g.get("interval") or [None, None]
        entries.append({"group": g.get("name"), "distance": g.get("distance"),
                        "mean_free_path": g.get("mean_free_path"), "l_low": interval[0], "l_high": interval[1],
                        "velocity": g.get("velocity"), "misfit": g.get("misfit"),
                        "flags": " ".join((g.get("result") or {}).get("flags", [])),
                        "warnings": len(g.get("warnings", []))})
    j = (fit or {}).get("joint")
    if j:
        ok = j.get("ok", j.get("mean_free_path") is not None) and not j.get("at_bound", False)
        interval = j.get("interval") or [None, None]
        entries.append({"group": "joint", "distance": None,
                        "mean_free_path": j.get("mean_free_path") if ok else None,
                        "l_low": interval[0] if ok else None, "l_high": interval[1] if ok else None,
                        "velocity": j.get("velocity"), "misfit": j.get("misfit"),
                        "flags": " ".join(j.get("flags", [])), "warnings": len(j.get("warnings", []))})
    return entries or [{"group": None, "distance": None, "mean_free_path": None, "l_low": None,
                        "l_high": None, "velocity": None, "misfit": None, "flags": None, "warnings": None}]


def _csv_text(rows: list, columns: list) -> str:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else _csv(r.get(k))) for k in columns})
    return buf.getvalue()


def _csv(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def _read(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def format_table(result: dict, max_rows: int = 60) -> str:
    cols = [c for c in result["columns"] if c not in ("warnings", "status", "velocity", "misfit")]
    lines = ["  ".join(cols)]
    for r in result["rows"][:max_rows]:
        lines.append("  ".join("-" if r.get(c) is None else (f"{r[c]:.4g}" if isinstance(r[c], float)
                                                             else str(r[c])) for c in cols))
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------
# The `sweep` verb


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
