"""Disordered Hertz-Mindlin packings under pressure as wave scenes (docs/contacts.md, 'Disordered
packings as wave scenes'): the compressed packing is cached, every contact carries its own springs,
the kernels' forces are -K u of the model's stiffness, their steps the reference stepper's with the
grains turning, and the run conserves energy."""
import dataclasses

import numpy as np
import pytest
from conftest import GLASS, GLASS_RANDOM, make_scene, pass_forces_and_stiffness, solver_from

from taichigran.errors import UserError
from taichigran.geometry.build import build_packing
from taichigran.geometry.pressed import PressedPacking
from taichigran.physics.wavelet import ricker
from taichigran.pipeline.run_scene import simulate
from taichigran.simulation import model as model_mod
from taichigran.simulation.reference import integrate

SMALL = GLASS_RANDOM
RANDOM = SMALL["packing"]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The scene, its model, the model built a second time (from the cache) and the cache."""
    cache = tmp_path_factory.mktemp("cache")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TAICHIGRAN_CACHE", str(cache))
        scene = make_scene(material=GLASS, **SMALL)
        first = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
        again = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    return scene, first, again, cache


def test_each_contact_has_its_own_springs_from_the_compressed_packing(built):
    scene, model, again, _ = built
    p = model.packing
    assert isinstance(p, PressedPacking) and p.info["pressure"] == pytest.approx(1e6, rel=1e-3)
    assert again.packing.info["cached"] and not p.info.get("cached")
    np.testing.assert_array_equal(again.packing.xy, p.xy)
    np.testing.assert_array_equal(again.contact_k, model.contact_k)
    assert model.per_contact and model.rotation and not model.lattice and model.k_g == 0
    k_n, k_t, k_g = model.contact_k.T
    assert np.all(k_n > 0) and np.ptp(k_n) > 0.3 * np.mean(k_n)            # each from its own overlap
    assert np.allclose(k_t / k_n, 2 * (1 - 0.22) / (2 - 0.22), rtol=1e-12)  # Mindlin's ratio, same radius
    length = np.linalg.norm(p.xy[p.contacts[:, 1]] - p.xy[p.contacts[:, 0]], axis=1)
    assert np.allclose(k_n * p.overlap, 1.5 * (-k_g * length), rtol=1e-10)  # f0 = 2/3 k_n delta
    for a, b in ((0, 1), (1, 0)):                                          # both slots of every contact
        i, j = p.contacts[:, a], p.contacts[:, b]
        slot = np.argmax(model.neighbour[i] == j[:, None], axis=1)
        np.testing.assert_array_equal(model.slot_k[i, slot], model.contact_k)
    assert model.slot_k[model.neighbour < 0].max(initial=0) == 0
    walls = model.wall_edge_k > 0                                          # the walls' own stiffness
    assert walls.any() and np.ptp(model.wall_edge_k[walls]) > 0 and np.all(model.boundary[walls.any(1)] == 2)
    lattice = model_mod.build_model(make_scene(material=GLASS, packing={"pressure": 1e6}),
                                    build_packing(make_scene(material=GLASS, packing={"pressure": 1e6}).packing,
                                                  scene.material.diameter))
    assert not lattice.per_contact                                       # the lattice keeps its scalars


def test_kernel_forces_of_per_contact_springs_are_minus_k_u(built):
    """Contact, wall and prestress forces and torques of the fused pass from a random state: -K [u,
    theta] to 1e-12 (normal, Mindlin and prestress springs of each contact, the walls' own)."""
    scene, model, _, _ = built
    rng = np.random.default_rng(3)
    u, theta = rng.normal(0, 1e-9, (model.n, 2)), rng.normal(0, 1e-6, model.n)
    solver = solver_from(model, scene, u, theta)
    assert solver.scheme.per_contact and solver.scheme.per_slot and not solver.scheme.paired
    got, x = pass_forces_and_stiffness(solver, model, u, theta)
    expect = -(model.stiffness_matrix() @ x)
    tol = 1e-12 * np.max(np.abs(expect))
    assert np.max(np.abs(got - expect)) < tol
    no_prestress = dataclasses.replace(model, contact_k=model.contact_k * [1, 1, 0])
    assert np.max(np.abs(got + no_prestress.stiffness_matrix() @ x)) > 1e3 * tol      # k_g counts
    means = dataclasses.replace(model, contact_k=None, slot_k=None)
    assert np.max(np.abs(got + means.stiffness_matrix() @ x)) > 1e-2 * np.max(np.abs(expect))


@pytest.mark.parametrize("strips", [False, True])
def test_steps_with_turning_grains_are_the_reference_steppers(built, strips):
    """40 steps (fused, or in strips) from a random state with the source firing: displacements,
    rotations and velocities as the NumPy reference stepper's on [u, theta] to 1e-12."""
    scene, model, _, _ = built
    rng = np.random.default_rng(4)
    u, theta = rng.normal(0, 1e-9, (model.n, 2)), rng.normal(0, 1e-6, model.n)
    v, omega = rng.normal(0, 1e-3, (model.n, 2)), rng.normal(0, 1.0, model.n)
    steps = 40
    solver = solver_from(model, scene, u, theta, v, omega, steps=steps, strips=strips)
    if strips:
        solver.strip_steps(0, steps, steps + 1)
    else:
        for n in range(steps):
            solver.fused_steps(n, 1)
    src, dt = scene.source, solver.dt

    def force(n):
        f = np.zeros(2 * model.n)
        f[2 * model.source_id: 2 * model.source_id + 2] = (np.asarray(src.direction) * src.amplitude
                                                           * ricker(n * dt, src.frequency, src.delay))
        return f
    _, (u_ref, v_ref, th_ref, w_ref) = integrate(
        model.stiffness_matrix(), model.mass, model.damping, np.zeros_like(model.wall_k), dt, steps,
        np.concatenate([u.ravel(), theta]), np.concatenate([v.ravel(), omega]), force=force,
        inertia=model.inertia)
    close = lambda a, b: np.max(np.abs(a - b)) < 1e-12 * np.max(np.abs(b))
    assert close(solver.state.displacement(steps), u_ref) and close(solver.state.velocity(), v_ref)
    assert close(solver.state.theta.to_numpy()[steps % 2], th_ref) and close(solver.state.omega.to_numpy(), w_ref)


def test_random_hertz_scene_runs_and_conserves_energy(built, monkeypatch):
    scene, _, _, cache = built
    monkeypatch.setenv("TAICHIGRAN_CACHE", str(cache))
    sim = simulate(scene, progress=False)
    energy = sim.summary["energy"]
    assert energy["source_work"] > 0 and abs(energy["balance_error_relative"]) < 1e-12
    assert sim.model.per_contact
    c = sim.summary["compression"]                 # summary.json records what the walls carry
    assert c["pressure_target"] == 1e6 and abs(c["pressure"][0] / 1e6 - 1) < 1e-3
    assert len(c["pressure"]) == scene.run.realisations and c["residual_force_relative"][0] < 1e-3


def test_disordered_hertz_scene_errors():
    with pytest.raises(UserError, match=r'^test.toml: \[packing\] vacancy_fraction: must be 0 with contact_law = '
                                        r'"hertz"'):
        make_scene(material=GLASS, packing={**RANDOM, "vacancy_fraction": 0.1})
    with pytest.raises(UserError, match=r'\[boundary\] kind: must be "rigid" with contact_law = "hertz"'):
        make_scene(material=GLASS, packing=RANDOM, boundary={"kind": "absorbing"})


def test_the_memory_estimate_counts_the_per_contact_springs(built):
    """footprint's model bytes a grain against the built model's arrays (the springs per slot and per
    contact, the walls per edge): within 0.8-1.5 x, where leaving the springs out gives 0.7 x."""
    from taichigran.simulation import footprint

    scene, model, _, _ = built

    def nbytes(obj):
        return sum(v.nbytes if isinstance(v, np.ndarray) else nbytes(v) if dataclasses.is_dataclass(v) else 0
                   for v in (getattr(obj, f.name) for f in dataclasses.fields(obj)))

    est = footprint.estimate(scene)
    ratio = (est.memory["model"] / est.grains) / (nbytes(model) / model.n)
    assert 0.8 <= ratio <= 1.5, ratio


def test_a_compression_that_misses_its_pressure_is_refused(built, monkeypatch):
    """A servo that ends with the walls off the target (a packing too loose there) is an error in one
    line, never a packing (nor a cached one); one that finds no strain at all, likewise."""
    from taichigran.geometry import compress, pressed

    scene, _, _, _ = built
    packing = build_packing(scene.packing, scene.material.diameter)
    real = compress.compress
    monkeypatch.setattr(compress, "compress", lambda *a, **k: dataclasses.replace(real(*a, **k), pressure=0.0))
    with pytest.raises(UserError, match=r"^\[packing\] pressure: the compression of this packing .* did not "
                                        r"reach 1e\+06 Pa \(the walls carry 0 Pa") as err:
        pressed.pressed(packing, scene.material, 1e6, cache=False)
    assert "\n" not in str(err.value)

    def fails(*a, **k):
        raise RuntimeError("compression: the walls did not reach the pressure")
    monkeypatch.setattr(compress, "compress", fails)
    with pytest.raises(UserError, match=r"^\[packing\] pressure: compression: the walls did not reach"):
        pressed.pressed(packing, scene.material, 1e6, cache=False)
