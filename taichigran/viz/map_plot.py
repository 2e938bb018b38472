"""The map of where each transport model holds (docs/inversion.md, 'The map'): a panel per source
frequency, l (mm) against distance L (mm), a line per fit model (Eq. 2's scalar RTE, elastic, lattice)
with its realisation-aware interval, and the coherent field's l_ext at that frequency as a grey band
(its interval; hatched up to the panel's top where only a lower bound exists), the models' legend
below the panels. Input: the rows
of `taichigran.analysis.mfp_map.map_rows`."""
from __future__ import annotations

import math

from taichigran.io.atomic import save_figure

STYLE = {"free": ("o", "tab:blue", "scalar RTE (Eq. 2)"), "box": ("D", "tab:cyan", "scalar RTE, box"),
         "elastic": ("s", "tab:orange", "elastic (P-SV)"), "lattice": ("^", "tab:green", "lattice")}


def _finite(x):
    return x is not None and math.isfinite(x)


def plot_map(path, rows, title: str = "Where each transport model holds") -> None:
    """Draw the map of `rows` into `path` (PNG)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    freqs = sorted({r["frequency"] for r in rows})
    ncol = min(len(freqs), 2) or 1
    nrow = max(1, math.ceil(len(freqs) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(5.2 * ncol, 3.8 * nrow + 0.4), layout="constrained",
                             squeeze=False, sharex=True)
    handles = {}
    for ax, f in zip(axes.flat, freqs):
        here = [r for r in rows if r["frequency"] == f]
        for model in dict.fromkeys(r["model"] for r in here):
            sel = [r for r in here if r["model"] == model and _finite(r["l"])]
            marker, colour, label = STYLE.get(model, ("x", "0.3", model))
            ls = [r["l"] * 1e3 for r in sel]
            iv = [r["interval_realisations"] or r["interval"] or [r["l"], r["l"]] for r in sel]
            err = [[l - (lo or l / 1e3) * 1e3 for l, (lo, _) in zip(ls, iv)],
                   [((hi if _finite(hi) else l / 1e3) * 1e3) - l for l, (_, hi) in zip(ls, iv)]]
            handles[label] = ax.errorbar([r["distance"] * 1e3 for r in sel], ls, yerr=err, marker=marker,
                                         capsize=3, color=colour, label=label)
        values = [r["l"] * 1e3 for r in here if _finite(r["l"])]
        if _finite(here[0].get("l_ext")) and here[0].get("l_ext_finite"):
            values.append(here[0]["l_ext"] * 1e3)
        ax.set(yscale="log", title=f"{f / 1e3:.0f} kHz", ylabel="mean free path l (mm)",
               ylim=(min(values) / 1.6, max(values) * 1.6) if values else None)
        _l_ext(ax, here[0])
        ax.yaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.yaxis.set_minor_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.grid(alpha=0.3, which="both")
    for ax in axes[-1]:
        ax.set_xlabel("distance L from the source (mm)")
    for ax in axes.flat[len(freqs):]:
        ax.set_visible(False)
    fig.legend(list(handles.values()), list(handles), fontsize=8, loc="outside lower center",
               ncol=len(handles))
    fig.suptitle(f"{title}: l from each ring's envelope (bars: interval with the realisation scatter);"
                 " grey: coherent l_ext", fontsize=9)
    save_figure(fig, path, dpi=110)
    plt.close(fig)


def _l_ext(ax, row) -> None:
    """The coherent l_ext of one frequency as a band across the panel, or a note where not measured."""
    iv = row.get("l_ext_interval")
    if not (iv and _finite(iv[0])):
        ax.text(0.98, 0.03, "coherent l_ext: not measured (below the noise)", transform=ax.transAxes,
                ha="right", fontsize=7, color="0.3")
        return
    lo, hi = iv[0] * 1e3, (iv[1] * 1e3 if _finite(iv[1]) else None)
    if hi is None:                                  # a lower bound: hatched up to the panel's top
        ax.axhspan(lo, max(ax.get_ylim()[1], lo), color="0.6", alpha=0.25, hatch="//")
        ax.text(0.98, 0.03, f"coherent l_ext > {lo:.2f} mm", transform=ax.transAxes, ha="right",
                fontsize=7, color="0.3")
        return
    ax.axhspan(lo, hi, color="0.6", alpha=0.25)
    value = row["l_ext"] * 1e3 if row.get("l_ext_finite") and _finite(row.get("l_ext")) else None
    if value:
        ax.axhline(value, color="0.4", lw=1, ls="--")
    ax.text(0.98, 0.03, f"coherent l_ext {value:.2f} mm ({lo:.2f}-{hi:.2f})" if value else
            f"coherent l_ext {lo:.2f}-{hi:.2f} mm", transform=ax.transAxes, ha="right", fontsize=7, color="0.3")
