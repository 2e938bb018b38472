"""The run's viewer page, ``viewer.html``: one self-contained HTML file (no server, no network) that
shows the wavefield with a time slider, the field switch and a fixed colour bar, the receiver traces
and energy envelopes with a cursor at the slider's time, and, when the run has ``fit.json``, the
fitted Eq. 2 envelope over the data with the mean free path l and its interval (docs/viewer.md).

Packing (measured in docs/viewer.md, 20-30 times smaller than one palette PNG per frame):

- the rasteriser's pixel map (``Raster.ids``: the grain under each pixel, grains at rest), once, as
  an RGB PNG holding the 24-bit grain index;
- per field, each frame's palette index per grain (``ColourScale.index``, one byte per grain), the
  frames as rows of one greyscale PNG; the browser decodes it and colours the pixels in a canvas;
- traces [n_rec, nt, 2] (m/s) and envelopes [n_rec, nt] (J) as little-endian float32, base64.

A size budget (bytes of the page) keeps every k-th frame, and drops fields from the end of
``VIEW_FIELDS`` when fewer than ``MIN_FRAMES`` frames would be left; the page says what it left out.
Envelopes: kinetic energy 1/2 m |v|^2 of each receiver grain (J; |v|^2 in m^2/s^2 without a grain
mass) smoothed over one source period. Fit overlay: the group's envelope as ``fit_run`` built it and
W E(l) of Eq. 2 rebuilt from fit.json's numbers (l, v, smoothing, ln W, b) with ``taichigran.rte``.
"""
from __future__ import annotations

import base64
import io
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from taichigran.analysis import envelope as env
from taichigran.analysis import rte
from taichigran.errors import UserError
from taichigran.io.atomic import save_text
from taichigran.io.runfolder import load_fit, load_frames, load_summary, load_traces
from taichigran.viz.movie import scale_samples
from taichigran.viz.raster import BACKGROUND, FIELDS, ColourScale, Raster, field_values, frame_extent

VIEW_FIELDS = ("vmag", "vx", "vy", "umag", "ux", "uy")   # in the order they are dropped last to first
DEFAULT_BUDGET = 4_000_000     # bytes of the page
MIN_FRAMES = 25                # fewer frames than this: drop a field instead
MAX_TRACE_SAMPLES = 4000       # traces longer than this are decimated for the plot
TIME_BYTES = 28                # a kept frame's time and index in the page's data
PNG_COLUMNS = 4096             # grains per PNG row (browsers cap a canvas side near 32k px)
TEMPLATE = Path(__file__).with_name("viewer_template.html")


def _png_b64(array, mode) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array), mode).save(buf, format="PNG", optimize=True)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _f32_b64(array) -> str:
    return base64.b64encode(np.ascontiguousarray(array, "<f4").tobytes()).decode("ascii")


def pixel_map(raster: Raster) -> str:
    """The grain index of each pixel [H, W] (background = N) as a base64 RGB PNG, 24 bits per pixel."""
    ids = raster.ids.astype(np.uint32)
    rgb = np.stack([(ids >> 16) & 255, (ids >> 8) & 255, ids & 255], axis=-1).astype(np.uint8)
    return _png_b64(rgb, "RGB")


def field_rows(index, columns=PNG_COLUMNS) -> np.ndarray:
    """Palette indices [nk, N] (uint8) as rows of a greyscale image: each frame takes
    ceil(N / columns) rows, zero-padded."""
    nk, n = index.shape
    cols = min(n, columns)
    rows = -(-n // cols)
    out = np.zeros((nk, rows * cols), np.uint8)
    out[:, :n] = index
    return out.reshape(nk * rows, cols)


def encode_field(frames, field, scale: ColourScale, ks) -> dict:
    """One field's frames ``ks`` (indices into frames.npz) for the page: palette, colour bar, PNG."""
    index = np.stack([scale.index(field_values(field, frames["velocity"][k], frames["displacement"][k]))
                      for k in ks])
    rows = field_rows(index)
    return {"name": field, "label": scale.label, "kind": scale.kind, "vmin": scale.vmin,
            "vmax": scale.vmax, "palette": base64.b64encode(scale.palette().tobytes()).decode("ascii"),
            "ticks": [[v, pos] for v, pos in scale.ticks()], "rows": rows.shape[0] // len(ks),
            "columns": rows.shape[1], "png": _png_b64(rows, "L")}


def _ordinal(k):
    return f"{k}{'th' if 10 <= k % 100 <= 20 else {1: 'st', 2: 'nd', 3: 'rd'}.get(k % 10, 'th')}"


def pack_fields(frames, fields, budget) -> tuple[list, list, list]:
    """(encoded fields, frame indices kept, notes on what was left out) within ``budget`` bytes.

    The stride k (every k-th frame) comes from a first encoding's bytes per frame, then grows until
    the fields fit; a field is dropped (from the end) while the stride would leave < MIN_FRAMES."""
    nf, n = frames["velocity"].shape[:2]
    fields = [f for f in fields if f in FIELDS] or ["vmag"]
    scales = {f: ColourScale.for_field(f, scale_samples(frames, f)) for f in fields}
    probe = list(range(0, nf, max(1, math.ceil(nf * n * len(fields) / max(8 * budget, 1)))))
    first = {f: encode_field(frames, f, scales[f], probe) for f in fields}
    per_frame = {f: len(first[f]["png"]) / len(probe) for f in fields}
    fixed = {f: len(json.dumps({**first[f], "png": ""})) for f in fields}
    def stride():  # from the first encoding's bytes per frame; TIME_BYTES: a frame's time and index
        room = budget - sum(fixed[f] for f in fields)
        return max(1, math.ceil(nf * (sum(per_frame[f] for f in fields) + TIME_BYTES) / room)) if room > 0 else nf

    dropped, k = [], stride()
    while True:
        ks = list(range(0, nf, k))
        if len(fields) > 1 and len(ks) < min(MIN_FRAMES, nf):
            dropped.insert(0, fields.pop())
            k = stride()
            continue
        packed = [encode_field(frames, f, scales[f], ks) for f in fields]
        if len(json.dumps(packed)) + TIME_BYTES * len(ks) <= budget or len(ks) <= 2:
            break
        k += 1
    notes = []
    if k > 1:
        notes.append(f"every {_ordinal(k)} frame ({len(ks)} of {nf})")
    if dropped:
        notes.append("fields " + ", ".join(FIELDS[f][0] for f in dropped))
    return packed, ks, notes


def _names(summary, groups) -> list[str]:
    """Receiver names: the scene's group name, with the member number when a group has several."""
    recs = (summary.get("scene") or {}).get("receivers") or []
    out, seen = [], {}
    for g in groups:
        g = int(g)
        name = recs[g].get("name") if g < len(recs) and isinstance(recs[g], dict) else None
        seen[g] = seen.get(g, 0) + 1
        size = int(np.sum(np.asarray(groups) == g))
        out.append((name or f"group {g}") + (f" #{seen[g]}" if size > 1 else ""))
    return out


def _frequency(traces, summary):
    f = traces.get("frequency")
    if f is None:
        f = ((summary.get("scene") or {}).get("source") or {}).get("frequency")
    return float(np.asarray(f)) if f is not None and float(np.asarray(f)) > 0 else None


def _mass(summary):
    m = summary.get("grain_mass")
    return float(m) if isinstance(m, (int, float)) and m > 0 else None


def trace_data(tr, summary, raster) -> dict | None:
    """Receiver traces ``tr`` (traces.npz) and their envelopes for the plots (None without traces)."""
    if tr is None:
        return None
    t, vel = np.asarray(tr["t"], float), np.asarray(tr["velocity"], float)
    n_rec, nt = vel.shape[:2]
    dt = float(np.mean(np.diff(t))) if nt > 1 else 1.0
    frequency, mass = _frequency(tr, summary), _mass(summary)
    n_smooth = env.smoothing_window(1.0, frequency, dt) if frequency else 1
    energy = env.moving_average(env.kinetic_energy(vel, mass), n_smooth)
    step = max(1, math.ceil(nt / MAX_TRACE_SAMPLES))
    groups = np.asarray(tr["receiver_group"]).astype(int)
    col, row = raster.to_pixel(np.asarray(tr["receiver_grain_xy"], float))
    real = np.asarray(tr.get("realisation", np.zeros(n_rec)), int)
    return {"t": _f32_b64(t[::step]), "nt": len(t[::step]), "n": n_rec, "step": step,
            "velocity": _f32_b64(vel[:, ::step]), "envelope": _f32_b64(np.nan_to_num(energy[:, ::step])),
            "envelope_unit": "J" if mass else "m^2/s^2",
            "names": _names(summary, groups), "group": groups.tolist(),
            "pixel": np.round(np.stack([col, row], 1), 2).tolist(), "on_map": (real == 0).tolist()}


def fit_model(fit, t, geometry, dt):
    """W E(t; l) of Eq. 2 at ``t`` [n] (s) from one fit of fit.json: l its best point, v, the boxcar
    of the smoothing (``dt`` when unsmoothed), ln W, absorption b; the mean over the group's receivers
    (free space: ``geometry["distances"]``; box: images of ``geometry["source"]`` in ``geometry["box"]``)."""
    l, v, w = fit.get("best"), fit.get("velocity"), fit.get("log_source") or []
    if not (l and v and w):
        return None
    b = fit.get("absorption") or 0.0
    b_in = max(b, 0.0)  # Eq. 2 takes b >= 0; a negative fitted b stays a factor exp(-b t)
    window = fit.get("smoothing") or dt
    if fit.get("model") == "box":
        e = np.mean([rte.box_energy_density(r, t, l, v, geometry["source"], geometry["box"], window=window,
                                            absorption=b_in) for r in geometry["receivers"]], axis=0)
    else:
        e = np.mean([rte.smoothed_energy_density(d, t, l, v, window, b_in) for d in geometry["distances"]],
                    axis=0)
    return math.exp(w[0]) * e * np.exp(-(b - b_in) * t)


def _geometry(tr, summary, idx) -> dict:
    """What Eq. 2 needs for the receivers ``idx``: distances (m) for free space; receivers, source (m)
    from the box corner and the box (width, height) (m) for the images."""
    box = summary.get("box") or [0.0, 0.0, 1.0, 1.0]
    origin = np.asarray(box[:2], float)
    return {"distances": np.asarray(tr["receiver_distance"], float)[idx],
            "receivers": np.asarray(tr["receiver_grain_xy"], float)[idx] - origin,
            "source": np.asarray(tr["source_xy"], float) - origin, "box": (box[2] - box[0], box[3] - box[1])}


def _model_entry(name, f, entry, t, step, geometry) -> dict:
    """One model of a group's fit for the page: l, interval, flags and its curve over its window."""
    win = f.get("window") or entry.get("window")
    sel = np.flatnonzero((t >= win[0]) & (t <= win[1]))[::step] if win and None not in win else []
    curve = fit_model(f, t[sel], geometry, float(t[1] - t[0])) if len(sel) else None
    return {"model": name, "primary": name == entry.get("model"), "mean_free_path": f.get("mean_free_path"),
            "interval": f.get("interval"), "velocity": f.get("velocity"), "misfit": f.get("misfit"),
            "flags": f.get("flags", []), "error": f.get("error"), "window": win,
            "t": _f32_b64(t[sel]) if curve is not None else None,
            "curve": _f32_b64(curve) if curve is not None else None}


def fit_data(run_dir, tr, summary) -> dict | None:
    """The fit of fit.json drawn over the data: per group the smoothed group envelope the fit saw (the
    envelope kind, band-pass and smoothing of fit.json) and each model's curve over its window, with l,
    its interval and the flags (None without fit.json)."""
    if tr is None or not (Path(run_dir) / "fit.json").is_file():
        return None
    fit = load_fit(run_dir)
    t = np.asarray(tr["t"], float)
    dt = float(np.mean(np.diff(t)))
    band = fit.get("bandpass")
    energy = env.envelope(tr["velocity"], dt, mass=_mass(summary), quadrature=fit.get("envelope") == "quadrature",
                          band=tuple(band) if band else None)
    ids, group_energy, members = env.group_average(energy, tr["receiver_group"])
    step = max(1, math.ceil(len(t) / MAX_TRACE_SAMPLES))
    groups = []
    for entry in fit.get("groups", []):
        i = int(np.searchsorted(ids, entry.get("group", -1)))
        if i >= len(ids) or ids[i] != entry.get("group"):
            continue
        geometry = _geometry(tr, summary, members[i])
        data = env.moving_average(group_energy[i], env.smoothing_samples(entry.get("smoothing") or 0.0, dt))
        groups.append({"group": int(ids[i]), "name": entry.get("name", ""), "members": members[i].tolist(),
                       "distance": entry.get("distance"), "velocity_source": entry.get("velocity_source"),
                       "data": _f32_b64(np.nan_to_num(data[::step])), "warnings": entry.get("warnings", []),
                       "models": [_model_entry(name, f, entry, t, step, geometry)
                                  for name, f in (entry.get("fits") or {}).items()]})
    return {"groups": groups, "warnings": fit.get("warnings", []), "joint": fit.get("joint")}


def _page(data: dict) -> str:
    text = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    return TEMPLATE.read_text(encoding="utf-8").replace("/*VIEWER_DATA*/", text)


def build_page(run_dir, *, size=512, budget=DEFAULT_BUDGET, fields=VIEW_FIELDS, fps=20) -> tuple[str, dict]:
    """The viewer page of ``run_dir`` as a string, and what it holds (frames, fields, notes, bytes)."""
    run_dir = Path(run_dir)
    frames = load_frames(run_dir, lazy=True)   # only the frames the page shows are read
    summary = load_summary(run_dir) if (run_dir / "summary.json").is_file() else {}
    tr = load_traces(run_dir) if (run_dir / "traces.npz").is_file() else None
    raster = Raster(frames["xy"], frames["radius"], frame_extent(frames["xy"], frames["radius"], frames["box"]),
                    size)
    src = raster.to_pixel(frames["xy"][int(frames["source_id"])])
    data = {"title": str((summary.get("scene") or {}).get("name") or run_dir.name), "fps": fps,
            "width": raster.shape[1], "height": raster.shape[0], "grains": raster.n, "background": BACKGROUND,
            "extent_mm": [1e3 * x for x in raster.extent], "px_per_mm": raster.px_per_m * 1e-3,
            "pixels": pixel_map(raster), "source_pixel": [round(float(src[0]), 2), round(float(src[1]), 2)],
            "traces": trace_data(tr, summary, raster), "fit": fit_data(run_dir, tr, summary)}
    fixed = len(_page({**data, "fields": [], "t": [], "frames": [], "notes": []}).encode())
    if fixed >= budget:
        raise UserError(f"{run_dir}: the page without frames already takes {fixed / 1e6:.2f} MB, over the "
                        f"budget of {budget / 1e6:.2f} MB; give a larger --budget")
    room = budget - fixed - 200
    while True:  # the notes and number formats are only known once packed: shrink the room if over
        packed, ks, notes = pack_fields(frames, fields, room)
        if data["traces"] and data["traces"]["step"] > 1:
            notes.append(f"trace samples: the plots show every {_ordinal(data['traces']['step'])}")
        data.update(fields=packed, frames=ks, t=[float(frames["t"][k]) for k in ks], notes=notes,
                    frames_total=len(frames["t"]), budget=budget)
        page = _page(data)
        over = len(page.encode()) - budget
        if over <= 0 or len(ks) <= 2:
            break
        room -= over
    info = {"frames": len(ks), "frames_total": len(frames["t"]), "fields": [p["name"] for p in packed],
            "notes": notes, "bytes": len(page.encode())}
    return page, info


def write_viewer(run_dir, *, out=None, size=512, budget=DEFAULT_BUDGET, fields=VIEW_FIELDS, fps=20,
                 progress=True) -> Path:
    """Write ``viewer.html`` (or ``out``) for ``run_dir``; see the module docstring. budget in bytes."""
    t0 = time.perf_counter()
    page, info = build_page(run_dir, size=size, budget=budget, fields=fields, fps=fps)
    path = save_text(Path(out) if out else Path(run_dir) / "viewer.html", page)
    if progress:
        left = f"; left out: {'; '.join(info['notes'])}" if info["notes"] else ""
        print(f"viewer: {path} ({info['bytes'] / 1e6:.2f} MB, {info['frames']} frames, "
              f"{len(info['fields'])} fields{left}; {time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return path


def write_scene_viewer(run_dir, *, progress=True) -> Path | None:
    """viewer.html beside a scene run's movie, within the default budget; a run whose page cannot fit
    (its traces alone over the budget) says so in one line and goes on without it."""
    try:
        return write_viewer(run_dir, progress=progress)
    except UserError as err:
        print(f"viewer: not written ({err}); try render RUN_DIR --format html --budget MB", file=sys.stderr)
        return None
