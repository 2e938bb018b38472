"""`python -m taichigran hertz --waves`: the long-wave P speed of a compressed random packing of glass
beads measured in the time loop, against the static P modulus of the same packing (docs/contacts.md,
'Waves against the static modulus').

For each pressure: the random packing of BOX_D diameters (radius spread SPREAD, FIRE's) compressed to
the pressure (geometry.pressed, cached), its static long-wave P speed sqrt(M / rho) from
`compress.moduli` (non-affine relaxation of the linearised stiffness), then the scene on that packing
(`contact_law = "hertz"`, per-contact springs, rigid walls): a Ricker force along +x at the centre whose
wavelength at the static speed is WAVELENGTH_D diameters, stations on the rays at 0 and +-RAY_DEG
degrees from +x and from -x at DISTANCES_D diameters. At each distance the stations' radial velocities
are averaged, signed by the P wave's polarisation (F.r) r (the coherent field over the stations at that
distance), the arrival is its first peak (the main lobe of the pulse, `first_peak`), and the
group velocity is the slope of a least-squares line through arrival time against the stations' mean
distance (its standard error from the fit). Writes OUT/hertz_waves.json.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from taichigran.analysis import arrivals
from taichigran.config import materials
from taichigran.config import scene as scene_mod
from taichigran.geometry import compress, pressed
from taichigran.geometry.build import build_packing
from taichigran.io.atomic import save_json
from taichigran.pipeline.run_scene import simulate

OUT = Path("runs/hertz")
PRESSURES = (1e5, 1e6, 1e7)              # Pa
BOX_D = (70, 40)                         # box, in diameters
SPREAD = 0.1                             # radius spread of the random packing
WAVELENGTH_D = 10                        # source wavelength at the static P speed, in diameters
DISTANCES_D = tuple(range(6, 25, 2))     # station distances from the source, in diameters
FIT_FROM_D = 8                           # the fit uses the stations from here (past the near field)
RAY_DEG = 20.0                           # rays at 0 and +-RAY_DEG about +x and -x


def _raw(pressure: float, frequency: float, duration: float, seed: int) -> dict:
    d = materials.PRESETS["glass"]["diameter"]
    w, h = BOX_D[0] * d, BOX_D[1] * d
    c = np.array([w / 2, h / 2])
    receivers = []
    for side in (0.0, 180.0):
        for k in (-RAY_DEG, 0.0, RAY_DEG):
            a = math.radians(side + k)
            receivers += [{"name": f"{side + k:g} deg {r} D", "position": list(c + r * d * np.array(
                [math.cos(a), math.sin(a)]))} for r in DISTANCES_D]
    return {"name": f"hertz_random_{pressure:g}",
            "material": {"preset": "glass", "contact_law": "hertz"},
            "packing": {"kind": "random", "width": w, "height": h, "radius_spread": SPREAD, "seed": seed,
                        "pressure": pressure},
            "boundary": {"kind": "rigid"},
            "source": {"frequency": frequency, "position": c.tolist()},
            "receivers": receivers, "run": {"duration": duration}, "output": {"frame_interval": 0.0}}


def static_speeds(pressure: float, seed: int = 1, *, progress: bool = False) -> dict:
    """The compressed packing's static moduli and speeds (compress.moduli) and its compression."""
    scene = scene_mod.parse(_raw(pressure, 1e5, 1e-4, seed), where=f"<hertz waves {pressure:g} Pa>")
    mat = scene.material
    pp = pressed.pressed(build_packing(scene.packing, mat.diameter, progress=progress), mat, pressure)
    m = compress.moduli(pressed.as_compressed(pp), mat.thickness, mat.shear_modulus, mat.poisson_ratio,
                        mat.density)
    return {**m, "pressure_reached": pp.info["pressure"], "residual_force": pp.info["residual_force_relative"]}


def wave_speed(sim, frequency: float) -> dict:
    """Arrival times of the stations' averaged radial velocity at each distance, and the group
    velocity fitted through them (m/s, with its standard error)."""
    model, result = sim.model, sim.result
    d = sim.scene.material.diameter
    rel = model.packing.xy[model.receiver_ids] - model.packing.xy[model.source_id]
    dist = np.linalg.norm(rel, axis=1)
    unit = rel / dist[:, None] * np.sign(rel @ np.asarray(sim.scene.source.direction))[:, None]
    radial = np.einsum("rtk,rk->rt", result.traces, unit)  # the P polarisation (F.r) r: one sign both sides
    per = len(DISTANCES_D)
    rows = []
    for k, r in enumerate(DISTANCES_D):
        idx = np.arange(k, len(dist), per)                     # the stations at this distance
        t = first_peak(result.t, radial[idx].mean(axis=0), sim.scene.source.delay)
        rows.append({"distance_d": r, "mean_distance": float(dist[idx].mean()), "arrival": t})
    use = [x for x in rows if x["distance_d"] >= FIT_FROM_D and x["arrival"] is not None]
    r, t = np.array([x["mean_distance"] for x in use]), np.array([x["arrival"] for x in use])
    (slope, icpt), cov = np.polyfit(r, t, 1, cov=True)
    return {"stations": rows, "vp_group": float(1 / slope),
            "vp_group_error": float(math.sqrt(cov[0, 0]) / slope ** 2),
            "intercept_minus_delay": float(icpt - sim.scene.source.delay), "fit_points": len(use),
            "diameter": d}


def first_peak(t: np.ndarray, x: np.ndarray, t_min: float) -> float | None:
    """The time (s) of the first local maximum of x after t_min that reaches half the largest value
    there: the main lobe of the coherent P pulse (which the Ricker's force makes positive along the
    P polarisation), refined by a parabola through the three samples around it (`arrivals.first_peak`)."""
    return arrivals.first_peak(t, x, int(np.searchsorted(t, t_min)))


def measure(pressures=PRESSURES, seed: int = 1, *, out: Path = OUT, progress: bool = True):
    """Static and time-domain P speeds at each pressure; returns (text, written paths)."""
    rows = []
    d = materials.PRESETS["glass"]["diameter"]
    for p in pressures:
        static = static_speeds(p, seed, progress=progress)
        f = static["vp"] / (WAVELENGTH_D * d)
        duration = 1.2 / f + (max(DISTANCES_D) + 2 * WAVELENGTH_D) * d / static["vp"]
        scene = scene_mod.parse(_raw(p, f, duration, seed), where=f"<hertz waves {p:g} Pa>")
        sim = simulate(scene, progress=progress)
        wave = wave_speed(sim, f)
        rows.append({"pressure": p, "frequency": f, "static": static, "wave": wave,
                     "ratio": wave["vp_group"] / static["vp"], "grains": sim.model.n,
                     "energy_balance_error": sim.summary["energy"]["balance_error_relative"],
                     "steps": sim.summary["steps"]})
    result = {"box_d": list(BOX_D), "radius_spread": SPREAD, "seed": seed, "wavelength_d": WAVELENGTH_D,
              "rows": rows, "method": __doc__.split("\n\n")[1].replace("\n", " ")}
    path = save_json(Path(out) / "hertz_waves.json", result)
    return format_result(result), [path]


def format_result(result: dict) -> str:
    lines = [f"Random glass packing ({result['box_d'][0]} x {result['box_d'][1]} D), compressed: P speed "
             "in the time loop against the static modulus",
             "  p (MPa)  grains  Z      f (kHz)  vP static  vP waves (m/s)   ratio   energy error"]
    for r in result["rows"]:
        s, w = r["static"], r["wave"]
        lines.append(f"  {r['pressure'] / 1e6:7.2f}  {r['grains']:6d}  {s['coordination']:.3f}  "
                     f"{r['frequency'] / 1e3:7.1f}  {s['vp']:9.1f}  {w['vp_group']:7.1f} +- {w['vp_group_error']:4.1f}"
                     f"  {r['ratio']:.4f}  {r['energy_balance_error']:.1e}")
    return "\n".join(lines)
