"""The map of where the scalar RTE holds (docs/inversion.md): RTE l against distance, one line per
source frequency, with its realisation-aware interval, and the coherent field's l_ext at that
frequency as a band on the right-hand axis of the same panel (both in mm). Input: the rows of
`taichigran.analysis.mfp_map.map_rows`."""
from __future__ import annotations

import math

from taichigran.io.atomic import save_figure


def _finite(x):
    return x is not None and math.isfinite(x)


def plot_map(path, rows) -> None:
    """Draw the map of `rows` into `path` (PNG): left, l (mm) against L (mm) per frequency; right,
    l_ext (mm) against frequency (kHz), an arrow up where only a lower bound exists, "not measured"
    where the coherent wave does not stand above the noise at two distances."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10.5, 4.2), constrained_layout=True,
                                 gridspec_kw={"width_ratios": [3, 2]})
    freqs = sorted({r["frequency"] for r in rows})
    cmap = plt.get_cmap("viridis")
    for i, f in enumerate(freqs):
        colour = cmap(i / max(len(freqs) - 1, 1))
        sel = [r for r in rows if r["frequency"] == f and _finite(r["l"])]
        d = [r["distance"] * 1e3 for r in sel]
        ls = [r["l"] * 1e3 for r in sel]
        iv = [r["interval_realisations"] or r["interval"] for r in sel]
        err = [[l - lo * 1e3 for l, (lo, _) in zip(ls, iv)], [hi * 1e3 - l for l, (_, hi) in zip(ls, iv)]]
        ax.errorbar(d, ls, yerr=err, marker="o", capsize=3, color=colour, label=f"{f / 1e3:.0f} kHz")
        first = next((r for r in rows if r["frequency"] == f), None)
        if not (first and first["l_ext_interval"] and _finite(first["l_ext_interval"][0])):
            bx.text(f / 1e3, 0.05, "not\nmeasured", transform=bx.get_xaxis_transform(), ha="center",
                    fontsize=8, color="0.3")
        else:
            lo, hi = first["l_ext_interval"]           # high None (JSON) or inf: a lower bound
            top = hi * 1e3 if _finite(hi) else None
            value = first["l_ext"] * 1e3 if first["l_ext_finite"] and _finite(first["l_ext"]) else None
            bx.vlines(f / 1e3, lo * 1e3, top if top else lo * 1e3 * 3, color=colour, lw=3, alpha=0.5)
            if value:
                bx.plot(f / 1e3, value, "s", color=colour)
            if not top:
                bx.annotate("", (f / 1e3, lo * 3e3), (f / 1e3, lo * 1e3), arrowprops={"arrowstyle": "->"})
    ax.set(xlabel="distance L (mm)", ylabel="RTE mean free path l (mm)", yscale="log",
           title="scalar RTE, free space: l against distance")
    ax.legend(fontsize=8)
    bx.set(xlabel="source frequency (kHz)", ylabel="coherent l_ext (mm)", yscale="log",
           title="coherent field: extinction length", xticks=[f / 1e3 for f in freqs])
    bx.set_xlim(min(freqs) / 1e3 - 40, max(freqs) / 1e3 + 40)
    save_figure(fig, path, dpi=110)
    plt.close(fig)
