"""The ensemble of a run (issue 16): the coherent field of its traces, the velocity a fit of a
disordered packing uses, and intervals of the fit that see the realisation-to-realisation scatter.

- `measure_run`: P and S phase and group velocity and the extinction length l_ext of the coherent
  field (`taichigran.analysis.coherent`) from a run's traces and scene, for summary.json.
- `format_coherent`: its lines in the printed summary.
- `fit_velocity`: the transport velocity for the fit of a packing other than the perfect lattice,
  the coherent P wave's group velocity (m/s) where it was measured (its phase velocity where the
  group velocity's interval is too wide).
- `extinction`, `fit_extras`: the coherent l_ext as fit.json sets it beside the RTE's l.
- `group_interval`: fit.json's realisation-aware interval of one receiver group.
- `realisation_interval`: a fit's interval widened by the jackknife over realisations
  (`taichigran.analysis.uncertainty`): l is fitted to the average over the realisations kept,
  leaving one realisation (or one of 16 blocks) out at a time.
- `coverage_check`: the calibration of those intervals on a large ensemble: intervals from small
  subsets (4 realisations) against the whole ensemble's l.

Units: SI (m, s, m/s, Hz).
"""
from __future__ import annotations

import math

import numpy as np

from taichigran.analysis import coherent
from taichigran.analysis.uncertainty import combine, coverage, jackknife, subsets

SPEED_BRACKET = (0.5, 1.05)     # each wave's window speeds, in units of its Eq. 10 speed
METHOD = ("coherent field (the realisation average at each receiver), per wave on the rays within "
          "22.5 degrees of the force (P, radial) or its normal (S, transverse), or, for a random "
          "packing with rings of 8 or more receivers around the source, each ring projected on the "
          "point force's radiation pattern (P: cos, S: -sin of the angle from the force): phase and group "
          "velocity at the source frequency from the phase of its spectrum against distance, l_ext "
          "from its amplitude's decay beyond 2D spreading, exp(-r / 2 l_ext); jackknife intervals")


def is_perfect_lattice(scene: dict) -> bool:
    """A hexagonal packing without vacancies: no scatterers (its one realisation is its ensemble)."""
    packing = scene.get("packing") or {}
    return packing.get("kind", "hexagonal") == "hexagonal" and not packing.get("vacancy_fraction")


def measure_run(traces: dict, scene: dict, theory: dict, box=None) -> dict:
    """The coherent field of a run: {"method", "deterministic", "realisations", "P": {...}, "S": {...}}
    (each wave as `coherent.CoherentWave.to_dict`). traces: traces.npz's arrays; scene: the scene
    as resolved (summary.json "scene"); theory: summary.json "theory" (Eq. 10 speeds bracket the
    windows); box (x0, y0, x1, y1) m: rigid walls end the windows before their first echo."""
    src = scene["source"]
    lo, hi = SPEED_BRACKET
    speeds = {w: (lo * theory[key], hi * theory[key]) for w, key in (("P", "vp_eq10"), ("S", "vs_eq10"))
              if theory.get(key)}
    n_traces = len(traces["receiver_distance"])
    realisation = np.asarray(traces.get("realisation", np.zeros(n_traces, int)))
    rigid = (scene.get("boundary") or {}).get("kind") == "rigid"
    deterministic = is_perfect_lattice(scene)
    waves = coherent.measure(traces["t"], traces["velocity"], realisation=realisation,
                             receiver_xy=traces["receiver_xy"], receiver_distance=traces["receiver_distance"],
                             source_xy=traces["source_xy"], direction=src["direction"],
                             frequency=src["frequency"], delay=src["delay"], speeds=speeds,
                             box=box if rigid else None, deterministic=deterministic,
                             isotropic=(scene.get("packing") or {}).get("kind") == "random")
    out = {w: c.to_dict() for w, c in waves.items()}
    if deterministic and "S" in out and theory.get("vs_group_source_frequency") is None:
        out["S"] = {**out["S"], **{k: None for k in ("phase_velocity", "group_velocity", "extinction_length")},
                    "notes": ["the lattice has no S branch at the source frequency across the force "
                              "(lattice theory): what arrives there is no S wave"]}
    return {"method": METHOD, "deterministic": deterministic, "realisations": int(np.unique(realisation).size),
            **out}


def format_coherent(coherent_run: dict | None) -> list[str]:
    """The printed summary's lines for `measure_run`'s dict: per wave v_phase, v_group, l_ext (or why
    not), with intervals; none without a measurement."""
    lines = []
    for w in ("P", "S"):
        c = (coherent_run or {}).get(w)
        if not c:
            continue

        def val(x, iv, scale=1.0, unit="m/s", fmt=".0f"):
            if x is None:
                return "-"
            if iv and iv[0] is not None:
                hi = "inf" if iv[1] is None else f"{iv[1] * scale:{fmt}}"
                return f"{x * scale:{fmt}} ({iv[0] * scale:{fmt}}-{hi}) {unit}"
            return f"{x * scale:{fmt}} {unit}"

        l_ext = (val(c["extinction_length"], c["extinction_interval"], 1e3, "mm", ".2f") if c["finite"]
                 else "no finite value")
        line = (f"  coherent {w}: phase {val(c['phase_velocity'], c['phase_velocity_interval'])}, group "
                f"{val(c['group_velocity'], c['group_velocity_interval'])}, l_ext {l_ext}")
        lines.append(line + (f" ({c['notes'][0].split(';')[0]})" if c["notes"] and not c["finite"] else ""))
    return lines


GROUP_SPAN_MAX = 1.5    # a group velocity whose 95 % interval spans more than this factor gives way to the phase
SPAN_MAX = 2.0          # a velocity whose interval spans more than this factor (or is open) is not used


def fit_velocity(summary: dict):
    """(v m/s, interval, label) for the fit of a packing other than the perfect lattice: the coherent
    P group velocity of summary["coherent"] (label "coherent"); where its interval spans more than a
    factor GROUP_SPAN_MAX (an arrival picked at two or three distances) and the phase velocity's is
    narrower, the phase velocity (label "coherent phase", which says why). Neither is used where its
    interval is open or spans more than SPAN_MAX. (None, None, why not) where there is none."""
    if is_perfect_lattice(summary.get("scene") or {}):
        return None, None, "perfect lattice: its own dispersion relation gives the velocity"
    p = (summary.get("coherent") or {}).get("P") or {}
    speeds = {kind: (p.get(f"{kind}_velocity"), p.get(f"{kind}_velocity_interval") or [None, None])
              for kind in ("group", "phase")}
    found = {kind: v for kind, (v, _) in speeds.items() if isinstance(v, (int, float)) and v > 0 and math.isfinite(v)}
    span = {kind: _span(speeds[kind][1]) for kind in found}
    ok = {kind: v for kind, v in found.items() if span[kind] <= SPAN_MAX}
    if not ok:
        notes = "; ".join(p.get("notes") or []) or ("no coherent measurement in summary.json" if not found else "")
        loose = ", ".join(f"{kind} {found[kind]:.4g} m/s, interval a factor {span[kind]:.3g}" for kind in found)
        return None, None, "no measured P group velocity (" + "; ".join(
            x for x in (notes, loose and f"too loose to use: {loose}") if x) + ")"
    if "group" in ok and (span["group"] <= GROUP_SPAN_MAX or "phase" not in ok or span["phase"] >= span["group"]):
        return float(ok["group"]), speeds["group"][1], "coherent"
    return float(ok["phase"]), speeds["phase"][1], (
        f"coherent phase (the P group velocity's interval spans a factor {span.get('group', math.inf):.3g}, "
        f"its phase velocity's {span['phase']:.3g})")


def _span(interval) -> float:
    """hi / lo of an interval (inf where it is open)."""
    lo, hi = interval
    ok = all(isinstance(x, (int, float)) and math.isfinite(x) for x in (lo, hi)) and lo > 0
    return hi / lo if ok else math.inf


def per_realisation(idx, realisation):
    """The traces `idx` of one receiver group split by realisation: a list of index arrays."""
    idx = np.asarray(idx)
    real = np.asarray(realisation)[idx]
    return [idx[real == k] for k in np.unique(real)]


def realisation_interval(fit_l, n, value, profile, confidence=0.95) -> dict:
    """The interval of l = `value` (m) widened by the realisation scatter.

    fit_l(keep) -> l (m, NaN: no result) fits the average over realisations `keep`; profile: the
    misfit-profile interval of the fit of all n. Returns {"interval_realisations": (low, high) m,
    the profile and the jackknife combined, "realisation_spread": the jackknife
    (uncertainty.Spread.to_dict)}."""
    spread = jackknife(fit_l, n, confidence=confidence) if n > 1 else None
    if spread is None or not math.isfinite(spread.se):
        why = "one realisation" if n < 2 else "a leave-out fit had no result"
        return {"interval_realisations": list(profile), "realisation_spread": {
            "n_units": int(n), "method": "none",
            "note": f"{why}: the interval leaves out the realisation-to-realisation scatter"}}
    return {"interval_realisations": list(combine(value, profile, spread, confidence)),
            "realisation_spread": spread.to_dict()}


def group_interval(entry: dict, idx, realisation, fit_l) -> dict:
    """fit.json's realisation-aware interval of one receiver group (entry: its fit.json entry, idx its
    traces, realisation [n_traces] or None). fit_l(traces) -> l (m) refits the group's mean envelope
    of those traces. {} when the group has no mean free path."""
    if entry.get("mean_free_path") is None:
        return {}
    parts = per_realisation(idx, np.zeros(int(np.max(idx)) + 1, int) if realisation is None else realisation)
    return realisation_interval(lambda keep: fit_l(np.concatenate([parts[k] for k in keep])), len(parts),
                                entry["mean_free_path"], entry["interval"])


def fit_extras(summary: dict, groups: list) -> dict:
    """What fit.json adds from the coherent field: "coherent" (summary.json's) and "extinction_length"
    (`extinction`), the latter also set in each group's entry beside its mean free path."""
    ext = extinction(summary.get("coherent"))
    for g in groups:
        g["extinction_length"] = ext["value"]
    return {"coherent": summary.get("coherent"), "extinction_length": ext}


def extinction(coherent_run: dict | None) -> dict:
    """The coherent P wave's l_ext for fit.json, beside the RTE's l: {"value" m or None, "interval",
    "finite", "note"} from `measure_run`'s dict (None: not measured)."""
    p = (coherent_run or {}).get("P") or {}
    if not p:
        return {"value": None, "interval": [None, None], "finite": False, "note": "not measured"}
    notes = p.get("notes") or []
    return {"value": p.get("extinction_length") if p.get("finite") else None,
            "interval": p.get("extinction_interval"), "finite": bool(p.get("finite")),
            "note": notes[0] if notes else "coherent P wave, exp(-r / 2 l_ext) beyond 2D spreading"}


def coverage_check(fit_group, n, *, size=4, count=None, confidence=0.95, seed=0) -> dict:
    """How often intervals from `size`-realisation subsets cover the n-realisation l.

    fit_group(keep) -> (l, (low, high)) fits the average over realisations `keep` (the profile
    interval). Subsets: the n // size disjoint ones, then random ones up to `count`. Returns the
    reference l and, for the profile interval, the jackknife alone and the two combined, the
    coverage (`uncertainty.coverage`)."""
    cache = {}

    def fitted(keep):
        key = tuple(int(k) for k in keep)
        if key not in cache:
            cache[key] = fit_group(np.asarray(keep))
        return cache[key]

    reference = fitted(np.arange(n))[0]

    def spread(idx):
        return jackknife(lambda i: fitted(idx[i])[0], len(idx), confidence=confidence)

    def combined(idx):
        value, profile = fitted(idx)
        return tuple(combine(value, profile, spread(idx), confidence))

    sets = subsets(n, size, count=count, seed=seed)
    values = np.array([fitted(s)[0] for s in sets], float)
    return {"reference": reference, "n_realisations": int(n), "subset_size": int(size), "subsets": len(sets),
            "subset_l": [float(np.nanmin(values)), float(np.nanmedian(values)), float(np.nanmax(values))],
            "profile": coverage(lambda s: fitted(s)[1], reference, sets),
            "jackknife": coverage(lambda s: spread(s).interval, reference, sets),
            "combined": coverage(combined, reference, sets)}
