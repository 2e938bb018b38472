"""`python -m taichigran bench`: speed against accuracy, in figures (not timed tests).

1. Throughput, grain-steps per second, of the triangular lattice of Table 1 grains at N = 1e3 ... 1e6,
   f32 and f64, on one and on all threads, beside the NumPy reference stepper (`simulation.reference`,
   its forces gathered as the kernels gather them), all in one run so that the ratios hold on a noisy
   machine; with the fraction of the memory-bandwidth bound (bytes a grain-step must move / a large
   copy's bandwidth).
2. Accuracy of the same step: receiver-trace and envelope error against the time-continuous answer
   (Richardson's extrapolation of two plain f64 runs at dt_safety 0.01 and 0.005) and the error of the
   measured wave speed against the lattice's dispersion relation, for dt_safety 0.05 ... 0.95, plain and
   with the time-dispersion correction, at 1e4 and 1e5 grains; charted as wall time per simulated
   microsecond against trace and envelope error (`viz.bench_chart`).
3. The bundled scenes end to end (`python -m taichigran scene`), cold and with Taichi's kernel cache
   warm, split by phase.
"""
from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from taichigran.backend import init_taichi
from taichigran.config import scene as scene_mod
from taichigran.errors import UserError
from taichigran.geometry.build import build_packing
from taichigran.io.atomic import save_json
from taichigran.io.paths import check_file, check_folder, check_image
from taichigran.physics import lattice
from taichigran.pipeline.run_scene import energy_period, simulate
from taichigran.pipeline.scale import RANDOM_GRAINS, run_scale, scale_table
from taichigran.simulation import fields, reference
from taichigran.simulation import model as model_mod
from taichigran.simulation.solver import Solver
from taichigran.simulation.strips import ONE_THREAD_BELOW
from taichigran.viz.bench_chart import bench_chart

TABLE1 = scene_mod.Material()           # the grains of Table 1, from the one place for defaults
D = TABLE1.diameter                     # m
ROW = math.sqrt(3) / 2 * D              # m, row spacing of the triangular lattice
F0 = scene_mod.Source().frequency       # Hz, the default source's centre frequency


def lattice_scene(width, height, *, precision="f32", boundary="free", frequency=F0, dt_safety=0.5,
                  duration=20e-6, receivers=None, arch="cpu", energy_samples=200, time_dispersion="none"):
    cx, cy = width / 2, height / 2
    raw = {"name": "bench", "packing": {"width": width, "height": height},
           "boundary": {"kind": boundary},
           "source": {"frequency": frequency, "position": [cx, cy]},
           "receivers": receivers or [{"position": [cx + 5e-3, cy]}],
           "run": {"duration": duration, "dt_safety": dt_safety, "precision": precision, "arch": arch,
                   "time_dispersion": time_dispersion},
           "output": {"frame_interval": 0.0, "energy_samples": energy_samples}}
    return scene_mod.parse(raw, where="bench")


def square_lattice(n, **kw):
    side = math.sqrt(n * D * ROW)
    return lattice_scene(side, side, **kw)


# ---------------------------------------------------------------------------------------------
# 1. Throughput


def taichi_throughput(model, scene, *, precision, threads, arch="cpu", K=8, seconds=1.0,
                      energy_every=0) -> float:
    """Grain-steps/s of the step as `Solver.run` advances it (on the CPU in strips, all steps
    between two stops in one launch, on `threads` threads (None: all), as `simulate` does; on a GPU
    launches of K fused steps), median of three timed runs after one that compiles the passes.
    `energy_every`: steps between energy samples, as a scene takes them (`scene_sample_period`; 0:
    only the last, the bare step)."""
    per_launch = max(1e-6, model.n * K / 1.5e8)          # rough guess to size the runs
    steps = K * max(2, int(seconds / 3 / per_launch))
    solver = Solver(model, scene.source, dt=5e-8, steps=steps, precision=precision, arch=arch,
                    steps_per_launch=K, threads=threads)
    every = energy_every or steps
    solver.run(energy_every=every)
    rates = [model.n * steps / solver.run(energy_every=every).wall["time_loop"] for _ in range(3)]
    return float(np.median(rates))


def scene_sample_period(model, scene) -> int:
    """Steps between the energy samples of a scene on this lattice that lasts as long as a P wave
    (Eq. 10) takes to cross the packing, at the default time step of a free lattice, as the scene
    path takes them (`run_scene.energy_period`): the sampling the scene path is timed with (every
    step up to 1e5 grains, every 5 at 1e6)."""
    m = float(model.mass[0])
    dt = scene_mod.DT_SAFETY_DEFAULT["free"] * lattice.critical_dt(model.k_n, m)
    crossing = max(scene.packing.width, scene.packing.height) / lattice.eq10_speeds(D, model.k_n, m)[0]
    return energy_period(scene, math.ceil(crossing / dt))


def numpy_throughput(model, precision, seconds=1.0) -> float:
    """Grain-steps/s of the NumPy reference stepper, its forces gathered over the neighbour table
    as the kernels gather them (`reference.Gather`)."""
    dtype = np.float32 if precision == "f32" else np.float64
    stiffness = reference.Gather(model, dtype)
    u0 = np.zeros((model.n, 2), dtype)
    u0[model.n // 2] = 1e-10

    def rate(steps):
        t0 = time.perf_counter()
        reference.integrate(stiffness, model.mass, model.damping, model.wall_k, 5e-8, steps, u0)
        return steps / (time.perf_counter() - t0)

    steps = max(1, int(seconds * rate(2)))               # the warm-up sizes the timed run
    return model.n * rate(steps)


def bandwidth() -> dict:
    """Copy bandwidth (bytes read + written per second) of a 256 MB array, NumPy (one thread) and
    Taichi (all threads)."""
    import taichi as ti

    a = np.ones(32 * 2 ** 20)                            # 256 MB
    b = np.empty_like(a)
    np.copyto(b, a)
    t0 = time.perf_counter()
    for _ in range(5):
        np.copyto(b, a)
    numpy_bw = 5 * 2 * a.nbytes / (time.perf_counter() - t0)
    init_taichi("cpu", "f64")
    x = ti.field(ti.f64, shape=a.size)
    y = ti.field(ti.f64, shape=a.size)

    @ti.kernel
    def copy():
        for i in x:
            y[i] = x[i]

    copy()
    ti.sync()
    t0 = time.perf_counter()
    for _ in range(5):
        copy()
    ti.sync()
    return {"numpy_1_thread": numpy_bw, "taichi_all_threads": 5 * 2 * a.nbytes / (time.perf_counter() - t0)}


def bytes_per_grain_step(model, precision) -> int:
    """Bytes a fused step must move per grain, neighbours' displacements assumed cached: the
    neighbour table (or its pattern byte, fields.offset_patterns), own u read and u written (double
    buffer), v read and written; plus the stored normals and masses where they are not compile-time
    constants (the receivers' traces are written after the pass, a few grains a step)."""
    r = 4 if precision == "f32" else 8
    slots = model.neighbour.shape[1]
    table = 1 if fields.offset_patterns(model) is not None else 4 * slots
    total = table + 2 * r * 2 + 2 * r * 2
    if not model.lattice:
        total += 2 * r * slots
    if not np.all(model.mass == model.mass[0]):
        total += r
    return total


def run_throughput(sizes, arch, progress) -> list[dict]:
    """Per size and precision: taichigran on one and on all threads, and the NumPy stepper."""
    rows = []
    for n in sizes:
        for precision in ("f32", "f64"):
            scene = square_lattice(n, precision=precision, arch=arch)
            model = model_mod.build_model(scene, build_packing(scene.packing, D))
            row = {"grains": model.n, "precision": precision,
                   "bytes_per_grain_step": bytes_per_grain_step(model, precision)}
            thread_options = (1, None) if arch == "cpu" else (None,)
            for threads in thread_options:
                key = "taichi_1_thread" if threads == 1 else "taichi_all_threads"
                row[key] = taichi_throughput(model, scene, precision=precision, threads=threads, arch=arch)
                progress(f"N = {model.n:>8}, {precision}, {key}: {row[key]:.3g} grain-steps/s")
            default = 1 if (arch == "cpu" and model.n < ONE_THREAD_BELOW) else None
            row["taichi_default"] = row["taichi_1_thread" if default == 1 else "taichi_all_threads"]
            row["taichi_scene_path"] = taichi_throughput(model, scene, precision=precision, threads=default,
                                                         arch=arch, energy_every=scene_sample_period(model, scene))
            progress(f"N = {model.n:>8}, {precision}, scene path: {row['taichi_scene_path']:.3g} grain-steps/s")
            row["numpy"] = numpy_throughput(model, precision, seconds=0.5 if n <= 1e5 else 2.0)
            row["speedup_vs_numpy"] = row["taichi_default"] / row["numpy"]
            progress(f"N = {model.n:>8}, {precision}, numpy: {row['numpy']:.3g} grain-steps/s")
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# 2. Accuracy


REFERENCE_SAFETIES = (0.01, 0.005)     # the reference: Richardson's extrapolation of two plain f64 runs
ACCURACY_GRAINS = (10_000, 100_000)
FRONTIER_SAFETIES = (0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95)


def run_accuracy(safeties, arch, progress, sizes=ACCURACY_GRAINS) -> list[dict]:
    """Trace and envelope error against the time-continuous answer and wall time per simulated us,
    plain and with the time-dispersion correction (docs/time_dispersion.md), for a rigid square lattice
    of `sizes` grains, a ring of eight receivers at 7 mm, 400 kHz, 30 us; f64, and f32 at the first size."""
    rows = []
    for grains in sizes:
        def scene(safety, precision="f64", mode="none", grains=grains):
            return square_lattice(grains, precision=precision, boundary="rigid", dt_safety=safety,
                                  duration=30e-6, arch=arch, energy_samples=4, time_dispersion=mode,
                                  receivers=[{"ring": {"radius": 7e-3, "count": 8}}])

        truth, ref_error = _reference(scene)
        progress(f"{grains} grains: reference (Richardson, dt_safety {REFERENCE_SAFETIES}); plain "
                 f"dt_safety {REFERENCE_SAFETIES[0]} is off it by {ref_error:.1e}")
        for precision in ("f64", "f32") if grains == sizes[0] else ("f64",):
            for mode in ("none", "correct"):
                for safety in safeties:
                    row = _accuracy_row(simulate(scene(safety, precision, mode)), truth, grains)
                    rows.append(row | {"reference_error": ref_error})
                    progress(f"{grains} {precision} {mode} dt_safety {safety:.2f}: trace error "
                             f"{row['trace_error']:.2e}, envelope error {row['envelope_error']:.2e}, "
                             f"{row['wall_per_simulated_us'] * 1e3:.3f} ms per simulated us")
    return rows


def _reference(scene):
    """The time-continuous traces as a spline in t, and how far the plain run at the first reference
    step is from them: (4 v(dt/2) - v(dt)) / 3 cancels the scheme's dt^2 error term."""
    from scipy.interpolate import CubicSpline

    a, b = (simulate(scene(s)).result for s in REFERENCE_SAFETIES)
    n = min(a.steps, (b.steps + 1) // 2)
    extrapolated = (4 * b.traces[:, ::2][:, :n] - a.traces[:, :n]) / 3
    error = np.linalg.norm(a.traces[:, :n] - extrapolated) / np.linalg.norm(extrapolated)
    return CubicSpline(a.t[:n], extrapolated, axis=1), float(error)


def frontier(name: str, overrides: dict | None = None, safeties=FRONTIER_SAFETIES, progress=print) -> list[dict]:
    """The accuracy rows of `run_accuracy` for a scene file (`bench --frontier rigid.toml`), its own
    receivers, duration and boundary, plain and corrected at each dt_safety."""
    def scene(safety, mode="none"):
        o = {**(overrides or {}), "run.dt_safety": safety, "run.time_dispersion": mode,
             "output.frame_interval": 0.0, "output.energy_samples": 4}
        return scene_mod.load(name, o)

    truth, ref_error = _reference(scene)
    progress(f"{name}: reference (Richardson, dt_safety {REFERENCE_SAFETIES}); plain dt_safety "
             f"{REFERENCE_SAFETIES[0]} is off it by {ref_error:.1e}")
    rows = []
    for safety in safeties:
        for mode in ("none", "correct"):
            sim = simulate(scene(safety, mode))
            rows.append(_accuracy_row(sim, truth, sim.model.n) | {"reference_error": ref_error})
            progress(f"dt_safety {safety}, {mode}: trace error {rows[-1]['trace_error']:.2e}")
    return rows


def frontier_table(rows: list[dict]) -> str:
    """The frontier as a Markdown table: one line per dt_safety, plain beside corrected."""
    lines = ["| dt_safety | steps plain / corrected | trace error plain | corrected | envelope error plain "
             "| corrected | ms per simulated us plain | corrected |", "|" + "---|" * 8]
    for p, c in zip(rows[::2], rows[1::2]):
        lines.append(f"| {p['dt_safety']:g} | {p['steps']} / {c['steps_stepped']} | {p['trace_error']:.2e} | "
                     f"{c['trace_error']:.2e} | {p['envelope_error']:.2e} | {c['envelope_error']:.2e} | "
                     f"{p['wall_per_simulated_us'] * 1e3:.3f} | {c['wall_per_simulated_us'] * 1e3:.3f} |")
    return "\n".join(lines)


def _accuracy_row(sim, truth, grains) -> dict:
    r, scene = sim.result, sim.scene
    ref = truth(r.t)
    err = np.linalg.norm(r.traces - ref) / np.linalg.norm(ref)
    env, env_ref = (_energy_envelope(x, r.dt, scene.source.frequency) for x in (r.traces, ref))
    group = sim.summary["theory"]["vp_group_source_frequency"]
    vp = sim.summary["measured"]["vp"]
    loop = r.wall["time_loop"] + r.wall.get("time_dispersion", 0.0)
    return {"grains": grains, "precision": scene.run.precision, "time_dispersion": scene.run.time_dispersion,
            "dt_safety": scene.run.dt_safety, "steps": r.steps,
            "steps_stepped": sim.summary["time_dispersion"].get("steps_stepped", r.steps),
            "wall_per_simulated_us": loop / (r.steps * r.dt * 1e6),
            "correction_s": r.wall.get("time_dispersion", 0.0),
            "trace_error": float(err), "envelope_error": float(np.linalg.norm(env - env_ref) / np.linalg.norm(env_ref)),
            "vp_measured": vp, "vp_error_vs_dispersion": vp / group - 1 if vp and group else None,
            "energy_balance_error": sim.summary["energy"]["balance_error_relative"]}


def _energy_envelope(traces, dt, frequency=F0):
    """|v|^2 smoothed over one source period: the energy envelope an RTE fit compares."""
    w = max(1, int(round(1 / (frequency * dt))))
    e = np.sum(traces ** 2, axis=-1)
    kernel = np.ones(w) / w
    return np.stack([np.convolve(x, kernel, mode="same") for x in e])


# ---------------------------------------------------------------------------------------------
# 3. Bundled scenes end to end


def run_scenes(progress) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, TI_OFFLINE_CACHE_FILE_PATH=str(Path(tmp) / "cache"))
        for name in ("rigid.toml", "absorbing.toml"):
            for cache in ("cold", "warm"):
                out = Path(tmp) / name
                t0 = time.perf_counter()
                proc = subprocess.run([sys.executable, "-m", "taichigran", "scene", name, "--out", str(out),
                                       "--quiet"], capture_output=True, text=True, env=env)
                wall = time.perf_counter() - t0
                if proc.returncode != 0:
                    raise UserError(f"bench: scene {name} failed: {proc.stderr.strip()[-300:]}")
                phases = json.loads((out / "summary.json").read_text())["wall_time"]
                rows.append({"scene": name, "cache": cache, "process_wall": wall, "phases": phases})
                progress(f"{name} ({cache} kernel cache): {wall:.2f} s")
    return rows


# ---------------------------------------------------------------------------------------------


def run(*, quick=False, arch="cpu", skip=(), progress=print) -> dict:
    sizes = (1_000, 10_000, 100_000) if quick else (1_000, 10_000, 100_000, 1_000_000)
    safeties = (0.1, 0.5, 0.9) if quick else (0.05, 0.1, 0.25, 0.5, 0.7, 0.8, 0.9, 0.95)
    result = {"units": "grain-steps per second; seconds; bytes", "arch": arch, "quick": quick,
              "machine": {"cpus": os.cpu_count(), "python": platform.python_version()}}
    if "throughput" not in skip:
        result["bandwidth_bytes_per_s"] = bandwidth()
        result["throughput"] = run_throughput(sizes, arch, progress)
        bw = max(result["bandwidth_bytes_per_s"].values())     # the best copy measured
        for r in result["throughput"]:
            r["bandwidth_bound"] = bw / r["bytes_per_grain_step"]
            r["fraction_of_bound"] = r["taichi_all_threads"] / r["bandwidth_bound"]
    if "accuracy" not in skip:
        result["accuracy"] = run_accuracy(safeties, arch, progress,
                                          sizes=ACCURACY_GRAINS[:1] if quick else ACCURACY_GRAINS)
    if "scenes" not in skip:
        result["scenes"] = run_scenes(progress)
    if "scale" not in skip:                # set-up, packing and peak memory against grains (pipeline.scale)
        result["scale"] = run_scale(lattice=sizes, random=RANDOM_GRAINS[:2] if quick else RANDOM_GRAINS,
                                    arch=arch, progress=progress)
    return result


def table(result: dict) -> str:
    lines = []
    if "throughput" in result:
        lines.append(f"{'grains':>9} {'prec':>4} {'1 thread':>10} {'all':>10} {'scene':>10} {'NumPy':>10} "
                     f"{'x NumPy':>8} {'B/step':>7} {'of bound':>8}")
        for r in result["throughput"]:
            lines.append(f"{r['grains']:>9} {r['precision']:>4} {r['taichi_1_thread']:>10.3g} "
                         f"{r['taichi_all_threads']:>10.3g} {r.get('taichi_scene_path', math.nan):>10.3g} "
                         f"{r['numpy']:>10.3g} {r['speedup_vs_numpy']:>8.1f} "
                         f"{r['bytes_per_grain_step']:>7} {r['fraction_of_bound']:>8.0%}")
    if "accuracy" in result:
        lines.append(f"\n{'grains':>7} {'prec':>4} {'time disp.':>10} {'dt_safety':>9} {'steps':>6} "
                     f"{'trace err':>10} {'env err':>9} {'vp err':>8} {'ms/us':>7}")
        for r in result["accuracy"]:
            lines.append(f"{r['grains']:>7} {r['precision']:>4} {r['time_dispersion']:>10} {r['dt_safety']:>9.2f} "
                         f"{r['steps_stepped']:>6} {r['trace_error']:>10.2e} {r['envelope_error']:>9.2e} "
                         f"{r['vp_error_vs_dispersion'] or math.nan:>8.1%} {r['wall_per_simulated_us'] * 1e3:>7.3f}")
    if "scenes" in result:
        lines.append("")
        for r in result["scenes"]:
            ph = ", ".join(f"{k} {v:.2f}" for k, v in r["phases"].items())
            lines.append(f"{r['scene']:>15} {r['cache']:>5}: {r['process_wall']:.2f} s ({ph})")
    if "scale" in result:
        lines += ["", scale_table(result["scale"])]
    return "\n".join(lines)


OUT = Path("runs/bench")     # the default output folder; `--out media` refreshes the committed figures


def output_paths(out=OUT, json_path=None, chart_path=None) -> tuple[Path, Path]:
    """bench.json and the chart (by default in `out`), checked before any work: one-line UserErrors."""
    out = check_folder(out, "--out")
    return (check_file(json_path or out / "bench.json", "--json", "bench.json"),
            check_image(chart_path or out / "speed_accuracy.png", "--chart"))


def _previous(json_path: Path, arch: str, quick: bool, skip) -> dict:
    """The last bench.json, for the parts skipped, when it was measured as this bench is (arch, --quick)."""
    if not skip or not json_path.exists():
        return {}
    try:
        previous = json.loads(json_path.read_text())
        why = None if (previous.get("arch"), previous.get("quick")) == (arch, quick) else \
            f"measured with arch {previous.get('arch')}, quick {previous.get('quick')}"
    except (OSError, ValueError, AttributeError) as err:
        why = f"unreadable ({type(err).__name__})"
    if why:
        print(f"bench: {', '.join(skip)} from {json_path} not kept: {why}", file=sys.stderr)
        return {}
    return previous


def bench_to_files(*, quick=False, arch="cpu", skip=(), out=OUT, json_path=None,
                   chart_path=None) -> tuple[str, list]:
    """Run the benchmarks, write their JSON and chart (default OUT/bench.json and OUT/speed_accuracy.png,
    checked before anything runs); return the printed tables and the paths written. Parts skipped keep
    their figures from the last JSON when it was measured on the same arch with the same --quick."""
    json_path, chart_path = output_paths(out, json_path, chart_path)
    previous = _previous(json_path, arch, quick, skip)
    result = run(quick=quick, arch=arch, skip=skip,
                 progress=lambda msg: print(msg, file=sys.stderr, flush=True))
    for part in skip:                          # keep the parts not re-run from the last bench
        if part in previous:
            result[part] = previous[part]
    if "throughput" in skip and "bandwidth_bytes_per_s" in previous:
        result["bandwidth_bytes_per_s"] = previous["bandwidth_bytes_per_s"]
    save_json(json_path, result)
    if "throughput" in result or "accuracy" in result:
        bench_chart(result, chart_path)
    charted = "throughput" in result or "accuracy" in result
    return table(result), [json_path, chart_path] if charted else [json_path]
