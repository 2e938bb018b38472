"""The chart of the `bench` verb (docs/benchmarks.md, 'Throughput' and 'Accuracy against the time
step'): throughput (grain-steps/s) of taichigran (bare step and scene path) and of the NumPy
reference stepper against the number of grains (the numba peer is not a dependency: its figures,
measured beside ours, are in the docs), and wall time per simulated microsecond against
receiver-trace and envelope error, plain and with the time-dispersion correction
(docs/time_dispersion.md)."""
from __future__ import annotations

from pathlib import Path

from taichigran.io.atomic import save_figure


def bench_chart(result: dict, path: Path) -> Path:
    """Left: throughput per precision; middle and right: trace and envelope error against wall time per
    simulated microsecond, one point per dt_safety, plain (dashed) and with the time-dispersion
    correction (solid), per lattice size; errors against the time-continuous answer."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    _throughput(axes[0], result.get("throughput", []))
    for ax, key in zip(axes[1:], ("trace_error", "envelope_error")):
        _accuracy(ax, result.get("accuracy", []), key)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    plt.close(fig)
    return path


def _throughput(ax, rows):
    for precision, style in (("f32", "-"), ("f64", "--")):
        sel = [r for r in rows if r["precision"] == precision]
        if not sel:
            continue
        n = [r["grains"] for r in sel]
        ax.plot(n, [r["taichi_default"] for r in sel], "o" + style, color="C0", label=f"taichigran {precision}")
        if all("taichi_scene_path" in r for r in sel):
            ax.plot(n, [r["taichi_scene_path"] for r in sel], "^" + style, color="C2",
                    label=f"taichigran scene path {precision}")
        ax.plot(n, [r["numpy"] for r in sel], "s" + style, color="C1", label=f"NumPy {precision}")
    ax.set(xscale="log", yscale="log", xlabel="grains", ylabel="grain-steps / s",
           title="Throughput (triangular lattice, this machine)")
    if rows:
        ax.legend(fontsize=8)


def _accuracy(ax, rows, key):
    curves = sorted({(r["grains"], r["precision"], r.get("time_dispersion", "none")) for r in rows})
    colours = sorted({c[:2] for c in curves})          # one colour per lattice and precision
    for grains, precision, mode in curves:
        sel = [r for r in rows if (r["grains"], r["precision"], r.get("time_dispersion", "none"))
               == (grains, precision, mode)]
        x = [r["wall_per_simulated_us"] * 1e3 for r in sel]
        ax.plot(x, [r[key] for r in sel], ("o-" if mode == "correct" else "s--"),
                color=f"C{colours.index((grains, precision))}",
                label=f"{grains:.0e} grains {precision}, {'corrected' if mode == 'correct' else 'plain'}")
        for r, xi in zip(sel, x):
            ax.annotate(f"{r['dt_safety']:.2f}", (xi, r[key]), fontsize=6, xytext=(2, 2),
                        textcoords="offset points")
    ax.set(xscale="log", yscale="log", xlabel="wall time per simulated microsecond (ms)",
           ylabel=key.replace("_", " ") + " vs the time-continuous answer",
           title="Speed against accuracy (labels: dt_safety)")
    if rows:
        ax.legend(fontsize=7)
