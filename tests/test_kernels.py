"""The kernels alone, on models small enough to check by hand: the contact forces of a 3-grain chain
against Kn x stretch, and steps of the fused passes and of strips against the NumPy reference stepper
to round-off (walls, dashpots, source, both ways of knowing the normals)."""
import dataclasses

import numpy as np
import pytest
import taichi as ti
from conftest import make_scene

from taichigran.geometry.build import build_packing
from taichigran.geometry.packing import Packing
from taichigran.physics.wavelet import ricker
from taichigran.simulation import fields, kernels
from taichigran.simulation import model as model_mod
from taichigran.simulation.reference import Gather, integrate
from taichigran.simulation.solver import Solver, mid_step

R = 0.35e-3


def chain(boundary="free", lattice=True, **material):
    """Three touching grains on the x axis in a box they fill: contacts 0-1 and 1-2."""
    packing = Packing(xy=np.array([[R, R], [3 * R, R], [5 * R, R]]), radius=np.full(3, R),
                      contacts=np.array([[0, 1], [1, 2]]), overlap=np.zeros(2), box=(0.0, 0.0, 6 * R, 2 * R))
    scene = make_scene(boundary={"kind": boundary}, material=material)
    model = model_mod.build_model(scene, packing)
    assert model.lattice and model.neighbour.shape == (3, 6)
    return dataclasses.replace(model, lattice=lattice), scene


def solver_at(model, scene, u, v=None, theta=None, steps=1, strips=False, **kw):
    """A solver whose state is u_0 = u, v_{-1/2} = v (and theta_0 = theta), its launches fused (a
    GPU's) or `strips` (the CPU's)."""
    solver = Solver(model, scene.source, dt=0.2 * 2 / model.omega_max(), steps=steps, fused=not strips, **kw)
    solver.state.u.from_numpy(np.stack([u, np.zeros_like(u)]))
    if v is not None:
        solver.state.v.from_numpy(v)
    if theta is not None:
        solver.state.theta.from_numpy(np.stack([theta, np.zeros_like(theta)]))
    return solver


def close(a, b, rel=1e-13):
    """Equal to round-off of the largest entry (the compiled-in normal at 180 degrees is (-1, 1e-16))."""
    b = np.asarray(b, float)
    return np.max(np.abs(np.asarray(a) - b)) <= rel * np.max(np.abs(b))


def contact_forces(solver):
    force = ti.Vector.field(2, ti.f64, shape=solver.model.n)
    torque = ti.field(ti.f64, shape=solver.model.n)
    kernels.forces(solver.scheme, solver.fields, solver.state, solver.record, 0, force, torque)
    return force.to_numpy(), torque.to_numpy()


@pytest.mark.parametrize("lattice", [True, False])        # normals compiled in, or read from memory
def test_chain_forces_are_kn_times_stretch(lattice):
    model, scene = chain(lattice=lattice)
    u = np.array([[1e-9, 4e-10], [-2e-9, 0.0], [5e-10, -3e-10]])
    f, tau = contact_forces(solver_at(model, scene, u))
    k, s01, s12 = model.k_n, u[1, 0] - u[0, 0], u[2, 0] - u[1, 0]      # stretches along the chain
    expect = np.array([[k * s01, 0.0], [k * (s12 - s01), 0.0], [-k * s12, 0.0]])
    assert close(f, expect) and np.all(tau == 0)


def test_chain_forces_with_walls_contact_law_and_shear_springs():
    u = np.array([[1e-9, 4e-10], [-2e-9, 0.0], [5e-10, -3e-10]])
    model, scene = chain("rigid")                      # every grain touches the bottom and top walls
    f, _ = contact_forces(solver_at(model, scene, u))
    k, s01, s12 = model.k_n, u[1, 0] - u[0, 0], u[2, 0] - u[1, 0]
    walls = model.wall_k * u
    assert np.all(model.wall_k[:, 1] == 2 * k) and model.wall_k[0, 0] == k and model.wall_k[1, 0] == 0
    assert close(f, np.array([[k * s01, 0], [k * (s12 - s01), 0], [-k * s12, 0]]) - walls)

    model, scene = chain(contact_law="contact", initial_overlap=1e-9)
    f, _ = contact_forces(solver_at(model, scene, u))   # 0-1 compressed (3e-9 m), 1-2 pulled past 1e-9
    assert close(f[:, 0], [k * s01, k * (1e-9 - s01), -k * 1e-9])

    model, scene = chain(shear_stiffness=1e9)
    theta = np.array([1e-6, -2e-6, 0.0])
    f, tau = contact_forces(solver_at(model, scene, u, theta=theta))
    ks = model.k_s
    slip01 = (u[1, 1] - u[0, 1]) - R * theta[0] - R * theta[1]  # t = (0, 1) along the chain
    slip12 = (u[2, 1] - u[1, 1]) - R * theta[1] - R * theta[2]
    assert close(f[:, 1], [ks * slip01, ks * (slip12 - slip01), -ks * slip12])
    assert close(tau, [R * ks * slip01, R * ks * (slip01 + slip12), R * ks * slip12])


def source_force(model, scene, dt):
    """F_src(t_n) [2N] (N) of the scene's Ricker source at the model's source grain."""
    src = scene.source
    amp = np.asarray(src.direction) * src.amplitude

    def force(n):
        f = np.zeros(2 * model.n)
        f[2 * model.source_id: 2 * model.source_id + 2] = amp * ricker(n * dt, src.frequency, src.delay)
        return f
    return force


def reference_steps(model, scene, dt, u, v, steps):
    """The reference stepper from the same state with the same source; its record of every step."""
    walls_in_k = np.zeros_like(model.wall_k)           # stiffness_matrix holds the walls
    return integrate(model.stiffness_matrix(), model.mass, model.damping, walls_in_k, dt, steps,
                     u, v, record=range(steps), force=source_force(model, scene, dt))


@pytest.mark.parametrize("boundary, lattice, strips", [("absorbing", True, False), ("rigid", False, False),
                                                       ("absorbing", False, True)])
def test_steps_are_the_reference_steppers(boundary, lattice, strips):
    """40 steps of the chain from a random state (the source at grain 2, firing): u, v, the trace and
    the tallies (source work and absorbed energy) equal the reference stepper's to round-off."""
    model, scene = chain(boundary, lattice)
    rng = np.random.default_rng(1)
    u, v = rng.normal(0, 1e-9, (3, 2)), rng.normal(0, 1e-3, (3, 2))
    steps = 40
    solver = solver_at(model, scene, u, v, steps=steps, strips=strips)
    if strips:
        solver.strip_steps(0, steps, steps + 1)
    else:
        for n in range(steps):
            solver.fused_steps(n, 1)
    rec, (u_ref, v_ref) = reference_steps(model, scene, solver.dt, u, v, steps)
    tol = lambda x: 1e-12 * np.max(np.abs(x))
    assert np.max(np.abs(solver.state.displacement(steps) - u_ref)) < tol(u_ref)
    assert np.max(np.abs(solver.state.velocity() - v_ref)) < tol(v_ref)
    trace = np.array([rec[n][1][model.receiver_ids[0]] for n in range(steps)])       # the mid-step mean
    half = solver.record.trace.to_numpy()[:1]                                          # v_{n+1/2}
    before = np.concatenate([[v[model.receiver_ids[0]]], half[0, :-1]])[None]         # v_{-1/2}: the start
    assert np.max(np.abs(0.5 * (before + half)[0] - trace)) < tol(trace)
    assert np.array_equal(mid_step(half)[0, 1:], (0.5 * (before + half))[0, 1:])
    v_mid = np.array([rec[n][1] for n in range(steps)])                          # [steps, 3, 2]
    absorbed = solver.dt * np.sum(model.damping * v_mid ** 2)
    src = scene.source
    f_src = np.outer(ricker(np.arange(steps) * solver.dt, src.frequency, src.delay), src.direction) * src.amplitude
    work = solver.dt * np.sum(v_mid[:, model.source_id] * f_src)
    tally = solver.record.read()
    assert tally["source_work"] == pytest.approx(work, rel=1e-10) and work != 0
    assert tally["absorbed"] == pytest.approx(absorbed, rel=1e-10) and (absorbed > 0) == (boundary == "absorbing")


def test_gather_is_the_stiffness_matrix_and_steps_as_the_kernels():
    """The bench's NumPy form (`Gather`) on a lattice with vacancies: K u as the sparse K, and 30
    steps of it as 30 steps of the fused pass."""
    scene = make_scene(boundary={"kind": "free"}, packing={"vacancy_fraction": 0.1})
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    rng = np.random.default_rng(2)
    u = rng.normal(0, 1e-9, (model.n, 2))
    assert np.allclose(Gather(model) @ u.reshape(-1), model.stiffness_matrix() @ u.reshape(-1),
                       rtol=0, atol=1e-12 * model.k_n * 1e-9)
    solver = solver_at(model, scene, u, steps=30)
    solver.fused_steps(0, 8)                           # one launch of 8 steps, then single steps
    for n in range(8, 30):
        solver.fused_steps(n, 1)
    _, (u_ref, _) = reference_steps(model, scene, solver.dt, u, None, 30)
    _, (u_gather, _) = integrate(Gather(model), model.mass, model.damping, model.wall_k, solver.dt, 30, u,
                                 force=source_force(model, scene, solver.dt))
    assert np.max(np.abs(u_gather - u_ref)) < 1e-12 * np.max(np.abs(u_ref))
    assert np.max(np.abs(solver.state.displacement(30) - u_gather)) < 1e-12 * np.max(np.abs(u_ref))


@pytest.mark.parametrize("strips, every", [(False, 3), (False, 9), (True, 7)])
def test_energy_samples_ride_on_the_step(strips, every):
    """The energy sample a step takes of the state before it (fused launches of 8 steps sampling
    every 2 (asked 3: the largest divisor of 8 below) or at their first step (asked 9: 8), strips
    every 7 steps, and after the last) equals the energy pass run alone on that state, and K + P
    equals the source work less the absorbed energy (the discrete energy is exact: docs/model.md)."""
    model, scene = chain("absorbing", lattice=True, shear_stiffness=1e9)
    u, v = np.zeros((3, 2)), np.zeros((3, 2))
    steps = 60
    solver = solver_at(model, scene, u, v, steps=steps, strips=strips)
    period = solver.sample_period(every)
    assert period == {3: 2, 9: 8, 7: 7}[every]
    result = solver.run(energy_every=every)
    alone, again, done = [], solver_at(model, scene, u, v, steps=steps), 0
    for n in [*range(0, steps, period), steps]:        # the same states, stepped again, measured alone
        for k in range(done, n):
            again.fused_steps(k, 1)
        done = n
        again.energy(n, 0)
        alone.append(again.record.series.to_numpy()[0])
    alone = np.array(alone)
    e = result.energy
    assert len(e["kinetic"]) == len(alone) == -(-steps // period) + 1 and e["t"][-1] == (steps - 0.5) * solver.dt
    scale = np.max(np.abs(alone[:, :2]))
    assert scale > 0 and np.max(np.abs(np.column_stack([e["kinetic"], e["potential"]]) - alone[:, :2])) < 1e-12 * scale
    budget = e["kinetic"] + e["potential"] - e["source_work"] + e["absorbed"]
    assert np.max(np.abs(budget)) < 1e-9 * np.max(e["source_work"]) and e["absorbed"][-1] > 0


def test_offset_patterns_are_the_neighbour_table():
    """A lattice's neighbour table as a dozen offset patterns (realisations side by side share them),
    exactly; a packing without the lattice's regularity keeps its table."""
    scene = make_scene(boundary={"kind": "rigid"}, packing={"width": 12e-3, "height": 6e-3},
                       source={"position": [6e-3, 3e-3]}, receivers=[{"position": [8e-3, 3e-3]}])
    one = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    model = model_mod.merge([one, one, one])
    pattern, offsets = fields.offset_patterns(model)
    assert len(offsets) <= 16 and pattern.dtype == np.uint8
    assert np.array_equal(np.arange(model.n)[:, None] + offsets[pattern], model.neighbour_or_self())
    assert fields.offset_patterns(dataclasses.replace(model, lattice=False)) is None
    assert fields.offset_patterns(model, most=len(offsets) - 1) is None


def test_traces_written_by_a_parallel_loop_as_on_one_thread():
    """The GPU's way of writing the traces (a parallel loop over the receivers at the top of the
    kernel of fused launches, `Scheme.gpu`), run here on the CPU: the same traces, bit for bit, as
    the one-thread loop, for several receivers (two of them on one grain) over launches of 8 steps."""
    positions = [[9.0e-3, 4.0e-3], [3.0e-3, 4.0e-3], [6.0e-3, 6.5e-3], [6.0e-3, 1.5e-3], [9.0e-3, 4.0e-3]]
    scene = make_scene(receivers=[{"position": p} for p in positions])
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    traces = []
    for parallel in (False, True):
        solver = Solver(model, scene.source, dt=0.5 * 2 / model.omega_max(), steps=64, fused=True)
        solver.scheme = dataclasses.replace(solver.scheme, gpu=parallel)
        traces.append(solver.run(energy_every=16).traces)
    assert traces[0].shape == (5, 64, 2) and np.max(np.abs(traces[0])) > 0
    assert np.array_equal(traces[0], traces[1])
