"""Paper figures (matplotlib, Agg): Liu & Hu Fig. 4 for two runs that differ in their boundary.

- Fig. 4(a)/(b) (``fig4ab_wavefield.png``): |v| of both runs at the same time, side by side on one
  fixed log colour scale; axes in mm; source (blue star), receivers (green triangles, R1 labelled)
  and boundary grains (outlined red, as in Fig. 3).
- Fig. 4(c) (``fig4c_receiver1.png``): x velocity (m/s) of Receiver 1 (the receiver in the source's
  +x direction) of both runs against time (µs), with the reflected arrival marked: the first time the
  two traces differ by more than ``5 %`` of the first run's peak (same medium, different boundary:
  before the reflection arrives they agree); and the time of the snapshots (a), (b), by default the
  reflected arrival.

Inputs per run folder: ``frames.npz``, ``traces.npz`` (``t`` [nt] s, ``velocity`` [n_rec, nt, 2] m/s,
``receiver_grain_xy`` [n_rec, 2] m, ``source_xy`` [2] m) and optionally ``summary.json`` (boundary kind
for the panel titles).
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from taichigran.analysis import rte
from taichigran.errors import UserError
from taichigran.geometry.packing import Packing
from taichigran.io.atomic import save_figure
from taichigran.io.paths import check_folder, check_image
from taichigran.io.runfolder import TRACE_KEYS, load_frames, load_npz
from taichigran.viz.movie import scale_samples
from taichigran.viz.raster import ColourScale, Raster, field_values, frame_extent


def boundary_kind(run_dir) -> str | None:
    """``scene.boundary.kind`` from summary.json, or None when there is none to read."""
    try:
        s = json.loads((Path(run_dir) / "summary.json").read_text())
        return str(s["scene"]["boundary"]["kind"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def receiver_one(receiver_xy, source_xy) -> int:
    """Index of Receiver 1: the receiver closest to the +x axis through the source (ties: nearest)."""
    d = np.asarray(receiver_xy, float) - np.asarray(source_xy, float)
    ang = np.abs(np.arctan2(d[:, 1], d[:, 0]))
    return int(np.lexsort((np.hypot(d[:, 0], d[:, 1]), np.round(ang, 3)))[0])


def reflected_arrival(t, va, t_b, vb, threshold=0.05):
    """First time (s) at which trace ``va`` (on ``t``) and ``vb`` (on ``t_b``, interpolated) differ by
    more than ``threshold`` times max|va|; None if they never do."""
    vb_on_a = np.interp(t, t_b, vb, left=np.nan, right=np.nan)
    diff = np.abs(va - vb_on_a)
    peak = np.nanmax(np.abs(va)) if len(va) else 0.0
    hit = np.nonzero(np.nan_to_num(diff) > threshold * peak)[0] if peak > 0 else []
    return float(t[hit[0]]) if len(hit) else None


def divergence_time(fa, fb, level=0.5):
    """First frame time (s) of run a at which the wavefields of two runs on the same grains differ by
    ``level`` (relative L2 norm of the velocity difference): the reflection is then plain to see.
    None when the grains differ or the fields never part that far."""
    if fa["xy"].shape != fb["xy"].shape or not np.allclose(fa["xy"], fb["xy"]):
        return None
    for k, tk in enumerate(fa["t"]):
        kb = int(np.argmin(np.abs(fb["t"] - tk)))
        if abs(fb["t"][kb] - tk) > 1e-3 * max(abs(tk), 1e-30) + 1e-15:
            continue
        va, vb = fa["velocity"][k].astype(float), fb["velocity"][kb].astype(float)
        na = np.linalg.norm(va)
        if na > 0 and np.linalg.norm(va - vb) > level * na:
            return float(tk)
    return None


def _panel(ax, frames, k, scale, size):
    from matplotlib.collections import EllipseCollection

    xy, r = frames["xy"], frames["radius"]
    ext = frame_extent(xy, r, frames["box"])
    raster = Raster(xy, r, ext, size)
    img = scale.palette()[raster.index_image(
        scale.index(field_values("vmag", frames["velocity"][k], frames["displacement"][k])))]
    mm = 1e3
    ax.imshow(img, extent=(ext[0] * mm, ext[2] * mm, ext[1] * mm, ext[3] * mm),
              interpolation="nearest", origin="upper")
    b = np.asarray(frames["boundary"]) > 0
    if b.any():
        ax.add_collection(EllipseCollection(
            2 * r[b] * mm, 2 * r[b] * mm, np.zeros(b.sum()), units="xy", offsets=xy[b] * mm,
            offset_transform=ax.transData, facecolors="none", edgecolors="red", linewidths=0.4))
    rec = xy[np.asarray(frames["receiver_ids"], int)] * mm
    ax.plot(rec[:, 0], rec[:, 1], "^", color="limegreen", mec="k", mew=0.5, ms=6, label="receivers")
    src = xy[int(frames["source_id"])] * mm
    ax.plot(src[0], src[1], "*", color="royalblue", mec="w", mew=0.5, ms=12, label="source")
    ax.set_xlim(ext[0] * mm, ext[2] * mm)
    ax.set_ylim(ext[1] * mm, ext[3] * mm)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_aspect("equal")


def compare_runs(run_a, run_b, out_dir=None, *, time=None, size=800, scale="linear") -> list[Path]:
    """Fig. 4(a)/(b) and 4(c) for runs ``run_a`` (e.g. rigid) and ``run_b`` (e.g. absorbing).

    time: snapshot time in s, within the frames of both runs (UserError otherwise); default: the
    reflected arrival at Receiver 1 (marked in Fig. 4(c)), else the first frame at which the two
    wavefields differ by half their norm (same grains), else mid-record.
    scale: colour scale of |v| ("linear", 0 .. 99.5th percentile of both runs, or "log").
    out_dir: default ``<run_a>/../compare_<a>_<b>``. Returns the two PNG paths.
    """
    run_a, run_b = Path(run_a), Path(run_b)
    out_dir = check_folder(out_dir if out_dir is not None else
                           run_a.resolve().parent / f"compare_{run_a.resolve().name}_{run_b.resolve().name}",
                           "compare --out")
    fa, fb = load_frames(run_a), load_frames(run_b)
    ta, tb = _load_traces(run_a), _load_traces(run_b)
    names = [boundary_kind(run_a) or run_a.name, boundary_kind(run_b) or run_b.name]
    if fa["xy"].shape != fb["xy"].shape or not np.allclose(fa["xy"], fb["xy"]):
        print(f"compare: {run_a} and {run_b} hold different grains ({len(fa['xy'])} and "
              f"{len(fb['xy'])}); the reflected arrival is meaningful for one medium with two "
              "boundaries", file=sys.stderr)
    ia = receiver_one(ta["receiver_grain_xy"], ta["source_xy"])
    ib = receiver_one(tb["receiver_grain_xy"], tb["source_xy"])
    va, vb = ta["velocity"][ia, :, 0], tb["velocity"][ib, :, 0]
    t_refl = reflected_arrival(ta["t"], va, tb["t"], vb)
    if time is not None:
        check_time(time, fa["t"], fb["t"])
    t_snap = time if time is not None else t_refl if t_refl is not None else divergence_time(fa, fb)
    if t_snap is None:
        t_snap = 0.5 * (fa["t"][0] + fa["t"][-1])
    return [_fig4ab(fa, fb, t_snap, names, scale, size, out_dir / "fig4ab_wavefield.png"),
            _fig4c(ta["t"], va, tb["t"], vb, t_refl, t_snap, names, out_dir / "fig4c_receiver1.png")]


def check_time(time: float, *frame_times) -> None:
    """A snapshot time (s) that the frames of every run hold, to half a frame interval; else UserError."""
    lo, hi = max(float(t[0]) for t in frame_times), min(float(t[-1]) for t in frame_times)
    half = 0.5 * min(float(np.median(np.diff(t))) if len(t) > 1 else 0.0 for t in frame_times)
    span = f"the frames of both runs span {lo:g} to {hi:g} s"
    if not math.isfinite(time):
        raise UserError(f"compare --time {time:g}: give a time in s; {span}")
    if time < lo - half or time > hi + half:
        where = "before the first" if time < lo else "after the last"
        raise UserError(f"compare --time {time:g}: {where} frame; {span}")


def _load_traces(run: Path) -> dict:
    tr = load_npz(run / "traces.npz", TRACE_KEYS)
    if tr["velocity"].ndim != 3 or tr["velocity"].shape[1:] != (len(tr["t"]), 2) or len(tr["velocity"]) == 0:
        raise UserError(f"{run / 'traces.npz'}: velocity has shape {tr['velocity'].shape}, "
                        f"expected [n_receivers > 0, {len(tr['t'])}, 2]")
    return tr


def _fig4ab(fa, fb, t_snap, names, scale, size, path) -> Path:
    """Fig. 4(a)/(b): |v| of both runs at the frame nearest `t_snap`, on one colour scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    ka = int(np.argmin(np.abs(fa["t"] - t_snap)))
    kb = int(np.argmin(np.abs(fb["t"] - fa["t"][ka])))
    scale = ColourScale.for_field("vmag", np.concatenate([scale_samples(fa, "vmag"),
                                                          scale_samples(fb, "vmag")]), scale=scale)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), constrained_layout=True)
    for ax, fr, k, letter, name in zip(axes, (fa, fb), (ka, kb), "ab", names):
        _panel(ax, fr, k, scale, size)
        ax.set_title(f"({letter}) {name} boundary, t = {fr['t'][k] * 1e6:.2f} µs")
    axes[0].legend(loc="upper right", fontsize=8, framealpha=0.8)
    norm = LogNorm(scale.vmin, scale.vmax) if scale.kind == "log" else Normalize(0.0, scale.vmax)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=scale.cmap)
    fig.colorbar(sm, ax=axes, shrink=0.85, label="|v| (m/s)")
    written = save_figure(fig, path, dpi=150)
    plt.close(fig)
    return written


def _fig4c(t_a, va, t_b, vb, t_refl, t_snap, names, path) -> Path:
    """Fig. 4(c): Receiver 1 velocity v_x (m/s) of both runs against time (µs), the reflection and the
    time of the snapshots (a), (b) marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6), constrained_layout=True)
    us = 1e6
    ax.plot(t_a * us, va, color="k", lw=1.0, label=f"(a) {names[0]}")
    ax.plot(t_b * us, vb, color="tab:red", lw=1.0, ls="--", label=f"(b) {names[1]}")
    peak = max(np.nanmax(np.abs(va)), np.nanmax(np.abs(vb)))
    if t_refl is not None:
        ax.axvline(t_refl * us, color="0.5", lw=0.8, ls=":")
        ax.annotate(f"reflected arrival, {t_refl * us:.1f} µs", xy=(t_refl * us, 1.02 * peak),
                    xytext=(t_refl * us + 0.04 * (t_a[-1] - t_a[0]) * us, 1.22 * peak),
                    ha="left", va="center", arrowprops=dict(arrowstyle="->", color="0.3"),
                    fontsize=9)
    ax.axvline(t_snap * us, color="tab:blue", lw=0.8, ls="--", label=f"snapshots (a), (b): {t_snap * us:.1f} µs")
    ax.set_ylim(-1.35 * peak, 1.35 * peak)
    ax.set_xlim(max(t_a[0], t_b[0]) * us, min(t_a[-1], t_b[-1]) * us)
    ax.set_xlabel("t (µs)")
    ax.set_ylabel("Receiver 1 velocity $v_x$ (m/s)")
    ax.set_title("Receiver 1 velocity")
    ax.legend(fontsize=8, loc="lower right")
    written = save_figure(fig, path, dpi=150)
    plt.close(fig)
    return written


def rte_figure1(path="rte.png"):
    """Paper Fig. 1: the dimensionless diffuse solution Eq. 3 against tau (a) and gamma (b).

    Writes `path` (format from the suffix) atomically and returns it. Coherent deltas are marked by
    dotted vertical lines at tau = gamma.
    """
    path = check_image(path, "rte")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    tau = np.linspace(0, 20, 4001)[1:]
    for g in (0.5, 1, 2, 5, 10):
        line, = ax_a.plot(tau, rte.energy_density(g, tau, 1.0, 1.0), label=f"γ = {g:g}")
        ax_a.axvline(g, color=line.get_color(), ls=":", lw=0.8)
    ax_a.set(xlabel="dimensionless time τ = vt / l", ylabel="ε = E l² / W", yscale="log",
             ylim=(1e-4, 1), title="(a) against dimensionless time")
    ax_a.legend()
    gamma = np.linspace(0, 20, 4001)[1:]
    for tv in (1, 2, 5, 10, 20):
        ax_b.plot(gamma, rte.energy_density(gamma, tv, 1.0, 1.0), label=f"τ = {tv:g}")
    ax_b.set(xlabel="dimensionless distance γ = r / l", ylabel="ε = E l² / W", yscale="log",
             ylim=(1e-4, 1), title="(b) against dimensionless distance")
    ax_b.legend()
    fig.suptitle("2D radiative transfer, isotropic scattering (Eq. 3, diffuse term; dotted: coherent front)")
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out


def packing_figure(p: Packing, path, *, normal_stiffness: float = 1.0, title: str = "", max_px: int = 1200):
    """PNG of the grains (outlines) and their contacts, coloured and sized by Kn x rest overlap (N)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection, PatchCollection
    from matplotlib.patches import Circle

    x0, y0, x1, y1 = p.box
    aspect = (y1 - y0) / (x1 - x0)
    width_in = 10.0
    fig, ax = plt.subplots(figsize=(width_in, max(0.8 * width_in * aspect, 2.5) + 0.8),
                           layout="constrained")
    ax.add_collection(PatchCollection([Circle(c, r) for c, r in zip(p.xy * 1e3, p.radius * 1e3)],
                                      facecolors="0.93", edgecolors="0.6", linewidths=0.3))
    force = normal_stiffness * p.overlap
    segs = p.xy[p.contacts] * 1e3                       # [M, 2, 2] mm
    if len(segs):
        fmax = float(force.max()) if force.max() > 0 else 1.0
        lc = LineCollection(segs, array=force, cmap="viridis", norm=plt.Normalize(0, fmax),
                            linewidths=0.3 + 2.2 * force / fmax if force.max() > 0 else 0.6)
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="rest contact force Kn x overlap (N)", shrink=0.8)
    ax.add_patch(matplotlib.patches.Rectangle((x0 * 1e3, y0 * 1e3), (x1 - x0) * 1e3, (y1 - y0) * 1e3,
                                              fill=False, edgecolor="k", linewidth=1.0))
    ax.set_xlim(x0 * 1e3 - 0.3, x1 * 1e3 + 0.3)
    ax.set_ylim(y0 * 1e3 - 0.3, y1 * 1e3 + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(title, fontsize=10)
    dpi = min(150, max_px / width_in)
    save_figure(fig, path, dpi=dpi)
    plt.close(fig)
    return Path(path)
