"""`python -m taichigran scene SCENE`: run a scene end to end and write its run folder.

The method, in the order of the paper's Section 3, one function a step:
  build_model        the packing of each realisation and its contact network (simulation.model)
  time_step          dt = dt_safety x 2 / omega_max, omega_max the model's own highest frequency
  check_source       the source frequency below omega_max / 2 pi; check_fit_geometry: receivers to fit
  propagate          the Ricker source through the time loop (simulation.solver), recording the
                     receivers, the energy budget and the wavefield frames
  summarise          Eq. 10 speeds and the lattice's phase and group velocities at the source
                     frequency, P and S speeds from first arrivals, the energy budget (source work =
                     kinetic + potential + absorbed, to round-off): pipeline.summary
  write_run_folder   traces.npz, energy.npz, frames.npz (io.runfolder) and summary.json
  measure_run        P and S phase and group velocity and l_ext of the coherent field, the realisation
                     average (analysis.ensemble, analysis.coherent), into summary.json "coherent"
then, when asked, the RTE fit (analysis.fit_run) and the pictures (viz.movie). SI units throughout.
"""
from __future__ import annotations

import dataclasses
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichigran.analysis.ensemble import measure_run
from taichigran.analysis.fit_run import fit_run
from taichigran.backend import resolve_arch
from taichigran.errors import SimulationError, UserError
from taichigran.geometry.build import build_packing
from taichigran.io.atomic import save_json
from taichigran.io.frames import FrameWriter
from taichigran.io.runfolder import check_new_run_folder, load_traces, record_pictures, write_arrays
from taichigran.physics.time_dispersion import TimeDispersion
from taichigran.pipeline.checkpoints import Checkpoints
from taichigran.pipeline.summary import summarise
from taichigran.progress import Progress
from taichigran.simulation import footprint, spectrum
from taichigran.simulation import model as model_mod
from taichigran.simulation.solver import Solver
from taichigran.simulation.strips import ONE_THREAD_BELOW
from taichigran.viz.fit_plot import plot_fit
from taichigran.viz.live import LiveView
from taichigran.viz.movie import render_run
from taichigran.viz.viewer import write_scene_viewer


@dataclass
class Simulation:
    """A finished run in memory: what `run_scene` writes."""
    scene: object
    packing: object
    model: object
    result: object
    summary: dict


# ----------------------------------------------------------------------------------------------
# The method: model, time step, propagation


def run_scene(scene, out: Path, *, render: bool = True, fit: bool = True, progress: bool = True,
              show: bool = False, threads: int | None = None, frames: bool = True, resume: bool = False) -> dict:
    """Run `scene` and write its run folder `out`, then fit and draw it there; return the summary (also
    in summary.json). The run is written beside `out` and swapped in whole (io.runfolder.Staging): an
    old run there is replaced, none of its files stays; an interrupted run leaves the old one as it was;
    the frames stream into it as the run goes (io.frames). The fit and the pictures follow in the new
    folder (an interrupt there leaves the run without them). `frames` False: frames only where the scene
    sets [output] frame_interval (its default is for the movie: `scene --no-render` saves none).
    Checkpoints every [run] checkpoint_interval s; `resume`: go on from the last one of a run of `out`
    that stopped (pipeline.checkpoints)."""
    out = check_new_run_folder(out)        # before any work: the results must be able to land
    if not (frames or scene.frames_asked):
        scene = dataclasses.replace(scene, output=dataclasses.replace(scene.output, frame_interval=0.0))
    size = footprint.estimate(scene)       # before anything large is built: refused if it cannot fit
    footprint.check(scene, size, out)
    Progress(scene.name, progress).say(footprint.header(scene, size))
    ckpt = Checkpoints.open(scene, out, resume=resume, say=Progress(scene.name, progress).say)
    staging = ckpt.staging
    try:
        sim = simulate(scene, progress=progress, threads=threads, show=show, frames_to=staging.dir,
                       checkpoints=ckpt)
        ckpt.close(sim.summary)
        say = Progress(scene.name, progress and scene.run.realisations >= SAY_FROM).say
        write_run(staging.dir, scene, sim, say=say)
    except BaseException as err:
        ckpt.abandon(err)
        raise
    staging.commit()
    derive(out, scene, sim.summary, fit=fit, render=render, progress=progress)
    return sim.summary


SAY_FROM = 8     # realisations from which writing and the coherent field take long enough to announce


def write_run(folder: Path, scene, sim: Simulation, say=lambda text: None) -> None:
    """The run's own files: the arrays (write_run_folder), the coherent field measured from the traces
    (analysis.ensemble) and summary.json; `say(text)` before each of the two."""
    summary, wall = sim.summary, sim.summary["wall_time"]
    say("writing the run folder")
    t0 = time.perf_counter()
    write_run_folder(folder, scene, sim.packing, sim.model, sim.result)
    wall["write"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    if scene.receivers:
        say(f"the coherent field of {scene.run.realisations} realisation(s) (analysis.ensemble)")
    summary["coherent"] = (measure_run(load_traces(folder), summary["scene"], summary["theory"], summary["box"])
                           if scene.receivers else None)          # no receivers, no traces to measure
    wall["coherent"] = time.perf_counter() - t0
    save_json(folder / "summary.json", summary)


def derive(out: Path, scene, summary: dict, *, fit: bool, render: bool, progress: bool) -> None:
    """What is made from the run's files: the [fit] (fit.json, fit.png) and the pictures (snapshots,
    movie, viewer.html); a run without frames (frame_interval = 0) has no pictures, and says so."""
    wall = summary["wall_time"]
    if fit and scene.fit is not None:
        t0 = time.perf_counter()
        fit_run(out, config=scene.fit, plot=plot_fit, progress=progress)
        wall["fit"] = time.perf_counter() - t0
    if render and not (out / "frames.npz").is_file():
        if progress:
            print(f"render: {scene.name} saved no frames ([output] frame_interval = 0): no pictures",
                  file=sys.stderr)
    elif render:
        t0 = time.perf_counter()
        render_run(out, progress=progress)
        page = write_scene_viewer(out, progress=progress)   # viewer.html (docs/viewer.md)
        if page is not None:
            record_pictures(out, {page: {"page": "viewer"}})
        wall["render"] = time.perf_counter() - t0
    save_json(out / "summary.json", summary)


def simulate(scene, *, progress: bool = False, threads: int | None = None, show: bool = False,
             frames_to: Path | None = None, checkpoints=None) -> Simulation:
    """Build and run `scene`; `show`: a live window where a display exists. The frames are kept in
    memory (result.frames), or with `frames_to` written there as frames.npz as the run goes.
    `checkpoints` (pipeline.checkpoints.Checkpoints): taken as it goes, or gone on from."""
    packing, model, dt, dt_crit, steps, t_model = prepare(scene, progress=progress)
    arch, threads = _arch_and_threads(scene, model, threads)
    t0 = time.perf_counter()
    solver = Solver(model, scene.source, dt=dt, steps=steps, precision=scene.run.precision,
                    arch=arch, steps_per_launch=scene.run.steps_per_launch, threads=threads,
                    dt_critical=dt_crit, from_rest=True,
                    correction=TimeDispersion.of(dt, 2 / dt_crit, scene.source)
                    if scene.run.time_dispersion == "correct" else None)
    result = propagate(solver, scene, model, dt, steps, progress=progress, show=show, frames_to=frames_to,
                       checkpoints=checkpoints)
    if solver.correction is not None and result.opened_contact_steps:
        print('taichigran: warning: contacts opened in a run with [run] time_dispersion = "correct": its traces '
              'are not exact (docs/time_dispersion.md); use "none" with the contact law', file=sys.stderr)
    refuse_unstable(scene, dt, dt_crit)
    summary = summarise(scene, packing, model, solver, result, dt, dt_crit, steps)
    summary["wall_time"] = {"model": t_model, **result.wall,
                            "simulation_total": time.perf_counter() - t0}
    return Simulation(scene, packing, model, result, summary)


def prepare(scene, *, progress: bool = False):
    """Packing, model, time step and step count, checked: (packing, model, dt, dt_crit, steps, seconds);
    `progress`: the packing's relaxation says how it goes."""
    t0 = time.perf_counter()
    model = build_model(scene, progress=progress)
    omega = spectrum.omega_max(model, resolve_arch(scene.run.arch))   # rad/s, the model's highest
    dt, dt_crit, steps = time_step(scene, omega)
    check_source(scene, omega, dt, dt_crit)
    check_fit_geometry(scene, model)
    return model.packing, model, dt, dt_crit, steps, time.perf_counter() - t0


def build_model(scene, *, progress: bool = False):
    """The packing of each realisation (seed, seed + 1, ...) and its contact network, merged side by
    side into one model."""
    models = []
    for r in range(scene.run.realisations):
        p = dataclasses.replace(scene.packing, seed=scene.packing.seed + r)
        packing = build_packing(p, scene.material.diameter, progress=progress, where=scene.path)
        models.append(model_mod.build_model(scene, packing))
    return model_mod.merge(models)


def time_step(scene, omega: float) -> tuple[float, float, int]:
    """dt = dt_safety x the model's critical step 2 / omega_max (or [run] time_step), the critical step
    (s), and the number of steps covering the duration."""
    dt_crit = 2 / omega
    dt = scene.run.time_step or scene.run.dt_safety * dt_crit
    if scene.run.duration < dt:
        raise UserError(f"{scene.path}: [run] duration: {scene.run.duration:g} s is shorter than one "
                        f"time step ({dt:.3g} s = dt_safety x critical step {dt_crit:.3g} s)")
    return dt, dt_crit, int(math.ceil(scene.run.duration / dt))


def check_source(scene, omega: float, dt: float, dt_crit: float) -> None:
    """The source frequency must lie below the highest the model carries, omega_max / 2 pi; a warning
    when a source period spans fewer than 10 steps."""
    f_max = omega / (2 * math.pi)
    if scene.source.frequency > f_max:
        raise UserError(f"{scene.path}: [source] frequency: {scene.source.frequency:g} Hz is above the "
                        f"highest frequency the packing carries ({f_max:.4g} Hz): nothing would propagate")
    if scene.run.time_dispersion == "none" and 1 / scene.source.frequency < 10 * dt <= 10 * dt_crit:
        print(f"taichigran: warning: a source period is only {1 / scene.source.frequency / dt:.1f} time "
              f"steps; lower [run] dt_safety or time_step for a resolved wavelet", file=sys.stderr)


def check_fit_geometry(scene, model) -> None:
    """What the [fit] will need, checked before anything runs: receivers, none on the source grain."""
    if scene.fit is None:
        return
    if len(model.receiver_ids) == 0:
        raise UserError(f"{scene.path}: [fit] needs at least one [[receivers]] entry")
    if np.any(model.receiver_ids[model.realisation[model.receiver_ids] == 0] == model.source_id):
        raise UserError(f"{scene.path}: [fit]: a receiver sits on the source grain (distance 0); "
                        f"move it at least one grain away")


def _arch_and_threads(scene, model, threads):
    """The arch this machine has (the CPU when the asked one is missing) and the CPU threads: one
    below ONE_THREAD_BELOW grains unless asked."""
    arch = resolve_arch(scene.run.arch)
    if arch != scene.run.arch:
        print(f"taichigran: arch {scene.run.arch} is not available here; running on the CPU",
              file=sys.stderr)
    if threads is None and arch == "cpu":
        threads = 1 if model.n < ONE_THREAD_BELOW else None
    return arch, threads


def energy_period(scene, steps: int) -> int:
    """Steps between the energy samples of a run of `steps` steps: [output] energy_samples a run."""
    return max(1, steps // scene.output.energy_samples)


def propagate(solver, scene, model, dt: float, steps: int, *, progress: bool, show: bool,
              frames_to: Path | None = None, checkpoints=None):
    """The time loop (solver.run), sampling the energy budget and the wavefield frames (in memory, or
    streamed into `frames_to`/frames.npz); `show`: a live window fed with the frames of realisation 0."""
    energy_every = energy_period(scene, steps)
    fi = scene.output.frame_interval
    frame_every = max(1, int(round(fi / dt))) if fi else 0
    view = None
    if show:                               # after the solver: it (re)initialises Taichi
        n0, packing = model.grains_per_realisation, model.packing
        view = LiveView.open(packing.box, packing.xy[:n0], packing.radius[:n0])
        frame_every = frame_every or max(1, steps // 100)
    on_frame = (lambda t, v, u: view.update(t, v[:n0], u[:n0])) if view else None
    writer = checkpoints.frame_writer if checkpoints is not None else FrameWriter
    sink = (writer(frames_to, steps // frame_every + 1, model.grains_per_realisation)
            if frames_to is not None and frame_every else None)
    report = Progress(scene.name, progress)
    try:
        result = solver.run(energy_every=energy_every, frame_every=frame_every, on_frame=on_frame, frame_sink=sink,
                            **(checkpoints.run_args(solver, sink, report) if checkpoints else {"progress": report}))
        if sink is not None:
            sink.close(**frame_statics(model))
        return result
    except BaseException:
        if sink is not None:
            sink.abort(keep=checkpoints is not None and checkpoints.keeps_frames())
        raise
    finally:
        if view is not None:
            view.close()


def refuse_unstable(scene, dt: float, dt_crit: float) -> None:
    """A step above the critical one is unstable even where the run has not blown up yet."""
    if dt > dt_crit:
        what = (f"[run] time_step {dt:.4g} s" if scene.run.time_step
                else f"[run] dt_safety {scene.run.dt_safety:g}")
        raise SimulationError(f"{what} is above the critical time step {dt_crit:.4g} s: the run is "
                              f"unstable even where it has not blown up yet; lower it below "
                              f"{'the critical step' if scene.run.time_step else '1'}")


# ----------------------------------------------------------------------------------------------
# The run folder and the printed summary


def write_run_folder(out: Path, scene, packing, model, result) -> None:
    """traces.npz (every receiver of every realisation), energy.npz (all realisations together),
    frames.npz (realisation 0), through io.runfolder."""
    per = [g for g, grp in enumerate(scene.receivers) for _ in grp.positions]
    asked = np.array([p for grp in scene.receivers for p in grp.positions]).reshape(-1, 2)
    reps = scene.run.realisations
    rec_real = model.realisation[model.receiver_ids]
    src_of = model.source_ids[rec_real]
    rec_xy = packing.xy[model.receiver_ids].reshape(-1, 2)
    local_xy = rec_xy - model.offsets[rec_real]            # each realisation in its own frame
    write_arrays(out, "traces.npz", t=result.t, velocity=result.traces,
                 receiver_xy=np.tile(asked, (reps, 1)), receiver_grain_xy=local_xy,
                 receiver_ids=model.receiver_ids, receiver_group=np.tile(np.array(per, np.int64), reps),
                 receiver_distance=np.linalg.norm(rec_xy - packing.xy[src_of], axis=1),
                 realisation=rec_real, source_xy=packing.xy[model.source_id], source_id=model.source_id,
                 frequency=scene.source.frequency, **({} if result.raw_traces is None else {
                     "velocity_raw": result.raw_traces, "t_raw": np.arange(result.raw_traces.shape[1]) * result.dt}))
    write_arrays(out, "energy.npz", **result.energy)
    if result.frames is not None:          # kept in memory (simulate without frames_to)
        n0 = model.grains_per_realisation
        write_arrays(out, "frames.npz", t=result.frames["t"], velocity=result.frames["velocity"][:, :n0],
                     displacement=result.frames["displacement"][:, :n0], **frame_statics(model))


def frame_statics(model) -> dict:
    """What frames.npz holds beside the frames: the grains of realisation 0 (xy, radius, boundary), the
    source grain, the receivers of realisation 0 and the box."""
    n0, packing = model.grains_per_realisation, model.packing
    return {"xy": packing.xy[:n0], "radius": packing.radius[:n0], "boundary": model.boundary[:n0],
            "source_id": model.source_id,
            "receiver_ids": model.receiver_ids[model.realisation[model.receiver_ids] == 0],
            "box": np.array(packing.box)}
