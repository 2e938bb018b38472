"""Where the scalar RTE holds (issue 16, item 5): l against distance and frequency, with the
coherent field's extinction length beside it.

Input: finished run folders of `scenes/paper_map.toml` (one per source frequency), each with
``fit.json`` (the RTE fit of every ring) and ``summary.json`` (its "coherent" entry). `map_rows`
collects one row per ring: frequency (Hz), distance (m), the RTE l with its interval (m), the
velocity used (m/s) and where it came from, and the coherent P wave's l_ext with its interval (m,
one value per frequency); `format_map` prints them as the table in docs/inversion.md; the figure is
`taichigran.viz.map_plot.plot_map`. `spread` is max l / min l over the rings of one frequency.
"""
from __future__ import annotations

import math

from taichigran.io.runfolder import load_fit, load_summary


def _mm(x):
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e3:.2f}"


def _interval_mm(iv):
    """(low, high) m as "low-high" mm; a missing high after a low (JSON null) is a lower bound."""
    if not iv or iv[0] is None:
        return "-"
    lo, hi = iv
    return f"{_mm(lo)}-{'inf' if hi is None or math.isinf(hi) else _mm(hi)}"


def map_rows(run_dirs) -> list[dict]:
    """One dict per ring of every run folder in `run_dirs` (see the module docstring), sorted by
    frequency and distance."""
    rows = []
    for run in run_dirs:
        fit, summary = load_fit(run), load_summary(run)
        coherent = (summary.get("coherent") or {}).get("P") or {}
        for g in fit.get("groups", []):
            rows.append({
                "run": str(run), "frequency": float(fit["frequency"]), "distance": g["distance"],
                "l": g.get("mean_free_path"), "interval": g.get("interval"),
                "interval_realisations": g.get("interval_realisations"),
                "velocity": g.get("velocity"), "velocity_source": g.get("velocity_source"),
                "l_ext": coherent.get("extinction_length"), "l_ext_interval": coherent.get("extinction_interval"),
                "l_ext_finite": coherent.get("finite"),
            })
    return sorted(rows, key=lambda r: (r["frequency"], r["distance"]))


def spread(rows, frequency) -> float:
    """max l / min l over the rings at `frequency` (Hz) with a result; NaN with fewer than two."""
    ls = [r["l"] for r in rows if r["frequency"] == frequency and r["l"]]
    return max(ls) / min(ls) if len(ls) > 1 else math.nan


def format_map(rows) -> str:
    """The rows as a Markdown table: f, L, v, l (profile and realisation-aware intervals), l_ext."""
    out = ["| f (kHz) | L (mm) | v (m/s) | RTE l (mm) | profile interval | with realisations | "
           "coherent l_ext (mm) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        v = "-" if r["velocity"] is None else f"{r['velocity']:.0f} {r['velocity_source'] or ''}".strip()
        l_ext = _mm(r["l_ext"]) if r["l_ext_finite"] else "no finite value"
        out.append(f"| {r['frequency'] / 1e3:.0f} | {r['distance'] * 1e3:.1f} | {v} | {_mm(r['l'])} | "
                   f"{_interval_mm(r['interval'])} | {_interval_mm(r['interval_realisations'])} | "
                   f"{l_ext} ({_interval_mm(r['l_ext_interval'])}) |")
    return "\n".join(out)
