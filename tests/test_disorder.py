"""Disordered packings (taichigran.geometry.disorder, .fire): targets, equilibrium, determinism, cache,
errors, verb, and the FIRE kernels and controller alone."""
import json

import numpy as np
import pytest
from conftest import make_scene

from taichigran.backend import init_taichi
from taichigran.cli import main
from taichigran.errors import UserError
from taichigran.geometry import disorder, fire, fire_kernels
from taichigran.geometry import packing as packing_mod
from taichigran.geometry.build import build_packing
from taichigran.pipeline.run_scene import run_scene
from taichigran.pipeline.summary import format_summary

D = 0.7e-3


@pytest.fixture(autouse=True)
def cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("TAICHIGRAN_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module")
def random_packing():
    return disorder.generate("random", 8e-3, 8e-3, D, radius_spread=0.2, target_porosity=0.14, seed=3)


def test_random_packing_hits_its_porosity_and_is_jammed(random_packing):
    p, info = random_packing, random_packing.info
    s = disorder.statistics(p, 3e9)
    assert info["converged"] and info["target_porosity"] == 0.14
    # the grains generated fill 1 - 0.14 of the box exactly; removing rattlers only adds porosity
    assert 0.14 <= s["porosity"] < 0.14 + 0.02
    d = 2 * p.radius
    assert d.mean() == pytest.approx(D, rel=0.02)
    assert 0.2 * 0.8 < (d.max() - d.min()) / 2 / d.mean() <= 0.2 * 1.01          # +- 20 % spread
    # jammed frictionless disks: isostatic, at least 2 constraints per grain (contacts + wall contacts)
    constraints = len(p.contacts) + int(disorder.wall_contacts(p).sum())
    assert constraints >= 2 * p.n
    assert 3.8 < s["mean_coordination"] < 6.0
    assert s["rattlers_left"] == 0
    assert np.all(p.overlap > 0) and s["mean_overlap_over_diameter"] < 0.03


def test_random_packing_is_in_equilibrium(random_packing):
    # recomputed here in NumPy from the final overlaps, independently of the Taichi relaxation
    assert disorder.residual_force(random_packing) < 1e-5
    assert random_packing.info["residual_force_relative"] < 1e-5


def test_same_seed_same_packing_other_seed_another(random_packing):
    again = disorder.generate("random", 8e-3, 8e-3, D, radius_spread=0.2, target_porosity=0.14, seed=3)
    np.testing.assert_array_equal(again.xy, random_packing.xy)
    np.testing.assert_array_equal(again.contacts, random_packing.contacts)
    other = disorder.generate("random", 8e-3, 8e-3, D, radius_spread=0.2, target_porosity=0.14, seed=4)
    assert other.n != random_packing.n or not np.array_equal(other.xy, random_packing.xy)


def test_jittered_lattice_loses_contacts_to_its_size_disorder():
    p = disorder.generate("jittered", 6e-3, 6e-3, D, radius_spread=0.03, seed=1)
    lattice = packing_mod.hexagonal(6e-3, 6e-3, D)
    s = disorder.statistics(p, 3e9)
    assert p.info["converged"] and disorder.residual_force(p) < 1e-5
    assert p.info["target_porosity"] == pytest.approx(disorder.statistics(lattice)["porosity"])
    assert s["mean_coordination"] < disorder.statistics(lattice)["mean_coordination"]
    assert s["mean_coordination"] > 3.5
    assert np.max(np.linalg.norm(p.xy - lattice.xy[:p.n], axis=1)) < D or p.n < lattice.n


def test_scene_builds_cached_packing_and_runs(tmp_path):
    scene = make_scene(packing={"kind": "random", "width": 6e-3, "height": 6e-3, "radius_spread": 0.2,
                                "target_porosity": 0.14},
                       material={"contact_law": "contact"},
                       source={"position": [3e-3, 3e-3]}, receivers=[{"position": [5e-3, 3e-3]}],
                       run={"duration": 5e-6})
    first = build_packing(scene.packing, D)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1 and not first.info.get("cached")
    second = build_packing(scene.packing, D)
    assert second.info["cached"]
    np.testing.assert_array_equal(first.xy, second.xy)
    np.testing.assert_array_equal(first.overlap, second.overlap)
    from taichigran.pipeline.run_scene import simulate
    sim = simulate(scene)
    assert sim.summary["energy"]["balance_error_relative"] < 1e-9
    assert sim.model.n == first.n


@pytest.mark.parametrize("packing, material, needle", [
    ({"kind": "hexagonal", "radius_spread": 0.1}, {}, "radius_spread"),
    ({"kind": "random", "radius_spread": 0.7}, {}, "radius_spread"),
    ({"kind": "random", "target_porosity": 0.8}, {}, "target_porosity"),
    ({"kind": "random", "vacancy_fraction": 0.1}, {"contact_law": "contact"}, "vacancy_fraction"),
    ({"kind": "poisson"}, {}, "kind"),
])
def test_bad_packing_keys_fail_in_one_line(packing, material, needle):
    with pytest.raises(UserError) as err:
        make_scene(packing=packing, material=material)
    assert needle in str(err.value) and "\n" not in str(err.value)


def test_a_packing_too_loose_to_jam_is_a_user_error():
    with pytest.raises(UserError, match="does not jam") as err:
        disorder.generate("random", 5e-3, 5e-3, D, radius_spread=0.2, target_porosity=0.3, seed=1)
    assert "\n" not in str(err.value)


def test_equal_disks_that_order_instead_of_jamming_stop_early_and_are_a_user_error():
    """rigid.toml's box of equal disks at a porosity of 0.15 orders and unjams: FIRE, asked to as the
    generator asks it for random packings, stops once the contacts carry no force (mean overlap below
    fire_kernels.UNJAMMED) instead of running to MAX_STEPS (400 000
    steps and a packing at twice the porosity asked, before), and the generator says so in one line."""
    xy0, r, box, _ = disorder._placement("random", 30e-3, 10.8e-3, D, 0.0, 0.15, np.random.default_rng(1))
    _, steps, converged, _ = fire.relax(xy0, r, box, D, no_force_below=fire_kernels.UNJAMMED)
    assert not converged and steps < 20_000
    with pytest.raises(UserError, match="does not jam .*mean overlap") as err:
        disorder.generate("random", 30e-3, 10.8e-3, D, radius_spread=0.0, target_porosity=0.15, seed=1)
    assert "radius_spread" in str(err.value) and "\n" not in str(err.value)


def test_a_cached_packing_without_a_force_network_is_refused(random_packing):
    """A packing cached before the no-force test (its contacts at zero overlap) is refused on loading."""
    keys = {"kind": "random", "width": 8e-3, "height": 8e-3, "radius_spread": 0.2, "target_porosity": 0.14,
            "seed": 3}
    scene_packing = make_scene(packing=keys, source={"position": [4e-3, 4e-3]},
                               receivers=[{"position": [6e-3, 4e-3]}]).packing
    path = disorder.cache_dir() / f"{disorder.cache_key({**keys, 'diameter': D})}.npz"
    path.parent.mkdir(parents=True, exist_ok=True)
    disorder._save(path, disorder.DisorderedPacking(
        xy=random_packing.xy, radius=random_packing.radius, contacts=random_packing.contacts,
        overlap=np.zeros_like(random_packing.overlap), box=random_packing.box, info=random_packing.info))
    with pytest.raises(UserError, match="does not jam"):
        build_packing(scene_packing, D)
    path.unlink()
    assert build_packing(scene_packing, D).n == random_packing.n      # made again: jammed


def test_packing_verb_draws_and_prints(tmp_path, capsys):
    scene_file = tmp_path / "p.toml"
    scene_file.write_text('[packing]\nkind = "random"\nwidth = 5e-3\nheight = 4e-3\nradius_spread = 0.2\n'
                          'target_porosity = 0.14\n[source]\nposition = [2.5e-3, 2e-3]\n')
    png = tmp_path / "p.png"
    assert main(["packing", str(scene_file), "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert "porosity" in out and "rattlers removed" in out and "mean coordination" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # a bad override: one line, exit status 2
    assert main(["packing", str(scene_file), "--set", "packing.radius_spread=2"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_vacancies_share_the_cached_relaxed_packing(tmp_path):
    base = make_scene(packing={"kind": "random", "width": 5e-3, "height": 5e-3, "radius_spread": 0.2,
                               "target_porosity": 0.14}, source={"position": [2.5e-3, 2.5e-3]},
                      receivers=[{"position": [4e-3, 2.5e-3]}])
    dense = build_packing(base.packing, D)
    from dataclasses import replace
    loose = build_packing(replace(base.packing, vacancy_fraction=0.2), D)
    assert len(list((tmp_path / "cache").glob("*.npz"))) == 1          # one relaxation for both
    assert loose.info["cached"] and loose.info["vacancies_removed"] > 0
    assert loose.n == dense.n - loose.info["vacancies_removed"] - (loose.info["rattlers_removed"]
                                                                   - dense.info["rattlers_removed"])
    s_dense, s_loose = disorder.statistics(dense), disorder.statistics(loose)
    assert s_loose["porosity"] > s_dense["porosity"] + 0.15
    assert s_loose["mean_coordination"] < s_dense["mean_coordination"] and s_loose["rattlers_left"] == 0


def test_fire_forces_on_three_grains():
    """The force kernel alone (lengths in D, k = 1): two disks overlapping by 0.1 push each other apart
    by 0.1, a third overlapping the top wall by 0.2 is pushed down by 0.2."""
    init_taichi("cpu", "f64")
    xy, r = np.array([[1.0, 1.0], [1.9, 1.0], [3.0, 3.0]]), np.array([0.5, 0.5, 0.4])
    s = fire.allocate(xy, r, np.ones(3), fire.grid(xy, r, (0.0, 0.0, 4.0, 3.2)))
    fire.build_lists(s, 1.0)
    assert s.nc.to_numpy().tolist() == [1, 1, 0]
    power, f2, v2, fmax, disp2 = fire.forces(s, 1.0)
    np.testing.assert_allclose(s.f.to_numpy(), [[-0.1, 0.0], [0.1, 0.0], [0.0, -0.2]], atol=1e-12)
    assert power == 0 and v2 == 0 and disp2 == 0                  # at rest, where the lists were built
    assert f2 == pytest.approx(0.01 + 0.01 + 0.04) and fmax == pytest.approx(0.2)
    assert fire.forces(s, 0.5)[1] == pytest.approx(0.0)            # radii halved: no overlap left
    assert fire.forces(s, 0.5)[3] == 0


def device_control(c, triples):
    """The device's FIRE controller started from Control `c`, fed (F.v, |F|^2, |v|^2) triples; returns
    (dt, cv, cf) after each and the final state."""
    init_taichi("cpu", "f64")
    xy, r = np.array([[1.0, 1.0], [2.5, 1.0]]), np.array([0.5, 0.5])
    s = fire.allocate(xy, r, np.ones(2), fire.grid(xy, r, (0.0, 0.0, 4.0, 3.0)))
    c.load(s)
    out = []
    for power, f2, v2 in triples:
        sums = np.zeros(7)
        sums[[fire_kernels.POWER, fire_kernels.F2, fire_kernels.V2]] = power, f2, v2
        s.sums.from_numpy(sums)
        fire_kernels._fire(s, 0.0, 0)                              # tolerance 0: never stops
        ctl = s.ctl.to_numpy()
        out.append((ctl[fire.DT], ctl[fire_kernels.CV], ctl[fire_kernels.CF]))
    return out, ctl


def test_fire_control_speeds_up_going_downhill_and_stops_going_uphill():
    c = fire.Control(m_min=1.0)
    dt0 = c.dt
    steps, ctl = device_control(c, [(1.0, 4.0, 1.0)] * (fire.FIRE["n_min"] + 3))
    assert steps[0] == pytest.approx((dt0, 1 - fire.FIRE["alpha0"], fire.FIRE["alpha0"] * 0.5))  # alpha |v| / |F|
    assert steps[-1][0] == pytest.approx(dt0 * fire.FIRE["f_inc"] ** 3)          # after n_min steps
    assert ctl[fire.ALPHA] < fire.FIRE["alpha0"]
    more, ctl = device_control(c, [(1.0, 4.0, 1.0)] * (fire.FIRE["n_min"] + 3) + [(-1.0, 4.0, 1.0)])
    dt, cv, cf = more[-1]                                   # uphill: stop, smaller step, alpha reset
    assert (cv, cf) == (0.0, 0.0) and dt == pytest.approx(steps[-1][0] * fire.FIRE["f_dec"])
    assert ctl[fire.ALPHA] == fire.FIRE["alpha0"] and ctl[fire.SINCE] == 0


def test_a_packing_fire_did_not_relax_is_recorded_and_warned_of(tmp_path, monkeypatch):
    """A run on packings whose relaxation stopped at its step limit says so (two realisations, merged
    into one model): summary.json's packing records relaxed = false and the FIRE steps, and the
    summary lines warn."""
    monkeypatch.setattr(disorder, "relax", lambda *a, **k: fire.relax(*a, **{**k, "max_steps": 300}))
    scene = make_scene(packing={"kind": "random", "width": 6e-3, "height": 6e-3, "radius_spread": 0.2,
                                "target_porosity": 0.12, "seed": 5},
                       source={"position": [3e-3, 3e-3]}, receivers=[{"position": [4e-3, 3e-3]}],
                       run={"duration": 2e-6, "realisations": 2})
    summary = run_scene(scene, tmp_path / "run", render=False, fit=False, progress=False)
    assert summary["packing"]["relaxed"] is False and summary["packing"]["fire_steps"] == 300
    text = format_summary(summary, tmp_path / "run")
    assert "warning: the packing is not relaxed" in text
    assert "those of the triangular lattice of these grains, not of this random packing" in text
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["packing"]["relaxed"] is False


def test_a_cached_jittered_lattice_without_jitter_is_read_back():
    """The jittered packing without jitter is the lattice itself (contacts at zero overlap, no FIRE):
    read back from the cache, it is not taken for a packing that failed to jam."""
    scene = make_scene(packing={"kind": "jittered", "width": 6e-3, "height": 6e-3, "radius_spread": 0.0},
                       source={"position": [3e-3, 3e-3]}, receivers=[{"position": [4e-3, 3e-3]}])
    first = build_packing(scene.packing, D)
    again = build_packing(scene.packing, D)
    assert again.info.get("cached") and again.n == first.n and np.array_equal(again.xy, first.xy)


def test_a_jittered_lattice_with_a_tiny_spread_is_no_unjammed_packing():
    """A jittered lattice's overlaps are of the order of its radius spread times D (here 1e-6): they
    carry its rest forces, and neither FIRE's no-force stop nor the generator's test applies to it."""
    p = disorder.generate("jittered", 5e-3, 5e-3, D, radius_spread=1e-6, seed=1)
    assert p.info["converged"] and p.n >= 0.9 * p.info["grains_generated"]
    assert 0 < np.mean(p.overlap) / D < disorder.NO_FORCE


def test_a_quiet_run_says_nothing_of_its_packing(tmp_path, capsys):
    """`scene --quiet` (progress off): no progress lines from the packing's relaxation either."""
    scene = make_scene(packing={"kind": "random", "width": 30e-3, "height": 10.8e-3, "radius_spread": 0.2},
                       source={"position": [15e-3, 5e-3]}, receivers=[{"position": [17e-3, 5e-3]}],
                       run={"duration": 1e-6})
    run_scene(scene, tmp_path / "run", render=False, fit=False, progress=False)
    captured = capsys.readouterr()
    assert "FIRE" not in captured.out + captured.err
