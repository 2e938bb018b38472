"""`python -m taichigran absorption`: how much of a plane wave each absorbing boundary takes, against
incidence angle and frequency (issue 5; docs/absorption.md; docs/model.md, 'Matched dashpot' to
'Energy or amplitude').

Method. A strip of the scene's triangular lattice, one lattice period wide along the boundary face with
Bloch-periodic sides (u(x + P t) = u(x) exp(i q_t P)), so that a plane wave of any tangential
wavenumber q_t, i.e. any incidence angle, is exact and laterally infinite, at the cost of 2 grains per
lattice spacing of depth. The face is either the left edge (normal x, along a bond) or the bottom edge
(normal y, perpendicular to the bonds). The boundary under test is built by the same code a scene
uses (`taichigran.geometry.layer`, the dashpot rule of `taichigran.simulation.model`) on that face; the
other end is free.

The initial state is a Gaussian packet of one lattice eigenmode (P-like or S-like branch of
D(q) = (2k/m) sum_j (1 - cos(a q.e_j)) e_j e_j^T) of centre frequency f and phase direction theta from
the face normal, moving into the face:
    u(x, t) = p A(xi - v_g,xi t) exp(i (q.x - omega t)),   A(xi) = exp(-(xi - xi_c)^2 / (2 sigma^2)),
xi the depth into the region, sigma = `sigma_wavelengths` wavelengths 2 pi / |q|, p the polarisation,
v_g the group velocity, omega the leapfrog's own frequency. The reflected field is the difference
between that run and a reference run in a strip whose region continues beyond the face far enough that
nothing comes back in time; its energy, kinetic 1/2 m |v|^2 plus potential 1/2 k |n.(u_j - u_i)|^2 of
the region's grains and contacts, is maximal once everything reflected has left the face. So

    absorbed = 1 - E_reflected / E_incident          (energy, all reflected modes, P and S)
    |R|      = sqrt(E_reflected / E_incident)        (amplitude reflection coefficient, rms)

The pieces: the plane wave and its packet are `physics.lattice`'s, the strip `geometry.strip`'s, the time
stepping the NumPy reference stepper `simulation.reference.integrate` (the solver's scheme for complex
Bloch fields, checked against the Taichi solver in the tests). `pipeline.receiver1` reproduces the paper's
own measurement (Fig. 3, Receiver 1) with the Taichi solver. Units SI; angles in degrees on the command line.
"""
from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from taichigran.config import scene as scene_mod
from taichigran.config.scene import Material
from taichigran.errors import UserError
from taichigran.geometry.strip import FACES, TABLE1, Strip, face_geometry, grains, plane_wave, strip
from taichigran.io.atomic import save_json, save_text
from taichigran.io.paths import check_file, check_folder, check_image
from taichigran.physics import absorber, lattice
from taichigran.physics.lattice import WAVES
from taichigran.pipeline.receiver1 import receiver1, receiver1_scene
from taichigran.progress import Progress
from taichigran.simulation.reference import integrate
from taichigran.viz.absorption_plot import absorption_figure

# The rigid face reflects all the energy that reaches it: a measurement whose rigid run returns less
# than 1 - CLOSURE_TOLERANCE of the packet's energy in time (packets straddling a band edge, where
# part of the spectrum is slow or evanescent) is repeated with narrower-band packets, and flagged
# unreliable and left out of worst cases if still off.
CLOSURE_TOLERANCE = 0.02
# Time step of the plane-wave runs, as a fraction of the critical step: the boundaries' absorption hardly
# depends on it (against 0.1, the scenes' default: dashpot within 0.15, Eq. 11 within 0.4, the layer
# within 0.0003 percentage points at 100-600 kHz), and 0.5 is 5 times cheaper.
MEASURE_DT_SAFETY = 0.5
OUT = Path("runs/absorption")     # the default output folder; `--out media` refreshes the committed figures
RETRY_SIGMA = (3.0, 8.0)         # such a measurement is repeated with packets this much longer


def _layer(material: Material, layer_grains, layer_damping) -> tuple[int, float]:
    """The layer's grains and gamma_max / sqrt(Kn/m): as given, else the scene defaults for Table 1's
    400 kHz source."""
    k, m, D = grains(material)
    grains0, damping0 = absorber.defaults(400e3, D, k, m)
    return (grains0 if layer_grains is None else layer_grains), (damping0 if layer_damping is None else layer_damping)


# ----------------------------------------------------------------------------------------------
# One plane wave into each boundary


@dataclass(frozen=True)
class Window:
    """Sizes and times of one measurement (SI): the packet's width `sigma` and starting depth `xi_c`,
    its group speed `v_in` into the face, the region's `depth`, the reference strip's extension
    `ext_cells` (lattice spacings), the step `dt`, the number of `steps` and the `frames` (steps) at
    which the reflected energy is read."""
    sigma: float
    xi_c: float
    v_in: float
    depth: float
    ext_cells: int
    dt: float
    steps: int
    frames: list


def _window(w: lattice.Wave, normal, spacing_d: float, layer_length: float, material: Material,
            sigma_wavelengths: float, dt_safety) -> Window:
    """The packet starts 6 sigma from the face; the run lasts until its slowest reflected mode has
    crossed the thickest layer twice and left the face; region and reference strip are deep enough
    that nothing comes back from their far ends within the run."""
    k, m, D = grains(material)
    vp, vs = lattice.eq10_speeds(D, k, m)
    v_max = 1.05 * vp
    v_in = float(w.vg @ normal)
    v_slow = max(w.v_out_min, 0.2 * vs)
    sigma = sigma_wavelengths * 2 * math.pi / float(np.linalg.norm(w.q))
    xi_c = 6 * sigma
    t_b = 1.1 * ((xi_c + 6 * sigma) / v_in + (2 * layer_length + 3 * sigma) / v_slow)
    dt = (MEASURE_DT_SAFETY if dt_safety is None else dt_safety) * lattice.critical_dt(k, m)
    steps = int(math.ceil(t_b / dt)) + 1
    t_a = xi_c / v_in
    frames = sorted({0} | set(np.linspace(int(t_a / dt), steps - 1, 40).astype(int).tolist()))
    return Window(sigma=sigma, xi_c=xi_c, v_in=v_in, depth=max(xi_c + 7 * sigma, v_max * t_b / 2 + sigma),
                  ext_cells=int(math.ceil((v_max * t_b / 2 + 2 * sigma) / (spacing_d * D))),
                  dt=dt, steps=steps, frames=frames)


def _run(s: Strip, w: lattice.Wave, win: Window, real: bool) -> dict:
    """The packet through strip `s`: {frame: (u, v)} of the region's grains."""
    u0, u_prev = lattice.packet(w, s.ext.packing.xy, s.xi, win.xi_c, win.sigma, win.v_in, win.dt)
    if real:                        # a real field: needs q_t commensurate with the strip's width
        u0, u_prev = u0.real, u_prev.real
    rec, _ = integrate(s.K, s.mass, s.damping, s.wall_k, win.dt, win.steps, u0, (u0 - u_prev) / win.dt,
                       record=win.frames, n_record=s.n_region)
    return rec


def _reflected_energy(s: Strip, rec: dict, ref: dict, frames) -> float:
    """Largest energy of the reflected field (the run minus the reference run) over the frames (J)."""
    return max(s.energy(rec[f][0] - ref[f][0], rec[f][1] - ref[f][1]) for f in frames if f > 0)


def measure(frequency: float, theta: float, wave: str, face: str, kinds, material: Material = TABLE1, *,
            layer_grains: int | None = None, layer_damping: float | None = None,
            layer_power: float = absorber.DEFAULT_POWER, sigma_wavelengths: float = 1.0,
            dt_safety: float | None = None, periods: int = 1, real: bool = False) -> dict:
    """Energy absorbed (fraction) and |R| of each boundary kind for one incident plane wave (the layer:
    the scene defaults for a 400 kHz source unless given; a dict kind {kind, label, layer_*} overrides).
    Returns {"theta": actual phase angle (deg), "kinds": {kind: {absorbed, R}}, ...}, or
    {"propagates": False} where the lattice carries no such wave."""
    w = plane_wave(frequency, theta, wave, face, material)
    if w is None:
        return {"propagates": False}
    normal, tangent, _, spacing_d = face_geometry(face)
    layer_grains, layer_damping = _layer(material, layer_grains, layer_damping)
    thickest = max([layer_grains, 1] + [kd.get("layer_grains", 0) for kd in kinds if not isinstance(kd, str)])
    win = _window(w, normal, spacing_d, thickest * spacing_d * material.diameter, material, sigma_wavelengths,
                  dt_safety)
    q_t = float(w.q @ tangent)
    ref_strip = strip(face, win.depth, "reference", material, q_t, extension=win.ext_cells, periods=periods)
    ref = _run(ref_strip, w, win, real)
    e_inc = ref_strip.energy(*ref[0])
    out = {"propagates": True, "theta": float(math.degrees(math.atan2(abs(q_t), float(w.q @ normal)))),
           "q": w.q.tolist(), "group_velocity": w.vg.tolist(), "sigma": win.sigma, "steps": win.steps,
           "dt": win.dt, "grains_reference": ref_strip.ext.packing.n, "incident_energy": e_inc,
           "kinds": {}}
    kinds = list(kinds)
    if "rigid" not in kinds:
        kinds = ["rigid"] + kinds
    e_rigid = None
    for kind in kinds:
        spec = {"kind": kind} if isinstance(kind, str) else dict(kind)
        label = spec.pop("label", spec["kind"])
        opts = {"layer_grains": layer_grains, "layer_damping": layer_damping, "layer_power": layer_power}
        opts.update({key: v for key, v in spec.items() if key != "kind"})
        s = strip(face, win.depth, spec["kind"], material, q_t, periods=periods, **opts)
        assert s.n_region == ref_strip.n_region
        e_ref = _reflected_energy(s, _run(s, w, win, real), ref, win.frames)
        if label == "rigid":              # energy-conserving: reflects all that arrives
            e_rigid = e_ref
            out["closure"] = e_ref / e_inc
            out["reliable"] = abs(e_ref / e_inc - 1) < CLOSURE_TOLERANCE
        ratio = e_ref / e_rigid
        out["kinds"][label] = {"absorbed": 1 - ratio, "R": math.sqrt(max(ratio, 0.0)),
                               "grains_added": s.ext.packing.n - s.n_region}
    return out


# ----------------------------------------------------------------------------------------------
# The table


def _rows(base: dict, r: dict, kinds) -> list:
    """Table rows of one measurement `r`, one per boundary kind."""
    if not r["propagates"]:
        return [dict(base, kind=k, angle=None, absorbed=None, R=None, reliable=False, closure=None,
                     note="no propagating wave of this branch, frequency and direction")
                for k in ["rigid", *kinds]]
    return [dict(base, kind=k, angle=r["theta"], absorbed=v["absorbed"], R=v["R"],
                 reliable=bool(r["reliable"]), closure=r["closure"], grains_added_per_cell=v["grains_added"],
                 note="" if r["reliable"] else f"band edge: rigid check off by {abs(1 - r['closure']) * 100:.1f} %")
            for k, v in r["kinds"].items()]


def _worst(rows, kinds) -> dict:
    """The least absorbed reliable row of each kind at normal incidence, 0-60 degrees and all angles."""
    worst = {}
    for k in ["rigid", *kinds]:
        for label, lo, hi in (("normal", 0, 0), ("0-60 deg", 0, 60), ("all angles", 0, 90)):
            ok = [r for r in rows if r["kind"] == k and r["reliable"] and lo <= r["angle_requested"] <= hi]
            if ok:
                w = min(ok, key=lambda r: r["absorbed"])
                worst.setdefault(k, {})[label] = {key: w[key] for key in
                                                  ("absorbed", "R", "face", "wave", "frequency", "angle")}
    return worst


def table(kinds=("dashpot", "eq11", "layer"), frequencies=(100e3, 200e3, 300e3, 400e3, 500e3, 600e3),
          angles=(0, 10, 20, 30, 40, 50, 60, 70), waves=WAVES, faces=FACES, material: Material = TABLE1, *,
          layer_grains: int | None = None, layer_damping: float | None = None,
          layer_power: float = absorber.DEFAULT_POWER, sigma_wavelengths: float = 1.0,
          dt_safety: float | None = None, progress=None) -> dict:
    """`measure` over every face x wave x frequency x angle; rows ready for JSON/CSV, and the
    worst case of each kind over 0-60 degrees (reliable rows only)."""
    layer_grains, layer_damping = _layer(material, layer_grains, layer_damping)
    rows = []
    cases = [(fc, wv, f, a) for fc in faces for wv in waves for f in frequencies for a in angles]
    for n, (fc, wv, f, a) in enumerate(cases):
        sw = sigma_wavelengths
        r = measure(f, a, wv, fc, kinds, material, layer_grains=layer_grains, layer_damping=layer_damping,
                    layer_power=layer_power, sigma_wavelengths=sw, dt_safety=dt_safety)
        for factor in RETRY_SIGMA:                   # near a band edge: narrower bands
            if not r["propagates"] or r["reliable"]:
                break
            sw = factor * sigma_wavelengths
            r = measure(f, a, wv, fc, kinds, material, layer_grains=layer_grains, layer_damping=layer_damping,
                        layer_power=layer_power, sigma_wavelengths=sw, dt_safety=dt_safety)
        rows += _rows({"face": fc, "wave": wv, "frequency": f, "angle_requested": a, "sigma_wavelengths": sw},
                      r, kinds)
        if progress is not None:
            progress(n + 1, len(cases), f"{wv} {f / 1e3:g} kHz {a:g} deg face {fc}")
    return {"rows": rows, "worst": _worst(rows, kinds),
            "layer": {"grains": layer_grains, "damping": layer_damping, "power": layer_power},
            "sigma_wavelengths": sigma_wavelengths,
            "dt_safety": MEASURE_DT_SAFETY if dt_safety is None else dt_safety}


def _csv(rows) -> str:
    keys = ("face", "wave", "frequency", "angle_requested", "angle", "kind", "absorbed_percent", "R",
            "reliable", "closure", "note")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys)
    for r in rows:
        w.writerow([r["face"], r["wave"], f"{r['frequency']:g}", f"{r['angle_requested']:g}",
                    "" if r["angle"] is None else f"{r['angle']:.2f}", r["kind"],
                    "" if r["absorbed"] is None else f"{100 * r['absorbed']:.6f}",
                    "" if r["R"] is None else f"{r['R']:.3e}", int(r["reliable"]),
                    "" if r["closure"] is None else f"{r['closure']:.4f}", r["note"]])
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# The verb


def _within(option: str, values, lo: float, hi: float, unit: str):
    for v in values:
        if not (lo <= v <= hi):
            raise UserError(f"{option} {v:g}: must lie in [{lo:g}, {hi:g}] {unit}")
    return tuple(values)


def output_paths(out: Path, **files) -> dict:
    """The files of the verb, each as given (e.g. json=PATH) or in `out` (json=None: OUT/absorption.json),
    checked before any work: one-line UserErrors. Returns {name: path}."""
    out = check_folder(out, "--out")
    paths = {}
    for name, path in files.items():
        default = out / f"absorption.{name}"
        paths[name] = (check_image(path or default, "--out") if name == "png"
                       else check_file(path or default, f"--{name}", default.name))
    return paths


def replot(json_path: Path, out: Path = OUT, csv_path: Path | None = None) -> tuple[str, list]:
    """Redraw OUT/absorption.png and the CSV from a table written before (no runs)."""
    paths = output_paths(out, csv=csv_path, png=None)
    try:
        result = json.loads(Path(json_path).read_text())
        result["rows"], result["layer"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(f"{json_path}: --replot needs a table written by this verb ({err})") from None
    written = [save_text(paths["csv"], _csv(result["rows"]))]
    absorption_figure(result, paths["png"])
    return format_result(result), written + [paths["png"]]


def _check(*, layer_grains, layer_damping, layer_power, dt_safety):
    """One-line UserErrors for the verb's options other than frequencies and angles."""
    if layer_grains is not None and not (1 <= layer_grains <= 400):
        raise UserError(f"--layer-grains {layer_grains}: must lie in [1, 400]")
    if layer_damping is not None and not (math.isfinite(layer_damping) and layer_damping >= 0):
        raise UserError(f"--layer-damping {layer_damping:g}: must be >= 0")
    if not (math.isfinite(layer_power) and layer_power > 0):
        raise UserError(f"--layer-power {layer_power:g}: must be > 0")
    if dt_safety is not None and not (0 < dt_safety < 1):
        raise UserError(f"--dt-safety {dt_safety:g}: must lie in (0, 1) (1 is the stability limit)")


def measure_boundaries(*, boundaries=None, frequencies=None, angles=None, waves="both", faces="both",
                       layer_grains=None, layer_damping=None, layer_power=absorber.DEFAULT_POWER,
                       dt_safety=None, quick=False, receiver_1=True, out=OUT, json_path=None,
                       csv_path=None, progress=True) -> tuple[str, list]:
    """The `absorption` verb: measure, write JSON, CSV and absorption.png into `out`; returns the
    printed table and the paths written. Frequencies in Hz, angles in degrees."""
    k, m, _ = grains(TABLE1)
    f_max = lattice.omega_max(k, m) / (2 * math.pi)
    kinds = tuple(dict.fromkeys(boundaries or ("dashpot", "eq11", "layer")))
    freqs = (100e3, 400e3, 600e3) if quick else tuple(100e3 * n for n in range(1, 7))
    angles_ = (0, 30, 60) if quick else tuple(range(0, 80, 10))
    if frequencies:
        freqs = _within("--frequencies", frequencies, 1.0, f_max, "Hz")
        if min(freqs) < 0.02 * f_max:
            raise UserError(f"--frequencies {min(freqs):g}: below {0.02 * f_max:g} Hz the packets get "
                            "too long to run here (wavelengths of over 200 grains)")
    if angles:
        angles_ = _within("--angles", angles, 0.0, 85.0, "degrees")
    waves_ = ("P",) if quick and waves == "both" else (WAVES if waves == "both" else (waves,))
    faces_ = FACES if faces == "both" else (faces,)
    _check(layer_grains=layer_grains, layer_damping=layer_damping, layer_power=layer_power, dt_safety=dt_safety)
    paths = output_paths(out, json=json_path, csv=csv_path, png=None)
    report = Progress("absorption", progress)
    result = table(kinds, freqs, angles_, waves_, faces_, TABLE1, layer_grains=layer_grains,
                   layer_damping=layer_damping, layer_power=layer_power, dt_safety=dt_safety, progress=report)
    result["units"] = "frequency Hz, angle deg (phase direction from the face normal), absorbed: " \
                      "fraction of the incident energy, R = sqrt(reflected / incident energy)"
    result["method"] = __doc__.split("Method. ")[1].split("\n\n")[0].replace("\n", " ")
    if receiver_1:
        report.say("Receiver 1 of Fig. 3 (Taichi runs)")
        result["receiver1"] = receiver1(duration=40e-6 if quick else 60e-6, layer_grains=layer_grains,
                                        layer_damping=layer_damping, layer_power=layer_power)
    written = [save_json(paths["json"], result), save_text(paths["csv"], _csv(result["rows"]))]
    absorption_figure(result, paths["png"])
    return format_result(result), written + [paths["png"]]


def format_result(result: dict) -> str:
    lines = [f"energy absorbed, worst case over faces x/y, P/S and the frequencies asked "
             f"(layer: {result['layer']['grains']} grains, gamma_max {result['layer']['damping']:g} "
             f"sqrt(Kn/m), p = {result['layer']['power']:g}):"]
    for k, w in result["worst"].items():
        parts = []
        for label, v in w.items():
            parts.append(f"{label} {100 * v['absorbed']:.4f} % ({v['wave']} {v['frequency'] / 1e3:g} kHz "
                         f"{v['angle']:.0f} deg face {v['face']})")
        lines.append(f"  {k:8s} " + "; ".join(parts))
    r1 = result.get("receiver1")
    if r1:
        lines.append(f"Receiver 1 of Fig. 3 ({r1['distance'] * 1e3:g} mm from a 400 kHz source, "
                     f"{r1['duration'] * 1e6:g} us): reflected wave absorbed, against the rigid box "
                     f"(paper: 92.11 %)")
        for k, v in r1["kinds"].items():
            if k != "rigid" and "absorbed_energy" in v:
                lines.append(f"  {k:9s} energy {100 * v['absorbed_energy']:.4f} % (reflected "
                             f"{1 - v['absorbed_energy']:.2e} of the rigid box's), amplitude "
                             f"{100 * v['absorbed_amplitude']:.4f} %  ({v['grains']} grains)")
    return "\n".join(lines)


def measure_packing(scene_name: str, *, frequencies=None, duration: float = 60e-6, layer_grains=None,
                    out: Path = OUT, json_path: Path | None = None,
                    progress: bool = True) -> tuple[str, list]:
    """Receiver 1 in the packing of a scene (`receiver1_scene`) at each frequency (default 200 and
    400 kHz), 7 mm from the source (at most 0.3 of the packing's smaller side), for the dashpots and
    layers of 20, 30 and the default grains (or `layer_grains`); written to OUT/absorption_<scene>.json.
    Returns the table as text and the paths written."""
    scene = scene_mod.load(scene_name)
    if not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration {duration:g}: must be a time > 0 in s")
    _check(layer_grains=layer_grains, layer_damping=None, layer_power=absorber.DEFAULT_POWER, dt_safety=None)
    k, m, _ = grains(scene.material)
    frequencies = _within("--frequencies", frequencies or (200e3, 400e3), 1.0,
                          lattice.omega_max(k, m) / (2 * math.pi), "Hz")
    name = f"absorption_{scene.name}.json"
    json_path = check_file(json_path or check_folder(out, "--out") / name, "--json", name)
    distance = min(7e-3, 0.3 * min(scene.packing.width, scene.packing.height))
    layers = (layer_grains,) if layer_grains else (20, 30, None)
    report = Progress("absorption", progress)
    results = []
    for f in frequencies:
        report.say(f"Receiver 1 in {scene.name} ({scene.packing.kind}), {f / 1e3:g} kHz, {duration * 1e6:g} us")
        results.append(receiver1_scene(scene, f, duration=duration, distance=distance, layers=layers))
    path = save_json(json_path, {"receiver1": results})
    lines = [f"Receiver 1 ({results[0]['distance'] * 1e3:g} mm from the source at the centre of "
             f"{scene.name}'s {scene.packing.kind} packing, {duration * 1e6:g} us): energy absorbed "
             "against the rigid box, the reference its undamped continuation"]
    for r in results:
        cells = [f"{name} {100 * v['absorbed_energy']:.4f} % (reflected {1 - v['absorbed_energy']:.1e}, "
                 f"{v['grains']} grains)"
                 for name, v in r["kinds"].items() if name != "rigid"]
        lines.append(f"  {r['frequency'] / 1e3:g} kHz: " + "; ".join(cells))
    return "\n".join(lines), [path]
