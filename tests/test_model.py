"""Packing, model and the optional physics a scene can switch on (rotation, compression-only contacts)."""
import dataclasses
import math

import numpy as np
import pytest
from conftest import make_scene

from taichigran.geometry import disorder
from taichigran.geometry import packing as packing_mod
from taichigran.geometry.build import build_packing
from taichigran.pipeline.run_scene import run_scene, simulate
from taichigran.simulation import model as model_mod

D = 0.70e-3


def test_hexagonal_packing_geometry():
    p = packing_mod.hexagonal(30e-3, 10.8e-3, D)
    assert p.n == 42 * 17                                  # 42 grains a row, 17 rows (Fig. 6 box)
    coord = p.coordination()
    assert coord.max() == 6 and np.mean(coord == 6) > 0.8
    d = np.linalg.norm(p.xy[p.contacts[:, 1]] - p.xy[p.contacts[:, 0]], axis=1)
    assert np.allclose(d, D) and np.all(p.overlap < 1e-15)
    x0, y0, x1, y1 = p.box
    assert (x0, y0) == (0, 0) and x1 <= 30e-3 and y1 <= 10.8e-3


def test_vacancies_remove_the_asked_fraction_reproducibly():
    full = packing_mod.hexagonal(30e-3, 30e-3, D)
    a = packing_mod.hexagonal(30e-3, 30e-3, D, vacancy_fraction=0.15, seed=3)
    b = packing_mod.hexagonal(30e-3, 30e-3, D, vacancy_fraction=0.15, seed=3)
    assert np.array_equal(a.xy, b.xy)
    assert 1 - a.n / full.n == pytest.approx(0.15, abs=0.03)


def test_ring_receivers_start_on_plus_x_and_go_clockwise():
    s = make_scene(packing={"width": 20e-3, "height": 20e-3}, source={"position": [10e-3, 10e-3]},
                   receivers=[{"ring": {"radius": 7e-3, "count": 8}}])
    xy = np.array(s.receivers[0].positions) - [10e-3, 10e-3]
    angles = np.degrees(np.arctan2(xy[:, 1], xy[:, 0]))
    assert np.allclose(angles, [0, -45, -90, -135, 180, 135, 90, 45])


def test_boundary_models():
    rigid = model_mod.build_model(make_scene(), build_packing(make_scene().packing, D))
    assert rigid.walls and not rigid.damped
    s = make_scene(boundary={"kind": "absorbing"})
    absorbing = model_mod.build_model(s, build_packing(s.packing, D))
    assert absorbing.damped and not absorbing.walls
    m = absorbing.mass[0]
    assert absorbing.dashpot_coefficient == pytest.approx(math.sqrt(3e9 * m))   # 1749 kg/s
    s = make_scene(boundary={"kind": "absorbing", "dashpot": "eq11"})
    eq11 = model_mod.build_model(s, build_packing(s.packing, D))
    assert eq11.dashpot_coefficient == pytest.approx(37.79, rel=1e-3)           # sqrt(Kn m_sphere)


def test_rotation_only_with_shear_stiffness_and_its_budget_closes():
    plain = simulate(make_scene())
    assert not plain.summary["model_choices"]["rotation"]
    sim = simulate(make_scene(material={"shear_stiffness": 1.0e9}))
    assert sim.summary["model_choices"]["rotation"]
    e = sim.result.energy
    err = e["kinetic"] + e["potential"] - e["source_work"]
    assert np.max(np.abs(err)) / e["source_work"].max() < 1e-9
    # tangential springs stiffen the lattice: the critical step is shorter
    assert sim.summary["dt_critical"] < plain.summary["dt_critical"]


def test_contact_law_opens_contacts_only_when_the_wave_beats_the_preload():
    run = {"time_dispersion": "none"}          # the contact law's default, for the bonded run too
    bonded = simulate(make_scene(run=run))
    tight = simulate(make_scene(material={"contact_law": "contact", "initial_overlap": 1e-6}, run=run))
    assert tight.summary["contacts_opened"]["contact_steps"] == 0
    assert np.allclose(tight.result.traces, bonded.result.traces, rtol=0, atol=1e-12)
    loose = simulate(make_scene(material={"contact_law": "contact", "initial_overlap": 1e-12}, run=run))
    assert loose.summary["contacts_opened"]["contact_steps"] > 0
    assert not np.allclose(loose.result.traces, bonded.result.traces, rtol=0, atol=1e-9)


def test_batched_realisations_match_separate_runs():
    """Two vacancy realisations in one launch give the traces of two separate runs: as stepped, to the
    bit; corrected for time dispersion to 1e-9, since the inverse transform's taper starts at the
    model's own omega_max, and the batched model's is the larger of the two."""
    batched = simulate(make_scene(packing={"vacancy_fraction": 0.1, "seed": 5},
                                  run={"time_step": 2.0e-7, "realisations": 2}))
    one = [simulate(make_scene(packing={"vacancy_fraction": 0.1, "seed": s}, run={"time_step": 2.0e-7}))
           for s in (5, 6)]
    tr = batched.result.traces
    assert tr.shape[0] == 2
    assert not np.allclose(one[0].result.traces, one[1].result.traces)   # they do differ
    for r in range(2):
        assert np.array_equal(batched.result.raw_traces[r], one[r].result.raw_traces[0])
        assert np.allclose(tr[r], one[r].result.traces[0], rtol=0, atol=1e-9 * np.abs(tr).max())
    e = batched.result.energy
    assert e["source_work"][-1] == pytest.approx(sum(o.result.energy["source_work"][-1] for o in one))


def test_realisations_are_written_each_in_its_own_frame(tmp_path):
    scene = make_scene(run={"realisations": 3, "duration": 5e-6})
    run_scene(scene, tmp_path, render=False, fit=False, progress=False)
    tr = np.load(tmp_path / "traces.npz")
    assert list(tr["realisation"]) == [0, 1, 2] and list(tr["receiver_group"]) == [0, 0, 0]
    assert np.allclose(tr["receiver_grain_xy"], tr["receiver_grain_xy"][0])   # same lattice site
    assert np.allclose(tr["receiver_distance"], tr["receiver_distance"][0])
    assert np.allclose(tr["velocity"], tr["velocity"][0], rtol=0, atol=1e-12 * np.abs(tr["velocity"]).max())


def test_absorbing_boundary_follows_vacancies_to_the_outermost_grain():
    """Where random vacancies remove a row's end grain, the next grain in takes its dashpot."""
    for vacancies in (0.0, 0.3):
        s = make_scene(packing={"width": 20e-3, "height": 20e-3, "vacancy_fraction": vacancies, "seed": 2},
                       source={"position": [10e-3, 10e-3]}, receivers=[{"position": [12e-3, 10e-3]}],
                       boundary={"kind": "absorbing"})
        m = model_mod.build_model(s, build_packing(s.packing, D))
        x, y = m.packing.xy.T
        row = np.rint(y / (math.sqrt(3) * D / 2)).astype(int)
        for r in np.unique(row):
            ends = np.nonzero(row == r)[0]
            for end in (ends[np.argmin(x[ends])], ends[np.argmax(x[ends])]):
                assert m.damping[end, 0] >= m.dashpot_coefficient     # normal dashpot along x


@pytest.mark.parametrize("kind", ["vacancies", "random"])
def test_the_contact_table_holds_each_contact_from_both_sides(kind):
    """Every contact (i, j) sits once in i's slots and once in j's, with opposite unit normals along
    x_j - x_i and its rest overlap; a lattice's slot s is the direction s x 60 degrees."""
    if kind == "vacancies":
        p = packing_mod.hexagonal(12e-3, 12e-3, D, vacancy_fraction=0.1, seed=2)
    else:
        p = disorder.generate("random", 12e-3, 12e-3, D, radius_spread=0.2, seed=4)
    neighbour, normal, overlap, lattice = model_mod.contact_table(p, initial_overlap=1e-9)
    assert lattice == (kind == "vacancies")
    grain, slot = np.nonzero(neighbour >= 0)
    other = neighbour[grain, slot]
    assert len(grain) == 2 * len(p.contacts)
    pairs = {(a, b) for a, b in p.contacts}
    assert all((min(a, b), max(a, b)) in pairs for a, b in zip(grain, other))
    assert len(set(zip(grain, other))) == len(grain)     # each way round once
    d = p.xy[other] - p.xy[grain]
    assert np.allclose(normal[grain, slot], d / np.linalg.norm(d, axis=1)[:, None], atol=1e-12)
    back = {(a, b): (s, n) for a, b, s, n in zip(grain, other, slot, normal[grain, slot])}
    assert all(np.array_equal(back[(b, a)][1], -n) for a, b, _, n in zip(grain, other, slot, normal[grain, slot]))
    ov = dict(zip(map(tuple, p.contacts), p.overlap))
    assert np.allclose(overlap[grain, slot], [ov[(min(a, b), max(a, b))] + 1e-9 for a, b in zip(grain, other)],
                       rtol=0, atol=1e-15)
    if lattice:
        angle = np.degrees(np.arctan2(d[:, 1], d[:, 0])) % 360
        assert np.allclose(angle, 60 * slot, atol=1e-6)
    else:                                                # slots in the order of the contact list
        c = p.contacts
        both, ends = np.concatenate([c[:, 0], c[:, 1]]), np.concatenate([c[:, 1], c[:, 0]])
        assert np.array_equal(neighbour[neighbour >= 0], ends[np.argsort(both, kind="stable")])
    assert np.all(normal[neighbour < 0] == 0) and np.all(overlap[neighbour < 0] == 0)


def test_a_lattice_with_a_second_neighbour_in_one_direction_is_not_a_lattice():
    row = packing_mod.hexagonal(5 * D, D, D)                     # one row of five grains
    assert model_mod.contact_table(row)[3]
    extra = dataclasses.replace(row, contacts=np.vstack([row.contacts, [0, 2]]),
                                overlap=np.append(row.overlap, -D))
    neighbour, _, _, lattice = model_mod.contact_table(extra)
    assert not lattice                                           # grain 0 has two neighbours along +x
    assert neighbour.tolist()[0] == [1, 2, -1]                   # slots in contact-list order; grain 2 has 3
