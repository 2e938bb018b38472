"""Command line: ``python -m taichigran VERB ...``. Argparse only.

Each verb is one small function that parses nothing further and calls the library, so the CLI and the
Python API are the same functions. User mistakes raise ``UserError`` and are printed as one line with
exit status 2, never as a traceback; a run that blows up exits with status 3.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from taichigran.analysis import fit_run as fit_run_mod
from taichigran.backend import default_threads
from taichigran.config import scene as scene_mod
from taichigran.config.fit import MODELS
from taichigran.config.validate import parse_overrides
from taichigran.errors import SimulationError, UserError
from taichigran.io.paths import check_run_folder
from taichigran.io.runfolder import load_fit, record_pictures
from taichigran.physics.absorber import DEFAULT_POWER
from taichigran.pipeline import absorption, api, bench, hertz_speeds, hertz_waves, inspect_packing, summary, sweep
from taichigran.viz import figures, fit_plot, movie, viewer

FIELDS = ("vmag", "vx", "vy", "umag", "ux", "uy")


def _set_option(p):
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="override any scene key, the value in TOML syntax (repeatable)")


def _floats(option: str):
    """argparse type: numbers separated by commas."""
    def parse(text):
        try:
            vals = [float(x) for x in text.replace(",", " ").split()]
        except ValueError:
            raise UserError(f"{option} {text!r}: expected numbers separated by commas, e.g. "
                            f"{'100e3,400e3' if option == '--frequencies' else '0,30,60'}") from None
        if not vals or not all(math.isfinite(v) for v in vals):
            raise UserError(f"{option} {text!r}: give finite numbers separated by commas")
        return vals
    return parse


# -- scene --------------------------------------------------------------------------------------------

def add_scene(sub):
    p = sub.add_parser("scene", help="run a scene file and write its run folder",
                       description="Run a scene (a bundled name such as rigid.toml, or a path) and "
                       "write traces.npz, energy.npz, frames.npz and summary.json into its run folder.")
    p.add_argument("scene", help="scene file: a bundled name (rigid.toml, absorbing.toml) or a path")
    p.add_argument("--out", type=Path, help="run folder (default runs/<scene name>)")
    p.add_argument("--arch", choices=scene_mod.ARCHS, help="override [run] arch")
    p.add_argument("--precision", choices=scene_mod.PRECISIONS, help="override [run] precision")
    p.add_argument("--duration", type=float, help="override [run] duration (s)")
    _set_option(p)
    p.add_argument("--no-render", action="store_true", help="skip pictures and movies, and the frames "
                   "they are drawn from unless the scene sets [output] frame_interval")
    p.add_argument("--no-fit", action="store_true", help="skip the [fit] even if the scene has one")
    p.add_argument("--show", action="store_true", help="live window where a display exists")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--resume", action="store_true", help="go on from the checkpoint of a run of this scene "
                   "into this run folder that stopped (docs/checkpoints.md)")
    p.set_defaults(func=scene_verb)


def scene_verb(args) -> int:
    overrides = parse_overrides(args.set)
    for key, value in (("run.arch", args.arch), ("run.precision", args.precision),
                       ("run.duration", args.duration)):
        if value is not None:
            overrides[key] = value
    note_defaults(scene_mod.load(args.scene, overrides))
    run = api.run(args.scene, args.out, render=not args.no_render, fit=not args.no_fit,
                  progress=not args.quiet, show=args.show, frames=not args.no_render, resume=args.resume,
                  **overrides)
    print(summary.format_summary(run.summary, run.folder))
    if "fit" in run.summary["wall_time"]:
        print(fit_plot.format_table(load_fit(run.folder)))
    return 0


def note_defaults(scene) -> None:
    """Say on stderr what the scene file left to the defaults that decides the run (scene.defaulted)."""
    for note in scene.notes:
        print(f"taichigran: note: {note}", file=sys.stderr)


# -- fit, rte ---------------------------------------------------------------------------------------

def add_fit(sub):
    p = sub.add_parser(
        "fit", help="fit the scattering mean free path of a finished run (radiative transfer, Eq. 2)",
        description="Invert the receiver energy envelopes of RUN_DIR for the scattering mean free path "
        "with the 2D radiative transfer equation; writes RUN_DIR/fit.json and RUN_DIR/fit.png. Options "
        "left out come from the scene's [fit] table, else the defaults.")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run folder with traces.npz and summary.json")
    p.add_argument("--model", choices=MODELS, default=None,
                   help="free space, box (method of images), both, or auto (box too for walls that reflect): "
                   "Eq. 2; elastic: the P-SV radiative transfer with mode conversion (docs/inversion.md)")
    p.add_argument("--velocity", default=None, metavar="CHOICE|M/S",
                   help="transport velocity: auto (the coherent field's P group velocity for a disordered "
                   "packing, else the lattice group velocity at the source frequency), coherent, eq10, "
                   "measured, group, fit, or a speed in m/s")
    p.add_argument("--window", nargs=2, type=float, default=None, metavar=("T0", "T1"),
                   help="fit window in s (default: after the direct pulse to the end of the record)")
    p.add_argument("--smoothing", type=float, default=None, metavar="PERIODS",
                   help="moving-average length in source periods (default 3)")
    p.add_argument("--fit-absorption", action="store_true", help="fit intrinsic absorption b (1/s) too")
    p.set_defaults(func=fit_verb)


def fit_verb(args) -> int:
    result = fit_run_mod.fit_run(args.run_dir, model=args.model, velocity=args.velocity, progress=True,
                                 window=args.window, smoothing=args.smoothing,
                                 fit_absorption=True if args.fit_absorption else None, plot=fit_plot.plot_fit)
    print(fit_plot.format_table(result))
    print(f"wrote {Path(args.run_dir) / 'fit.json'} and fit.png ({result['wall_time']:.2f} s)")
    return 0


def add_rte(sub):
    p = sub.add_parser("rte", help="draw paper Fig. 1 (dimensionless 2D radiative transfer solution)",
                       description="Draw the dimensionless solution of Eq. 3 against tau and gamma.")
    p.add_argument("path", nargs="?", default="rte.png", help="output image (default rte.png)")
    p.set_defaults(func=rte_verb)


def rte_verb(args) -> int:
    print(f"wrote {figures.rte_figure1(args.path)}")
    return 0


# -- render, compare ------------------------------------------------------------------------------

def add_render(sub):
    p = sub.add_parser(
        "render", help="snapshots and a movie of a run's frames (off-screen)",
        description="Draw the frames saved in RUN_DIR/frames.npz: PNG snapshots with a colour bar "
        "and a movie, written into RUN_DIR. Times in s.")
    p.add_argument("run_dir", metavar="RUN_DIR")
    p.add_argument("--field", choices=FIELDS, default="vmag",
                   help="vmag |v|, vx, vy (m/s); umag |u|, ux, uy (m); default vmag")
    p.add_argument("--format", choices=(*movie.FORMATS, "html"), default="gif",
                   help="movie format (png: animated PNG; mp4 needs imageio-ffmpeg; html: viewer.html, "
                   "the self-contained viewer page, docs/viewer.md); default gif")
    p.add_argument("--budget", type=float, default=viewer.DEFAULT_BUDGET / 1e6,
                   help="html: largest page in MB (default 4); every k-th frame and fewer fields above it")
    p.add_argument("--fps", type=float, default=20, help="movie frames per second (default 20)")
    p.add_argument("--size", type=int, default=None,
                   help="longer side of the wavefield image in px (default 800: frames about 1000 px wide "
                   "with their axes and colour bar; html: 512)")
    p.add_argument("--times", type=_floats("--times"), help="snapshot times in s, comma-separated "
                   "(default: 1/10, 1/4, 1/2 and the end of the record)")
    p.add_argument("--every", type=int, default=1, help="movie of every N-th frame (default 1)")
    p.add_argument("--scale", choices=("log", "linear", "symmetric"),
                   help="colour scale (default: linear from 0 for magnitudes, where the wavefront stands "
                   "out; log shows the faint coda; symmetric for components)")
    p.add_argument("--vmax", type=float, help="top of the colour scale (default: 99.5th percentile)")
    p.add_argument("--cmap", help="matplotlib colour map (default inferno / RdBu_r)")
    p.add_argument("--vtk", action="store_true",
                   help="also write a ParaView .vtu series with a .pvd index (needs meshio)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.set_defaults(func=render_verb)


def render_verb(args) -> int:
    check_run_folder(args.run_dir, "render")
    size = {} if args.size is None else {"size": args.size}      # each writer's own default
    if args.format == "html":
        page = viewer.write_viewer(args.run_dir, fps=args.fps, budget=int(args.budget * 1e6),
                                   progress=not args.quiet, **size)
        record_pictures(args.run_dir, {page: {"page": "viewer"}})
        print(page)
        return 0
    paths = movie.render_run(args.run_dir, field=args.field, fmt=args.format, fps=args.fps,
                             vtk=args.vtk, **size, progress=not args.quiet, scale=args.scale,
                             vmax=args.vmax, cmap=args.cmap, snapshot_times=args.times,
                             every=args.every)
    for p in paths:
        if p.suffix != ".vtu":
            print(p)
    return 0


def add_compare(sub):
    c = sub.add_parser(
        "compare", help="paper Fig. 4: two runs side by side and Receiver 1 overlaid",
        description="Fig. 4(a)/(b): the wavefields of RUN_A and RUN_B at the same time (axes in mm, "
        "source, receivers, boundary grains in red); Fig. 4(c): Receiver 1 velocity (x) of both runs "
        "with the reflected arrival marked.")
    c.add_argument("run_a", metavar="RUN_A")
    c.add_argument("run_b", metavar="RUN_B")
    c.add_argument("--out", help="output folder (default: RUN_A/../compare_<A>_<B>)")
    c.add_argument("--time", type=float, help="snapshot time in s, within both runs' frames (default: the "
                   "reflected arrival at Receiver 1, as marked in Fig. 4(c))")
    c.set_defaults(func=compare_verb)


def compare_verb(args) -> int:
    for p in figures.compare_runs(args.run_a, args.run_b, args.out, time=args.time):
        print(p)
    return 0


# -- packing, sweep ---------------------------------------------------------------------------------

def add_packing(sub):
    p = sub.add_parser("packing", help="build a scene's packing, draw it and print its statistics",
                       description="Build (or load from the cache) the packing a scene asks for, print "
                       "its porosity, coordination, rattlers and size distribution, and draw it with "
                       "its contacts coloured by the rest contact force Kn x overlap. No waves are run.")
    p.add_argument("scene", help="scene file: a bundled name or a path")
    p.add_argument("--out", type=Path, help="PNG to write (default runs/<scene name>/packing.png)")
    _set_option(p)
    p.add_argument("--no-cache", action="store_true", help="generate anew, ignoring the packing cache")
    p.set_defaults(func=packing_verb)


def packing_verb(args) -> int:
    scene = scene_mod.load(args.scene, parse_overrides(args.set))
    note_defaults(scene)
    text, out = inspect_packing.inspect_packing(scene, args.out, cache=not args.no_cache)
    print(text)
    print(f"  wrote {out}")
    return 0


def add_sweep(sub):
    p = sub.add_parser("sweep", help="run a parameter grid over scene keys and tabulate the fits",
                       description="Run every point of a sweep file's [grid] (a run folder each), fit "
                       "the mean free path, and collect table.csv, table.json and sweep.png. "
                       "Finished points are skipped, so an interrupted sweep resumes where it stopped.")
    p.add_argument("sweep", type=Path, help="sweep file (TOML: scene, [grid], optional [set], out, fit)")
    p.add_argument("--workers", type=int, help="local worker processes (default: one per core; "
                                               "0: run in this process)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask distributed cluster (e.g. tcp://host:8786); needs "
                        "the 'cluster' extra and a file system shared with the workers")
    p.add_argument("--out", type=Path, help="override the sweep file's out folder")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=sweep_verb)


def sweep_verb(args) -> int:
    result, text = sweep.sweep_file(args.sweep, out=args.out, workers=args.workers,
                                    scheduler=args.scheduler, progress=not args.quiet)
    print(text)
    for label, err in result["failed"]:
        print(f"taichigran: sweep point {label} failed: {err}", file=sys.stderr)
    return 1 if result["failed"] else 0


# -- absorption, bench ------------------------------------------------------------------------------

def add_absorption(sub):
    p = sub.add_parser("absorption", help="measure the absorbing boundaries against angle and frequency",
                       description="Send plane-wave packets (P and S, Table 1 grains) at a set angle and "
                       "centre frequency into each boundary and measure the energy absorbed and the "
                       "amplitude reflection coefficient; writes a JSON and CSV table and "
                       "absorption.png (into runs/absorption/ unless --out), and reproduces the paper's "
                       "Receiver 1 measurement (Fig. 3).")
    p.add_argument("--boundary", action="append", choices=("dashpot", "eq11", "layer"),
                   help="boundary kind to measure (repeatable; default all three; a rigid face is always "
                   "run as the control)")
    p.add_argument("--frequencies", type=_floats("--frequencies"), help="centre frequencies in Hz, "
                   "comma-separated (default 100e3,200e3,...,600e3)")
    p.add_argument("--angles", type=_floats("--angles"), help="incidence angles in degrees from the "
                   "normal, comma-separated (default 0,10,...,70; 80 costs as much again: packets that "
                   "slow along the normal need long strips)")
    p.add_argument("--waves", choices=("P", "S", "both"), default="both", help="incident wave (default both)")
    p.add_argument("--faces", choices=("x", "y", "both"), default="both",
                   help="face normal: x (along a bond) or y (perpendicular to the bonds); default both")
    p.add_argument("--layer-grains", type=int, help="layer thickness in grains (default: the scene "
                   "default for a 400 kHz source)")
    p.add_argument("--layer-damping", type=float, help="gamma_max / sqrt(Kn/m) (default: the scene "
                   "default for a 400 kHz source)")
    p.add_argument("--layer-power", type=float, default=DEFAULT_POWER,
                   help=f"ramp exponent p (default {DEFAULT_POWER:g})")
    p.add_argument("--dt-safety", type=float, help=f"time step of the plane-wave runs as a fraction of "
                   f"the critical step (default {absorption.MEASURE_DT_SAFETY:g}; the scenes use 0.1, "
                   "which changes the results by under 0.4 percentage points)")
    p.add_argument("--quick", action="store_true", help="100, 400, 600 kHz at 0, 30, 60 deg, P only, and a "
                   "shorter Receiver 1 run: under a minute (the default: about 2 min)")
    p.add_argument("--no-receiver1", action="store_true", help="skip the Fig. 3 Receiver 1 runs (Taichi)")
    p.add_argument("--packing", metavar="SCENE", help="instead: Receiver 1 in the packing of SCENE (any kind, "
                   "e.g. porous.toml) at --frequencies (default 200e3,400e3) against its own undamped "
                   "continuation, for the dashpots and layers of 20, 30 and the default grains (or --layer-grains)")
    p.add_argument("--duration", type=float, default=60e-6, help="with --packing: the run (s, default 60e-6)")
    p.add_argument("--out", type=Path, default=absorption.OUT, help=f"output folder (default {absorption.OUT}; "
                   "--out media refreshes the committed figures)")
    p.add_argument("--json", type=Path, help="table as JSON (default OUT/absorption.json)")
    p.add_argument("--csv", type=Path, help="table as CSV (default OUT/absorption.csv)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--replot", type=Path, metavar="JSON", help="redraw OUT/absorption.png and the CSV "
                   "from a table written before (no runs)")
    p.set_defaults(func=absorption_verb)


def absorption_verb(args) -> int:
    if args.replot is not None:
        text, paths = absorption.replot(args.replot, args.out, args.csv)
    elif args.packing is not None:
        text, paths = absorption.measure_packing(args.packing, frequencies=args.frequencies,
                                                 duration=args.duration, layer_grains=args.layer_grains,
                                                 out=args.out, json_path=args.json, progress=not args.quiet)
    else:
        text, paths = absorption.measure_boundaries(
            boundaries=args.boundary, frequencies=args.frequencies, angles=args.angles,
            waves=args.waves, faces=args.faces, layer_grains=args.layer_grains,
            layer_damping=args.layer_damping, layer_power=args.layer_power, dt_safety=args.dt_safety,
            quick=args.quick, receiver_1=not args.no_receiver1, out=args.out, json_path=args.json,
            csv_path=args.csv, progress=not args.quiet)
    print(text)
    for p in paths:
        print(p)
    return 0


def add_bench(sub):
    p = sub.add_parser("bench", help="benchmarks: throughput, speed against accuracy, scene run times",
                       description=bench.__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="smaller sizes and fewer settings (about 1.5 min on 2 cores)")
    p.add_argument("--arch", choices=scene_mod.ARCHS, default="cpu")
    p.add_argument("--out", type=Path, default=bench.OUT, help=f"output folder (default {bench.OUT}; "
                   "--out media refreshes the committed figures)")
    p.add_argument("--json", type=Path, help="figures as JSON (default OUT/bench.json)")
    p.add_argument("--chart", type=Path, help="speed against accuracy chart (default OUT/speed_accuracy.png)")
    p.add_argument("--skip", nargs="*", default=[], choices=["throughput", "accuracy", "scenes", "scale"])
    p.add_argument("--frontier", metavar="SCENE", help="instead: trace and envelope error of SCENE against "
                   "the time-continuous answer, plain and with [run] time_dispersion = \"correct\", per "
                   "dt_safety (a Markdown table; docs/time_dispersion.md)")
    p.add_argument("--set", action="append", default=[], metavar="TABLE.KEY=VALUE",
                   help="with --frontier: override a scene key (repeatable)")
    p.set_defaults(func=bench_verb)


def bench_verb(args) -> int:
    if args.frontier:
        rows = bench.frontier(args.frontier, parse_overrides(args.set),
                              progress=lambda msg: print(msg, file=sys.stderr, flush=True))
        print(bench.frontier_table(rows))
        return 0
    text, paths = bench.bench_to_files(quick=args.quick, arch=args.arch, skip=args.skip, out=args.out,
                                       json_path=args.json, chart_path=args.chart)
    print(text)
    print("wrote " + " and ".join(map(str, paths)))
    return 0


def add_hertz(sub):
    p = sub.add_parser("hertz", help="P and S speeds of Hertz-Mindlin grains against confining pressure",
                       description=hertz_speeds.__doc__.split("\n\n")[1].replace("\n", " "))
    p.add_argument("--preset", choices=("glass", "lunar"), default="glass", help="the grains (default glass)")
    p.add_argument("--pressures", type=_floats("--pressures"), help="confining pressures in Pa, "
                   "comma-separated (default 1e5,3e5,1e6,3e6,1e7)")
    p.add_argument("--out", type=Path, default=hertz_speeds.OUT, help=f"output folder (default "
                   f"{hertz_speeds.OUT}; --out media refreshes the committed figure)")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--waves", action="store_true", help="instead: a compressed random glass packing's P speed "
                   "in the time loop against its static modulus (default pressures 1e5,1e6,1e7)")
    p.set_defaults(func=hertz_verb)


def hertz_verb(args) -> int:
    if args.waves:
        if args.preset != "glass":
            raise UserError("--waves: measures glass beads only (leave out --preset)")
        pressures = hertz_waves.PRESSURES if args.pressures is None else hertz_speeds.check_pressures(args.pressures)
        text, paths = hertz_waves.measure(pressures, out=args.out, progress=not args.quiet)
    else:
        text, paths = hertz_speeds.measure(args.preset, hertz_speeds.check_pressures(args.pressures),
                                           out=args.out, progress=not args.quiet)
    print(text)
    for p in paths:
        print(p)
    return 0


# -- the parser -------------------------------------------------------------------------------------

VERBS = (add_scene, add_bench, add_render, add_compare, add_rte, add_fit, add_packing, add_sweep,
         add_absorption, add_hertz)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m taichigran",
        description="Elastic waves in granular media: a Taichi DEM simulator and its post-processing. "
        "All quantities are SI (m, s, kg, N).")
    sub = parser.add_subparsers(dest="verb", metavar="VERB")
    sub.required = True
    for add in VERBS:
        add(sub)
    return parser


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
        default_threads()                      # $TAICHIGRAN_THREADS checked before any work
        return int(args.func(args) or 0)
    except UserError as err:
        print(f"taichigran: error: {err}", file=sys.stderr)
        return 2
    except SimulationError as err:
        print(f"taichigran: simulation stopped: {err}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("taichigran: interrupted; files already written are complete", file=sys.stderr)
        return 130
    except BrokenPipeError:                    # stdout closed early (| head): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141                             # as a shell reports it: 128 + SIGPIPE


if __name__ == "__main__":
    sys.exit(main())
