"""Contacts under the `contact` law (compression only): each open contact counted once, and the walls
as contacts too: they push and never pull, with the working-point overlap that balances the rest
preload of the grains touching them; under `bonded` the walls stay two-way springs."""
import numpy as np
import pytest
from conftest import make_scene
from test_kernels import R, chain, contact_forces, solver_at

from taichigran.geometry.build import build_packing
from taichigran.simulation import model as model_mod

OVERLAP = 1e-9      # m, the chain's initial overlap


def open_contacts(model, u):
    """Contacts (grain pairs, each once) and wall contacts stretched past their rest overlap at u."""
    i, j = model.packing.contacts.T
    d = model.packing.xy[j] - model.packing.xy[i]
    n = d / np.linalg.norm(d, axis=1)[:, None]
    stretch = np.sum(n * (u[j] - u[i]), axis=1)
    grains = int(np.count_nonzero(stretch > model.packing.overlap + OVERLAP))
    gap = -(u @ model_mod.WALL_NORMALS.T)                          # [N, 4] away from each edge
    walls = int(np.count_nonzero((model.wall_edge_k > 0) & (gap > model.wall_overlap)))
    return grains, walls


@pytest.mark.parametrize("boundary", ["free", "rigid"])
def test_open_contacts_are_counted_once(boundary):
    """The chain of three grains from a state that opens and closes its contacts: the tally is the
    number of (contact, step) pairs open, each contact once (today: twice, from both grains' tables),
    and under rigid walls each wall contact that has let go of its grain counts as one too."""
    model, scene = chain(boundary, contact_law="contact", initial_overlap=OVERLAP)
    rng = np.random.default_rng(4)
    u, v = rng.normal(0, 3 * OVERLAP, (3, 2)), rng.normal(0, 2e-3, (3, 2))
    steps = 30
    solver = solver_at(model, scene, u, v, steps=steps)
    want = np.zeros(2, int)
    for n in range(steps):
        want += open_contacts(model, solver.state.displacement(n))
        solver.fused_steps(n, 1)
    assert want[0] > 5 and (want[1] > 5) == (boundary == "rigid")
    assert solver.record.read()["open_contact_steps"] == want.sum()


def test_walls_push_and_never_pull_under_the_contact_law():
    """Grain 0 pulled off the left wall by more than the wall's overlap: the wall's force cancels its
    preload and goes no further (no tension); pushed into a wall, it is Kn times the push. Grain 0's
    left wall carries the chain's preload (overlap 1e-9 m), the unloaded bottom and top walls none."""
    model, scene = chain("rigid", contact_law="contact", initial_overlap=OVERLAP)
    assert np.allclose(model.wall_overlap[0], [OVERLAP, 0, 0, 0], rtol=1e-12, atol=0)
    assert np.allclose(model.wall_overlap[2], [0, 0, OVERLAP, 0], rtol=1e-12, atol=0)
    k = model.k_n
    u = np.array([[5 * OVERLAP, 2e-10], [0.0, -3e-10], [0.0, 0.0]])
    f, _ = contact_forces(solver_at(model, scene, u))
    # grain 0 in x: the 0-1 contact closes by 5e-9 (k 5e-9 to the left), the wall lets go: -k 1e-9
    assert f[0, 0] == pytest.approx(-k * 5 * OVERLAP - k * OVERLAP, rel=1e-12)
    # in y: moved up 2e-10 off the unloaded bottom wall (which lets go) and into the top one
    assert f[0, 1] == pytest.approx(-k * 2e-10, rel=1e-12)
    assert f[1, 1] == pytest.approx(k * 3e-10, rel=1e-12)                 # pushed into the bottom wall
    bonded, scene_b = chain("rigid")                                      # bonded: two-way springs
    f, _ = contact_forces(solver_at(bonded, scene_b, u))
    assert f[0, 1] == pytest.approx(-2 * k * 2e-10, rel=1e-12)
    assert f[0, 0] == pytest.approx(-k * 5 * OVERLAP - k * 5 * OVERLAP, rel=1e-12)


def test_wall_overlap_balances_the_rest_preload_of_the_edge_grains():
    """Rigid lattice under the contact law: every contact is pre-compressed by the initial overlap, so
    a grain on the bottom wall is pushed down by sqrt(3) Kn overlap and one on the left wall by 2 Kn
    overlap; each wall's working-point overlap pushes back by as much. Along each wall normal the
    grain's rest forces then sum to zero."""
    scene = make_scene(material={"contact_law": "contact", "initial_overlap": 1e-8})
    model = model_mod.build_model(scene, build_packing(scene.packing, 2 * R))
    touching = model.wall_edge_k > 0
    assert touching[:, 1].sum() > 10 and touching[:, 0].sum() > 3
    bottom_only = touching[:, 1] & (touching.sum(axis=1) == 1)
    left_only = touching[:, 0] & (touching.sum(axis=1) == 1)
    assert np.allclose(model.wall_overlap[bottom_only, 1], np.sqrt(3) * 1e-8, rtol=1e-9)
    assert np.allclose(model.wall_overlap[left_only, 0], 2e-8, rtol=1e-9)
    push = -np.einsum("ns,nsk->nk", model.overlap, model.normal)      # contacts' preload / Kn
    walls = -(model.wall_overlap * touching) @ model_mod.WALL_NORMALS  # the walls' / Kn
    net = push + walls
    for e, ax in enumerate((0, 1, 0, 1)):
        assert np.max(np.abs(net[touching[:, e], ax])) < 1e-12 * 1e-8
    bonded = model_mod.build_model(make_scene(), build_packing(scene.packing, 2 * R))
    assert np.array_equal(bonded.wall_k, model.wall_k) and not bonded.wall_overlap.any()
