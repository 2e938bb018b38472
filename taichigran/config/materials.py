"""Material presets (`[material] preset`) and the Hertz working point of a scene's grains.

A preset is a set of [material] values; keys given in the scene override them, the rest of the
Material defaults (config/scene.py) stay. The values and their sources: docs/contacts.md, 'Material
presets'. `table1` is the paper's Table 1, the Material defaults themselves. The `glass` and `lunar`
presets model a monolayer: the disks are as thick as they are wide unless `thickness` is given.

With `contact_law = "hertz"` the scene gives the solid's shear modulus and Poisson ratio and
`[packing] pressure`; `hertz_values` turns them into the linearised springs of the working point
(normal_stiffness, shear_stiffness, and the prestress stiffness and rest overlap), the values the
run uses and records in summary.json.
"""
from __future__ import annotations

import dataclasses

from taichigran.config.validate import Table
from taichigran.errors import UserError
from taichigran.physics import hertz

PRESETS = {
    "table1": {},
    "glass": {                       # soda-lime glass beads
        "diameter": 0.70e-3,         # m, a 0.6-0.8 mm sieve fraction (the paper's grain size)
        "density": 2500.0,           # kg/m^3
        "shear_modulus": 29.0e9,     # Pa, E = 71 GPa, nu = 0.22: G = E / (2 (1 + nu))
        "poisson_ratio": 0.22,
        "friction": 0.3,             # glass on glass, dry: 0.1-0.5 with the surface's state
    },
    "lunar": {                       # JSC-1A lunar mare regolith simulant (basaltic)
        "diameter": 0.10e-3,         # m, median grain size, ~0.1 mm (broad grading, docs/contacts.md)
        "density": 2900.0,           # kg/m^3, grain (specific gravity ~2.9)
        "shear_modulus": 35.0e9,     # Pa, basaltic glass and plagioclase grains: 30-40 GPa
        "poisson_ratio": 0.27,       # 0.25-0.30
        "friction": 0.6,             # angular grains: 0.5-0.8 in DEM calibrations
    },
}
MONOLAYER = ("glass", "lunar")       # thickness = diameter unless the scene gives it
NOT_WITH_HERTZ = ("normal_stiffness", "shear_stiffness", "initial_overlap")
HERTZ_NEEDS = ("shear_modulus", "poisson_ratio")
DERIVED = ("working_overlap", "geometric_stiffness")   # resolved, never given


def preset_values(name: str, given: dict) -> dict:
    """The [material] defaults that preset `name` sets, thickness included for a monolayer (= the
    diameter, the scene's own if it gives one)."""
    values = dict(PRESETS[name])
    if name in MONOLAYER:
        values["thickness"] = given.get("diameter", values["diameter"])
    return values


def parse(raw: dict, where: str, cls, laws: tuple):
    """The scene's [material] table as a `cls` (config.scene.Material): its preset's values, then the
    keys the table gives; `laws` the contact laws allowed."""
    given = resolved_table(raw.get("material", {}))
    keys = tuple(f.name for f in dataclasses.fields(cls) if f.name not in DERIVED)
    t = Table(given, where, "material", keys)
    preset = t.choice("preset", cls.preset, tuple(PRESETS))
    d = cls(**preset_values(preset, given))
    law = t.choice("contact_law", d.contact_law, laws)
    number = {k: t.number(k, getattr(d, k), positive=True)
              for k in ("diameter", "density", "normal_stiffness", "thickness", "shear_modulus")}
    number.update({k: t.number(k, getattr(d, k), nonnegative=True)
                   for k in ("shear_stiffness", "initial_overlap", "friction")})
    ratio = t.number("poisson_ratio", d.poisson_ratio, nonnegative=True, maximum=0.5)
    nonlinear = t.boolean("nonlinear", d.nonlinear)
    if nonlinear and law != "hertz":
        t.fail("nonlinear", 'applies to contact_law = "hertz" (the Hertz law itself in the time loop)')
    material = cls(**number, poisson_ratio=ratio, contact_law=law, preset=preset, nonlinear=nonlinear)
    if material.initial_overlap >= 0.1 * material.diameter:
        t.fail("initial_overlap", f"must be well below the diameter (< {0.1 * material.diameter:g} m)")
    if law == "hertz":
        for key in NOT_WITH_HERTZ:
            if key in given:
                t.fail(key, 'comes from the working point with contact_law = "hertz" (shear_modulus, '
                            "poisson_ratio and [packing] pressure): leave it out")
    return material


def resolved_table(given):
    """The [material] table to parse: as given, or, for a table written from a resolved Material
    (`dataclasses.asdict`, as summary.json and the Receiver 1 runs write it: every DERIVED key present),
    without the values the parser derives (DERIVED, and the working point's springs with the hertz
    law) and without None (defaults TOML cannot spell): parsing it again gives the same Material."""
    if not isinstance(given, dict) or not all(k in given for k in DERIVED):
        return given
    drop = DERIVED + (NOT_WITH_HERTZ if given.get("contact_law") == "hertz" else ())
    return {k: v for k, v in given.items() if k not in drop and v is not None}


def check_boundary(material, kind: str, where: str):
    """With the hertz law the rigid walls carry the confining pressure: at a free, absorbing or layer edge
    the edge grains' rest forces would be out of balance, and the prestress makes the grains that roll on
    a single neighbour unstable (docs/contacts.md, 'Boundaries')."""
    if material.contact_law == "hertz" and kind != "rigid":
        raise UserError(f'{where}: [boundary] kind: must be "rigid" with contact_law = "hertz" (the walls '
                        f"carry the confining pressure; a {kind} edge leaves its grains out of balance)")


def hertz_values(material, packing, where: str) -> dict:
    """The Material fields of the working point of a `contact_law = "hertz"` scene: the lattice's
    uniform contact under [packing] pressure (physics.hertz.lattice_working_point). A jittered or random
    packing records the same values, the lattice's at its pressure, as a reference: its model takes
    each contact's own springs from the compressed packing (geometry.pressed)."""
    def fail(table, key, what):
        raise UserError(f"{where}: [{table}] {key}: {what}")

    for key in HERTZ_NEEDS:
        if getattr(material, key) is None:
            fail("material", key, 'is required with contact_law = "hertz" (or take preset = "glass" or '
                                  '"lunar")')
    if packing.pressure is None:
        fail("packing", "pressure", 'is required with contact_law = "hertz": the confining pressure (Pa)')
    if packing.vacancy_fraction > 0:
        fail("packing", "vacancy_fraction", 'must be 0 with contact_law = "hertz" (a vacancy unbalances the '
                                            "working point; for a looser packing take kind = \"random\" with "
                                            "target_porosity)")
    wp = hertz.lattice_working_point(packing.pressure, material.diameter, material.thickness,
                                     material.shear_modulus, material.poisson_ratio)
    if wp.overlap > 0.05 * material.diameter:
        fail("packing", "pressure", f"{packing.pressure:g} Pa overlaps the grains by "
                                    f"{wp.overlap / material.diameter:.3g} D: beyond Hertz's small "
                                    "contacts (keep below 0.05 D)")
    return {"normal_stiffness": wp.k_n, "shear_stiffness": wp.k_t, "working_overlap": wp.overlap,
            "geometric_stiffness": wp.k_g}
