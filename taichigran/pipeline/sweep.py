"""`python -m taichigran sweep SWEEP.toml`: a parameter grid over scene keys, each point a run folder,
collected into one table (CSV and JSON) and charts of the fitted mean free path against porosity and
coordination number, one series per source frequency; where the grid leaves the packing alone (a sweep
over frequency, say), the map of l against distance, frequency and fit model instead.

The sweep file (its keys, and how it is checked) is described in ``taichigran.config.sweep``. Points
live in ``OUT/points/NNN_key=value_.../`` (a run folder each, plus ``packing.json``: the packing
statistics of each realisation, and ``point.json``, written last: the key of what the point ran, a hash
of its resolved scene, every default filled, and the code version). A point is finished when its
record holds the key of the point as the sweep file and scene now resolve it, and its summary.json and
(when fitted) fit.json exist. A rerun keeps finished points, runs again a point whose scene or code
changed since it ran (the table's ``action`` says ``rerun``), and only fits a point whose run finished
but whose fit did not. Results: ``OUT/table.csv`` and ``OUT/table.json`` (one row per
point and receiver group, plus the joint fit of all groups; porosity and coordination averaged over the
realisations; l with its interval, the transport velocity v the fit used and v l, which a diffusive
envelope constrains better than l alone), ``OUT/sweep.png`` (``taichigran.viz.sweep_chart``).

Execution: a local process pool (``--workers N``, default one per core; Taichi state is per process, so
each worker runs its points one after another on cores / N threads; Ctrl-C stops it and its workers
never outlive it, ``taichigran.pipeline.pool``), or an existing Dask distributed cluster (``--scheduler
ADDRESS``, reached first, within CONNECT_TIMEOUT; workers need this package and a file system shared
with the client).
Packings are generated (and cached, taichigran.geometry.disorder) first, one task per distinct packing,
so that two points never build the same packing at once.
"""
from __future__ import annotations

import hashlib
import importlib.util
import json
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

from taichigran import backend
from taichigran.analysis.fit_run import fit_run
from taichigran.analysis.mfp_map import format_map, format_spreads, map_rows
from taichigran.config import scene as scene_mod
from taichigran.config.sweep import Sweep, load
from taichigran.errors import UserError
from taichigran.geometry import disorder
from taichigran.geometry.build import build_packing
from taichigran.geometry.pressed import pressed
from taichigran.io.atomic import save_json, save_text
from taichigran.io.paths import check_folder
from taichigran.pipeline.pool import WorkerPool
from taichigran.pipeline.run_scene import run_scene
from taichigran.pipeline.sweep_table import TABLE_UNITS, collect, format_table, read_json
from taichigran.version import __version__
from taichigran.viz.fit_plot import plot_fit
from taichigran.viz.map_plot import plot_map
from taichigran.viz.sweep_chart import sweep_chart

RECORD = "point.json"       # written last: the point finished, for the key it holds
CONNECT_TIMEOUT = 10        # s to reach a Dask scheduler


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:g}"
    return str(v).replace("/", "_").replace(" ", "")


def point_label(index: int, point: dict) -> str:
    return f"{index:03d}_" + "_".join(f"{k.split('.')[1]}={_fmt(v)}" for k, v in point.items())


def scene_key(scene) -> str:
    """What a point computes, in 16 hex digits: its resolved scene (every default filled) and the code
    version. A point is finished only for the key it ran."""
    text = json.dumps({"scene": scene.to_dict(), "version": __version__}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _missing_fits(task: dict) -> dict:
    """{file stem: model} of the point's fits not written yet (task["fit"]: Sweep.fit_files)."""
    return {stem: m for stem, m in task["fit"].items() if not (Path(task["out"]) / f"{stem}.json").is_file()}


def point_state(task: dict) -> str:
    """finished; fit (run for this key, not fitted yet); changed (finished for another key, or from
    before point records: runs again); new (nothing, or a run cut short: runs)."""
    out = Path(task["out"])
    record = read_json(out / RECORD) or {}
    if record.get("key") == task["key"] and (out / "summary.json").is_file():
        return "fit" if _missing_fits(task) else "finished"
    return "changed" if record or (out / "summary.json").is_file() else "new"


# ----------------------------------------------------------------------------------------------
# Tasks (top-level functions: they travel to worker processes and Dask workers)


def packing_task(task: dict) -> dict:
    """Build (and cache) the packings of one point: every realisation (compressed to the pressure where
    the scene's contacts are hertz, geometry.pressed); returns their statistics."""

    scene = scene_mod.load(task["scene"], task["overrides"])
    mat, stats = scene.material, []
    for r in range(scene.run.realisations):
        p = replace(scene.packing, seed=scene.packing.seed + r)
        packing, k_n = build_packing(p, mat.diameter, where=scene.path), mat.normal_stiffness
        if mat.contact_law == "hertz" and p.kind != "hexagonal":
            packing, k_n = pressed(packing, mat, p.pressure), None    # each contact its own stiffness
        stats.append(disorder.statistics(packing, k_n))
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
    """Run the point afresh unless its record holds its key (nothing of another run stays beside it),
    then its record; then the fit, if asked for and not there."""
    out = Path(task["out"])
    status = "skipped"
    t0 = time.perf_counter()
    if point_state(task) in ("changed", "new"):
        if out.exists():
            shutil.rmtree(out)
        scene = scene_mod.load(task["scene"], task["overrides"])
        run_scene(scene, out, render=False, fit=False, progress=False, threads=task.get("threads"))
        save_json(out / "packing.json", packing_task(task))
        save_json(out / RECORD, {"key": task["key"], "version": __version__, "point": task["point"]})
        status = "ran"
    for stem, model in _missing_fits(task).items():     # the scene's [fit], or each of the sweep's models
        fit_run(out, plot=plot_fit, name=stem, model=model)
        status = "ran" if status == "ran" else "fitted"
    return {"label": task["label"], "status": status, "wall_time": time.perf_counter() - t0}


# ----------------------------------------------------------------------------------------------
# Running


def run_sweep(sweep: Sweep | str | Path, *, workers: int | None = None, scheduler=None,
              progress: bool = True) -> dict:
    """Run (or resume) a sweep; returns {'rows', 'columns', 'ran', 'skipped', 'rerun', 'failed',
    'wall_time', 'out', 'notes'} and writes the table and chart. workers: local processes (None: one per
    core; 0: this process, one point after another). scheduler: a Dask distributed scheduler address
    (or a dask.distributed Client). The output folder and the scheduler are checked before anything is
    run or written. Ctrl-C stops the workers, writes the table of the points finished and re-raises."""
    if not isinstance(sweep, Sweep):
        sweep = load(sweep)
    check_folder(sweep.out, "sweep out folder")
    client = connect(scheduler)
    try:
        return _run(sweep, workers, client, progress,
                    cluster=scheduler if isinstance(scheduler, str) else "a Dask cluster")
    finally:
        if client is not None and client is not scheduler:
            client.close()


def _run(sweep: Sweep, workers, client, progress, cluster: str) -> dict:
    t0 = time.perf_counter()
    n_proc, threads = _pool(len(sweep.points()), workers, client)
    tasks = point_tasks(sweep, threads)
    _write_plan(sweep, tasks)
    states = {t["label"]: point_state(t) for t in tasks}
    todo = [t for t in tasks if states[t["label"]] != "finished"]
    where = f"on {cluster}" if client else "in this process" if workers == 0 else f"on {n_proc} worker processes"
    _say(progress, f"{sweep.name}: {len(tasks)} points, {len(tasks) - len(todo)} finished, "
                   f"{sum(s == 'changed' for s in states.values())} changed since they ran (run again), "
                   f"{len(todo)} to run {where}")
    results, interrupted = [], False
    try:
        if todo:
            _execute(packing_tasks([t for t in todo if states[t["label"]] != "fit"]), todo, results,
                     client=client, workers=workers, n_proc=n_proc, threads=threads, progress=progress,
                     name=sweep.name)
    except KeyboardInterrupt:
        interrupted = True
    actions = _actions(states, results)
    ran = sum(r["status"] in ("ran", "fitted") for r in results)
    failed = sorted((r["label"], r["error"]) for r in results if r["status"] == "failed")
    rerun = sorted(label for label, a in actions.items() if a == "rerun")
    notes = [f"{label} failed: {err}" for label, err in failed]
    if interrupted:
        notes.append("interrupted: the points not finished run when the sweep is run again")
    finished = {t["label"] for t in tasks if point_state(t) == "finished"}
    table = collect([k for k, _ in sweep.grid], tasks, finished, actions)
    chart = _write_results(sweep, table, notes, rerun, [t["out"] for t in tasks if t["label"] in finished])
    kept = sum(a == "kept" for a in actions.values())
    if interrupted:
        _say(progress, f"{sweep.name}: interrupted; {kept + ran} of {len(tasks)} points finished and kept, "
                       "the others run when the sweep is run again")
        raise KeyboardInterrupt
    wall = time.perf_counter() - t0
    _say(progress, f"{sweep.name}: {ran} points run ({len(rerun)} of them rerun: changed since they ran), "
                   f"{kept} kept, {len(failed)} failed, {wall:.1f} s; wrote {sweep.out / 'table.csv'}"
                   + (f" and {chart}" if chart else ""))
    return {"rows": table["rows"], "columns": table["columns"], "ran": ran, "skipped": kept, "rerun": rerun,
            "failed": failed, "wall_time": wall, "out": sweep.out, "notes": notes}


ACTIONS = {"finished": "kept", "fit": "fitted", "changed": "rerun", "new": "ran"}


def _actions(states: dict, results: list) -> dict:
    """What this sweep did with each point: kept, ran, rerun, fitted, failed or interrupted."""
    status = {r["label"]: r["status"] for r in results}
    return {label: ("kept" if state == "finished" else "failed" if status.get(label) == "failed"
                    else ACTIONS[state] if label in status else "interrupted")
            for label, state in states.items()}


def connect(scheduler):
    """The Dask client of `scheduler`: None, a Client as given, or an address reached now (UserError in
    one line when no scheduler answers there within CONNECT_TIMEOUT s)."""
    if not isinstance(scheduler, str):
        return scheduler
    if importlib.util.find_spec("distributed") is None:
        raise UserError("--scheduler needs Dask distributed: pip install 'taichigran[cluster]'")
    from dask.distributed import Client

    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT)
    except (OSError, TimeoutError, ValueError) as err:
        raise UserError(f"--scheduler {scheduler}: cannot reach a Dask scheduler there "
                        f"({' '.join(str(err).split())}); nothing was run or written") from None


def _pool(n_points: int, workers: int | None, scheduler) -> tuple[int, int | None]:
    """Worker processes (at most one per point) and threads per worker (cores / processes); a Dask
    cluster chooses its own threads."""
    cores = backend.cores()
    n_workers = None if scheduler is not None else cores if workers is None else workers
    n_proc = max(1, min(n_workers or 1, n_points))
    return n_proc, (max(1, cores // n_proc) if scheduler is None else None)


def point_tasks(sweep: Sweep, threads: int | None) -> list[dict]:
    """One task per grid point: its label, overrides, key (`scene_key`) and run folder OUT/points/<label>."""
    tasks = []
    for k, point in enumerate(sweep.points()):
        label = point_label(k, point)
        overrides = {**sweep.fixed, **point}
        scene = scene_mod.load(sweep.scene, overrides)
        tasks.append({"label": label, "index": k, "point": point, "scene": sweep.scene, "overrides": overrides,
                      "key": scene_key(scene), "frequency": scene.source.frequency,
                      "out": str((sweep.out / "points" / label).resolve()), "fit": sweep.fit_files(),
                      "threads": threads})
    return tasks


def packing_tasks(todo: list) -> list[dict]:
    """One task per distinct packing among the points to simulate (vacancies are cheap, on top)."""
    seen, tasks = set(), []
    for t in todo:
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
        "models": list(sweep.models),
        "points": [{"label": t["label"], "key": t["key"], **t["point"]} for t in tasks]})


def _write_results(sweep: Sweep, table: dict, notes: list, rerun: list, finished: list) -> Path | None:
    """OUT/table.json, OUT/table.csv and (when a point has a mean free path) the chart: OUT/sweep.png
    against porosity where the grid varies the packing, else the map of l against distance, frequency
    and model (OUT/map.png, and its tables OUT/map.md) of the `finished` run folders; a chart of an
    earlier run is removed when there is nothing to chart now."""
    save_json(sweep.out / "table.json", {"name": sweep.name, "columns": table["columns"], "rows": table["rows"],
                                         "rerun": rerun, "notes": notes, "units": TABLE_UNITS})
    save_text(sweep.out / "table.csv", table["csv"])
    rows = map_rows(finished) if not any(k.startswith("packing.") for k, _ in sweep.grid) else None
    if rows is not None and any(r["l"] is not None for r in rows):
        save_text(sweep.out / "map.md", f"# {sweep.name}: l against distance, frequency and model (SI: m, Hz, "
                                        f"m/s)\n\n{format_map(rows)}\n\n{format_spreads(rows)}\n")
        plot_map(sweep.out / "map.png", rows, title=sweep.name)
        (sweep.out / "sweep.png").unlink(missing_ok=True)      # one chart: this sweep's
        return sweep.out / "map.png"
    for name in ("map.png", "map.md"):
        (sweep.out / name).unlink(missing_ok=True)
    if rows is None and any(r.get("mean_free_path") is not None for r in table["rows"]):
        return sweep_chart(sweep, table["rows"], sweep.out / "sweep.png")
    (sweep.out / "sweep.png").unlink(missing_ok=True)
    return None


def _say(enabled, line):
    if enabled:
        print(line, file=sys.stderr, flush=True)


def _execute(pack_tasks, tasks, results: list, *, client, workers, n_proc, threads, progress, name):
    """The packing tasks, then the points; each point's result appended to `results` as it comes, so
    that an interrupted sweep keeps what finished."""
    total, t0 = len(tasks), time.perf_counter()

    def report(r):
        results.append(r)
        _say(progress, f"{name}: point {len(results)}/{total} {r['label']} {r['status']} "
                       f"({r['wall_time']:.1f} s, {time.perf_counter() - t0:.0f} s in all)"
                       + (f": {r['error']}" if r.get("error") else ""))

    if client is not None:
        _on_cluster(client, pack_tasks, tasks, report)
    elif workers == 0:
        for t in pack_tasks:
            prebuild_task(t)
        for t in tasks:
            report(point_task(t))
    else:
        with WorkerPool(n_proc, threads) as pool:      # Ctrl-C here ends the workers (pipeline.pool)
            for _ in pool.map_unordered(prebuild_task, pack_tasks):
                pass
            for r in pool.map_unordered(point_task, tasks):
                report(r)


def _on_cluster(client, pack_tasks, tasks, report):
    """The tasks on a Dask cluster; Ctrl-C cancels those not finished."""
    from dask.distributed import as_completed

    futures = client.map(prebuild_task, pack_tasks, pure=False)
    try:
        for f in as_completed(futures):
            f.result()
        futures = client.map(point_task, tasks, pure=False)
        for f in as_completed(futures):
            report(f.result())
    except KeyboardInterrupt:
        client.cancel(futures)
        raise


# ----------------------------------------------------------------------------------------------
# The `sweep` verb


def sweep_file(path, *, out=None, workers=None, scheduler=None, progress=True) -> tuple[dict, str]:
    """Run the sweep file `path` (the `sweep` verb): returns the result and its printed table."""
    sweep = load(path)
    if out is not None:
        sweep = replace(sweep, out=Path(out))
    if workers is not None and workers < 0:
        raise UserError(f"--workers {workers}: must be >= 0")
    if scheduler is not None and workers is not None:
        raise UserError("--workers and --scheduler exclude each other (the cluster has its workers)")
    result = run_sweep(sweep, workers=workers, scheduler=scheduler, progress=progress)
    rerun = f" ({len(result['rerun'])} rerun: changed since they ran)" if result["rerun"] else ""
    text = (format_table(result) + "\n"
            + f"{sweep.name}: {result['ran']} points run{rerun}, {result['skipped']} kept, "
            f"{len(result['failed'])} failed, "
            f"{result['wall_time']:.1f} s; wrote {sweep.out}/table.csv, table.json"
            + "".join(f", {n}" for n in ("sweep.png", "map.png", "map.md") if (sweep.out / n).is_file()))
    return result, text
