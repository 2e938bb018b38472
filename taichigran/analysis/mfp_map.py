"""Where each transport model holds (issue 16, item 5): l against distance, frequency and model, with
the coherent field's extinction length beside it.

Input: finished run folders of `scenes/paper_map.toml` (one per source frequency: the points of
`scenes/sweep_paper_map.toml`), each with its fits (``fit.json`` and ``fit_<model>.json``: every ring
fitted by one model) and ``summary.json`` (its "coherent" entry). `map_rows` collects one row per ring
and model: frequency (Hz), model, distance (m), l with its intervals (m), the misfit, the velocity used
(m/s) and where it came from, and the coherent P wave's l_ext with its interval (m, one value per
frequency); `format_map` prints them as the table in docs/inversion.md and `format_spreads` the
max / min of l per frequency and model; the figure is `taichigran.viz.map_plot.plot_map`.
"""
from __future__ import annotations

import math

from taichigran.io.runfolder import fit_names, load_fit, load_summary

MODEL_ORDER = {"free": 0, "box": 1, "elastic": 2, "lattice": 3}
PROTOCOL_DISTANCES = (7e-3, 14e-3, 21e-3)    # m: issue 16's rings for "agrees with itself"


def _mm(x):
    return "-" if x is None or not math.isfinite(x) else f"{x * 1e3:.2f}"


def _ratio(x):
    return f"{x:.2f}" if math.isfinite(x) else "-"


def _interval_mm(iv):
    """(low, high) m as "low-high" mm; a missing high after a low (JSON null) is a lower bound."""
    if not iv or iv[0] is None:
        return "-"
    lo, hi = iv
    return f"{_mm(lo)}-{'inf' if hi is None or math.isinf(hi) else _mm(hi)}"


def map_rows(run_dirs) -> list[dict]:
    """One dict per ring, fit model and run folder of `run_dirs` (see the module docstring), sorted by
    frequency, model and distance."""
    rows = []
    for run in run_dirs:
        summary = load_summary(run)
        coherent = (summary.get("coherent") or {}).get("P") or {}
        for name in fit_names(run):
            fit = load_fit(run, name)
            for g in fit.get("groups", []):
                rows.append({
                    "run": str(run), "frequency": float(fit["frequency"]), "distance": g["distance"],
                    "model": fit.get("primary_model", "free"), "misfit": g.get("misfit"),
                    "l": g.get("mean_free_path"), "interval": g.get("interval"),
                    "interval_realisations": g.get("interval_realisations"),
                    "velocity": g.get("velocity"), "velocity_source": g.get("velocity_source"),
                    "l_ext": coherent.get("extinction_length"),
                    "l_ext_interval": coherent.get("extinction_interval"), "l_ext_finite": coherent.get("finite"),
                })
    return sorted(rows, key=lambda r: (r["frequency"], MODEL_ORDER.get(r["model"], 9), r["model"], r["distance"]))


def spread(rows, frequency, model="free", distances=None) -> float:
    """max l / min l over the rings of `model` at `frequency` (Hz) with a result (those at `distances`,
    m, within 1 %, where given); NaN with fewer than two."""
    ls = [r["l"] for r in rows if r["frequency"] == frequency and r["model"] == model and r["l"]
          and (distances is None or any(abs(r["distance"] - d) < 0.01 * d for d in distances))]
    return max(ls) / min(ls) if len(ls) > 1 else math.nan


def format_map(rows) -> str:
    """The rows as a Markdown table: f, model, L, v, l (profile and realisation-aware intervals),
    misfit, l_ext."""
    out = ["| f (kHz) | model | L (mm) | v (m/s) | l (mm) | profile interval | with realisations | misfit | "
           "coherent l_ext (mm) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        v = "-" if r["velocity"] is None else f"{r['velocity']:.0f} {r['velocity_source'] or ''}".strip()
        l_ext = _mm(r["l_ext"]) if r["l_ext_finite"] else "no finite value"
        misfit = "-" if r["misfit"] is None else f"{r['misfit']:.3f}"
        out.append(f"| {r['frequency'] / 1e3:.0f} | {r['model']} | {r['distance'] * 1e3:.1f} | {v} | {_mm(r['l'])} | "
                   f"{_interval_mm(r['interval'])} | {_interval_mm(r['interval_realisations'])} | {misfit} | "
                   f"{l_ext} ({_interval_mm(r['l_ext_interval'])}) |")
    return "\n".join(out)


def format_spreads(rows) -> str:
    """max / min of l over all rings and over those at 7, 14 and 21 mm, per frequency and model."""
    out = ["| f (kHz) | model | max / min, all rings | max / min, 7 / 14 / 21 mm |", "|---|---|---|---|"]
    for f, m in dict.fromkeys((r["frequency"], r["model"]) for r in rows):
        a, b = spread(rows, f, m), spread(rows, f, m, PROTOCOL_DISTANCES)
        out.append(f"| {f / 1e3:.0f} | {m} | {_ratio(a)} | {_ratio(b)} |")
    return "\n".join(out)
