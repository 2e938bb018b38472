"""One fit of a receiver group's envelope, and the sensitivity table of a group's mean free path: l
against the window end, the transport velocity and the smoothing, so nobody has to trust one choice
blindly (`taichigran.analysis.fit_run` calls both; its run object `run` carries the times, the options
and the velocities available). SI units: m, s, m/s."""
from __future__ import annotations

from taichigran.analysis import inversion, transport


def fit_one(t, energy, model, velocity, geometry, window, smoothing_s, fit_absorption):
    """One inversion.fit of `model` ("free", "box" or a transport.Transport); returns (Fit or None, error
    message or None)."""
    kw = dict(velocity=velocity, window=window, smoothing=smoothing_s or None, fit_absorption=fit_absorption)
    if isinstance(model, transport.Transport):
        kw["green"], model = model.green, model.geometry
    if model == "free":
        kw["distance"] = [geometry["distances"]] if energy.ndim == 1 else geometry["distances"]
    else:
        kw.update(source=geometry["source"], box=geometry["box"],
                  receiver=[geometry["receivers"]] if energy.ndim == 1 else geometry["receivers"])
    if energy.ndim == 2:
        kw["common_source"] = False
    try:
        return inversion.fit(t, energy, **kw), None
    except ValueError as err:
        return None, str(err)


def add_sensitivity(entry, run, e_g, geo, win, f_main, dmax):
    """entry["sensitivity"] and its spread (max l / min l); returns the warning if l moves by 30 %."""
    entry["sensitivity"] = _sensitivity(run, e_g, geo, win, f_main, dmax)
    ls = [r["mean_free_path"] for tab in entry["sensitivity"].values() for r in tab
          if r["mean_free_path"] is not None]
    if len(ls) < 2 or not f_main.ok:
        return []
    ratio = max(ls) / min(ls)
    entry["sensitivity_spread"] = ratio
    if ratio <= 1.3:
        return []
    return [f"the mean free path changes by a factor {ratio:.2g} across the "
            "sensitivity table (window end, velocity, smoothing): quote it with care"]


def _row(f, err, **labels):
    if f is None:
        return {**labels, "mean_free_path": None, "interval": [None, None], "at_bound": None, "error": err}
    return {**labels, "mean_free_path": f.mean_free_path if f.ok else None,
            "interval": list(f.interval) if f.ok else [None, None], "at_bound": f.at_bound,
            "misfit": f.misfit, "flags": list(f.flags)}


def _sensitivity(run, e_g, geo, win, f_main, dmax):
    """l against the window end, the velocity choice and the smoothing (primary model)."""
    cfg, model, fa, v_num = run.cfg, run.spec(run.primary), run.cfg.fit_absorption, f_main.velocity
    smooth_s = run.smoothing_s
    t0, t1 = win
    tab_w = []
    for frac in (0.4, 0.6, 0.8, 1.0):
        end = t0 + frac * (t1 - t0)
        f = f_main if frac == 1.0 else fit_one(run.t, e_g, model, v_num, geo, (t0, end), smooth_s, fa)[0]
        tab_w.append(_row(f, None, window_end=end, fraction=frac))
    tab_v = []
    for name, v in sorted(run.available.items(), key=lambda kv: kv[1]):
        w = cfg.window or run.default_window(dmax, v, smooth_s)
        f, err = (f_main, None) if (name == run.choice) else fit_one(run.t, e_g, model, v, geo, w,
                                                                               smooth_s, fa)
        tab_v.append(_row(f, err, velocity_source=name, velocity=v))
    if run.velocity_label in ("fit", "user"):
        tab_v.append(_row(f_main, None, velocity_source=run.velocity_label, velocity=v_num))
    tab_s = []
    for factor in (0.5, 1.0, 2.0):
        periods = cfg.smoothing * factor if cfg.smoothing > 0 else (0.0 if factor == 1.0 else factor)
        s = periods / run.frequency
        w = cfg.window or run.default_window(dmax, v_num, s)
        f, err = (f_main, None) if factor == 1.0 else fit_one(run.t, e_g, model, v_num, geo, w, s, fa)
        tab_s.append(_row(f, err, smoothing_periods=periods))
    return {"window_end": tab_w, "velocity": tab_v, "smoothing": tab_s}
