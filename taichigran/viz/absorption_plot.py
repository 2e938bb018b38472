"""The figure of the `absorption` verb (docs/absorption.md, 'Measured against angle and frequency'):
energy absorbed by each boundary against the incidence angle of a plane wave, one curve per frequency."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from taichigran.io.atomic import save_figure

PAPER_EFFICIENCY = 0.9211        # the paper's Fig. 4(c): energy absorbed by its dashpot boundary


def absorption_figure(result: dict, path: Path):
    """Absorbed energy against incidence angle: one panel per wave x boundary kind, one colour per
    frequency, face x solid and face y dashed, on a 'nines' axis (90, 99, 99.9 ... %)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["kind"] != "rigid"]
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    waves = list(dict.fromkeys(r["wave"] for r in rows))
    freqs = sorted({r["frequency"] for r in rows})
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(len(waves), len(kinds), figsize=(4.2 * len(kinds), 3.6 * len(waves)),
                             squeeze=False, sharey=True)
    nines = lambda a: -np.log10(np.maximum(1 - np.asarray(a, float), 1e-8)) + 0.0
    for i, wv in enumerate(waves):
        for j, k in enumerate(kinds):
            ax = axes[i, j]
            for c, f in enumerate(freqs):
                for face, style in (("x", "-"), ("y", "--")):
                    sel = [r for r in rows if r["kind"] == k and r["wave"] == wv and r["frequency"] == f
                           and r["face"] == face and r["absorbed"] is not None and r["reliable"]]
                    if not sel:
                        continue
                    ax.plot([r["angle"] for r in sel], nines([r["absorbed"] for r in sel]), style,
                            marker=".", color=cmap(c / max(len(freqs) - 1, 1)),
                            label=f"{f / 1e3:g} kHz" if face == "x" else None)
            ax.axhline(nines(PAPER_EFFICIENCY), color="crimson", lw=1)
            ax.text(1, nines(PAPER_EFFICIENCY), " paper 92.11 %", color="crimson", va="bottom", fontsize=8)
            ax.set_title(f"{k}, incident {wv}" + (f" ({result['layer']['grains']} grains)" if k == "layer"
                                                  else ""), fontsize=10)
            ax.set_xlabel("incidence angle (deg from the normal)")
            ax.set_xlim(0, 90)
            ax.set_yticks(range(9))
            ax.set_yticklabels(["0", "90", "99", "99.9", "99.99", "99.999", "99.9999", "99.99999",
                                "99.999999"])
            ax.set_ylim(0, 8.2)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel("energy absorbed (%, log of the rest)")
    axes[0, 0].legend(fontsize=7, title="solid: face x, dashed: y", title_fontsize=7)
    fig.suptitle("Plane-wave packets into each boundary (Table 1 grains, energy, all reflected modes)",
                 fontsize=11)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)
