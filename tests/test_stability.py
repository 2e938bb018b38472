"""Where methods fail: the time step, f32 precision, strong damping. Each test shows the failure
and the guard that keeps taichigran from writing garbage."""
import numpy as np
from conftest import make_scene

from taichigran.errors import SimulationError
from taichigran.geometry.build import build_packing
from taichigran.physics import lattice as theory
from taichigran.pipeline.run_scene import simulate
from taichigran.simulation import model as model_mod
from taichigran.simulation.solver import Solver

D = 0.70e-3


def blows_up(dt_safety: float) -> bool:
    """Run the solver itself (simulate refuses any step above the estimate) for 400 steps."""
    scene = make_scene(packing={"width": 8e-3, "height": 8e-3}, source={"position": [4e-3, 4e-3]},
                       receivers=[{"position": [6e-3, 4e-3]}])
    model = model_mod.build_model(scene, build_packing(scene.packing, D))
    dt_crit = 2 / model.omega_max()
    solver = Solver(model, scene.source, dt=dt_safety * dt_crit, steps=400, dt_critical=dt_crit,
                    threads=1)
    try:
        solver.run(energy_every=10)
    except SimulationError:
        return True
    return False


def test_critical_step_estimate_is_within_5_percent_of_the_true_threshold():
    """Bisection on dt_safety (dt = dt_safety x 2 / omega_max of the model's own stiffness)
    finds where the run really blows up: at 1 to within 5 %. (A scene above 1 is refused anyway.)"""
    lo, hi = 0.8, 1.3
    assert not blows_up(lo) and blows_up(hi)
    while hi - lo > 0.01:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if blows_up(mid) else (mid, hi)
    assert abs(0.5 * (lo + hi) - 1) < 0.05


def chain(n_steps, precision, absolute, amplitude=1e-9):
    """A 1D chain of 200 Table 1 grains at x0 = 2 cm + i D, leapfrog, the first grain kicked."""
    dt_type = np.float32 if precision == "f32" else np.float64
    m, k = theory.disk_mass(D, 2650.0, 1.0), 3e9
    dt = dt_type(0.1 * 2 / np.sqrt(4 * k / m))
    x0 = (0.02 + D * np.arange(200)).astype(dt_type)
    u = np.zeros(200, dt_type)
    v = np.zeros(200, dt_type)
    v[0] = dt_type(amplitude / (10 * dt))
    h, k_ = dt_type(1 / m), dt_type(k)
    out = []
    for _ in range(n_steps):
        if absolute:                        # the obvious formulation: stretch from absolute positions
            x = x0 + u
            stretch = (x[1:] - x[:-1]) - dt_type(D)
        else:                               # taichigran's: from displacements
            stretch = u[1:] - u[:-1]
        f = np.zeros_like(u)
        f[:-1] += k_ * stretch
        f[1:] -= k_ * stretch
        v += dt * h * f
        u += dt * v
        out.append(v[50])
    return np.array(out, np.float64)


def test_f32_keeps_a_1e_minus_9_m_wave_that_absolute_positions_lose():
    ref = chain(600, "f64", absolute=False)
    lost = chain(600, "f32", absolute=True)
    kept = chain(600, "f32", absolute=False)
    err = lambda x: np.linalg.norm(x - ref) / np.linalg.norm(ref)
    assert err(lost) > 1.0                 # the wave is gone: rounding of x ~ 2 cm is 1.9e-9 m
    assert err(kept) < 1e-5
    # and the 2D solver in f32 against f64
    a, b = (simulate(make_scene(run={"precision": p})).result.traces for p in ("f64", "f32"))
    assert np.linalg.norm(a - b) / np.linalg.norm(a) < 1e-5


def test_explicit_dashpot_fails_where_the_semi_implicit_one_holds():
    """A dashpot integrated explicitly (v += dt (F - c v) / m) is unstable once c dt / m > 2;
    taichigran's mid-step dashpot is stable for any c and still closes the energy budget."""
    m, c, dt = 1.0, 1e4, 1e-3               # c dt / m = 10
    v_explicit = v_ours = 1.0
    for _ in range(50):
        v_explicit += dt * (-c * v_explicit) / m
        a = c * dt / (2 * m)
        v_ours = (1 - a) / (1 + a) * v_ours
    assert abs(v_explicit) > 1e10 and abs(v_ours) < 1.0

    scene = make_scene(boundary={"kind": "absorbing"}, run={"duration": 20e-6})
    model = model_mod.build_model(scene, build_packing(scene.packing, D))
    model.damping *= 1e4                    # c dt / m about 400 on the boundary grains
    dt = 0.1 * 2 / model.omega_max()
    solver = Solver(model, scene.source, dt=dt, steps=400, dt_critical=10 * dt)
    r = solver.run(energy_every=20)
    e = r.energy
    assert np.isfinite(r.traces).all() and e["absorbed"][-1] > 0
    budget = e["kinetic"] + e["potential"] + e["absorbed"] - e["source_work"]
    assert np.max(np.abs(budget)) < 1e-9 * e["source_work"].max()
