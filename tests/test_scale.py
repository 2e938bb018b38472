"""Scale (issue 15): set-up linear in grains (lattice contacts in O(N), omega_max by Lanczos on a Taichi
pass above spectrum.EXACT_UP_TO grains), frames streamed to disk, the run's size known before it starts."""
import json
import math
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from conftest import make_scene

from taichigran.cli import main
from taichigran.config import scene as scene_mod
from taichigran.geometry import packing as packing_mod
from taichigran.geometry.build import build_packing
from taichigran.io.frames import FrameArray
from taichigran.io.runfolder import load_frames
from taichigran.physics import lattice
from taichigran.pipeline import bench
from taichigran.pipeline.run_scene import energy_period, prepare, run_scene, simulate, time_step
from taichigran.simulation import footprint, spectrum
from taichigran.simulation import model as model_mod
from taichigran.simulation.solver import Solver

D = 0.70e-3


@pytest.mark.parametrize("width, height, vacancies", [(30e-3, 10.8e-3, 0.0), (12.3e-3, 7.7e-3, 0.15),
                                                      (3.1e-3, 1.5e-3, 0.5), (1.4e-3, 1.4e-3, 0.0)])
def test_lattice_contacts_are_the_touching_pairs(width, height, vacancies):
    p = packing_mod.hexagonal(width, height, D, vacancies, seed=7)
    contacts, overlap = packing_mod.touching_pairs(p.xy, p.radius)
    assert np.array_equal(p.contacts, contacts) and np.array_equal(p.overlap, overlap)


def _model(n, **tables):
    side = math.sqrt(n * D * D * math.sqrt(3) / 2)
    scene = make_scene(packing={"width": side, "height": side, **tables.pop("packing", {})},
                       source={"position": [side / 2, side / 2]}, receivers=[], **tables)
    return model_mod.build_model(scene, build_packing(scene.packing, D, progress=False))


@pytest.mark.parametrize("equal_masses", [True, False])
def test_the_lanczos_pass_applies_the_models_stiffness(equal_masses):
    m = _model(600, packing={"vacancy_fraction": 0.15}, material={"shear_stiffness": 1e9})
    if not equal_masses:                   # masses per grain, as a disordered packing has them
        m.mass = m.mass * np.random.default_rng(2).uniform(0.5, 1.5, m.n)
        m.inertia = 0.5 * m.mass * m.radius ** 2
    x = np.random.default_rng(1).standard_normal(3 * m.n)
    s = sp.diags(1 / np.sqrt(m.mass_vector()))
    want = s @ m.stiffness_matrix() @ s @ x
    assert np.abs(spectrum.Operator(m).matvec(x) - want).max() < 1e-6 * np.abs(want).max()   # f32


@pytest.mark.parametrize("tables", [{"boundary": {"kind": "free"}},
                                    {"packing": {"vacancy_fraction": 0.15}},
                                    {"material": {"shear_stiffness": 1e9}}])
def test_lanczos_omega_max_matches_the_converged_eigenvalue(tables):
    """Within 2e-5 of the largest eigenvalue converged (ARPACK, tol 1e-9), from below, and 2e-4 of the
    exact path's (ARPACK, tol 1e-3, itself up to 1.3e-4 below)."""
    m = _model(5_000, **tables)
    s = sp.diags(1 / np.sqrt(m.mass_vector()))
    converged = math.sqrt(spla.eigsh((s @ m.stiffness_matrix() @ s).tocsr(), k=1, which="LA", tol=1e-9,
                                     return_eigenvectors=False, v0=np.ones(len(m.mass_vector())))[0])
    fast = math.sqrt(spectrum.lanczos(spectrum.Operator(m)))
    assert fast == pytest.approx(converged, rel=2e-5) and fast <= converged * (1 + 1e-7)
    assert fast == pytest.approx(m.omega_max(), rel=2e-4)
    assert math.sqrt(spectrum.lanczos(spectrum.Operator(m))) == fast         # the same bits again


def test_small_models_keep_the_exact_method():
    m = _model(800)
    assert m.n <= spectrum.EXACT_PER_REALISATION and spectrum.omega_max(m) == m.omega_max()


# ----------------------------------------------------------------------------------------------
# Frames: streamed into frames.npz as the run goes, read back a frame at a time


def _scene_file(folder, frame_interval=None):
    """A small scene file; [output] frame_interval only when given. The plain scheme at dt_safety 0.1:
    the step that the frame and byte counts below are written for."""
    output = "" if frame_interval is None else f"[output]\nframe_interval = {frame_interval}\n"
    path = folder / "small.toml"
    path.write_text('name = "small"\n[packing]\nwidth = 8e-3\nheight = 6e-3\n[boundary]\nkind = "rigid"\n'
                    "[source]\nposition = [4e-3, 3e-3]\n[[receivers]]\nposition = [6e-3, 3e-3]\n"
                    f"[run]\nduration = 6e-6\ndt_safety = 0.1\ntime_dispersion = \"none\"\n{output}")
    return path


def test_frames_stream_to_disk_equal_to_the_frames_in_memory(tmp_path):
    scene = scene_mod.load(_scene_file(tmp_path, 0.5e-6))
    out = tmp_path / "run"
    run_scene(scene, out, render=False, fit=False, progress=False)
    kept = simulate(scene).result.frames                       # the same run, frames kept in memory
    with np.load(out / "frames.npz") as z:
        assert len(z["t"]) == 13 and np.array_equal(z["t"], kept["t"])
        for name in ("velocity", "displacement"):
            assert z[name].dtype == np.float32 and np.array_equal(z[name], kept[name])
    with zipfile.ZipFile(out / "frames.npz") as z:             # stored: frame k at a known offset
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
    lazy = load_frames(out, lazy=True)
    assert isinstance(lazy["velocity"], FrameArray) and lazy["velocity"].shape == kept["velocity"].shape
    assert np.array_equal(lazy["velocity"][7], kept["velocity"][7])
    blocks = [block for _, block in lazy["displacement"].chunks(5)]
    assert [len(b) for b in blocks] == [5, 5, 3] and np.array_equal(np.concatenate(blocks), kept["displacement"])
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []          # no spool left


def test_a_sink_keeps_no_frames_in_memory(tmp_path):
    class Count:
        frames = 0

        def add(self, t, velocity, displacement):
            Count.frames += 1

    scene = scene_mod.load(_scene_file(tmp_path, 1e-6))
    packing, model, dt, dt_crit, steps, _ = prepare(scene)
    solver = Solver(model, scene.source, dt=dt, steps=steps, dt_critical=dt_crit)
    result = solver.run(energy_every=steps, frame_every=steps // 4, frame_sink=Count())
    assert result.frames is None and Count.frames == 5


def test_no_render_saves_frames_only_where_the_scene_asks(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["scene", str(_scene_file(tmp_path)), "--out", str(out), "--no-render", "--no-fit",
                 "--quiet"]) == 0
    assert not (out / "frames.npz").exists()
    assert json.loads((out / "summary.json").read_text())["scene"]["output"]["frame_interval"] == 0.0
    assert main(["scene", str(_scene_file(tmp_path, 2e-6)), "--out", str(out), "--no-render", "--no-fit",
                 "--quiet"]) == 0
    assert len(np.load(out / "frames.npz")["t"]) == 4                 # asked for: 0, 2, 4, 6 us
    run_scene(scene_mod.load(_scene_file(tmp_path)), out, render=False, fit=False, progress=False)
    assert 75 <= len(np.load(out / "frames.npz")["t"]) <= 151         # the default, duration / 100, in steps


# ----------------------------------------------------------------------------------------------
# The run's size, before it is built


def test_a_run_too_big_for_memory_is_refused_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(footprint, "available_memory", lambda: 8e9)
    out = tmp_path / "run"
    code = main(["scene", str(_scene_file(tmp_path)), "--out", str(out), "--set", "packing.width=10",
                 "--set", "packing.height=10", "--set", "source.position=[4e-3, 3e-3]", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "2.36e+08 grains" in err[0] and "GB of memory" in err[0] and "[packing] width and height" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["small.toml"]          # nothing written


def test_a_run_folder_too_big_for_the_disk_is_refused_in_one_line(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(footprint.shutil, "disk_usage", lambda path: shutil._ntuple_diskusage(1e12, 1e12, 1e5))
    code = main(["scene", str(_scene_file(tmp_path, 1e-8)), "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "of disk" in err[0] and "[output] frame_interval" in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["small.toml"]


def test_the_header_says_the_size_before_the_run(tmp_path, capsys):
    assert main(["scene", str(_scene_file(tmp_path, 1e-6)), "--out", str(tmp_path / "run"), "--no-render",
                 "--no-fit"]) == 0
    first = capsys.readouterr().err.splitlines()[0]
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    size = footprint.estimate(scene_mod.load(_scene_file(tmp_path, 1e-6)))
    assert first.startswith("small: about") and "steps" in first and "memory about" in first and "disk" in first
    assert size.grains == summary["grains"] and size.frames == 7
    assert abs(size.steps / summary["steps"] - 1) < 0.05     # the lattice's omega_max, not the model's own


PEAK = """
import json, sys
from taichigran.config import scene as scene_mod
from taichigran.pipeline.run_scene import run_scene
from taichigran.simulation import footprint
scene = scene_mod.load(sys.argv[1])
run_scene(scene, sys.argv[2], render=False, fit=False, progress=False)
print(json.dumps([footprint.estimate(scene).peak_memory, footprint.peak_memory()]))
"""


def test_the_memory_estimate_is_within_a_factor_1_5_of_the_peak(tmp_path):
    """A 2e4-grain lattice run in a process of its own: estimate against its peak resident memory."""
    path = _scene_file(tmp_path, 1e-6)
    path.write_text(path.read_text().replace("width = 8e-3\nheight = 6e-3", "width = 0.1\nheight = 0.12"))
    proc = subprocess.run([sys.executable, "-c", PEAK, str(path), str(tmp_path / "run")], capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    estimate, peak = json.loads(proc.stdout.strip().splitlines()[-1])
    assert 1 / 1.5 < estimate / peak < 1.5



def test_the_bench_samples_the_scene_path_as_a_scene_of_one_crossing():
    """The bench's scene-path figure takes the energy samples a `scene` run takes: a free lattice
    scene with the defaults, as long as one P-wave crossing (Eq. 10), stepped at its own critical
    step (the model's omega_max), samples as often as `bench.scene_sample_period` says."""
    timed = bench.square_lattice(1e5)     # 0.21 m square: 378 steps to cross, 1.89 x energy_samples
    model = model_mod.build_model(timed, build_packing(timed.packing, bench.D))
    side = max(timed.packing.width, timed.packing.height)
    v_p = lattice.eq10_speeds(bench.D, model.k_n, float(model.mass[0]))[0]
    scene = make_scene(boundary={"kind": "free"}, run={"duration": side / v_p},
                       packing={"width": timed.packing.width, "height": timed.packing.height})
    _, _, steps = time_step(scene, model.omega_max())
    assert steps > scene.output.energy_samples
    assert bench.scene_sample_period(model, timed) == energy_period(scene, steps)    # every step, not 2
