"""The paper's own measurement of its absorbing boundary (Fig. 3 and 4(c), Receiver 1; docs/absorption.md,
'The paper's own measurement: Receiver 1'), with the Taichi solver: the reflected wave at Receiver 1 is
its trace minus that of a rigid box so large that nothing comes back in time. Part of the `absorption`
verb. Units SI.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from taichigran.config import scene as scene_mod
from taichigran.config.scene import DT_SAFETY_DEFAULT
from taichigran.geometry.strip import TABLE1, grains
from taichigran.physics import lattice
from taichigran.pipeline.run_scene import build_model, simulate


def _receiver_trace(kind: str, dashpot: str, *, size: float, distance: float, duration: float, dt: float,
                    layer: dict, shift=(0.0, 0.0), box=None, progress: bool = False):
    """Receiver 1's trace (m/s) and the run summary: the 400 kHz source at the centre of the size x size
    packing (shifted by `shift` in a `box` (w, h) grown around it), the receiver `distance` to its +x."""
    c = (size / 2 + shift[0], size / 2 + shift[1])
    w, h = box or (size, size)
    boundary = {"kind": kind, "dashpot": dashpot}
    if kind == "layer":
        boundary.update({key: value for key, value in layer.items() if value is not None})
    raw = {"name": f"receiver1-{kind}-{dashpot}", "packing": {"width": w, "height": h},
           "boundary": boundary, "source": {"frequency": 400e3, "position": list(c)},
           "receivers": [{"position": [c[0] + distance, c[1]]}],
           "run": {"duration": duration, "time_step": dt}, "output": {"frame_interval": 0.0}}
    sim = simulate(scene_mod.parse(raw, where="receiver1"), progress=progress)
    return sim.result.traces[0], sim.summary


def receiver1(kinds=("rigid", "absorbing", "eq11", "layer"), *, size: float = 40e-3, distance: float = 7e-3,
              duration: float = 60e-6, layer_grains: int | None = None, layer_damping: float | None = None,
              layer_power: float | None = None, progress: bool = False) -> dict:
    """Fig. 3/4(c): the 400 kHz Ricker source at the centre of a size x size packing of Table 1 grains
    and Receiver 1 `distance` to its +x side, for each boundary kind (Taichi solver, `simulate`). The
    reflected wave is the trace minus that of a rigid domain grown by whole lattice periods so far that
    nothing comes back within `duration`. Efficiency, as the paper's 92.11 %:
        energy:    1 - sum |v_refl(kind)|^2 / sum |v_refl(rigid)|^2   (over the whole trace)
        amplitude: 1 - max |v_refl(kind)| / max |v_refl(rigid)|"""
    k, m, D = grains(TABLE1)
    row2 = math.sqrt(3) * D
    grow = 1.05 * lattice.eq10_speeds(D, k, m)[0] * duration / 2 + D
    gx, gy = D * math.ceil(grow / D), row2 * math.ceil(grow / row2)
    # one step for all runs (walls and layer shift omega_max a little): the plain scheme's dt_safety,
    # below every kind's default with the time-dispersion correction
    opts = {"size": size, "distance": distance, "duration": duration, "progress": progress,
            "dt": DT_SAFETY_DEFAULT["none"] * lattice.critical_dt(k, m),
            "layer": {"layer_grains": layer_grains, "layer_damping": layer_damping, "layer_power": layer_power}}
    ref, ref_summary = _receiver_trace("rigid", "matched", shift=(gx, gy), box=(size + 2 * gx, size + 2 * gy),
                                       **opts)
    out = {"size": size, "distance": distance, "duration": duration, "frequency": 400e3,
           "reference_grains": ref_summary["grains"], "kinds": {}}
    refl = {}
    for kk in kinds:
        kind, dashpot = ("absorbing", "eq11") if kk == "eq11" else (kk, "matched")
        trace, summary = _receiver_trace(kind, dashpot, **opts)
        refl[kk] = trace - ref
        out["kinds"][kk] = {"grains": summary["grains"], "layer_grains_added": summary.get("layer_grains_added", 0),
                            "boundary_model": summary["boundary_model"],
                            "wall_time": summary["wall_time"]["simulation_total"]}
    e_rigid = float(np.sum(refl["rigid"] ** 2)) if "rigid" in refl else None
    a_rigid = float(np.max(np.abs(refl["rigid"]))) if "rigid" in refl else None
    for kk in kinds:
        r = out["kinds"][kk]
        r["reflected_energy"] = float(np.sum(refl[kk] ** 2))
        if e_rigid:
            r["absorbed_energy"] = 1 - r["reflected_energy"] / e_rigid
            r["absorbed_amplitude"] = 1 - float(np.max(np.abs(refl[kk]))) / a_rigid
    out["direct_energy"] = float(np.sum(ref ** 2))
    return out


# ----------------------------------------------------------------------------------------------
# Any packing: the scene's own region, its layer, and its continuation as the reference

SCENE_DT_SAFETY = 0.5       # one step for all runs, of the rigid model's critical step


def _raw(scene, kind: str, frequency: float, duration: float, distance: float, dt=None, layer=None) -> dict:
    """The scene table of a Receiver 1 run in `scene`'s material and packing under boundary `kind`:
    the source at the packing's centre, the receiver `distance` to its +x."""
    p = scene.packing
    c = (p.width / 2, p.height / 2)
    return {"name": f"receiver1-{scene.name}-{kind}", "material": dataclasses.asdict(scene.material),
            "packing": {key: v for key, v in dataclasses.asdict(p).items() if v is not None},
            "boundary": {"kind": kind, **{key: v for key, v in (layer or {}).items() if v is not None}},
            "source": {"frequency": frequency, "position": list(c)},
            "receivers": [{"position": [c[0] + distance, c[1]]}],
            "run": {"duration": duration, **({"time_step": dt} if dt else {})},
            "output": {"frame_interval": 0.0}}


def _scene_run(raw: dict, progress: bool):
    """Receiver 1's trace (m/s) and the model's grain count."""
    sim = simulate(scene_mod.parse(raw, where=raw["name"]), progress=progress, threads=1)
    return sim.result.traces[0], sim.model.n


def receiver1_scene(scene, frequency: float, *, duration: float = 60e-6, distance: float = 7e-3,
                    layers=(None,), progress: bool = False) -> dict:
    """Receiver 1 in the packing of `scene` (any kind; its [material] and [packing] tables): a
    `frequency` Ricker source at the packing's centre, the receiver `distance` to its +x, `duration`
    long, one time step for every run (SCENE_DT_SAFETY of the rigid model's critical step). The
    reference is the region continued by the band a layer adds (`geometry.layer`: the lattice, or the
    packing's mirror images), undamped and so deep that nothing returns within `duration`. Absorbed,
    for the dashpots (`absorbing`) and a layer of each thickness in `layers` (None: the default for
    `frequency`), as in `receiver1`:
        energy:    1 - sum |v(kind) - v(ref)|^2 / sum |v(rigid) - v(ref)|^2;  amplitude likewise, by peaks."""
    mat, p = scene.material, scene.packing
    m = lattice.disk_mass(mat.diameter, mat.density, mat.thickness)
    rigid = build_model(scene_mod.parse(_raw(scene, "rigid", frequency, duration, distance), where="dt"))
    dt = SCENE_DT_SAFETY * 2 / rigid.omega_max()
    # nothing back in time: 2 (half the region + band) - distance > 1.05 vP(Eq. 10) duration; rows of
    # the lattice are 0.87 D apart
    reach = 1.05 * lattice.eq10_speeds(mat.diameter, mat.normal_stiffness, m)[0] * duration
    deep = int(math.ceil(((reach + distance) / 2 - min(p.width, p.height) / 2) / (0.85 * mat.diameter))) + 5
    run = lambda kind, layer=None: _scene_run(_raw(scene, kind, frequency, duration, distance, dt, layer), progress)
    ref, n_ref = run("layer", {"layer_grains": max(deep, 5), "layer_damping": 0.0})
    runs = {"rigid": run("rigid"), "absorbing": run("absorbing")}
    for g in layers:
        runs[f"layer {g or 'default'}"] = run("layer", {"layer_grains": g})
    e_rigid = float(np.sum((runs["rigid"][0] - ref) ** 2))
    a_rigid = float(np.max(np.abs(runs["rigid"][0] - ref)))
    out = {"scene": scene.name, "packing": p.kind, "frequency": frequency, "duration": duration,
           "distance": distance, "dt": dt, "reference_grains": n_ref, "kinds": {}}
    for name, (trace, n) in runs.items():
        refl = trace - ref
        out["kinds"][name] = {"grains": n, "absorbed_energy": 1 - float(np.sum(refl ** 2)) / e_rigid,
                              "absorbed_amplitude": 1 - float(np.max(np.abs(refl))) / a_rigid}
    return out
