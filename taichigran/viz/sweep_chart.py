"""The chart of a sweep (``OUT/sweep.png``): the fitted scattering mean free path l (mm, log axis, with
its interval from the misfit profile) against porosity and against the mean coordination number z, one
series per source frequency (and per fit model and other non-packing grid key); a grid over the confining
pressure gets a panel against it too. The joint fit of all receiver groups
is drawn where the table has one, else each group. Points whose interval is open or wider than x10 are
drawn as open markers, their bars cut at 10 l.

Input: the rows of ``pipeline.sweep_table.collect`` (``porosity``, ``mean_coordination``, ``group``,
``mean_free_path``, ``l_low``, ``l_high`` in m, ``flags``, the grid keys).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from taichigran.config.sweep import Sweep
from taichigran.io.atomic import save_figure

AXES = ("porosity", "mean_coordination")
XLABELS = {"porosity": "porosity", "mean_coordination": "mean coordination number z"}
OWN_AXES = {"packing.pressure": "confining pressure (Pa)"}   # grid keys drawn on an axis of their own
NOTE = "open markers: interval open or wider than x10 (shown to 10 l)"


def sweep_chart(sweep: Sweep, rows: list, path: Path) -> Path:
    """Draw the mean free path of `rows` against porosity and coordination; writes `path`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    joint = any(r["group"] == "joint" for r in rows)
    other = [k for k, _ in sweep.grid if k not in ("source.frequency",) and k.split(".")[0] != "packing"]
    own = [k for k, values in sweep.grid if k in OWN_AXES]        # e.g. the pressure: a panel of its own
    xkeys = own + list(AXES)
    fig, axes = plt.subplots(1, len(xkeys), figsize=(5.5 * len(xkeys), 4.2), layout="constrained", sharey=True)
    series = _series(rows, joint, other)
    any_loose = False
    for (key, rs), colour in zip(sorted(series.items(), key=lambda kv: str(kv[0])),
                                 plt.cm.tab10(np.arange(len(series)) % 10)):
        label = _label(key, joint, other)
        for ax, xkey in zip(axes, xkeys):
            any_loose |= _draw(ax, rs, xkey, colour, label)
    for ax, xkey in zip(axes, xkeys):
        ax.set_xlabel(XLABELS.get(xkey, OWN_AXES.get(xkey)))
        if xkey in OWN_AXES:
            ax.set_xscale("log")
    axes[0].set_ylabel("scattering mean free path l (mm)")
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    if any_loose:
        axes[1].text(0.02, 0.02, NOTE, transform=axes[1].transAxes, fontsize=7, color="0.3")
    axes[-1].legend(fontsize=8)
    fig.suptitle(f"{sweep.name}: RTE mean free path" + (" (joint fit of all receiver groups)" if joint
                                                         else "") + ", bars: interval from the misfit profile",
                 fontsize=10)
    save_figure(fig, path, dpi=130)
    plt.close(fig)
    return Path(path)


def _series(rows, joint: bool, other: list) -> dict:
    """Rows with a porosity, grouped by (frequency, [group,] [fit model,] other grid values)."""
    use = [r for r in rows if (r["group"] == "joint") == joint and r.get("porosity") is not None]
    series = {}
    for r in use:
        key = ((r.get("source.frequency", r.get("frequency")),) + (() if joint else (r["group"],))
               + ((r["model"],) if "model" in r else ()) + tuple(r.get(k) for k in other))
        series.setdefault(key, []).append(r)
    return series


def _label(key, joint: bool, other: list) -> str:
    label = f"{key[0] / 1e3:g} kHz" if key[0] else "?"
    for part in key[1:len(key) - len(other)]:      # the group, the fit model
        label += f", {part}"
    return label + "".join(f", {k.split('.')[1]} {v}" for k, v in zip(other, key[-len(other):] if other else ()))


def _draw(ax, rs, xkey: str, colour, label: str) -> bool:
    """One series on one axis: l with its interval bars; returns whether a point is poorly constrained."""
    ok = sorted((r for r in rs if r["mean_free_path"] is not None), key=lambda r: r[xkey])
    if not ok:
        return False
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
        ax.errorbar(x[loose], y[loose], yerr=[y[loose] - lo[loose], shown_hi[loose] - y[loose]],
                    fmt="o", mfc="white", color=colour, capsize=3, uplims=False,
                    label=f"{label}: interval open / > x10 (poorly constrained)")
    return bool(loose.any())
