"""The chart of the `bench` verb (docs/benchmarks.md, 'Throughput' and 'Accuracy against the time
step'): throughput (grain-steps/s) of taichigran and of the NumPy reference stepper against the
number of grains, and wall time per simulated microsecond against receiver-trace error."""
from __future__ import annotations

from pathlib import Path

from taichigran.io.atomic import save_figure

NUMBA_PARALLEL = 2.8e8           # grain-steps/s, docs/benchmarks.md, 'Peer codes' (numba, 2 cores)


def bench_chart(result: dict, path: Path, reference_safety: float) -> Path:
    """Left: throughput per precision; right: speed against accuracy, one point per dt_safety, the
    error against the f64 run at `reference_safety`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    _throughput(axes[0], result.get("throughput", []))
    _accuracy(axes[1], result.get("accuracy", []), reference_safety)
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
        ax.plot(n, [r["numpy"] for r in sel], "s" + style, color="C1", label=f"NumPy {precision}")
    ax.axhline(NUMBA_PARALLEL, color="grey", lw=0.8, ls=":")
    ax.text(1e3, 2.9e8, "numba parallel, 2 cores (docs/benchmarks.md)", fontsize=7,
            color="grey")
    ax.set(xscale="log", yscale="log", xlabel="grains", ylabel="grain-steps / s",
           title="Throughput (triangular lattice, this machine)")
    if rows:
        ax.legend(fontsize=8)


def _accuracy(ax, rows, reference_safety):
    for precision, marker in (("f64", "o"), ("f32", "^")):
        sel = [r for r in rows if r["precision"] == precision]
        if not sel:
            continue
        ax.plot([r["wall_per_simulated_us"] * 1e3 for r in sel], [r["trace_error"] for r in sel],
                marker + "-", label=precision)
        for r in sel:
            ax.annotate(f"{r['dt_safety']:.2f}", (r["wall_per_simulated_us"] * 1e3, r["trace_error"]),
                        fontsize=7, xytext=(3, 3), textcoords="offset points")
    ax.set(xscale="log", yscale="log", xlabel="wall time per simulated microsecond (ms)",
           ylabel=f"receiver-trace error vs f64, dt_safety {reference_safety}",
           title="Speed against accuracy (labels: dt_safety)")
    if rows:
        ax.legend(fontsize=8)
