"""summary.json of a run and its printed digest: the model as built, theory against measurement (Eq. 10,
the lattice's dispersion relation, first arrivals) and the energy budget. SI units throughout."""
from __future__ import annotations

import dataclasses
import math
import platform
from pathlib import Path

import numpy as np
import taichi as ti

from taichigran.analysis import arrivals
from taichigran.analysis.ensemble import format_coherent
from taichigran.geometry.disorder import statistics
from taichigran.geometry.fire import TOLERANCE
from taichigran.geometry.packing import Packing
from taichigran.io.runfolder import json_safe
from taichigran.physics import lattice as theory
from taichigran.version import __version__


def summarise(scene, packing, model, solver, result, dt, dt_crit, steps) -> dict:
    """summary.json of a run but its wall time and coherent field: the scene, the model as built, theory
    against measurement and the energy budget."""
    mat = scene.material
    m0 = float(np.median(model.mass))
    theory_speeds = lattice_theory(scene, m0, dt)
    measured = measure_speeds(scene, packing, model, result, theory_speeds, dt_crit)
    return {
        "units": "SI: m, s, kg, N, J (per thickness as modelled), Hz",
        "scene": scene.to_dict(),
        "scene_file": scene.path,
        "versions": _versions(),
        "arch": solver.arch, "precision": scene.run.precision, "threads": result.threads,
        "grains": model.n, "contacts": model.n_contacts, "realisations": scene.run.realisations,
        "mean_coordination": float(2 * model.n_contacts / model.n),
        "packing": _packing_statistics(model, mat.normal_stiffness),
        "compression": _compression(model),
        "grain_mass": m0,
        "box": list(packing.box),
        "boundary_grains": int(np.count_nonzero(model.boundary)),
        "boundary_model": _boundary_text(scene, model),
        "layer_grains_added": _layer_grains_added(model) if scene.boundary.kind == "layer" else 0,
        "source_grain": int(model.source_id), "source_xy": packing.xy[model.source_id].tolist(),
        "receiver_grains": model.receiver_ids.tolist(),
        "dt": dt, "dt_critical": dt_crit,
        "dt_critical_lattice_theory": theory.critical_dt(mat.normal_stiffness, m0, mat.shear_stiffness),
        "dt_safety": scene.run.dt_safety, "steps": steps, "duration_simulated": steps * dt,
        "time_dispersion": _time_dispersion_summary(model, solver, result),
        "theory": theory_speeds,
        "measured": measured,
        "energy": energy_balance(result.energy),
        "contacts_opened": {"contact_steps": result.opened_contact_steps,
                            "note": "contact law only: steps x contacts (each once, walls included) "
                                    "stretched past their overlap"},
        "max_displacement_over_diameter": result.max_displacement / mat.diameter,
        "model_choices": _model_choices(scene, model, result),
    }


def _time_dispersion_summary(model, solver, result) -> dict:
    """What the correction did, and where it is not exact (docs/time_dispersion.md)."""
    if solver.correction is None:
        return {"mode": "none"}
    inexact = {"dashpots or layer: the mid-step damping acts as c cos(w~ dt / 2), scaled by damping_factor "
               "to be c at the source frequency": model.damped,
               "contacts opened: the contact law is not linear": result.opened_contact_steps > 0}
    return {"mode": "correct", **dataclasses.asdict(solver.correction), "steps_stepped": solver.stepped,
            "source_delay_steps": solver.correction.delay_steps, "damping_factor": solver.damping_scale,
            "not_exact": [why for why, hit in inexact.items() if hit]}


def lattice_theory(scene, m0: float, dt: float) -> dict:
    """Eq. 10 speeds and the lattice's phase and group velocities at the source frequency along the
    source direction (P) and across it (S), with and without the time discretisation (m/s; None where
    the normal-spring dispersion relation does not apply, i.e. with shear springs)."""
    mat, src = scene.material, scene.source
    vp, vs = theory.eq10_speeds(mat.diameter, mat.normal_stiffness, m0, mat.shear_stiffness)
    theta = math.atan2(src.direction[1], src.direction[0])
    nan = {"phase": math.nan, "group": math.nan}
    if mat.shear_stiffness > 0:            # the dispersion relation here is that of normal springs only
        gp = gs = gp_dt = nan
    else:
        kn, d, f = mat.normal_stiffness, mat.diameter, src.frequency
        gp = theory.group_velocity(f, theta, kn, m0, d, "P")
        gs = theory.group_velocity(f, theta + math.pi / 2, kn, m0, d, "S")
        gp_dt = theory.group_velocity(f, theta, kn, m0, d, "P", dt=dt)
    return json_safe({                     # NaN (no dispersion relation) as null
        "vp_eq10": vp, "vs_eq10": vs,
        "vp_group_source_frequency": gp["group"], "vs_group_source_frequency": gs["group"],
        "vp_group_source_frequency_with_dt": gp_dt["group"],
        "vp_phase_source_frequency": gp["phase"], "vs_phase_source_frequency": gs["phase"],
        "direction_deg": math.degrees(theta),
        "of": "the triangular lattice of the scene's grains (Eq. 10, lattice dispersion), whatever its packing",
        "f_max_lattice": theory.omega_max(mat.normal_stiffness, m0, mat.shear_stiffness) / (2 * math.pi),
    })


def measure_speeds(scene, packing, model, result, theory_speeds: dict, dt_crit: float) -> dict:
    """P and S speeds from the first arrivals at the receivers of realisation 0 (analysis.arrivals)."""
    src = scene.source
    first = model.realisation[model.receiver_ids] == 0
    return arrivals.measure(result.t, result.traces[first], packing.xy[model.receiver_ids[first]],
                            packing.xy[model.source_id], src.direction, src.delay, src.frequency,
                            (theory_speeds["vp_eq10"], theory_speeds["vs_eq10"]),
                            box=packing.box if scene.boundary.kind == "rigid" else None,
                            f_max=1 / (math.pi * dt_crit))    # the model's own omega_max / 2 pi


def energy_balance(e: dict) -> dict:
    """Final energies (J) and the largest error of source work = kinetic + potential + absorbed,
    relative to the largest source work."""
    budget = e["kinetic"] + e["potential"] + e["absorbed"] - e["source_work"]
    work = float(np.max(np.abs(e["source_work"]))) if len(e["source_work"]) else 0.0
    return {
        "source_work": float(e["source_work"][-1]), "kinetic": float(e["kinetic"][-1]),
        "potential": float(e["potential"][-1]), "absorbed": float(e["absorbed"][-1]),
        "balance_error_relative": float(np.max(np.abs(budget)) / work) if work > 0 else 0.0,
    }


def _model_choices(scene, model, result) -> dict:
    """What the model as built includes and leaves out (docs/model.md, 'The model as built')."""
    mat = scene.material
    return {
        "contact_law": mat.contact_law, "rotation": model.rotation, "damping_in_pass": model.damped,
        "wall_springs": model.walls, "linearised_geometry": True,
        "linearised_geometry_ok": result.max_displacement / mat.diameter < 1e-3,
        "neighbour_search_in_loop": False, "lattice_normals_compiled_in": model.lattice,
        "uniform_mass_compiled_in": bool(np.all(model.mass == model.mass[0])),
        "steps_per_launch": scene.run.steps_per_launch, "threads": result.threads or "all",
        "gravity": False, "grain_steps_stepped": result.stepped_share,
    }


def _versions() -> dict:
    return {"taichigran": __version__, "taichi": ".".join(map(str, ti.__version__)),
            "numpy": np.__version__, "python": platform.python_version()}


def _layer_grains_added(model) -> int:
    """Grains of the graded layer in realisation 0."""
    return int(np.count_nonzero((model.boundary == 1) & (model.realisation == 0)))


def _boundary_text(scene, model) -> str:
    """How the boundary is modelled, in words."""
    b = scene.boundary
    if b.kind == "rigid":
        return ("walls as contacts: a linear spring Kn between each grain touching the box edge "
                "and the immovable wall, along the wall normal (no friction)")
    if b.kind == "absorbing":
        return (f"dashpots on the outermost grain of each row and column: normal "
                f"c = {model.dashpot_coefficient:.4g} kg/s"
                + (" (Eq. 11 as printed)" if b.dashpot == "eq11" else
                   " = sqrt(Kn m) with the disk mass; tangential c / sqrt(3)"))
    if b.kind == "layer":
        return (f"graded damping layer of {b.layer_grains} grains outside the "
                f"region on every side ({_layer_grains_added(model)} grains added): "
                f"mass-proportional gamma = {b.layer_damping:g} sqrt(Kn/m) "
                f"(d/L)^{b.layer_power:g}, then dashpots c = "
                f"{model.dashpot_coefficient:.4g} kg/s = sqrt(Kn m) on its outermost grains")
    return "no wall, no dashpot"


def _compression(model) -> dict | None:
    """What the walls carry in each realisation of a compressed (hertz) packing: the pressure asked
    for and reached (Pa), the residual force (of the mean contact force), the strain; None otherwise."""
    c = model.compression
    if not c:
        return None
    return {"pressure_target": c[0]["pressure_target"], "pressure": [x["pressure"] for x in c],
            "residual_force_relative": [x["residual_force_relative"] for x in c],
            "strain": [x["strain"] for x in c],
            "grains_without_contact_removed": [x["grains_without_contact_removed"] for x in c]}


def _packing_statistics(model, normal_stiffness) -> dict:
    """Porosity, coordination, rattlers and sizes of realisation 0 (geometry.disorder.statistics)."""
    n0, p = model.grains_per_realisation, model.packing
    keep = np.all(p.contacts < n0, axis=1)
    first = Packing(xy=p.xy[:n0], radius=p.radius[:n0], contacts=p.contacts[keep],
                    overlap=p.overlap[keep], box=p.box)
    stats = statistics(first, normal_stiffness)
    made = getattr(p, "info", None) or {}
    if "converged" in made:                # a relaxed packing: whether FIRE reached its tolerance
        stats["relaxed"], stats["fire_steps"] = bool(made["converged"]), int(made["steps"])
    return stats



def _lattice_theory_note(kind: str) -> list:
    """What the theory lines are of, where the packing is not the lattice they describe."""
    if kind == "hexagonal":
        return []
    return [f"  (Eq. 10 and the group velocities are those of the triangular lattice of these grains, not of "
            f"this {kind} packing)"]


def format_summary(s: dict, out: Path) -> str:
    th, me, e, w = s["theory"], s["measured"], s["energy"], s["wall_time"]

    def speed(x):
        return "-" if x is None else f"{x:.0f} m/s"

    lines = [
        f"{s['scene']['name']}: {s['grains']} grains, {s['contacts']} contacts, "
        f"{s['scene']['boundary']['kind']} boundary, {s['arch']} {s['precision']}",
        f"  dt {s['dt']:.4g} s ({s['dt_safety']:g} x critical {s['dt_critical']:.4g} s), "
        f"{s['steps']} steps, {s['duration_simulated'] * 1e6:.1f} us simulated",
        f"  vP: Eq. 10 {speed(th['vp_eq10'])}, lattice group velocity at "
        f"{s['scene']['source']['frequency'] / 1e3:g} kHz {speed(th['vp_group_source_frequency'])}, "
        f"measured {speed(me.get('vp'))}",
        f"  vS: Eq. 10 {speed(th['vs_eq10'])}, lattice group {speed(th['vs_group_source_frequency'])}, "
        f"measured {speed(me.get('vs'))}",
        *_lattice_theory_note(s["scene"]["packing"]["kind"]),
        *format_coherent(s.get("coherent")),
        f"  energy: source work {e['source_work']:.4g} J = kinetic {e['kinetic']:.4g} + potential "
        f"{e['potential']:.4g} + absorbed {e['absorbed']:.4g} (balance error "
        f"{e['balance_error_relative']:.1e})",
        "  wall time: " + ", ".join(f"{k} {v:.2f} s" for k, v in w.items()),
        f"  wrote {out}/",
    ]
    if s["contacts_opened"]["contact_steps"]:
        lines.insert(-1, f"  contacts opened during the run: {s['contacts_opened']['contact_steps']} "
                         "contact-steps")
    if s["packing"].get("relaxed") is False:
        lines.insert(-1, f"  warning: the packing is not relaxed: FIRE stopped at its limit of "
                         f"{s['packing']['fire_steps']} steps; the largest net force on a grain is "
                         f"{s['packing']['residual_force_relative']:.1e} of the mean contact force "
                         f"(the tolerance: {TOLERANCE:g})")
    if not s["model_choices"]["linearised_geometry_ok"]:
        lines.insert(-1, f"  warning: displacements reached {s['max_displacement_over_diameter']:.1e} D;"
                         " the linearised contact geometry is no longer accurate")
    return "\n".join(lines)
