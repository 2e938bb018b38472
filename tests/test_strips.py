"""The CPU's launches (`simulation.strips`): strips of grains handed to the threads
step by step give the traces of launches that step every grain at once, and energy sums that do not
depend on the thread count."""
import json
import os

import numpy as np
import pytest
import taichi as ti
from conftest import make_scene, scene_file

from taichigran import backend
from taichigran.backend import CPU_TASK, init_taichi
from taichigran.cli import main
from taichigran.errors import UserError
from taichigran.geometry.build import build_packing
from taichigran.pipeline.run_scene import prepare
from taichigran.simulation import model as model_mod
from taichigran.simulation.fields import index_reach
from taichigran.simulation.solver import Solver
from taichigran.simulation.strips import STRIP_GRAINS

RECEIVERS = [{"position": [x, y]} for x in (1.5e-3, 6e-3, 10.5e-3) for y in (1.5e-3, 6.5e-3)]
TALL = [{"position": [x, y]} for x in (2e-3, 6e-3) for y in (4e-3, 12e-3, 20e-3, 28e-3)]


def run(model, scene, every=8, **kw):
    """The run's traces, energy series and tallies, and its strips (None: fused); energy samples every
    `every` steps (8, a multiple of the fused K: the same samples)."""
    dt = 0.8 * 2 / model.omega_max()
    solver = Solver(model, scene.source, dt=dt, steps=150, precision="f64", dt_critical=2 / model.omega_max(), **kw)
    result = solver.run(energy_every=every)
    return result, solver.record.read(), getattr(solver, "strips", None)


@pytest.mark.parametrize("kind", ["hexagonal", "random"])
def test_strips_step_as_the_fused_launches_whatever_the_threads(kind):
    """A damped box (a lattice: offset patterns; a random packing: the neighbour table) in strips one
    reach wide, on two threads and on one, against fused launches of 8 steps: traces, energy series
    and tallies (source work, absorbed energy) equal to round-off, and between the thread counts the
    same bits, energies included (the strips add their sums in strip order)."""
    packing = {"kind": kind, "width": 8e-3, "height": 32e-3}      # rows along x: a short reach
    if kind == "random":
        packing.update(radius_spread=0.2, target_porosity=0.15)
    scene = make_scene(packing=packing, boundary={"kind": "absorbing"}, receivers=TALL)
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    reach = index_reach(model)
    assert 0 < reach < model.n / 6
    two, tally_two, strips = run(model, scene, threads=2, strip_width=reach)
    assert strips.count >= 6 and strips.workers == 2 and strips.width == reach
    rows = strips.rows.to_numpy()
    assert len(np.unique(rows)) > 3                      # the receivers lie in several strips
    one, tally_one, _ = run(model, scene, threads=1, strip_width=reach)
    fused, tally_fused, _ = run(model, scene, fused=True)
    assert np.array_equal(two.traces, one.traces)
    for key in ("kinetic", "potential", "source_work", "absorbed"):
        assert np.array_equal(two.energy[key], one.energy[key]), key
        scale = np.abs(fused.energy[key]).max()
        assert scale > 0 and np.abs(two.energy[key] - fused.energy[key]).max() < 1e-12 * scale, key
    assert tally_two == tally_one
    for key in ("source_work", "absorbed", "max_displacement"):
        assert tally_two[key] == pytest.approx(tally_fused[key], rel=1e-12) and tally_fused[key] > 0, key
    peak = np.abs(fused.traces).max()
    assert peak > 0 and np.abs(two.traces - fused.traces).max() < 1e-12 * peak
    every_step = [run(model, scene, every=1, threads=t, strip_width=reach)[0].energy for t in (2, 1)]
    for key in ("kinetic", "potential", "source_work", "absorbed"):    # the samples' ring reused most
        assert len(every_step[0][key]) == 151 and np.array_equal(every_step[0][key], every_step[1][key])
        assert np.array_equal(every_step[0][key][:150:8], two.energy[key][:-1]), key


def test_strips_are_a_reach_wide_at_least():
    """A grain's neighbours lie in its strip or the next ones: no strip is narrower than the reach,
    however narrow asked, and the default strips hold STRIP_GRAINS grains or more (two at least)."""
    scene = make_scene(packing={"width": 45e-3, "height": 45e-3}, receivers=RECEIVERS)
    model = model_mod.build_model(scene, build_packing(scene.packing, scene.material.diameter))
    reach = index_reach(model)
    solver = Solver(model, scene.source, dt=1e-8, steps=1, strip_width=1)
    assert solver.strips.width == reach and solver.strips.count == -(-model.n // reach)
    default = Solver(model, scene.source, dt=1e-8, steps=1).strips
    assert default.width >= STRIP_GRAINS and default.count == -(-model.n // default.width) > 1


def test_strips_with_turning_grains_open_contacts_and_realisations():
    """Shear springs (theta, omega), the contact law with contacts opening, rigid walls and two
    realisations side by side, in strips one reach wide on two threads: traces as the fused
    launches' to round-off, the contact-steps spent open the same count, two threads and one the
    same bits."""
    material = {"shear_stiffness": 1e9, "contact_law": "contact", "initial_overlap": 1e-11}
    scene = make_scene(packing={"width": 8e-3, "height": 16e-3}, material=material,
                       source={"amplitude": 5.0, "position": [4e-3, 4e-3]}, receivers=TALL[:2] + TALL[4:6],
                       run={"realisations": 2, "time_dispersion": "none"})
    model = prepare(scene)[1]                            # the realisations side by side
    assert model.rotation and model.contact_law == "contact" and len(model.source_ids) == 2
    reach = index_reach(model)
    two, tally_two, strips = run(model, scene, threads=2, strip_width=reach)
    one, tally_one, _ = run(model, scene, threads=1, strip_width=reach)
    fused, tally_fused, _ = run(model, scene, fused=True)
    assert strips.count >= 4
    assert np.array_equal(two.traces, one.traces) and tally_two == tally_one
    assert tally_two["open_contact_steps"] == tally_fused["open_contact_steps"] > 0
    peak = np.abs(fused.traces).max()
    assert peak > 0 and np.abs(two.traces - fused.traces).max() < 1e-12 * peak
    for key in ("kinetic", "potential"):
        assert np.array_equal(two.energy[key], one.energy[key])
        assert np.abs(two.energy[key] - fused.energy[key]).max() < 1e-12 * np.abs(fused.energy[key]).max()


def busy_threads(tasks: int) -> list[int]:
    """The threads of this process that a launch of `tasks` busy tasks ran on (their CPU time grew)."""
    def cpu(t):
        with open(f"/proc/self/task/{t}/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[11])       # utime, in clock ticks
    out = ti.field(ti.f64, shape=tasks)

    @ti.kernel
    def spin(n: ti.i32):
        for w in range(tasks * CPU_TASK):
            if w % CPU_TASK == 0:
                a = 0.0
                for k in range(n):
                    a += ti.sin(a + k)
                out[w // CPU_TASK] = a

    spin(1)                                              # compiled (on the launching thread) first
    ti.sync()
    before = {t: cpu(t) for t in backend._threads()}
    spin(20_000_000)
    ti.sync()
    return [t for t in before if cpu(t) > before[t] + 5]


@pytest.mark.skipif(len(getattr(os, "sched_getaffinity", lambda _: ())(0)) < 2,
                    reason="one core (or no affinity on this system): nothing to spread the workers over")
def test_the_workers_take_cores_of_their_own():
    """A CPU launch's workers spin while they wait on a neighbour strip, so Taichi's pool threads are
    pinned one a core (`backend._pin`) where it runs a thread a core: the threads a launch of two busy
    tasks runs on sit on two cores, one each; the launching thread keeps every core. More threads
    than cores, or one, pin nothing; a thread that is gone is skipped."""
    cores = os.sched_getaffinity(0)
    before = backend._threads()
    init_taichi("cpu", "f64", threads=len(cores))
    busy = busy_threads(2)
    masks = [os.sched_getaffinity(t) for t in busy]
    assert len(busy) == 2 and all(len(m) == 1 for m in masks) and masks[0] != masks[1]
    idle = sorted(backend._threads() - before - set(busy))       # the compile threads among them
    assert idle and all(os.sched_getaffinity(t) == cores for t in idle)
    assert os.sched_getaffinity(0) == cores
    backend._pin([2 ** 22 + 12345])                     # no such thread: skipped
    for threads in (1, 2 * len(cores)):
        seen = backend._threads()
        init_taichi("cpu", "f64", threads=threads)
        assert all(os.sched_getaffinity(t) == cores for t in sorted(backend._threads() - seen))


def test_the_thread_count_of_a_run_that_asks_for_none(monkeypatch):
    """One a core this process may use, or $TAICHIGRAN_THREADS (a sweep's workers share the cores);
    a value that is not a count is refused in one line that names it."""
    monkeypatch.delenv(backend.THREADS_ENV, raising=False)
    assert backend.default_threads() == backend.cores() >= 1
    monkeypatch.setenv(backend.THREADS_ENV, "1")
    init_taichi("cpu", "f64")
    assert backend.running()[1] == 1
    for bad in ("0", "two", "-1", "\u00b2", "1025"):
        monkeypatch.setenv(backend.THREADS_ENV, bad)
        with pytest.raises(UserError, match="TAICHIGRAN_THREADS=.*: a whole number of CPU threads from 1 to 1024"):
            backend.default_threads()


def test_a_bad_thread_count_stops_any_run_before_it_starts(monkeypatch, tmp_path, capsys):
    """$TAICHIGRAN_THREADS is checked before any verb's work, even where the run would take one
    thread (a scene under ONE_THREAD_BELOW grains): one line, status 2, no run folder; a run records
    the threads Taichi ran."""
    scene = scene_file(tmp_path, "small")
    monkeypatch.setenv(backend.THREADS_ENV, "abc")
    assert main(["scene", str(scene), "--no-render", "--no-fit", "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["taichigran: error: TAICHIGRAN_THREADS='abc': a whole number of CPU threads from 1 to 1024"]
    assert not (tmp_path / "run").exists()
    monkeypatch.setenv(backend.THREADS_ENV, "2")
    assert main(["scene", str(scene), "--no-render", "--no-fit", "--quiet", "--out", str(tmp_path / "run")]) == 0
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["threads"] == 1    # under 512 grains
