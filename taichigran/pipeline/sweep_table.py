"""The table of a sweep (``OUT/table.csv`` and ``OUT/table.json``): one row per point and receiver
group (and fit model, where the sweep names several), plus the joint fit of all groups; porosity and
coordination averaged over the realisations (``packing.json``); l with its interval, the transport
velocity v the fit used (and where it came from) and v l, which a diffusive envelope constrains better
than l alone; and what the sweep did with the point.
"""
from __future__ import annotations

import csv
import io as _io
import json
from pathlib import Path

TABLE_UNITS = ("SI: m, Hz, m/s; mean_free_path l, l_low, l_high (interval) in m; velocity: the fit's "
               "transport velocity, velocity_source where it came from; v_times_l (m^2/s): what a "
               "diffusive envelope constrains best; action: what this sweep did with the point (ran, "
               "rerun: its scene or code changed since it ran, fitted, kept, failed)")


def collect(grid_keys, tasks: list, finished, actions: dict | None = None) -> dict:
    """One row per point, fit (task["fit"]: {file stem: model}) and fitted group (and the joint fit).
    finished: the labels of the points finished (only their files are read: a point not finished has
    no l); actions: what this sweep did with each point, the column ``action``."""
    rows = []
    for t in tasks:
        folder = Path(t["out"])
        status = "done" if t["label"] in finished else "missing"
        base = {"point": t["label"], **{k: t["point"][k] for k in grid_keys},
                **_packing_columns((read_json(folder / "packing.json") if status == "done" else None) or {})}
        if "source.frequency" not in base:
            base["frequency"] = t["frequency"]
        for stem in t["fit"] or {"fit": None}:
            fit = read_json(folder / f"{stem}.json") if status == "done" else None
            model = {"model": (fit or {}).get("primary_model", t["fit"].get(stem))} if len(t["fit"]) > 1 else {}
            for e in _fit_entries(fit):
                v, l = e.get("velocity"), e.get("mean_free_path")
                e["v_times_l"] = v * l if v is not None and l is not None else None     # m^2/s
                rows.append({**base, **model, **e, "status": status, "action": (actions or {}).get(t["label"])})
    columns = list(dict.fromkeys(k for r in rows for k in r))
    return {"rows": rows, "columns": columns, "csv": _csv_text(rows, columns)}


def _packing_columns(pk: dict) -> dict:
    """Porosity, coordination, grains averaged over the realisations of packing.json; rattlers summed."""
    reals = pk.get("realisations", [])
    if not reals:
        return {}
    mean = lambda key: sum(r[key] for r in reals) / len(reals)
    return dict(porosity=mean("porosity"), mean_coordination=mean("mean_coordination"),
                grains=mean("grains"), realisations=len(reals),
                rattlers_removed=sum(r.get("generation", {}).get("rattlers_removed", 0) for r in reals),
                porosity_spread=max(r["porosity"] for r in reals) - min(r["porosity"] for r in reals))


def _fit_entries(fit: dict | None) -> list[dict]:
    """The columns of each fitted receiver group and of the joint fit (an empty row without a fit)."""
    entries = []
    for g in (fit or {}).get("groups", []):
        interval = g.get("interval") or [None, None]
        entries.append({"group": g.get("name"), "distance": g.get("distance"),
                        "mean_free_path": g.get("mean_free_path"), "l_low": interval[0], "l_high": interval[1],
                        "velocity": g.get("velocity"), "velocity_source": g.get("velocity_source"),
                        "misfit": g.get("misfit"),
                        "flags": " ".join((g.get("result") or {}).get("flags", [])),
                        "warnings": len(g.get("warnings", []))})
    j = (fit or {}).get("joint")
    if j:
        ok = j.get("ok", j.get("mean_free_path") is not None) and not j.get("at_bound", False)
        interval = j.get("interval") or [None, None]
        entries.append({"group": "joint", "distance": None,
                        "mean_free_path": j.get("mean_free_path") if ok else None,
                        "l_low": interval[0] if ok else None, "l_high": interval[1] if ok else None,
                        "velocity": j.get("velocity"), "velocity_source": j.get("velocity_source"),
                        "misfit": j.get("misfit"),
                        "flags": " ".join(j.get("flags", [])), "warnings": len(j.get("warnings", []))})
    return entries or [{"group": None, "distance": None, "mean_free_path": None, "l_low": None,
                        "l_high": None, "velocity": None, "velocity_source": None, "misfit": None, "flags": None,
                        "warnings": None}]


def _csv_text(rows: list, columns: list) -> str:
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if r.get(k) is None else _csv(r.get(k))) for k in columns})
    return buf.getvalue()


def _csv(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def read_json(path: Path):
    """A JSON file, or None when it is missing or not JSON."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def format_table(result: dict, max_rows: int = 60) -> str:
    cols = [c for c in result["columns"] if c not in ("warnings", "status", "velocity", "misfit")]
    lines = ["  ".join(cols)]
    for r in result["rows"][:max_rows]:
        lines.append("  ".join("-" if r.get(c) is None else (f"{r[c]:.4g}" if isinstance(r[c], float)
                                                             else str(r[c])) for c in cols))
    return "\n".join(lines)
