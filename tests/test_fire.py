"""The FIRE relaxation on the device (taichigran.geometry.fire): bit-identical whatever the run and the
thread count, in equilibrium by an independent NumPy check over all pairs (not the Verlet lists), and its
lists rebuilt only when needed (the kernels and the controller alone: tests/test_disorder.py)."""
import numpy as np
from scipy.spatial import cKDTree

from taichigran.backend import init_taichi
from taichigran.geometry import disorder, fire
from taichigran.geometry.packing import Packing

D = 0.7e-3


def placement(side=9e-3, seed=5):
    """About 180 grains (side 9 mm) of porous.toml's kind (radius spread 0.2, porosity 0.15), before relaxation."""
    return disorder._placement("random", side, side, D, 0.2, 0.15, np.random.default_rng(seed))


def fields_on(threads, xy0, r, box, launch_a_step=False, workers=None):
    """Fields for fire.iterate on `threads` CPU threads, lengths in D (`launch_a_step`: a GPU's loop,
    one launch a step that rebuilds its own lists, run on the CPU; `workers`: tasks of the CPU's
    launches, else one a thread); returns them and the masses."""
    init_taichi("cpu", "f64", threads=threads)
    xy, r = xy0 / D, r / D
    mass = (r / 0.5) ** 2
    s = fire.allocate(xy, r, mass, fire.grid(xy, r, tuple(b / D for b in box)))
    s.cpu, s.workers = not launch_a_step, workers or s.workers
    return s, mass


def iterate(s, mass, **limits):
    """fire.iterate from a fresh controller, the defaults but `limits`; returns (steps, converged, residual)."""
    kw = dict(tolerance=fire.TOLERANCE, max_steps=fire.MAX_STEPS, grow_steps=fire.GROW_STEPS) | limits
    return fire.iterate(s, fire.Control(float(mass.min())), lambda *a: None, grow_from=fire.GROW_FROM, **kw)


def relax_on(threads, xy0, r, box, launch_a_step=False, workers=None, **limits):
    """`fields_on` then `iterate`; returns the positions, the lists' rebuilds and (steps, converged,
    residual)."""
    s, mass = fields_on(threads, xy0, r, box, launch_a_step, workers)
    result = iterate(s, mass, **limits)
    return s.x.to_numpy(), int(s.flags[3]), result


def test_same_packing_bit_for_bit_whatever_the_run_and_thread_count():
    xy0, r, box, _ = placement()
    runs = [relax_on(threads, xy0, r, box) for threads in (1, 2, 2)]
    for xy, rebuilds, result in runs[1:]:
        np.testing.assert_array_equal(xy, runs[0][0])
        assert (rebuilds, result) == runs[0][1:]
    rebuilds, (steps, converged, _) = runs[0][1:]
    assert converged and 1 < rebuilds < steps / 10      # the lists rebuilt only when grains have moved


def test_cpu_launches_of_many_steps_give_the_one_launch_a_step_packing():
    """The CPU's launches (`_steps`: workers taking items, lists rebuilt between launches) against the
    GPU's loop run on the CPU (`_step`, its rebuild inside): the same packing, bit for bit."""
    xy0, r, box, _ = placement(seed=7)
    many, single = relax_on(2, xy0, r, box), relax_on(2, xy0, r, box, launch_a_step=True)
    np.testing.assert_array_equal(many[0], single[0])
    assert many[1:] == single[1:] and many[2][1]


def test_many_items_a_phase_on_two_threads_give_the_one_launch_a_step_packing():
    """About 1 400 grains: three force and three move items a step (the last one short), on two
    threads with two and four workers, stopped by the tolerance in mid-launch and cut at a max_steps
    that is not a multiple of the host's look: the same as one launch a step, bit for bit."""
    xy0, r, box, _ = placement(side=25e-3)
    cases = [dict(tolerance=0.05, grow_steps=100), dict(max_steps=437, grow_steps=100)]
    for limits in cases:
        single = relax_on(2, xy0, r, box, launch_a_step=True, **limits)
        for workers in (2, 4):
            many = relax_on(2, xy0, r, box, workers=workers, **limits)
            np.testing.assert_array_equal(many[0], single[0])
            assert many[1:] == single[1:]
    assert single[2][0] == 437 and not single[2][1]               # the second case: cut, not relaxed


def test_items_of_any_size_give_the_same_packing(monkeypatch):
    """A work item groups blocks and nothing else (`fire.Fields.item`): items of one block, the default
    (4), and one item a phase holding every block give the same packing on two workers, bit for bit."""
    xy0, r, box, _ = placement(side=25e-3)
    limits = dict(max_steps=300, grow_steps=100)
    default = relax_on(2, xy0, r, box, **limits)
    for least, a_worker in ((1, 10 ** 6), (10 ** 6, 8)):
        monkeypatch.setattr(fire, "ITEM", least)
        monkeypatch.setattr(fire, "ITEMS_A_WORKER", a_worker)
        s, _ = fields_on(2, xy0, r, box)
        assert s.item == (1 if least == 1 else 10 ** 6) and s.nb > 8
        other = relax_on(2, xy0, r, box, **limits)
        np.testing.assert_array_equal(other[0], default[0])
        assert other[1:] == default[1:]


def test_more_workers_than_threads_wait_for_no_one_and_give_the_same_packing():
    """Four tasks on one thread run one after the other: the first takes every item in order (a wait
    is only on items taken before, by a running worker), the others find none left: no deadlock."""
    xy0, r, box, _ = placement(seed=7)
    np.testing.assert_array_equal(relax_on(1, xy0, r, box, workers=4)[0], relax_on(2, xy0, r, box)[0])


def test_a_relaxed_packing_relaxes_again_the_same_on_both_loops():
    """A second `iterate` on the same fields, to a tighter tolerance after a loose one has stopped the
    first: the controller starts anew (running, no steps counted) on the CPU's launches and on the
    GPU's loop alike, so both move the grains the same, bit for bit."""
    xy0, r, box, _ = placement(seed=7)
    runs = []
    for launch_a_step in (False, True):
        s, mass = fields_on(2, xy0, r, box, launch_a_step)
        stages = [iterate(s, mass, tolerance=tol, grow_steps=100) for tol in (0.05, 1e-4)]
        runs.append((s.x.to_numpy(), stages))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    (first, _, _), (second, converged, residual) = runs[0][1]
    assert converged and residual < 1e-4 and 0 < second and first > 100


def numpy_net_forces(xy, r, box):
    """[N, 2] net force on each grain (k = 1, lengths in D) from every overlapping pair and wall, by a
    KD-tree over all pairs; and the overlaps of the pairs."""
    pairs = cKDTree(xy).query_pairs(2 * r.max(), output_type="ndarray")
    d = xy[pairs[:, 1]] - xy[pairs[:, 0]]
    dist = np.linalg.norm(d, axis=1)
    ov = r[pairs[:, 0]] + r[pairs[:, 1]] - dist
    on = ov > 0
    pairs, d, dist, ov = pairs[on], d[on], dist[on], ov[on]
    push = (ov / dist)[:, None] * d
    f = np.zeros_like(xy)
    np.add.at(f, pairs[:, 0], -push)
    np.add.at(f, pairs[:, 1], push)
    x0, y0, x1, y1 = box
    f[:, 0] += np.maximum(x0 - (xy[:, 0] - r), 0) - np.maximum(xy[:, 0] + r - x1, 0)
    f[:, 1] += np.maximum(y0 - (xy[:, 1] - r), 0) - np.maximum(xy[:, 1] + r - y1, 0)
    return f, ov


def test_relaxed_packing_is_in_equilibrium_by_an_independent_check():
    xy0, r, box, target = placement(seed=6)
    xy, _, (steps, converged, residual) = relax_on(2, xy0, r, box)
    assert converged and residual < fire.TOLERANCE
    box_d = tuple(b / D for b in box)
    f, ov = numpy_net_forces(xy, r / D, box_d)
    # every contact on the lists: the largest net force over the mean contact force, over all pairs
    assert np.max(np.linalg.norm(f, axis=1)) / ov.mean() < fire.TOLERANCE * 1.001
    # overlaps of a packing 0.01 below jamming: small, none beyond a tenth of a diameter
    assert 1e-3 < ov.mean() < 2e-2 and ov.max() < 0.1
    # the statistics of the relaxation before it ran on the device (porosity 0.158-0.162, mean
    # coordination 4.24-4.32 at 1e3-1e5 grains; here 500 grains, so a wider band)
    xy, r, contacts, overlap, _ = disorder._network(xy * D, r, box)
    s = disorder.statistics(Packing(xy=xy, radius=r, contacts=contacts, overlap=overlap, box=box))
    assert 0.15 < s["porosity"] < 0.175 and 4.0 < s["mean_coordination"] < 4.6
