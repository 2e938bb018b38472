"""Grain-scale inversion of a finished run: energy envelopes of the receiver groups fitted with the 2D
radiative transfer equation (paper Section 3.3), free space and/or a box with specular walls.

Input: a run folder with ``traces.npz`` and ``summary.json`` (README, run folder). Output:
``fit.json`` (per receiver group: distance, velocity and where it came from, mean free path with its
interval, absorption if fitted, misfit, window, smoothing, warnings, and how much l moves with the
window end, the velocity and the smoothing) and ``fit.png`` (paper Fig. 5(c-d) / Fig. 7 style, with a
sensitivity panel).

Which velocity (``velocity="auto"``): the lattice group velocity of P waves at the source frequency
(summary ``theory.vp_group_source_frequency``), falling back to the measured speed and then Eq. 10.
Eq. 2's v is the speed at which energy is carried. In the DEM lattice at 400 kHz (0.6 of the cut-off
frequency) energy travels at the group velocity, 20-25 % below Eq. 10's long-wave vP (PHYSICS.md).
Far from the source the envelope constrains mainly the product v l, so fitting with Eq. 10 puts l
low by about the same 20-25 %. On synthetic Eq. 2 envelopes whose energy travels at the group
velocity, the default gets l back to 0.1 % and Eq. 10 does not (tests/test_fit.py). The
sensitivity table gives l for every available velocity, so nobody has to trust this choice blindly.

Units: SI throughout (m, s, 1/s, m/s); energies in J (kinetic energy of the receiver grain).
"""
from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from taichigran.analysis import envelope as env
from taichigran.analysis import rte
from taichigran.config.fit import (
    FIT_VELOCITY_RANGE,
    MODELS,
    PULSE_PERIODS,
    VELOCITIES,
    FitConfig,
    is_number,
    parse_fit_table,
)
from taichigran.errors import UserError
from taichigran.io.atomic import save_figure, save_json

# --------------------------------------------------------------------------------------------------


def _load_run(run_dir: Path):
    tr_path, sum_path = run_dir / "traces.npz", run_dir / "summary.json"
    if not run_dir.is_dir():
        raise UserError(f"{run_dir}: no such run folder")
    for p in (tr_path, sum_path):
        if not p.is_file():
            raise UserError(f"{p}: missing (is {run_dir} a finished run folder?)")
    try:
        with np.load(tr_path) as z:
            traces = {k: z[k] for k in z.files}
    except Exception as err:  # a damaged file is the user's to fix
        raise UserError(f"{tr_path}: cannot be read ({type(err).__name__}: {err})") from None
    need = ("t", "velocity", "receiver_group", "receiver_distance", "source_xy")
    missing = [k for k in need if k not in traces]
    if missing:
        raise UserError(f"{tr_path}: missing array {missing[0]!r} (need {', '.join(need)})")
    try:
        summary = json.loads(sum_path.read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"{sum_path}: not valid JSON ({err})") from None
    if not isinstance(summary, dict):
        raise UserError(f"{sum_path}: must hold a JSON object")
    t = np.asarray(traces["t"], float)
    vel = np.asarray(traces["velocity"], float)
    if t.ndim != 1 or t.size < 8 or vel.ndim != 3 or vel.shape[1:] != (t.size, 2):
        raise UserError(f"{tr_path}: velocity must be [n_receivers, nt, 2] with t [nt] (got "
                        f"{vel.shape} and {t.shape})")
    if vel.shape[0] == 0:
        raise UserError(f"{tr_path}: the run has no receivers")
    return traces, summary


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _velocities(summary):
    """Available transport velocities: ({choice: m/s}, warnings). A speed more than 3 times off
    Eq. 10's vP either way is reported and left out (a failed pick, not a speed)."""
    out, warn = {}, []
    for name, keys in (("eq10", ("theory", "vp_eq10")), ("group", ("theory", "vp_group_source_frequency")),
                       ("measured", ("measured", "vp"))):
        v = _get(summary, *keys)
        if is_number(v) and v > 0:
            out[name] = float(v)
    ref = out.get("eq10")
    for name in [k for k in out if k != "eq10"]:
        if ref and not ref / 3 <= out[name] <= 3 * ref:
            warn.append(f"summary.json {name} velocity {out[name]:.4g} m/s is implausible next to Eq. 10's "
                        f"{ref:.4g} m/s; left out")
            del out[name]
    return out, warn


def _choose_velocity(choice, available, where):
    """(velocity m/s or (lo, hi) for "fit", label, warnings)."""
    warn = []
    if is_number(choice):
        return float(choice), "user", warn
    if choice == "auto":
        for name in ("group", "measured", "eq10"):
            if name in available:
                if name != "group":
                    warn.append(f"no lattice group velocity in summary.json; using {name} velocity")
                return available[name], name, warn
        raise UserError(f"{where}: no velocity in summary.json (theory.vp_eq10, "
                        "theory.vp_group_source_frequency, measured.vp); give --velocity M/S")
    if choice == "fit":
        ref = available.get("eq10") or available.get("group") or available.get("measured")
        if ref is None:
            raise UserError(f"{where}: velocity 'fit' needs a reference speed in summary.json; give --velocity M/S")
        return (FIT_VELOCITY_RANGE[0] * ref, FIT_VELOCITY_RANGE[1] * ref), "fit", warn
    if choice not in available:
        raise UserError(f"{where}: velocity {choice!r} is not available in summary.json "
                        f"(available: {', '.join(available) or 'none'})")
    return available[choice], choice, warn


def _resolve(config, **overrides) -> FitConfig:
    base = config if config is not None else FitConfig()
    vals = {k: v for k, v in overrides.items() if v is not None}
    if "model" in vals and vals["model"] not in MODELS:
        raise UserError(f"model {vals['model']!r} is not one of {', '.join(MODELS)}")
    if "velocity" in vals:
        v = vals["velocity"]
        if isinstance(v, str):
            try:
                v = float(v)
            except ValueError:
                pass
        if not ((is_number(v) and v > 0) or v in VELOCITIES):
            raise UserError(f"velocity {vals['velocity']!r} is not one of {', '.join(VELOCITIES)} "
                            "or a speed in m/s")
        vals["velocity"] = v
    if "window" in vals:
        w = vals["window"]
        if len(w) != 2 or not 0 <= float(w[0]) < float(w[1]):
            raise UserError(f"window {tuple(w)} must be T0 T1 in s with 0 <= T0 < T1")
        vals["window"] = (float(w[0]), float(w[1]))
    if "smoothing" in vals and not (is_number(vals["smoothing"]) and vals["smoothing"] >= 0):
        raise UserError(f"smoothing {vals['smoothing']!r} must be a number of source periods >= 0")
    return FitConfig(**{**base.__dict__, **vals})


def _fit_one(t, energy, model, velocity, geometry, window, smoothing_s, fit_absorption):
    """One rte.fit; returns (Fit or None, error message or None)."""
    kw = dict(velocity=velocity, window=window, smoothing=smoothing_s or None, fit_absorption=fit_absorption)
    if model == "free":
        kw["distance"] = [geometry["distances"]] if energy.ndim == 1 else geometry["distances"]
    else:
        kw.update(source=geometry["source"], box=geometry["box"],
                  receiver=[geometry["receivers"]] if energy.ndim == 1 else geometry["receivers"])
    if energy.ndim == 2:
        kw["common_source"] = False
    try:
        return rte.fit(t, energy, **kw), None
    except ValueError as err:
        return None, str(err)


def _entry(f: rte.Fit | None, err: str | None, velocity_label: str):
    if f is None:
        return {"error": err, "mean_free_path": None, "interval": [None, None]}
    d = f.to_dict()
    d["velocity_source"] = velocity_label
    return d


def fit_run(run_dir, *, model=None, velocity=None, window=None, smoothing=None, fit_absorption=None,
            config=None) -> dict:
    """Fit the mean free path of every receiver group of a run folder; writes fit.json and fit.png.

    model: "auto" | "free" | "box" | "both"; velocity: "auto" | "eq10" | "measured" | "group" | "fit"
    or m/s; window (t0, t1) s; smoothing in source periods; fit_absorption bool. Arguments left None
    come from `config` (a FitConfig, e.g. from the scene's [fit] table via parse_fit_table), else
    from the scene's own [fit] table stored in summary.json, else the FitConfig defaults.
    Returns the dictionary written to fit.json.
    """
    run_dir = Path(run_dir)
    clock = time.perf_counter()
    traces, summary = _load_run(run_dir)
    scene = summary.get("scene") if isinstance(summary.get("scene"), dict) else {}
    if config is None and isinstance(scene.get("fit"), dict):
        config = parse_fit_table(scene["fit"], str(run_dir / "summary.json"))
    cfg = _resolve(config, model=model, velocity=velocity, window=window, smoothing=smoothing,
                   fit_absorption=fit_absorption)
    where = str(run_dir)
    t = np.asarray(traces["t"], float)
    dt = float(np.mean(np.diff(t)))
    frequency = traces.get("frequency", _get(scene, "source", "frequency"))
    frequency = float(np.asarray(frequency)) if frequency is not None else None
    if not (frequency and frequency > 0):
        raise UserError(f"{where}: no source frequency in traces.npz or summary.json")
    mass = summary.get("grain_mass")
    mass = float(mass) if is_number(mass) and mass > 0 else None
    warnings = [] if mass else ["no grain_mass in summary.json: envelopes are |v|^2 (m^2/s^2)"]

    band = None
    if cfg.bandpass is True:
        band = env.source_band(frequency)
    elif isinstance(cfg.bandpass, tuple):
        band = cfg.bandpass
    try:
        energy = env.envelope(traces["velocity"], dt, mass=mass, quadrature=cfg.envelope == "quadrature",
                              band=band)
    except ValueError as err:
        raise UserError(f"{where}: {err}") from None
    ids, group_energy, members = env.group_average(energy, traces["receiver_group"])
    distance = np.asarray(traces["receiver_distance"], float)
    if np.any(~(distance > 0)):
        raise UserError(f"{where}: receiver_distance must be > 0 m (a receiver on the source grain?)")
    rec_xy = np.asarray(traces.get("receiver_grain_xy", traces.get("receiver_xy")), float)
    src_xy = np.asarray(traces["source_xy"], float)

    kind = _get(scene, "boundary", "kind")
    box4 = summary.get("box")
    box_ok = isinstance(box4, (list, tuple)) and len(box4) == 4 and all(map(is_number, box4))
    if cfg.model == "auto":
        models = ["free"] if kind in ("absorbing", "layer") or not box_ok else ["free", "box"]
    elif cfg.model == "both":
        models = ["free", "box"]
    else:
        models = [cfg.model]
    if "box" in models and not box_ok:
        raise UserError(f"{where}: the box model needs summary.json 'box' = [x0, y0, x1, y1] (m)")
    if "box" in models and kind in ("absorbing", "layer"):
        warnings.append("box model fitted to a run with absorbing boundaries")
    primary = "box" if "box" in models else "free"
    origin = np.array(box4[:2], float) if box_ok else np.zeros(2)
    box_wh = (float(box4[2] - box4[0]), float(box4[3] - box4[1])) if box_ok else None

    available, vwarn = _velocities(summary)
    warnings += vwarn
    v_used, v_label, vwarn = _choose_velocity(cfg.velocity, available, where)
    warnings += vwarn
    smoothing_s = cfg.smoothing / frequency if cfg.smoothing > 0 else 0.0
    period = 1.0 / frequency

    def default_window(dmax, v, smooth_s):
        vmin = v[0] if isinstance(v, tuple) else v
        return (dmax / vmin + PULSE_PERIODS * period + 0.5 * smooth_s + dt, float(t[-1]))

    def geometry(idx):
        return {"distances": distance[idx], "receivers": rec_xy[idx] - origin,
                "source": src_xy - origin, "box": box_wh}

    groups_out, fits_for_plot = [], []
    for gid, e_g, idx in zip(ids, group_energy, members):
        geo = geometry(idx)
        dmax = float(distance[idx].max())
        win = cfg.window or default_window(dmax, v_used, smoothing_s)
        g_warn = []
        spread = float(np.ptp(distance[idx]) / distance[idx].mean())
        if spread > 0.05:
            g_warn.append(f"receivers of this group span {100 * spread:.0f} % in distance; "
                          "the model averages them")
        fits = {}
        for m in models:
            f, err = _fit_one(t, e_g, m, v_used, geo, win, smoothing_s, cfg.fit_absorption)
            fits[m] = (f, err)
        f_main, err_main = fits[primary]
        v_num = f_main.velocity if f_main is not None else (v_used if is_number(v_used) else None)
        entry = {
            "group": int(gid),
            "name": _group_name(scene, int(gid)),
            "n_receivers": int(len(idx)),
            "receiver_ids": [int(x) for x in np.asarray(traces.get("receiver_ids", np.arange(len(distance))))[idx]],
            "distance": float(distance[idx].mean()),
            "velocity": v_num,
            "velocity_source": v_label,
            "window": list(win),
            "smoothing_periods": cfg.smoothing,
            "smoothing": smoothing_s,
            "model": primary,
            "fits": {m: _entry(f, err, v_label) for m, (f, err) in fits.items()},
        }
        if f_main is None:
            entry["result"] = None
            g_warn.append(f"{primary} fit failed: {err_main}")
            entry["scattering_detected"] = None
        else:
            entry["result"] = _entry(f_main, None, v_label)
            g_warn += list(f_main.warnings)
            entry["scattering_detected"] = "no_scattering" not in f_main.flags
            if f_main.ok:
                entry["mean_free_path"] = f_main.mean_free_path
                entry["interval"] = list(f_main.interval)
            else:
                entry["mean_free_path"] = None
                entry["interval"] = [None, None]
            if cfg.fit_absorption:
                entry["absorption"] = f_main.absorption
            entry["misfit"] = f_main.misfit
        if cfg.sensitivity and f_main is not None:
            entry["sensitivity"] = _sensitivity(t, e_g, primary, geo, win, v_used, v_label, available,
                                                cfg, frequency, f_main, default_window, dmax)
            ls = [r["mean_free_path"] for tab in entry["sensitivity"].values() for r in tab
                  if r["mean_free_path"] is not None]
            if len(ls) >= 2 and f_main.ok:
                ratio = max(ls) / min(ls)
                entry["sensitivity_spread"] = ratio
                if ratio > 1.3:
                    g_warn.append(f"the mean free path changes by a factor {ratio:.2g} across the "
                                  "sensitivity table (window end, velocity, smoothing): quote it with care")
        entry["warnings"] = g_warn
        groups_out.append(entry)
        fits_for_plot.append((entry, e_g, fits))

    joint = None
    if len(ids) > 1:
        win = cfg.window or default_window(float(distance.max()), v_used, smoothing_s)
        geo_all = {"distances": [distance[i] for i in members], "receivers": [rec_xy[i] - origin for i in members],
                   "source": src_xy - origin, "box": box_wh}
        f, err = _fit_one(t, group_energy, primary, v_used, geo_all, win, smoothing_s, cfg.fit_absorption)
        joint = _entry(f, err, v_label)
        joint["groups"] = [int(g) for g in ids]
        joint["model"] = primary

    detected = [g["scattering_detected"] for g in groups_out if g["scattering_detected"] is not None]
    if detected and not any(detected):
        warnings.append("no scattering detected in any receiver group: every fit ran to its upper bound "
                        "(a perfect lattice, or too short a record); there is no mean free path to report")
    out = {
        "run_dir": str(run_dir),
        "boundary": kind,
        "models": models,
        "primary_model": primary,
        "velocity_choice": v_label if v_label != "user" else float(v_used),
        "velocities_available": available,
        "frequency": frequency,
        "envelope": cfg.envelope,
        "bandpass": list(band) if band else None,
        "smoothing_periods": cfg.smoothing,
        "fit_absorption": cfg.fit_absorption,
        "scattering_detected": (any(detected) if detected else None),
        "groups": groups_out,
        "joint": joint,
        "warnings": warnings,
        "wall_time": None,
    }
    try:
        _plot(run_dir / "fit.png", t, dt, frequency, cfg, fits_for_plot, models, primary)
        out["figure"] = "fit.png"
    except Exception as err:  # a figure problem must not lose the numbers
        out["warnings"].append(f"fit.png not drawn: {type(err).__name__}: {err}")
    out["wall_time"] = time.perf_counter() - clock
    save_json(run_dir / "fit.json", _clean(out))
    return _clean(out)


def _group_name(scene, gid):
    recs = scene.get("receivers") if isinstance(scene, dict) else None
    if isinstance(recs, list) and 0 <= gid < len(recs) and isinstance(recs[gid], dict):
        name = recs[gid].get("name")
        if isinstance(name, str):
            return name
    return f"group {gid}"


def _clean(obj):
    """NaN/inf -> None, tuples -> lists, numpy -> builtin (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _row(f, err, **labels):
    if f is None:
        return {**labels, "mean_free_path": None, "interval": [None, None], "at_bound": None, "error": err}
    return {**labels, "mean_free_path": f.mean_free_path if f.ok else None,
            "interval": list(f.interval) if f.ok else [None, None], "at_bound": f.at_bound,
            "misfit": f.misfit, "flags": list(f.flags)}


def _sensitivity(t, e_g, model, geo, win, v_used, v_label, available, cfg, frequency, f_main,
                 default_window, dmax):
    """l against the window end, the velocity choice and the smoothing (primary model)."""
    v_num = f_main.velocity
    smooth_s = cfg.smoothing / frequency if cfg.smoothing > 0 else 0.0
    t0, t1 = win
    tab_w = []
    for frac in (0.4, 0.6, 0.8, 1.0):
        end = t0 + frac * (t1 - t0)
        f = f_main if frac == 1.0 else _fit_one(t, e_g, model, v_num, geo, (t0, end), smooth_s,
                                                cfg.fit_absorption)[0]
        tab_w.append(_row(f, None, window_end=end, fraction=frac))
    tab_v = []
    for name, v in sorted(available.items(), key=lambda kv: kv[1]):
        w = cfg.window or default_window(dmax, v, smooth_s)
        f, err = (f_main, None) if (name == v_label) else _fit_one(t, e_g, model, v, geo, w, smooth_s,
                                                                    cfg.fit_absorption)
        tab_v.append(_row(f, err, velocity_source=name, velocity=v))
    if v_label in ("fit", "user"):
        tab_v.append(_row(f_main, None, velocity_source=v_label, velocity=v_num))
    tab_s = []
    for factor in (0.5, 1.0, 2.0):
        periods = cfg.smoothing * factor if cfg.smoothing > 0 else (0.0 if factor == 1.0 else factor)
        s = periods / frequency
        w = cfg.window or default_window(dmax, v_num, s)
        f, err = (f_main, None) if factor == 1.0 else _fit_one(t, e_g, model, v_num, geo, w, s,
                                                               cfg.fit_absorption)
        tab_s.append(_row(f, err, smoothing_periods=periods))
    return {"window_end": tab_w, "velocity": tab_v, "smoothing": tab_s}


def _plot(path, t, dt, frequency, cfg, fits_for_plot, models, primary):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(fits_for_plot)
    fig = plt.figure(figsize=(5.0 * max(n, 1) + 0.5, 7.5), constrained_layout=True)
    gs = fig.add_gridspec(2, max(n, 1), height_ratios=[3, 2])
    n_smooth = env.smoothing_window(cfg.smoothing, frequency, dt)
    us = 1e6
    for i, (entry, e_g, fits) in enumerate(fits_for_plot):
        ax = fig.add_subplot(gs[0, i])
        t0, t1 = entry["window"]
        sel = (t >= t0) & (t <= t1)
        scale = float(np.mean(e_g[sel])) if sel.any() and np.mean(e_g[sel]) > 0 else float(np.max(e_g) or 1.0)
        ax.plot(t * us, e_g / scale, color="0.7", lw=0.6, label="normalised energy")
        ax.plot(t * us, env.moving_average(e_g, n_smooth) / scale, color="k", lw=1.2,
                label=f"smoothed ({cfg.smoothing:g} periods)")
        for m in models:
            f = fits[m][0]
            if f is None:
                continue
            lab = (f"{'box' if m == 'box' else 'free-space'} RTE, l = "
                   + (f"{f.mean_free_path * 1e3:.3g} mm" if f.ok else
                      "none (no scattering)" if "no_scattering" in f.flags else "none (at a bound)"))
            ax.plot(f.t * us, f.model_curve[0] / scale, color="red", lw=1.4 if m == primary else 1.0,
                    ls="-" if m == primary else "--", label=lab)
        ax.axvspan(t0 * us, t1 * us, color="tab:blue", alpha=0.05)
        ax.set_yscale("log")
        pos = e_g[e_g > 0] / scale
        if pos.size:
            ax.set_ylim(max(pos.min(), pos.max() * 1e-6), pos.max() * 3)
        v = entry["velocity"]
        ax.set(xlabel="time (µs)", ylabel="energy / window mean",
               title=f"{entry['name']}\nL = {entry['distance'] * 1e3:.3g} mm, v = "
                     + (f"{v:.4g} m/s ({entry['velocity_source']})" if v else "?"))
        ax.legend(fontsize=7, loc="lower left")
    ax = fig.add_subplot(gs[1, :])
    labels, xs, vals, misses = [], 0, [], []
    colors = {"window_end": "tab:blue", "velocity": "tab:orange", "smoothing": "tab:green"}
    names = {"window_end": lambda r: f"t1 {r['window_end'] * us:.0f} µs",
             "velocity": lambda r: f"v {r['velocity_source']} {r['velocity']:.0f}",
             "smoothing": lambda r: f"smooth {r['smoothing_periods']:g}"}
    for gi, (entry, _, _) in enumerate(fits_for_plot):
        for key, rows in (entry.get("sensitivity") or {}).items():
            for r in rows:
                lab = names[key](r)
                labels.append(f"{lab}\n{entry['name']}" if n > 1 else lab)
                lval = r["mean_free_path"]
                if lval is not None:
                    lo, hi = r["interval"]
                    ax.errorbar([xs], [lval * 1e3], yerr=[[(lval - lo) * 1e3], [(hi - lval) * 1e3]],
                                fmt="o", color=colors[key], capsize=3)
                    vals.append(lval * 1e3)
                else:
                    misses.append((xs, colors[key]))
                xs += 1
        xs += 1
        labels.append("")
    if vals:
        from matplotlib.ticker import FormatStrFormatter
        ax.set_yscale("log")
        ax.set_ylim(min(vals) / 3, max(vals) * 3)
        ax.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
        ax.tick_params(axis="y", which="minor", labelsize=7)
    for x, c in misses:   # no result: a cross on the bottom axis
        ax.plot([x], [0.03], marker="x", color=c, ms=9, transform=ax.get_xaxis_transform())
    if labels:
        ax.set_xticks(range(len(labels)))
        ax.set_xticklabels(labels, rotation=60, fontsize=6)
    ax.set(ylabel="mean free path (mm)",
           title="sensitivity of l (primary model): window end, velocity, smoothing; x = no result")
    ax.grid(alpha=0.3, which="both")
    save_figure(fig, path, dpi=110)
    plt.close(fig)


# --------------------------------------------------------------------------------------------------


def _fmt_mm(x):
    return "-" if x is None else f"{x * 1e3:.3f}"


def format_table(result: dict) -> str:
    """Short text table of a fit_run result."""
    lines = [f"{'group':<16}{'L (mm)':>8}  {'model':<5} {'v (m/s)':>8} {'from':<9}"
             f"{'l (mm)':>8}  {'interval (mm)':<17}{'misfit':>7}  notes"]
    for g in result["groups"]:
        for m, d in g["fits"].items():
            lval = d.get("mean_free_path")
            iv = d.get("interval") or [None, None]
            note = ", ".join(d.get("flags", [])) or d.get("error") or ""
            if d.get("error") is None and lval is None and "no_scattering" in d.get("flags", []):
                note = "NO SCATTERING DETECTED (no finite mean free path fits; see warnings)"
            v = g["velocity"]
            lines.append(f"{g['name'][:15]:<16}{g['distance'] * 1e3:>8.3f}  {m:<5} "
                         f"{(f'{v:.0f}' if v else '-'):>8} {g['velocity_source']:<9}{_fmt_mm(lval):>8}  "
                         f"{_fmt_mm(iv[0]) + '-' + _fmt_mm(iv[1]):<17}"
                         f"{(d.get('misfit') or float('nan')):>7.3f}  {note}")
    j = result.get("joint")
    if j and j.get("error") is None:
        iv = j.get("interval") or [None, None]
        lines.append(f"{'joint':<16}{'':>8}  {j['model']:<5} {'':>8} {'':<9}{_fmt_mm(j.get('mean_free_path')):>8}  "
                     f"{_fmt_mm(iv[0]) + '-' + _fmt_mm(iv[1]):<17}{(j.get('misfit') or float('nan')):>7.3f}  "
                     f"{', '.join(j.get('flags', []))}")
    for g in result["groups"]:
        for w in g["warnings"]:
            lines.append(f"warning [{g['name']}]: {w}")
    for w in result["warnings"]:
        lines.append(f"warning: {w}")
    return "\n".join(lines)
