"""Grain-scale inversion of a finished run: energy envelopes of the receiver groups fitted with the 2D
radiative transfer equation (paper Section 3.3), free space and/or a box with specular walls.

The steps of `fit_run`: read the run folder (``traces.npz``, ``summary.json``; README, run folder),
resolve the options and the transport velocity, form the envelopes of each receiver group, fit each
group (`taichigran.analysis.inversion`), measure how much l moves with the window end, the velocity and
the smoothing (the sensitivity table), fit all groups jointly, and write ``fit.json`` (per group:
distance, velocity and where it came from, mean free path with its interval, absorption if fitted,
misfit, window, smoothing, warnings). ``fit.png`` (paper Fig. 5(c-d) / Fig. 7 style, with a
sensitivity panel) is drawn by the `plot` function the caller passes (`taichigran.viz.fit_plot`).

Which velocity (``velocity="auto"``): for a packing other than the perfect lattice, the coherent field's
P group velocity where it was measured (summary ``coherent``, `taichigran.analysis.ensemble`); else the
lattice group velocity of P waves at the source frequency (summary ``theory.vp_group_source_frequency``),
falling back to the measured speed and then Eq. 10. Each group's l also gets an interval that sees the
realisation-to-realisation scatter (``interval_realisations``) and the coherent l_ext beside it.
Eq. 2's v is the speed at which energy is carried. In the DEM lattice at 400 kHz (0.6 of the cut-off
frequency) energy travels at the group velocity, 20-25 % below Eq. 10's long-wave vP (docs/model.md,
"Dispersion at 400 kHz"). Far from the source the envelope constrains mainly the product v l, so
fitting with Eq. 10 puts l low by about the same 20-25 %. On synthetic Eq. 2 envelopes whose energy
travels at the group velocity, the default gets l back to 0.1 % and Eq. 10 does not
(tests/test_fit.py). The sensitivity table gives l for every available velocity, so nobody has to
trust this choice blindly.

Units: SI throughout (m, s, 1/s, m/s); energies in J (kinetic energy of the receiver grain).
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichigran.analysis import ensemble, inversion, transport
from taichigran.analysis import envelope as env
from taichigran.analysis.sensitivity import add_sensitivity, fit_one
from taichigran.config.fit import PULSE_PERIODS, FitConfig, choose_velocity, is_number, override, parse_fit_table
from taichigran.errors import UserError
from taichigran.io.atomic import save_json
from taichigran.io.paths import check_run_folder
from taichigran.io.runfolder import digest, json_safe, load_summary, load_traces
from taichigran.progress import Progress


@dataclass(frozen=True)
class FitFigure:
    """What fit.png shows; `taichigran.viz.fit_plot.plot_fit(path, figure)` draws it."""
    t: np.ndarray           # [nt] s
    frequency: float        # Hz, of the source
    smoothing: float        # source periods
    models: list            # the models fitted ("free", "box")
    primary: str            # the model reported
    groups: list            # per receiver group: (fit.json entry, envelope [nt] J, {model: (Fit | None, error)})


@dataclass(frozen=True)
class _Run:
    """A run folder prepared for the fit: what every group's fit needs (SI units)."""
    dir: Path
    scene: dict
    cfg: FitConfig
    t: np.ndarray               # [nt] s
    dt: float                   # s
    frequency: float            # Hz
    distance: np.ndarray        # [n] m, each receiver from its source
    receiver_xy: np.ndarray     # [n, 2] m, from the box corner
    source_xy: np.ndarray       # [2] m, from the box corner
    box: tuple | None           # (width, height) m, or None without a box
    receiver_ids: np.ndarray    # [n] grain index
    boundary: str | None        # the scene's boundary kind
    models: list
    primary: str
    velocity: float | tuple     # m/s, or (low, high) m/s to fit it
    velocity_label: str         # where the velocity came from ("group", "coherent phase", "user", ...)
    available: dict             # {velocity choice: m/s} from summary.json
    transport: transport.Transport | None = None    # [fit] model = "elastic": its table

    def spec(self, model):
        """What `fit_one` (analysis.sensitivity) fits for `model`: "free" or "box" (Eq. 2), or the
        tabulated Transport."""
        return self.transport if self.transport is not None and model == self.transport.model else model

    @property
    def choice(self) -> str:
        """The velocity's key in `available` ("coherent" for "coherent group" and "coherent phase")."""
        return self.velocity_label.split()[0]

    @property
    def smoothing_s(self) -> float:
        """The smoothing window in s."""
        return self.cfg.smoothing / self.frequency if self.cfg.smoothing > 0 else 0.0

    def default_window(self, dmax, v, smooth_s):
        """(t0, t1) s: after the direct pulse at the farthest receiver dmax (m) to the end."""
        vmin = v[0] if isinstance(v, tuple) else v
        return (dmax / vmin + PULSE_PERIODS * (1.0 / self.frequency) + 0.5 * smooth_s + self.dt,
                float(self.t[-1]))

    def geometry(self, idx):
        """The geometry of the receivers `idx` for `fit_one` (analysis.sensitivity)."""
        return {"distances": self.distance[idx], "receivers": self.receiver_xy[idx],
                "source": self.source_xy, "box": self.box}


def fit_run(run_dir, *, model=None, velocity=None, window=None, smoothing=None, fit_absorption=None,
            config=None, plot=None, name: str = "fit", progress: bool = False) -> dict:
    """Fit the mean free path of every receiver group of a run folder; writes fit.json.

    model: "auto" | "free" | "box" | "both" | "elastic" (config.fit); velocity: "auto" | "eq10" |
    "measured" | "group" | "fit" or m/s; window (t0, t1) s; smoothing in source periods;
    fit_absorption bool. Arguments left None come from `config` (a FitConfig, e.g. from the scene's
    [fit] table via parse_fit_table), else from the scene's own [fit] table stored in summary.json,
    else the FitConfig defaults.
    plot: None, or a function (path, FitFigure) that draws fit.png (`taichigran.viz.fit_plot.plot_fit`).
    name: the files' stem, fit.json and fit.png by default (a sweep keeps other models' fits beside it
    as fit_<model>.json). progress: a line per receiver group fitted, with an ETA.
    Returns the dictionary written to fit.json.
    """
    clock = time.perf_counter()
    run_dir = check_run_folder(run_dir, "fit")     # writable, before any work
    traces, summary = _load_run(run_dir)
    cfg = _resolve_config(run_dir, summary, config, model=model, velocity=velocity, window=window,
                          smoothing=smoothing, fit_absorption=fit_absorption)
    check_window(cfg.window, traces["t"], run_dir)
    frequency = _source_frequency(traces, summary, run_dir)
    energy, band, warnings = _envelopes(traces, summary, cfg, frequency, run_dir)
    ids, group_energy, members = env.group_average(energy, traces["receiver_group"])
    run, more = _prepare(run_dir, traces, summary, cfg, frequency)
    warnings += more
    report = Progress(f"{name} ({run.primary})", progress, unit="receiver group")
    fitted = []
    for k, (gid, e_g, idx) in enumerate(zip(ids, group_energy, members)):
        entry, fits = _fit_group(run, int(gid), e_g, idx)
        # an interval that sees the realisations (analysis.ensemble)
        entry.update(ensemble.group_interval(entry, idx, traces.get("realisation"), _refit(run, energy, entry)))
        fitted.append((entry, fits))
        report(k + 1, len(ids), entry["name"])
    groups = [entry for entry, _ in fitted]
    joint = _joint_fit(run, ids, group_energy, members) if len(ids) > 1 else None
    out = {**_summary(run, band, groups, joint, warnings), **ensemble.fit_extras(summary, groups)}
    if plot is not None:
        figure = FitFigure(run.t, frequency, cfg.smoothing, run.models, run.primary,
                           [(entry, e_g, fits) for (entry, fits), e_g in zip(fitted, group_energy)])
        _draw(plot, run_dir / f"{name}.png", figure, out)
    out["wall_time"] = time.perf_counter() - clock
    out["made_from"] = {"traces.npz": digest(run_dir / "traces.npz")}   # the traces this fit belongs to
    out = json_safe(out)
    save_json(run_dir / f"{name}.json", out)
    return out


# --------------------------------------------------------------------------------------------------
# The run folder, the options, the velocity


def _load_run(run_dir: Path):
    """(traces, summary) of the run folder, checked (io.runfolder)."""
    traces = load_traces(run_dir)
    summary = load_summary(run_dir)
    if traces["t"].size < 8:
        raise UserError(f"{run_dir / 'traces.npz'}: {traces['t'].size} samples; the fit needs at least 8")
    return traces, summary


def check_window(window, t, run_dir) -> None:
    """A fit window (t0, t1) s that the record holds: t1 no later than its end (0 <= t0 < t1 is checked
    with the other options, config.fit)."""
    end = float(t[-1])
    if window is not None and window[1] > end * (1 + 1e-9):
        raise UserError(f"{run_dir}: fit window [{window[0]:g}, {window[1]:g}] s: t1 is past the end of the "
                        f"record, {end:g} s")


def _scene(summary) -> dict:
    return summary.get("scene") if isinstance(summary.get("scene"), dict) else {}


def _resolve_config(run_dir, summary, config, **overrides) -> FitConfig:
    """The options: `config`, else the scene's [fit] table in summary.json, else the defaults; the
    arguments given (not None) override them."""
    scene = _scene(summary)
    if config is None and isinstance(scene.get("fit"), dict):
        config = parse_fit_table(scene["fit"], str(run_dir / "summary.json"))
    return override(config, **overrides)


def _source_frequency(traces, summary, run_dir) -> float:
    frequency = traces.get("frequency", _get(_scene(summary), "source", "frequency"))
    frequency = float(np.asarray(frequency)) if frequency is not None else None
    if not (frequency and frequency > 0):
        raise UserError(f"{run_dir}: no source frequency in traces.npz or summary.json")
    return frequency


def _envelopes(traces, summary, cfg, frequency, run_dir):
    """(energy [n, nt] J of each receiver, the band-pass (Hz) or None, warnings)."""
    mass = summary.get("grain_mass")
    mass = float(mass) if is_number(mass) and mass > 0 else None
    warnings = [] if mass else ["no grain_mass in summary.json: envelopes are |v|^2 (m^2/s^2)"]
    band = None
    if cfg.bandpass is True:
        band = env.source_band(frequency)
    elif isinstance(cfg.bandpass, tuple):
        band = cfg.bandpass
    t = np.asarray(traces["t"], float)
    try:
        energy = env.envelope(traces["velocity"], float(np.mean(np.diff(t))), mass=mass,
                              quadrature=cfg.envelope == "quadrature", band=band)
    except ValueError as err:
        raise UserError(f"{run_dir}: {err}") from None
    return energy, band, warnings


def _prepare(run_dir, traces, summary, cfg, frequency):
    """(_Run, warnings): the geometry (box corner at the origin), the models and the velocity."""
    where, scene = str(run_dir), _scene(summary)
    distance = np.asarray(traces["receiver_distance"], float)
    if np.any(~(distance > 0)):
        raise UserError(f"{where}: receiver_distance must be > 0 m (a receiver on the source grain?)")
    kind = _get(scene, "boundary", "kind")
    box4 = summary.get("box")
    box_ok = isinstance(box4, (list, tuple)) and len(box4) == 4 and all(map(is_number, box4))
    if cfg.model == "auto":
        models = ["free"] if kind in ("absorbing", "layer") or not box_ok else ["free", "box"]
    elif cfg.model == "both":
        models = ["free", "box"]
    elif cfg.model in transport.TRANSPORTS:     # its geometry as "auto" would choose it
        models = [cfg.model]
    else:
        models = [cfg.model]
    warnings = []
    if "box" in models and not box_ok:
        raise UserError(f"{where}: the box model needs summary.json 'box' = [x0, y0, x1, y1] (m)")
    if "box" in models and kind in ("absorbing", "layer"):
        warnings.append("box model fitted to a run with absorbing boundaries")
    origin = np.array(box4[:2], float) if box_ok else np.zeros(2)
    available, more, coherent_kind = _velocities(summary)
    v_used, v_label, most = choose_velocity(cfg.velocity, available, where)
    if v_label == "coherent":                 # fit.json says which coherent velocity: group or phase
        v_label = f"coherent {coherent_kind}"
    t = np.asarray(traces["t"], float)
    run = _Run(dir=run_dir, scene=scene, cfg=cfg, t=t, dt=float(np.mean(np.diff(t))), frequency=frequency,
               distance=distance, receiver_xy=np.asarray(traces["receiver_grain_xy"], float) - origin,
               source_xy=np.asarray(traces["source_xy"], float) - origin,
               box=(float(box4[2] - box4[0]), float(box4[3] - box4[1])) if box_ok else None,
               receiver_ids=np.asarray(traces.get("receiver_ids", np.arange(len(distance)))),
               boundary=kind, models=models,
               primary="box" if "box" in models else models[0] if len(models) == 1 else "free",
               velocity=v_used, velocity_label=v_label, available=available)
    if cfg.model in transport.TRANSPORTS:
        geometry = "free" if kind in ("absorbing", "layer") or not box_ok else "box"
        run = dataclasses.replace(run, transport=transport.prepare(
            cfg.model, summary, float(v_used), v_label, conversion=cfg.conversion, geometry=geometry,
            distances=distance, t_max=float(t[-1])))
    return run, warnings + more + most


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _velocities(summary):
    """Available transport velocities: ({choice: m/s}, warnings, "group" or "phase": which coherent
    velocity "coherent" is, None without one). A speed more than 3 times off
    Eq. 10's vP either way is reported and left out (a failed pick, not a speed)."""
    out, warn = {}, []
    for name, keys in (("eq10", ("theory", "vp_eq10")), ("group", ("theory", "vp_group_source_frequency")),
                       ("measured", ("measured", "vp"))):
        v = _get(summary, *keys)
        if is_number(v) and v > 0:
            out[name] = float(v)
    kind = None
    v, _, why = ensemble.fit_velocity(summary)     # the coherent P group (or phase) velocity: analysis.ensemble
    if v is not None:
        out["coherent"] = v
        if why != "coherent":
            warn.append(f"the coherent velocity is the {why[len('coherent '):]}")
        kind = "phase" if why != "coherent" else "group"
    elif not ensemble.is_perfect_lattice(_scene(summary)):
        warn.append(f"{why}: the fit uses the lattice's velocity, which a disordered packing need not share")
    ref = out.get("eq10")
    for name in [k for k in out if k != "eq10"]:
        if ref and not ref / 3 <= out[name] <= 3 * ref:
            warn.append(f"summary.json {name} velocity {out[name]:.4g} m/s is implausible next to Eq. 10's "
                        f"{ref:.4g} m/s; left out")
            del out[name]
    return out, warn, kind


# --------------------------------------------------------------------------------------------------
# The fits: each group, its sensitivity, all groups jointly


def _refit(run: _Run, energy, entry):
    """fit_l(idx): l (m, NaN: none) of the group's reported fit to the mean envelope of receivers idx."""
    def fit_l(idx):
        f, _ = fit_one(run.t, energy[idx].mean(axis=0), run.spec(run.primary), run.velocity, run.geometry(idx),
                        entry["window"], run.smoothing_s, run.cfg.fit_absorption)
        return f.mean_free_path if f is not None and f.ok else float("nan")
    return fit_l


def _entry(f: inversion.Fit | None, err: str | None, velocity_label: str):
    if f is None:
        return {"error": err, "mean_free_path": None, "interval": [None, None]}
    d = f.to_dict()
    d["velocity_source"] = velocity_label
    return d


def _fit_group(run: _Run, gid: int, e_g, idx):
    """(fit.json entry, {model: (Fit | None, error)}) of receiver group `gid`: receivers idx, mean
    envelope e_g [nt] (J)."""
    cfg, d = run.cfg, run.distance[idx]
    geo = run.geometry(idx)
    win = cfg.window or run.default_window(float(d.max()), run.velocity, run.smoothing_s)
    warn = []
    spread = float(np.ptp(d) / d.mean())
    if spread > 0.05:
        warn.append(f"receivers of this group span {100 * spread:.0f} % in distance; the model averages them")
    fits = {m: fit_one(run.t, e_g, run.spec(m), run.velocity, geo, win, run.smoothing_s, cfg.fit_absorption)
            for m in run.models}
    f_main, err_main = fits[run.primary]
    v_num = f_main.velocity if f_main is not None else (run.velocity if is_number(run.velocity) else None)
    entry = {"group": gid, "name": _group_name(run.scene, gid), "n_receivers": int(len(idx)),
             "receiver_ids": [int(x) for x in run.receiver_ids[idx]], "distance": float(d.mean()),
             "velocity": v_num, "velocity_source": run.velocity_label, "window": list(win),
             "smoothing_periods": cfg.smoothing, "smoothing": run.smoothing_s, "model": run.primary,
             "fits": {m: _entry(f, err, run.velocity_label) for m, (f, err) in fits.items()}}
    if f_main is None:
        entry["result"] = None
        warn.append(f"{run.primary} fit failed: {err_main}")
        entry["scattering_detected"] = None
    else:
        entry["result"] = _entry(f_main, None, run.velocity_label)
        warn += list(f_main.warnings)
        entry["scattering_detected"] = "no_scattering" not in f_main.flags
        entry["mean_free_path"] = f_main.mean_free_path if f_main.ok else None
        entry["interval"] = list(f_main.interval) if f_main.ok else [None, None]
        if cfg.fit_absorption:
            entry["absorption"] = f_main.absorption
        entry["misfit"] = f_main.misfit
        if cfg.sensitivity:
            warn += add_sensitivity(entry, run, e_g, geo, win, f_main, float(d.max()))
    entry["warnings"] = warn
    return entry, fits


def _joint_fit(run, ids, group_energy, members):
    """All groups fitted at once (one source term each): the fit.json "joint" entry."""
    win = run.cfg.window or run.default_window(float(run.distance.max()), run.velocity, run.smoothing_s)
    geo = {"distances": [run.distance[i] for i in members], "receivers": [run.receiver_xy[i] for i in members],
           "source": run.source_xy, "box": run.box}
    f, err = fit_one(run.t, group_energy, run.spec(run.primary), run.velocity, geo, win, run.smoothing_s,
                      run.cfg.fit_absorption)
    joint = _entry(f, err, run.velocity_label)
    joint["groups"] = [int(g) for g in ids]
    joint["model"] = run.primary
    return joint


# --------------------------------------------------------------------------------------------------
# fit.json and fit.png


def _summary(run, band, groups, joint, warnings) -> dict:
    """The fit.json dictionary (wall_time filled in last)."""
    cfg = run.cfg
    detected = [g["scattering_detected"] for g in groups if g["scattering_detected"] is not None]
    if detected and not any(detected):
        warnings.append("no scattering detected in any receiver group: every fit ran to its upper bound "
                        "(a perfect lattice, or too short a record); there is no mean free path to report")
    return {
        "run_dir": str(run.dir), "boundary": run.boundary, "models": run.models, "primary_model": run.primary,
        "velocity_choice": run.velocity_label if run.velocity_label != "user" else float(run.velocity),
        "transport": run.transport.info if run.transport is not None else
        transport.scalar_info(run.velocity, run.velocity_label),
        "velocities_available": run.available, "frequency": run.frequency, "envelope": cfg.envelope,
        "bandpass": list(band) if band else None, "smoothing_periods": cfg.smoothing,
        "fit_absorption": cfg.fit_absorption, "scattering_detected": (any(detected) if detected else None),
        "groups": groups, "joint": joint, "warnings": warnings, "wall_time": None,
    }


def _draw(plot, path, figure, out):
    """Draw fit.png with `plot`; a figure problem must not lose the numbers (a warning instead)."""
    try:
        plot(path, figure)
        out["figure"] = path.name
    except Exception as err:
        path.unlink(missing_ok=True)       # an older fit's figure must not pass for this one's
        out["warnings"].append(f"{path.name} not drawn: {type(err).__name__}: {err}")


def _group_name(scene, gid):
    recs = scene.get("receivers") if isinstance(scene, dict) else None
    if isinstance(recs, list) and 0 <= gid < len(recs) and isinstance(recs[gid], dict):
        name = recs[gid].get("name")
        if isinstance(name, str):
            return name
    return f"group {gid}"
