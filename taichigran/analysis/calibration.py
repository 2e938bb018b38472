"""The calibration of fit.json's intervals (issue 16, item 1): do intervals from a few realisations
cover what the whole ensemble gives?

`interval_coverage(run_dir)` takes a finished run folder with many realisations (scenes/
paper_absorbing_64.toml: 64), fits the whole ensemble once (`fit_run`, the scene's [fit] options,
no sensitivity table) for each receiver group's reference l, then writes sub-run-folders that hold
only `size` realisations (the n // size disjoint subsets first, then random ones up to `count`),
fits each the same way and counts how often its intervals hold the reference: the misfit-profile
`interval` alone and `interval_realisations` (profile and jackknife over realisations combined).
A calibrated 95 % interval covers in about 95 % of subsets. The sub-folders keep the run's
summary.json, so every subset is fitted with the same velocity.
"""
from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path

import numpy as np

from taichigran.analysis.fit_run import fit_run
from taichigran.analysis.uncertainty import coverage, subsets
from taichigran.config.fit import FitConfig, parse_fit_table
from taichigran.io.runfolder import load_summary, load_traces


def _config(summary) -> FitConfig:
    table = (summary.get("scene") or {}).get("fit")
    base = parse_fit_table(table, "summary.json") if isinstance(table, dict) else FitConfig()
    return dataclasses.replace(base, sensitivity=False)


def write_subset(run_dir, keep, out_dir) -> Path:
    """A copy of run folder `run_dir` whose traces.npz holds only the realisations `keep`."""
    traces = load_traces(run_dir)
    rows = np.isin(traces["realisation"], np.asarray(keep))
    per_trace = {k for k, v in traces.items() if np.ndim(v) and len(v) == len(rows)
                 and k not in ("t", "t_raw")}
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez(out_dir / "traces.npz", **{k: (v[rows] if k in per_trace else v) for k, v in traces.items()})
    shutil.copy(Path(run_dir) / "summary.json", out_dir / "summary.json")
    return out_dir


def _groups(result) -> dict:
    """{group: (l, profile interval, realisation-aware interval)} of a fit_run result."""
    return {g["group"]: (g.get("mean_free_path"), g.get("interval"), g.get("interval_realisations"))
            for g in result["groups"]}


def interval_coverage(run_dir, *, size=4, count=None, seed=0) -> dict:
    """Coverage of the reference l (all realisations) by `size`-realisation subsets' intervals, per
    receiver group: {"reference": {group: l m}, "groups": {group: {"profile": ..., "combined": ...}}
    (`uncertainty.coverage`), "pooled": the same over all groups, "n_realisations", "subsets"}."""
    summary = load_summary(run_dir)
    cfg = _config(summary)
    n = int(np.unique(load_traces(run_dir)["realisation"]).size)
    with tempfile.TemporaryDirectory() as tmp:
        reference = _groups(fit_run(write_subset(run_dir, np.arange(n), Path(tmp) / "all"), config=cfg))
        sets = subsets(n, size, count=count, seed=seed)
        fitted = {}
        for i, keep in enumerate(sets):
            fitted[i] = _groups(fit_run(write_subset(run_dir, keep, Path(tmp) / f"s{i}"), config=cfg))
            shutil.rmtree(Path(tmp) / f"s{i}")
    out = {"n_realisations": n, "subset_size": int(size), "subsets": len(sets),
           "reference": {g: v[0] for g, v in reference.items()}, "groups": {}}
    pooled = {"profile": [0, 0], "combined": [0, 0]}
    for g, (l_ref, _, _) in reference.items():
        if l_ref is None:
            continue
        res = {}
        for name, col in (("profile", 1), ("combined", 2)):
            res[name] = coverage(lambda i, g=g, col=col: _interval(fitted[int(i[0])][g][col]), l_ref,
                                 [[i] for i in range(len(sets))])
            pooled[name][0] += res[name]["covered"]
            pooled[name][1] += res[name]["n"]
        out["groups"][g] = res
    out["pooled"] = {k: {"covered": a, "n": b, "coverage": a / b if b else None} for k, (a, b) in pooled.items()}
    return out


def _interval(iv):
    if not iv or any(x is None for x in iv):
        return (float("nan"), float("nan"))
    return (float(iv[0]), float(iv[1]))
