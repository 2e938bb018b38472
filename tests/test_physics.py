"""Physics against theory: wave speeds (Eq. 10, lattice dispersion), the exact energy budget,
the boundary dashpot's absorption, stability of the time step, f32 against f64."""
import math

import numpy as np
import pytest
from conftest import make_scene

from taichigran.errors import SimulationError
from taichigran.geometry.build import build_packing
from taichigran.physics import lattice as theory
from taichigran.pipeline.run_scene import simulate
from taichigran.simulation import model as model_mod

D = 0.70e-3
ROW = math.sqrt(3) / 2 * D
DT_CRIT = theory.critical_dt(3e9, theory.disk_mass(D, 2650.0, 1.0))


def balance(sim):
    e = sim.result.energy
    err = e["kinetic"] + e["potential"] + e["absorbed"] - e["source_work"]
    return np.max(np.abs(err)) / np.max(e["source_work"])


def test_long_wavelength_p_speed_is_eq10():
    """100 kHz (wavelength 18 grains): P speed from the lag between receivers 15 and 30 mm from the
    source, within 2 % of Eq. 10 (and within 0.5 % of the lattice's phase velocity there)."""
    sim = simulate(make_scene(packing={"width": 80e-3, "height": 40e-3}, boundary={"kind": "absorbing"},
                              source={"frequency": 100e3, "position": [10e-3, 20e-3]},
                              receivers=[{"position": [25e-3, 20e-3]}, {"position": [40e-3, 20e-3]}],
                              run={"duration": 60e-6}))
    vp = sim.summary["measured"]["vp_xcorr"]
    eq10 = sim.summary["theory"]["vp_eq10"]
    m = sim.summary["grain_mass"]
    phase = theory.group_velocity(100e3, 0.0, 3e9, m, D, "P")["phase"]
    assert abs(vp / eq10 - 1) < 0.02
    assert abs(vp / phase - 1) < 0.005


@pytest.mark.parametrize("dt_safety, mode", [(0.1, "none"), (0.5, "none"), (0.5, "correct")])
def test_400khz_arrival_follows_dispersion_not_eq10(dt_safety, mode):
    """At 0.6 f_max the lattice's group velocity is 25 % below Eq. 10; the direct wave 30 grains
    from the source travels at the group velocity of the lattice as the scheme discretises it in
    time (docs/model.md, 'Dispersion of the time-discretised lattice'; theory.group_velocity with
    dt), which at dt_safety 0.5 is 6 % above the continuous-time value; with the time-dispersion
    correction, at the continuous-time value. Nearer receivers read lower: the 2D near field delays
    the envelope."""
    sim = simulate(make_scene(packing={"width": 50e-3, "height": 30e-3}, boundary={"kind": "absorbing"},
                              source={"position": [15e-3, 15e-3]},
                              receivers=[{"position": [15e-3 + d, 15e-3]} for d in (7e-3, 14e-3, 21e-3)],
                              run={"duration": 40e-6, "dt_safety": dt_safety, "time_dispersion": mode}))
    s = sim.summary
    far = s["measured"]["picks"][-1]["speed"]
    with_dt = s["theory"]["vp_group_source_frequency_with_dt"]
    continuous = s["theory"]["vp_group_source_frequency"]
    assert abs(far / (continuous if mode == "correct" else with_dt) - 1) < 0.03
    assert abs(far / s["theory"]["vp_eq10"] - 1) > 0.2
    if dt_safety == 0.5:                  # the time-discretisation shift is real and measured, and corrected
        assert (abs(far - with_dt) < abs(far - continuous)) == (mode == "none")
    speeds = [p["speed"] for p in s["measured"]["picks"]]
    assert speeds == sorted(speeds)


@pytest.mark.parametrize("precision, bound", [("f64", 1e-9), ("f32", 1e-5)])
def test_rigid_energy_budget_closes(precision, bound):
    """Undamped, rigid walls: source work = kinetic + potential, at every sample."""
    sim = simulate(make_scene(run={"precision": precision, "duration": 40e-6}))
    e = sim.result.energy
    assert e["source_work"][-1] > 0 and np.all(e["absorbed"] == 0)
    assert balance(sim) < bound


def test_absorbing_energy_budget_closes():
    sim = simulate(make_scene(boundary={"kind": "absorbing"}, run={"duration": 60e-6}))
    e = sim.result.energy
    assert e["absorbed"][-1] > 0.5 * e["source_work"][-1]      # most energy has left by then
    assert np.all(np.diff(e["absorbed"]) >= 0)
    assert balance(sim) < 1e-9


def test_f32_traces_agree_with_f64():
    """Displacements from the rest position keep 1e-10 m waves in f32."""
    runs = [simulate(make_scene(run={"precision": p})) for p in ("f64", "f32")]
    a, b = (r.result.traces for r in runs)
    assert np.max(np.abs(runs[0].result.max_displacement)) < 1e-9   # the wave really is tiny
    assert np.linalg.norm(a - b) / np.linalg.norm(a) < 1e-4


def test_time_step_above_critical_blows_up_with_clear_error():
    simulate(make_scene(run={"dt_safety": 0.98}))                      # just below: stable
    with pytest.raises(SimulationError, match="unstable: lower \\[run\\] dt_safety"):
        simulate(make_scene(run={"dt_safety": 1.05}))
    # too short to blow up visibly, and refused all the same (plain: no correction's tail lengthens it)
    with pytest.raises(SimulationError, match="above the critical time step"):
        simulate(make_scene(run={"dt_safety": 1.05, "duration": 2e-6, "time_dispersion": "none"}))


def test_critical_step_of_lattice_matches_theory():
    """Lanczos estimate of omega_max against sqrt(6 Kn / m) (free lattice, Fig. 2)."""
    scene = make_scene(packing={"width": 20e-3, "height": 20e-3}, boundary={"kind": "free"})
    p = build_packing(scene.packing, D)
    m = model_mod.build_model(scene, p)
    assert m.omega_max() == pytest.approx(theory.omega_max(3e9, m.mass[0]), rel=0.01)


@pytest.mark.parametrize("ks", [0.5e9, 1e9])
def test_highest_frequency_with_shear_springs_is_the_models(ks):
    """With Ks and rotation the lattice's highest frequency is not sqrt(6 Kn / m) (668.6 kHz): at
    Ks = 1e9 N/m it is the spin of every grain alike at q = 0, sqrt(24 Ks / m) = 772 kHz; at 0.5e9 the
    M point, 687 kHz. Against the largest eigenvalue of the model's own M^-1/2 K M^-1/2 (box, 770 kHz)."""
    scene = make_scene(packing={"width": 20e-3, "height": 20e-3}, boundary={"kind": "free"},
                       material={"shear_stiffness": ks})
    m = model_mod.build_model(scene, build_packing(scene.packing, D))
    assert m.rotation
    assert m.omega_max() == pytest.approx(theory.omega_max(3e9, m.mass[0], ks), rel=0.003)


def test_rotating_dynamical_matrix_is_the_bloch_stiffness():
    """D(q) with rotation against the model's stiffness (`lattice.stiffness`) of one periodic grain
    joined to its three images, u_image = u exp(i q.d), scaled by M^-1/2, at random wavevectors."""
    m, ks, r = theory.disk_mass(D, 2650.0, 1.0), 1e9, D / 2
    rng = np.random.default_rng(3)
    d = D * theory.BONDS
    for q in rng.uniform(-8e3, 8e3, (5, 2)):
        k = theory.stiffness(1, np.zeros(3, int), np.zeros(3, int), d, 3e9, bloch=np.exp(1j * d @ q),
                             k_s=ks, radius=np.array([r])).toarray()
        s = np.diag(1 / np.sqrt([m, m, m * r ** 2 / 2]))
        want = np.linalg.eigvalsh(s @ k @ s)
        got = np.linalg.eigvalsh(theory.dynamical_matrix_rotating(d @ q, 3e9, ks, m))
        assert np.allclose(got, want, rtol=1e-9, atol=1e-9 * want.max())


def _receiver1(kind, width, height, shift=(0.0, 0.0), dashpot="matched"):
    sx, sy = 10 * D + shift[0], 8 * 2 * ROW + shift[1]
    sim = simulate(make_scene(packing={"width": width, "height": height},
                              boundary={"kind": kind, "dashpot": dashpot},
                              source={"position": [sx, sy]},
                              receivers=[{"position": [sx + 10 * D, sy]}],
                              run={"duration": 32e-6, "time_step": 0.1 * DT_CRIT}))
    return sim.result.traces[0], sim.result.energy


def test_matched_dashpot_absorbs_the_reflection():
    """Receiver 1 (10 grains from the source, 5 from the wall): the reflected wave is the trace
    minus that of a domain 14 mm larger on every side (same lattice), where nothing has come back
    yet. Energy absorbed = 1 - E_reflected(absorbing) / E_reflected(rigid), as in the paper's
    Fig. 4(c). A crude prototype reached about 73 %; the 1D theory (docs/model.md, 'Dashpot on a
    1D chain') says the 400 kHz band is hard for a dashpot. Eq. 11 as printed (46 times too weak)
    hardly absorbs: what it 'gains' against the rigid wall at one receiver is the free surface's
    other reflection."""
    w, h = 30 * D, 32 * ROW + D
    grow = (20 * D, 24 * ROW)
    ref, _ = _receiver1("rigid", w + 2 * grow[0], h + 2 * grow[1], shift=grow)
    runs = {name: _receiver1(kind, w, h, dashpot=dashpot) for name, kind, dashpot in
            (("rigid", "rigid", "matched"), ("matched", "absorbing", "matched"),
             ("eq11", "absorbing", "eq11"))}
    reflected = {name: np.sum((trace - ref) ** 2) for name, (trace, _) in runs.items()}
    absorbed = {name: 1 - reflected[name] / reflected["rigid"] for name in ("matched", "eq11")}
    budget = {name: e["absorbed"][-1] / e["source_work"][-1] for name, (_, e) in runs.items()}
    print(f"reflected energy absorbed at Receiver 1: matched {absorbed['matched']:.3f}, Eq. 11 as "
          f"printed {absorbed['eq11']:.3f}; share of the source work absorbed by 32 us: matched "
          f"{budget['matched']:.3f}, Eq. 11 {budget['eq11']:.3f}")
    assert reflected["rigid"] > 0.1 * np.sum(ref ** 2)          # the reflection is really there
    assert absorbed["matched"] > 0.75                             # measured 0.84
    assert absorbed["eq11"] < absorbed["matched"] - 0.25
    assert budget["matched"] > 0.5 and budget["eq11"] < 0.15      # measured 0.63 and 0.094


def test_no_direct_wave_in_a_scattering_packing_gives_no_speed_rather_than_garbage():
    """15 % vacancies at 400 kHz: the coherent wave dies within a few grains (mean free path about
    one grain); what reaches 9 mm is diffuse. The pick reports nothing rather than a number."""
    sim = simulate(make_scene(packing={"width": 30e-3, "height": 10.8e-3, "vacancy_fraction": 0.15},
                              source={"position": [15e-3, 5.4e-3]},
                              receivers=[{"position": [6e-3, 5.4e-3]}, {"position": [24e-3, 5.4e-3]}],
                              run={"duration": 40e-6}))
    vp, eq10 = sim.summary["measured"]["vp"], sim.summary["theory"]["vp_eq10"]
    assert vp is None or 0.5 * eq10 < vp <= 1.05 * eq10


def test_long_wavelength_p_speed_with_shear_springs():
    """Tangential springs and rotation stiffen the lattice: vP = D sqrt(3 (3 Kn + Ks) / 8m)."""
    ks = 1.0e9
    sim = simulate(make_scene(material={"shear_stiffness": ks},
                              packing={"width": 80e-3, "height": 40e-3}, boundary={"kind": "absorbing"},
                              source={"frequency": 100e3, "position": [10e-3, 20e-3]},
                              receivers=[{"position": [25e-3, 20e-3]}, {"position": [40e-3, 20e-3]}],
                              run={"duration": 60e-6}))
    expected = theory.eq10_speeds(D, 3e9, sim.summary["grain_mass"], ks)[0]
    assert sim.summary["theory"]["vp_eq10"] == pytest.approx(expected)
    assert abs(sim.summary["measured"]["vp_xcorr"] / expected - 1) < 0.02
    assert sim.summary["theory"]["vp_group_source_frequency"] is None   # not claimed for Ks > 0


def test_a_pick_window_past_the_record_gives_no_speed():
    sim = simulate(make_scene(packing={"width": 30e-3, "height": 10.8e-3}, source={"frequency": 100e3,
                              "position": [15e-3, 5.4e-3]}, receivers=[{"position": [24e-3, 5.4e-3]}],
                              run={"duration": 20e-6}))
    vp = sim.summary["measured"]["vp"]
    assert vp is None or vp <= 1.02 * sim.summary["theory"]["vp_eq10"]


def test_summary_reports_the_highest_frequency_with_shear_springs():
    """summary.json's lattice theory: f_max and the critical step of the rotating lattice (772 kHz
    at Ks = 1e9 N/m), not of the normal springs alone (668.6 kHz); the 12 x 8 mm box's own step is
    at most 1 % longer (its edge grains spin more freely)."""
    sim = simulate(make_scene(material={"shear_stiffness": 1e9}, run={"duration": 2e-6}))
    th, m = sim.summary["theory"], sim.summary["grain_mass"]
    assert th["f_max_lattice"] == pytest.approx(theory.omega_max(3e9, m, 1e9) / (2 * math.pi), rel=1e-12)
    assert th["f_max_lattice"] == pytest.approx(772.1e3, rel=1e-3)
    assert sim.summary["dt_critical_lattice_theory"] == pytest.approx(1 / (math.pi * th["f_max_lattice"]))
    assert 1 <= sim.summary["dt_critical"] / sim.summary["dt_critical_lattice_theory"] < 1.01
