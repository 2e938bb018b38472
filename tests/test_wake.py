"""The wake table (`fields.wake_table`): a run from rest steps only the blocks of grains that motion
can have reached, one contact a step from the sources, and gives the same bits as stepping them all."""
import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import make_scene
from scipy.sparse.csgraph import shortest_path

from taichigran.geometry.build import build_packing
from taichigran.physics.time_dispersion import TimeDispersion
from taichigran.simulation import model as model_mod
from taichigran.simulation.fields import wake_table
from taichigran.simulation.kernels import WAKE
from taichigran.simulation.solver import Solver

SQUARE = {"width": 60e-3, "height": 60e-3}
RING = {"radius": 4e-3, "count": 4}


def model_of(packing=None, realisations=1, **tables):
    """A model of `make_scene(**tables)` with its packing table updated by `packing`; `realisations`
    seeds merged side by side (one source each)."""
    packing = {**SQUARE, **(packing or {})}
    centre = [packing["width"] / 2, packing["height"] / 2]
    scene = make_scene(packing=packing, receivers=[{"ring": {**RING, "center": centre}}], source={"position": centre},
                       **tables)
    models = []
    for k in range(realisations):
        spec = dataclasses.replace(scene.packing, seed=scene.packing.seed + k)
        models.append(model_mod.build_model(scene, build_packing(spec, scene.material.diameter, progress=False)))
    return (models[0] if realisations == 1 else model_mod.merge(models)), scene


def contact_distance(model) -> np.ndarray:
    """[N] the fewest contacts from a source grain to each grain, by scipy's breadth-first shortest paths
    (inf where none leads)."""
    i, s = np.nonzero(model.neighbour >= 0)
    graph = sp.csr_matrix((np.ones(len(i)), (i, model.neighbour[i, s])), shape=(model.n, model.n))
    return shortest_path(graph, unweighted=True, indices=model.source_ids).min(axis=0)


@pytest.mark.parametrize("packing, realisations", [({"vacancy_fraction": 0.15}, 2),
                                                   ({"kind": "random", "radius_spread": 0.2,
                                                     "target_porosity": 0.15, "width": 10e-3,
                                                     "height": 10e-3}, 1)])
def test_wake_table_is_each_blocks_contact_distance_from_the_sources(packing, realisations):
    """Each block's entry is the least contact distance of its grains from any source (scipy's
    shortest paths, an independent search), capped at the run's steps; grains no contact path
    reaches (vacancies' islands, rattlers) never wake."""
    model, _ = model_of(packing, realisations)
    steps = 40
    hops = np.minimum(contact_distance(model), steps)
    padded = np.full(-(-model.n // WAKE) * WAKE, steps, float)
    padded[: model.n] = hops
    want = padded.reshape(-1, WAKE).min(axis=1)
    got = wake_table(model, steps)
    assert got.dtype == np.int32 and np.array_equal(got, want)
    assert got.min() == 0                                # the sources' blocks


def test_wake_table_steps_everything_where_rest_is_not_force_free():
    """The nonlinear Hertz law (prestressed contacts balanced only to the packing's relaxation) and a
    contact law with a negative rest overlap: every block from step 0."""
    model, _ = model_of()
    assert wake_table(model, 40).max() == 40             # blocks beyond reach
    assert not wake_table(dataclasses.replace(model, nonlinear=True), 40).any()
    stretched = dataclasses.replace(model, overlap=model.overlap - 1e-9)
    assert not wake_table(stretched, 40).any()


def run(model, scene, *, from_rest, fused, poke=None, steps=60, precision="f64", correct=False):
    """Traces, energy series, frames and tallies of `steps` steps at 0.9 of the critical step (with
    `correct`, the time-dispersion correction: more steps stepped); `poke`: (grain, displacement) set
    in the state before the run."""
    dt_crit = 2 / model.omega_max()
    correction = TimeDispersion.of(0.9 * dt_crit, 2 / dt_crit, scene.source) if correct else None
    solver = Solver(model, scene.source, dt=0.9 * dt_crit, steps=steps, precision=precision, dt_critical=dt_crit,
                    fused=fused, from_rest=from_rest, correction=correction)
    assert solver.scheme.wake == from_rest
    if poke is not None:
        u = np.zeros((2, model.n, 2))
        u[0, poke[0]] = poke[1]
        solver.state.u.from_numpy(u)
    result = solver.run(energy_every=1, frame_every=10)
    return result, solver.record.read(), solver.state.displacement(steps)


RANDOM_ROTATING = {"packing": {"kind": "random", "radius_spread": 0.2, "target_porosity": 0.15, "width": 30e-3,
                               "height": 30e-3},
                   "material": {"shear_stiffness": 1e9}}
CASES = {"dashpots-two-sources": ({"boundary": {"kind": "absorbing"}}, 2, {}),
         "contact-law": ({"material": {"contact_law": "contact"}}, 1, {}),
         "random-rotation": (RANDOM_ROTATING, 1, {"steps": 25}),
         "layer-f32-corrected": ({"boundary": {"kind": "layer", "layer_grains": 8}}, 1,
                                 {"steps": 40, "precision": "f32", "correct": True})}


@pytest.mark.parametrize("fused", [False, True], ids=["strips", "fused"])
@pytest.mark.parametrize("case", CASES)
def test_a_run_from_rest_is_the_same_bits_as_stepping_every_grain(fused, case):
    """Dashpots with two realisations' sources side by side, the contact law on rigid walls, a random
    packing (its neighbour table and normals) with shear springs and rotation, and the graded layer in
    f32 with the time-dispersion correction, in the CPU's strips and in fused launches (a GPU's):
    traces (raw ones too), frames and the final displacements byte for byte, the energy series and
    tallies too in strips (fused launches' sums come in the order the threads finish, so they agree to
    round-off, as two runs of them do), while the wake skipped a third of the grain-steps or more
    (`Result.stepped_share`, against a count of the blocks awake at each step); every grain stepped,
    the share is 1. (That stepping every grain gives the scheme's answer is the rest of the suite's:
    the reference stepper, the modal solution.)"""
    tables, realisations, options = CASES[case]
    tables = dict(tables)
    model, scene = model_of(tables.pop("packing", None), realisations, **tables)
    got = run(model, scene, from_rest=True, fused=fused, **options)
    want = run(model, scene, from_rest=False, fused=fused, **options)
    (a, tally_a, u_a), (b, tally_b, u_b) = got, want
    stepped = options.get("steps", 60) + (a.raw_traces.shape[1] - a.steps if a.raw_traces is not None else 0)
    awake = np.arange(stepped)[:, None] >= np.repeat(wake_table(model, stepped), WAKE)[: model.n]
    assert a.stepped_share == pytest.approx(awake.mean(), rel=1e-12) and a.stepped_share < 0.7
    assert b.stepped_share == 1.0
    assert a.traces.tobytes() == b.traces.tobytes() and np.abs(a.traces).max() > 0
    if options.get("correct"):
        assert a.raw_traces.tobytes() == b.raw_traces.tobytes()
    for key in a.energy:      # fused launches sum in the order the threads finish: round-off apart
        if fused:
            assert np.allclose(a.energy[key], b.energy[key], rtol=1e-13, atol=0), key
        else:
            assert a.energy[key].tobytes() == b.energy[key].tobytes(), key
    for key in ("velocity", "displacement"):
        assert a.frames[key].tobytes() == b.frames[key].tobytes(), key
    assert u_a.tobytes() == u_b.tobytes()
    assert a.max_displacement == b.max_displacement
    for key in tally_a:
        assert tally_a[key] == tally_b[key] if not fused else np.isclose(tally_a[key], tally_b[key], rtol=1e-13), key


@pytest.mark.parametrize("fused", [False, True], ids=["strips", "fused"])
def test_grains_the_wake_has_not_reached_are_not_stepped(fused):
    """A grain displaced by hand in a block the wake reaches only after the run keeps its displacement
    in a run `from_rest` (it is skipped, as the caller promised rest), and moves when every grain is
    stepped, as it does in a second run of the solver `from_rest` (which goes on from a moving state)."""
    model, scene = model_of()
    steps = 20
    far = int(np.argmax(np.repeat(wake_table(model, steps), WAKE)[: model.n]))
    assert wake_table(model, steps)[far // WAKE] == steps
    poke = (far, [1e-18, 0.0])
    *_, u_skipped = run(model, scene, from_rest=True, fused=fused, poke=poke, steps=steps)
    *_, u_stepped = run(model, scene, from_rest=False, fused=fused, poke=poke, steps=steps)
    assert np.array_equal(u_skipped[far], [1e-18, 0.0])
    assert not np.array_equal(u_stepped[far], [1e-18, 0.0])
    dt_crit = 2 / model.omega_max()
    again = Solver(model, scene.source, dt=0.9 * dt_crit, steps=steps, dt_critical=dt_crit, fused=fused, from_rest=True)
    again.run(energy_every=steps)
    u = np.zeros((2, model.n, 2))
    u[0, far] = u[1, far] = poke[1]
    again.state.u.from_numpy(u)
    second = again.run(energy_every=steps)
    assert second.stepped_share == 1.0 and not np.array_equal(again.state.displacement(steps)[far], [1e-18, 0.0])


def test_a_run_that_would_skip_little_carries_no_wake_table():
    """A box the wave fills within a few steps of its run: more than WAKE_WORTH of the grain-steps
    would be stepped, so none is skipped and the pass is compiled without the table."""
    model, scene = model_of({"width": 12e-3, "height": 8e-3})
    dt_crit = 2 / model.omega_max()
    solver = Solver(model, scene.source, dt=0.9 * dt_crit, steps=200, dt_critical=dt_crit, from_rest=True)
    assert not solver.scheme.wake and not hasattr(solver.fields, "wake")
    assert solver.run(energy_every=50).stepped_share == 1.0
