"""Material presets and Hertz-Mindlin contacts linearised at a confining pressure (docs/contacts.md):
the presets resolve and scene keys override them, the lattice's working point is the enthalpy
minimum, the prestressed lattice's speeds are its dynamical matrix's, the kernels' prestress force is
-K u, and the lattice's speeds follow p^(1/6) to 1 %."""
import dataclasses
import math

import numpy as np
import pytest
from conftest import make_scene, pass_forces_and_stiffness
from scipy.optimize import minimize_scalar

from taichigran.config import materials
from taichigran.errors import UserError
from taichigran.geometry import compress
from taichigran.geometry.build import build_packing
from taichigran.geometry.packing import hexagonal
from taichigran.physics import hertz, lattice
from taichigran.simulation import model as model_mod
from taichigran.simulation.solver import Solver

GLASS = {"preset": "glass", "contact_law": "hertz"}
D, G, NU = 0.70e-3, 29.0e9, 0.22


def test_presets_resolve_and_scene_keys_override():
    table1 = make_scene().material
    assert table1.preset == "table1" and table1.density == 2650.0 and table1.normal_stiffness == 3.0e9
    glass = make_scene(material={"preset": "glass"}).material
    assert (glass.density, glass.shear_modulus, glass.poisson_ratio, glass.friction) == (2500.0, 29e9, 0.22, 0.3)
    assert glass.thickness == glass.diameter == 0.70e-3          # a monolayer
    lunar = make_scene(material={"preset": "lunar"}, packing={"width": 2e-3, "height": 1e-3},
                       source={"position": [1e-3, 0.5e-3]}, receivers=[]).material
    assert (lunar.diameter, lunar.density, lunar.shear_modulus) == (0.10e-3, 2900.0, 35e9)
    mine = make_scene(material={"preset": "glass", "density": 2450.0, "diameter": 0.5e-3}).material
    assert mine.density == 2450.0 and mine.thickness == 0.5e-3 and mine.shear_modulus == 29e9
    thick = make_scene(material={"preset": "glass", "thickness": 1.0}).material
    assert thick.thickness == 1.0
    with pytest.raises(UserError, match=r"^test.toml: \[material\] preset: must be one of table1, glass, "
                                        r'lunar; got "steel"$'):
        make_scene(material={"preset": "steel"})
    assert set(materials.PRESETS) == {"table1", "glass", "lunar"}


@pytest.mark.parametrize("material, packing", [({}, {}), ({"preset": "glass"}, {}), (GLASS, {"pressure": 3e6})])
def test_the_resolved_material_is_recorded_and_parses_again(material, packing):
    """summary.json's scene (Scene.to_dict) holds the preset and every resolved value; the table written
    from it (as the Receiver 1 runs write it) parses to the same Material."""
    scene = make_scene(material=material, packing=packing)
    recorded = scene.to_dict()["material"]
    assert recorded["preset"] == scene.material.preset
    assert recorded["normal_stiffness"] == scene.material.normal_stiffness
    if packing:
        assert recorded["geometric_stiffness"] < 0 < recorded["working_overlap"]
        assert scene.to_dict()["packing"]["pressure"] == 3e6
    again = make_scene(material=dataclasses.asdict(scene.material), packing=packing)
    assert again.material == scene.material


@pytest.mark.parametrize("material, packing, message", [
    ({"contact_law": "hertz"}, {"pressure": 1e6}, r"\[material\] shear_modulus: is required"),
    (GLASS, {}, r"\[packing\] pressure: is required"),
    ({**GLASS, "normal_stiffness": 1e9}, {"pressure": 1e6}, r"\[material\] normal_stiffness: comes from"),
    ({"preset": "glass"}, {"pressure": 1e6}, r'\[packing\] pressure: applies to contact_law = "hertz"'),
    (GLASS, {"pressure": 1e6, "vacancy_fraction": 0.1}, r"\[packing\] vacancy_fraction: must be 0"),
    (GLASS, {"pressure": 1e11}, r"\[packing\] pressure: 1e\+11 Pa overlaps"),
])
def test_hertz_scene_errors(material, packing, message):
    with pytest.raises(UserError, match=message):
        make_scene(material=material, packing=packing)
    with pytest.raises(UserError, match=r'\[boundary\] kind: must be "rigid" with contact_law = "hertz"'):
        make_scene(material=GLASS, packing={"pressure": 1e6}, boundary={"kind": "absorbing"})


def test_prestressed_lattice_is_stable_in_its_walls_only():
    """At 10 MPa the walled hertz lattice's M^-1/2 K M^-1/2 is positive definite; without the walls
    (the confining load) grains rolling on one neighbour have a negative stiffness (why the scene
    refuses other boundaries): growth times of tens of microseconds."""
    scene = make_scene(material=GLASS, packing={"pressure": 1e7})
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    free = dataclasses.replace(model, wall_k=np.zeros_like(model.wall_k))
    lowest = []
    for m in (model, free):
        s = 1 / np.sqrt(m.mass_vector())
        lowest.append(np.linalg.eigvalsh((m.stiffness_matrix().toarray() * s).T * s)[0])
    assert lowest[0] > 0 and 1 / math.sqrt(-lowest[1]) < 1e-4


def test_lattice_working_point_is_the_enthalpy_minimum():
    """Under pressure p the periodic lattice takes the spacing L that minimises its enthalpy per grain,
    3 V(D - L) + p t (sqrt(3)/2) L^2 (V the Hertz energy 8/15 E* sqrt(R*) delta^(5/2), 3 contacts a
    grain): found numerically, it is the analytic working point's L, and its force is Hertz's."""
    e_eff, r_eff = hertz.effective_modulus(G, NU), D / 4
    for p in (1e5, 1e6, 1e7):
        wp = hertz.lattice_working_point(p, D, D, G, NU)
        def enthalpy(delta, p=p):                  # J per grain, L = D - delta
            return 3 * 8 / 15 * e_eff * math.sqrt(r_eff) * delta ** 2.5 + p * D * math.sqrt(3) / 2 * (D - delta) ** 2
        best = minimize_scalar(enthalpy, bounds=(0.0, 20 * wp.overlap), method="bounded",
                               options={"xatol": 1e-9 * wp.overlap})
        assert best.x == pytest.approx(wp.overlap, rel=1e-6)
        assert wp.force == pytest.approx(p * D * wp.length / math.sqrt(3), rel=1e-12)
        assert hertz.lattice_pressure(wp.overlap, D, D, G, NU) == pytest.approx(p, rel=1e-12)
        assert wp.k_n == pytest.approx(1.5 * wp.force / wp.overlap, rel=1e-12)      # d(c d^1.5)/dd
        assert wp.k_t / wp.k_n == pytest.approx(2 * (1 - NU) / (2 - NU), rel=1e-12)
        assert wp.k_g == -wp.force / wp.length


def bloch_speeds(wp, mass, theta):
    """Long-wave P and S speeds (m/s) of the one-grain periodic lattice from its Bloch stiffness."""
    R = D / 2
    q = 1e-4 / wp.length * np.array([math.cos(theta), math.sin(theta)])
    d = wp.length * lattice.BONDS
    k = lattice.stiffness(1, np.zeros(3, int), np.zeros(3, int), d, wp.k_n, bloch=np.exp(1j * (d @ q)),
                          k_s=wp.k_t, radius=np.array([R]), k_g=wp.k_g).toarray()
    m = np.array([mass, mass, 0.5 * mass * R ** 2])
    lam = np.sort(np.linalg.eigvalsh(k / np.sqrt(np.outer(m, m))))
    return np.sqrt(lam[1]) / np.linalg.norm(q), np.sqrt(lam[0]) / np.linalg.norm(q)


def test_prestressed_lattice_speeds_are_its_dynamical_matrix():
    mass = lattice.disk_mass(D, 2500.0, D)
    for p in (1e5, 1e7):
        wp = hertz.lattice_working_point(p, D, D, G, NU)
        for theta in (0.0, 0.4):
            assert bloch_speeds(wp, mass, theta) == pytest.approx(hertz.lattice_speeds(wp, mass), rel=1e-6)
    assert hertz.lattice_speeds(wp, mass)[1] < lattice.eq10_speeds(wp.length, wp.k_n, mass, wp.k_t)[1]


def test_lattice_speeds_go_as_pressure_to_one_sixth():
    """The fixed-coordination Hertzian lattice: v ~ p^(1/6) over 0.1-10 MPa to 1 % (exactly without the
    prestress and the spacing's contraction: k_n ~ f^(1/3) ~ p^(1/3))."""
    mass = lattice.disk_mass(D, 2500.0, D)
    p = np.geomspace(1e5, 1e7, 5)
    wps = [hertz.lattice_working_point(x, D, D, G, NU) for x in p]
    speeds = np.array([hertz.lattice_speeds(wp, mass) for wp in wps])
    modelled = np.array([hertz.lattice_speeds(wp, mass, D) for wp in wps])     # the model's spacing D
    for wave in (0, 1):
        fit = hertz.power_law(p, speeds[:, wave])
        assert abs(fit["n"] - 1 / 6) < 0.01 / 6 and fit["low"] <= fit["n"] <= fit["high"] < 1 / 6
        assert abs(hertz.power_law(p, modelled[:, wave])["n"] - 1 / 6) < 0.005 / 6
    bare = [lattice.eq10_speeds(D, wp.k_n, mass, wp.k_t)[0] for wp in
            (hertz.lattice_working_point(x, D, D, G, NU) for x in p)]
    assert hertz.power_law(p, bare)["n"] == pytest.approx(1 / 6, rel=2e-3)


def test_kernel_forces_with_prestress_are_minus_k_u():
    """The fused pass's contact and wall forces and torques on a walled hertz lattice from a random state are
    -K [u, theta] of the model's stiffness matrix (normal, Mindlin and prestress springs)."""
    scene = make_scene(material=GLASS, packing={"pressure": 1e7})
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    assert model.k_g == scene.material.geometric_stiffness < 0 and model.rotation
    solver = Solver(model, scene.source, dt=0.2 * 2 / model.omega_max(), steps=1, threads=1)
    rng = np.random.default_rng(3)
    u, theta = rng.normal(0, 1e-9, (model.n, 2)), rng.normal(0, 1e-6, model.n)
    solver.state.u.from_numpy(np.stack([u, np.zeros_like(u)]))
    solver.state.theta.from_numpy(np.stack([theta, np.zeros_like(theta)]))
    got, x = pass_forces_and_stiffness(solver, model, u, theta)
    expect = -(model.stiffness_matrix() @ x)
    tol = 1e-12 * np.max(np.abs(expect))
    assert np.max(np.abs(got - expect)) < tol
    bare = -(dataclasses.replace(model, k_g=0.0).stiffness_matrix() @ x)    # the prestress matters
    assert np.max(np.abs(got - bare)) > 1e3 * tol


def test_compressed_lattice_is_the_analytic_working_point_and_its_moduli_the_speeds():
    """geometry.compress on the walled lattice (Newton on the Hertz energy, servo walls) at 1 MPa: the
    walls' pressure to 1e-4, every grain in balance to 1e-7 of the mean contact force, the interior
    contacts' mean force the analytic f0 to 2 % (the walls' own contacts skew the edges), and the static
    moduli of its linearised stiffness give the lattice's long-wave speeds to 0.5 %."""
    lat = hexagonal(30 * D, 26 * D, D)
    c = compress.compress(lat.xy, lat.radius, lat.box, 1e6, D, G, NU)
    assert c.pressure == pytest.approx(1e6, rel=1e-4) and c.residual < 1e-7
    wp = hertz.lattice_working_point(1e6, D, D, G, NU)
    x0, y0, x1, y1 = c.box
    inside = lambda q: (np.minimum.reduce([q[:, 0] - x0, x1 - q[:, 0], q[:, 1] - y0, y1 - q[:, 1]]) > 4 * D)
    inner = inside(c.xy[c.contacts[:, 0]]) & inside(c.xy[c.contacts[:, 1]])
    assert np.count_nonzero(inner) > 1000 and np.mean(c.force[inner]) == pytest.approx(wp.force, rel=0.02)
    m = compress.moduli(c, D, G, NU, 2500.0)
    speeds = hertz.lattice_speeds(wp, lattice.disk_mass(D, 2500.0, D))
    assert m["vp"] == pytest.approx(speeds[0], rel=5e-3) and m["vs"] == pytest.approx(speeds[1], rel=5e-3)

