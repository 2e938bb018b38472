"""The time-dispersion transforms (taichigran/physics/time_dispersion.py, docs/time_dispersion.md)
against exact time-continuous answers: one oscillator, and a small lattice by its modes (the
eigendecomposition of M^-1 K, each mode's continuous-time response to the Ricker in closed form)."""
import dataclasses
import math

import numpy as np
import pytest
from conftest import make_scene

from taichigran.analysis.modal import modal_traces, modes, ricker_response
from taichigran.errors import UserError
from taichigran.geometry.build import build_packing
from taichigran.physics import time_dispersion as td
from taichigran.physics.wavelet import ricker
from taichigran.pipeline import bench
from taichigran.pipeline.run_scene import run_scene, simulate
from taichigran.simulation import model as model_mod
from taichigran.simulation.reference import integrate
from taichigran.simulation.solver import Solver

F0, DELAY, D = 400e3, 1.2 / 400e3, 0.70e-3


def lattice(width=16e-3, height=10e-3, grains=(0, 2, 6, 8)):
    """A rigid box of Table 1 grains, source at the centre along x, receivers `grains` spacings to
    its right. Returns the model, its highest frequency (rad/s) and exact(t, delay): the receivers'
    x velocity [R, nt] of the time-continuous model by its modes (taichigran.analysis.modal)."""
    scene = make_scene(packing={"width": width, "height": height},
                       source={"position": [width / 2, height / 2]},
                       receivers=[{"position": [width / 2 + k * D, height / 2]} for k in grains])
    m = model_mod.build_model(scene, build_packing(scene.packing, D))
    omega, shapes = modes(m.stiffness_matrix(), m.mass_vector())

    def exact(t, delay=DELAY):
        return modal_traces(omega, shapes, [2 * m.source_id], [1.0], 2 * m.receiver_ids, t, F0, delay)

    return m, omega, shapes, exact


def leapfrog_traces(m, dt, table):
    """The solver's scheme (NumPy reference stepper): x-velocity traces [R, nt] (mean of the two
    half steps at t_n) for the force table[n] along x on the source grain."""
    n2 = 2 * m.n

    def force(n):
        f = np.zeros(n2)
        f[2 * m.source_id] = table[n]
        return f

    rec, _ = integrate(m.stiffness_matrix(), m.mass, m.damping, np.zeros_like(m.wall_k), dt, len(table),
                       record=range(len(table)), force=force)
    return np.array([rec[n][1][m.receiver_ids, 0] for n in range(len(table))]).T


def rel(a, b):
    return np.linalg.norm(a - b, axis=-1) / np.linalg.norm(b, axis=-1)


def test_warp_and_its_inverse():
    dt = 1e-7
    w = np.linspace(0, 2 / dt, 101)
    assert np.allclose(td.warped(td.unwarped(w, dt), dt), w, rtol=1e-12, atol=0)
    assert td.unwarped(2 / dt, dt) == pytest.approx(math.pi / dt)
    assert np.all(td.unwarped(w[1:], dt) > w[1:])            # the scheme's frequency runs ahead


def test_ricker_spectrum_is_the_wavelets():
    dt = 2e-8
    t = np.arange(4000) * dt
    w = 2 * np.pi * np.linspace(0, 2e6, 41)
    direct = td.dtft(ricker(t, F0, 3 * DELAY), dt, w)
    assert np.max(abs(direct - td.ricker_spectrum(w, F0, 3 * DELAY))) < 1e-9 * np.max(abs(direct))


def test_source_table_has_the_prewarped_spectrum():
    """Forward transform: the table's spectrum at w~ is the Ricker's at W(w~), delayed by n_d steps."""
    dt = 0.8 * 2 / 4.176e6
    t = td.TimeDispersion(dt, 4.176e6, F0, DELAY)
    table = t.source_table(200)
    wt = np.linspace(0, math.pi / dt, 57)
    want = td.ricker_spectrum(td.warped(wt, dt), F0) * np.exp(-1j * wt * t.delay_steps * dt)
    assert np.max(abs(td.dtft(table, dt, wt) - want)) < 2e-4 * np.max(abs(want))
    plain = td.dtft(ricker(np.arange(200) * dt, F0, DELAY), dt, wt)
    assert np.max(abs(plain - want)) > 0.1 * np.max(abs(want))   # not the plain wavelet


@pytest.mark.parametrize("velocity", ["mean", "half"])
def test_one_oscillator_is_exact(velocity):
    """A mass on a spring at its resonance with the source, w dt = 0.3 (dt_safety 0.15): after 19
    periods the plain trace is off by a tenth; corrected, it is the continuous answer to round-off.
    Nothing limits it here: 2 / dt = 2 pi 6.7 f0 leaves no source content above, the delay 2 / f0
    none before t = 0, and 16 periods of record past the end let the taper there cut nothing."""
    omega, steps, delay = 2 * math.pi * F0, 400, 2 / F0
    dt = 0.3 / omega
    t = td.TimeDispersion(dt, omega, F0, delay, tail_periods=16)
    n = steps + t.extra_steps
    u, v, mean, halfstep = 0.0, 0.0, np.zeros(n), np.zeros(n)
    table = t.source_table(n)
    for k in range(n):                                         # u'' + w^2 u = f, leapfrog
        v_new = v + dt * (-omega ** 2 * u + table[k])
        mean[k], halfstep[k] = 0.5 * (v + v_new), v_new
        v, u = v_new, u + dt * v_new
    exact = ricker_response([omega], np.arange(steps) * dt, F0, delay)[0]
    got = t.correct(mean if velocity == "mean" else halfstep, steps, velocity=velocity)
    assert rel(got, exact) < 1e-11
    assert rel(mean[:steps] if velocity == "mean" else halfstep[:steps], exact) > 0.1  # (table: not the Ricker)


def test_lattice_traces_match_the_modal_solution():
    """dt_safety 0.8, 20 us in a rigid box: plain leapfrog traces are wrong by order one; corrected
    ones (4 periods of tail) match the exact modal solution to 1e-4 six and eight grains from the source."""
    m, omega, _, exact_at = lattice()
    dt = 0.8 * 2 / omega.max()
    steps = int(20e-6 / dt)
    t = td.TimeDispersion(dt, omega.max(), F0, DELAY, tail_periods=4)     # (the default 2: 2e-4)
    exact = exact_at(np.arange(steps) * dt)
    corrected = t.correct(leapfrog_traces(m, dt, t.source_table(steps + t.extra_steps)), steps)
    plain = leapfrog_traces(m, dt, ricker(np.arange(steps) * dt, F0, DELAY))
    assert np.all(rel(plain, exact)[2:] > 0.5)
    assert np.all(rel(corrected, exact)[2:] < 1e-4)


def test_what_limits_it_is_the_source_above_two_over_dt():
    """The scheme represents the source only up to W = 2 / dt; the rest of the true trace, the
    evanescent response to the Ricker above 2 / dt, is what the corrected trace misses: on the
    source grain and two grains away the error is that part (within 30 %)."""
    m, omega, shapes, exact_at = lattice(grains=(0, 2))
    dt = 0.8 * 2 / omega.max()
    steps = int(20e-6 / dt)
    t = td.TimeDispersion(dt, omega.max(), F0, DELAY, tail_periods=4)
    exact = exact_at(np.arange(steps) * dt)
    corrected = t.correct(leapfrog_traces(m, dt, t.source_table(steps + t.extra_steps)), steps)
    w = np.linspace(2 / dt, 12 * omega.max(), 40001)        # no mode up there: a smooth spectrum
    gain = shapes[2 * m.receiver_ids] * shapes[2 * m.source_id]           # [R, Q] 1/kg
    above = (gain @ (1 / (omega[:, None] ** 2 - w ** 2))) * (1j * w * td.ricker_spectrum(w, F0))
    norm_above = np.sqrt(np.sum(abs(above) ** 2, axis=1) * (w[1] - w[0]) / np.pi)
    norm_exact = np.linalg.norm(exact, axis=1) * math.sqrt(dt)
    assert np.allclose(rel(corrected, exact), norm_above / norm_exact, rtol=0.3)


def test_scene_run_with_the_correction(tmp_path):
    """`[run] time_dispersion = "correct"` end to end on the Taichi solver at dt_safety 0.8: the run
    is stepped with the pre-warped table (velocity_raw: the NumPy reference stepper's to round-off),
    traces.npz holds the inverse transform of it, which matches the modal solution to the default
    tail's 1e-3; the plain run at the same step is wrong by order one."""
    receivers = [{"position": [6e-3 + k * D, 4e-3]} for k in (6, 8)]
    runs = {}
    for mode in ("none", "correct"):
        scene = make_scene(receivers=receivers, run={"dt_safety": 0.8, "time_dispersion": mode})
        out = tmp_path / mode
        summary = run_scene(scene, out, render=False, fit=False, progress=False)
        runs[mode] = (summary, np.load(out / "traces.npz"))
    summary, traces = runs["correct"]
    sim = simulate(make_scene(receivers=receivers, run={"dt_safety": 0.8, "time_dispersion": "correct"}))
    m, dt, steps = sim.model, sim.result.dt, summary["steps"]
    t = td.TimeDispersion.of(dt, 2 / summary["dt_critical"], sim.scene.source)
    raw = leapfrog_traces(m, dt, t.source_table(summary["time_dispersion"]["steps_stepped"]))
    omega, shapes = modes(m.stiffness_matrix(), m.mass_vector())
    exact = modal_traces(omega, shapes, [2 * m.source_id], [1.0], 2 * m.receiver_ids, traces["t"], F0, DELAY)
    assert summary["time_dispersion"]["mode"] == "correct" and summary["time_dispersion"]["not_exact"] == []
    assert traces["velocity_raw"].shape[1] == raw.shape[1] > steps
    assert np.max(abs(traces["velocity_raw"][..., 0] - raw)) < 1e-9 * np.max(abs(raw))
    assert np.allclose(traces["velocity"][..., 0], t.correct(raw, steps), rtol=0, atol=1e-9 * np.max(abs(raw)))
    assert np.all(rel(traces["velocity"][..., 0], exact) < 1e-3)
    assert np.all(rel(runs["none"][1]["velocity"][..., 0], exact) > 0.5)
    assert runs["none"][0]["time_dispersion"] == {"mode": "none"} and "velocity_raw" not in runs["none"][1]


def test_scene_key():
    assert make_scene().run.time_dispersion in ("none", "correct")
    with pytest.raises(UserError, match=r"\[run\] time_dispersion: must be one of correct, none"):
        make_scene(run={"time_dispersion": "yes"})


def test_dtft_at_any_frequency_is_the_direct_sum():
    rng = np.random.default_rng(1)
    dt = 1e-7
    for nt in (5, 64, 999):
        x = rng.standard_normal((2, nt))
        w = rng.uniform(-math.pi / dt, 3 * math.pi / dt, 300)
        direct = dt * np.exp(-1j * np.outer(w, dt / 2 + np.arange(nt) * dt)) @ x.T
        assert np.max(abs(td.dtft(x, dt, w, t0=dt / 2) - direct.T)) < 1e-9 * np.max(abs(direct))


@pytest.mark.parametrize("velocity", ["mean", "half"])
def test_traces_are_corrected_alike_in_any_batch(velocity):
    """The inverse transform takes CHUNK traces at a time: 2 x 19 traces (two full chunks and a short
    one) give each trace's correction alone, to round-off, and keep the leading shape."""
    t = td.TimeDispersion(dt=2.5e-7, omega_max=5e6, frequency=400e3, delay=3e-6)
    steps = 180
    nt = steps + t.extra_steps
    rng = np.random.default_rng(3)
    tn = np.arange(nt) * t.dt
    x = np.stack([[ricker(tn, 400e3, 3e-6 + rng.uniform(0, 20e-6)) * rng.uniform(-1, 1) for _ in range(2)]
                  for _ in range(19)])                               # [19, 2, nt]
    assert x.shape[0] * x.shape[1] > 2 * td.CHUNK
    batch = t.correct(x, steps, velocity=velocity)
    alone = np.stack([[t.correct(x[r, c], steps, velocity=velocity) for c in range(2)] for r in range(19)])
    assert batch.shape == (19, 2, steps) and abs(batch).max() > 0
    assert np.max(abs(batch - alone)) < 1e-13 * np.max(abs(alone))


def test_dashpots_of_a_corrected_run_are_scaled_to_be_exact_at_the_source_frequency():
    """The mid-step dashpot acts as c cos(w~ dt / 2) at W: a corrected run steps it as c times
    damping_factor = 1 / sqrt(1 - (pi f dt)^2) (recorded in summary.json), which on a 20 mm dashpot
    box at dt_safety 0.6 leaves under 0.6 of the trace error the unscaled dashpot gives (measured 0.84 %
    against 1.65 %, 0.51) against the time-continuous answer (Richardson's extrapolation of plain runs at 0.01 and
    0.005); the energy budget balances with the scaled dashpots."""
    def scene(safety, mode="none"):
        return make_scene(packing={"width": 20e-3, "height": 20e-3}, boundary={"kind": "absorbing"},
                          source={"position": [10e-3, 10e-3]}, receivers=[{"position": [13.5e-3, 10e-3]}],
                          run={"duration": 40e-6, "dt_safety": safety, "time_dispersion": mode},
                          output={"frame_interval": 0.0, "energy_samples": 4})

    truth, _ = bench._reference(scene)
    sim = simulate(scene(0.6, "correct"))
    r, correction = sim.result, td.TimeDispersion.of(sim.result.dt, 2 / sim.summary["dt_critical"], sim.scene.source)
    factor = correction.damping_factor
    assert factor == pytest.approx(1 / math.sqrt(1 - (math.pi * F0 * r.dt) ** 2)) and factor > 1.03
    assert sim.summary["time_dispersion"]["damping_factor"] == factor
    assert sim.summary["energy"]["balance_error_relative"] < 1e-10
    unscaled = dataclasses.replace(sim.model, damping=sim.model.damping / factor)    # stepped as c exactly
    solver = Solver(unscaled, sim.scene.source, dt=r.dt, steps=r.steps, dt_critical=sim.summary["dt_critical"],
                    correction=correction)
    damping = solver.fields.damping.to_numpy()          # what the pass steps: c times the factor
    assert np.allclose(damping, sim.model.damping, rtol=1e-14, atol=0)
    assert np.allclose(solver.fields.a.to_numpy(), damping * r.dt / (2 * sim.model.mass[:, None]), rtol=1e-14, atol=0)
    plain = solver.run(energy_every=r.steps)
    ref = truth(r.t)
    error = np.linalg.norm(r.traces - ref) / np.linalg.norm(ref)
    error_unscaled = np.linalg.norm(plain.traces - ref) / np.linalg.norm(ref)
    assert error < 0.6 * error_unscaled and error_unscaled > 1e-3
