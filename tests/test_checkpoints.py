"""Checkpoints and `scene --resume` (issue 15, docs/checkpoints.md): a run killed (SIGKILL) or
interrupted (Ctrl-C) after a checkpoint, resumed, gives the traces, energy series and frames of a run
that was never stopped, to the bit, in f64 and f32; a checkpoint of another scene or code is refused
in one line; the float results do not depend on how the steps are grouped into launches."""
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
from conftest import make_scene

from taichigran.cli import main
from taichigran.io import checkpoint
from taichigran.pipeline import checkpoints
from taichigran.pipeline.run_scene import prepare
from taichigran.simulation.solver import WAKE_WORTH, Solver

SCENE = """
name = "tiny"
[packing]
width = 6e-3
height = 4e-3
[boundary]
kind = "absorbing"
[material]
shear_stiffness = {ks}
[source]
position = [3e-3, 2e-3]
[[receivers]]
position = [5e-3, 2e-3]
[run]
duration = 8e-6
dt_safety = 0.25           # a frame every second step (the kill below is timed in steps and frames)
precision = "{precision}"
checkpoint_interval = 1e-9
[output]
frame_interval = 0.25e-6
energy_samples = 10
"""

# SIGKILL the run a few stops after its one checkpoint (at the first stop past step 40), so that
# frames written after the checkpoint must be cut on resume
KILLER = """
import os, signal, sys
from taichigran.cli import main
from taichigran.pipeline import checkpoints
real_write, real_stop = checkpoints.Checkpoints.write, checkpoints.Checkpoints.on_stop
def write(self, n):
    if n > 40 and not self.written["count"]:
        return real_write(self, n)
def on_stop(self, n):
    real_stop(self, n)
    if self.written["count"] and n > self.written["step"] + 20:
        os.kill(os.getpid(), signal.SIGKILL)
checkpoints.Checkpoints.write, checkpoints.Checkpoints.on_stop = write, on_stop
sys.exit(main(sys.argv[1:]))
"""
ARGS = ["--no-fit", "--no-render"]


def scene_file(tmp_path, precision="f64", ks=0.0):
    path = tmp_path / "tiny.toml"
    path.write_text(SCENE.format(precision=precision, ks=ks))
    return path


def arrays(folder) -> dict:
    out = {}
    for name in ("traces.npz", "energy.npz", "frames.npz"):
        with np.load(folder / name) as z:
            out.update({f"{name}:{k}": z[k] for k in z.files})
    return out


def assert_same_run(a, b):
    x, y = arrays(a), arrays(b)
    assert x.keys() == y.keys()
    different = [k for k in x if not np.array_equal(x[k], y[k])]
    assert different == []


def staging_folders(tmp_path) -> list:
    return sorted(p.name for p in tmp_path.iterdir() if p.name.startswith("."))


def interrupt_after_checkpoints(monkeypatch, count: int):
    """Ctrl-C at the stop where the `count`-th checkpoint was written."""
    real = checkpoints.Checkpoints.on_stop

    def on_stop(self, n):
        real(self, n)
        if self.written["count"] >= count:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoints.Checkpoints, "on_stop", on_stop)
    return real


def test_an_interrupted_f32_run_with_rotation_resumed_is_bit_identical(tmp_path, monkeypatch, capsys):
    """f32 with shear springs (theta, omega): Ctrl-C keeps the checkpoint; the resume says so."""
    path = scene_file(tmp_path, "f32", ks=1.0e9)
    real = interrupt_after_checkpoints(monkeypatch, 3)
    assert main(["scene", str(path), "--out", str(tmp_path / "out"), "--quiet", *ARGS]) == 130
    assert "the checkpoint at step" in capsys.readouterr().err
    [ckpt] = checkpoint.find(tmp_path / "out")
    assert {"u", "v", "theta", "omega"} <= set(checkpoint.read(ckpt)[0]["state"])
    monkeypatch.setattr(checkpoints.Checkpoints, "on_stop", real)
    step = checkpoint.read(ckpt)[1]["step"]
    assert main(["scene", str(path), "--out", str(tmp_path / "out"), "--resume", *ARGS]) == 0
    err = capsys.readouterr().err
    assert f"resuming from {ckpt}" in err and f"step {step} of" in err
    assert f"resumed at step {step}" in err.splitlines()[-1]          # the progress line
    assert main(["scene", str(path), "--out", str(tmp_path / "ref"), "--quiet", *ARGS]) == 0
    assert_same_run(tmp_path / "out", tmp_path / "ref")


WIDE = """
name = "wide"
[packing]
width = 40e-3
height = 40e-3
[source]
position = [20e-3, 20e-3]
[[receivers]]
position = [23e-3, 20e-3]
[run]
duration = 10e-6
checkpoint_interval = 1e-9
[output]
frame_interval = 0.5e-6
"""


def test_a_resumed_run_that_skips_grains_at_rest_is_bit_identical(tmp_path, monkeypatch):
    """A box wide enough that its wave reaches only part of it within the run, so the pass carries the
    wake table (`model_choices` `grain_steps_stepped` below WAKE_WORTH): interrupted after its third
    checkpoint and resumed, the same bits as an uninterrupted run."""
    path = tmp_path / "wide.toml"
    path.write_text(WIDE)
    real = interrupt_after_checkpoints(monkeypatch, 3)
    assert main(["scene", str(path), "--out", str(tmp_path / "out"), "--quiet", *ARGS]) == 130
    monkeypatch.setattr(checkpoints.Checkpoints, "on_stop", real)
    assert main(["scene", str(path), "--out", str(tmp_path / "out"), "--resume", "--quiet", *ARGS]) == 0
    assert main(["scene", str(path), "--out", str(tmp_path / "ref"), "--quiet", *ARGS]) == 0
    assert_same_run(tmp_path / "out", tmp_path / "ref")
    share = json.loads((tmp_path / "ref" / "summary.json").read_text())["model_choices"]["grain_steps_stepped"]
    assert share < WAKE_WORTH


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def test_a_killed_run_resumed_is_bit_identical(tmp_path, monkeypatch, capsys):
    """f64, time-dispersion correction and dashpots: SIGKILL after a checkpoint, then --resume; on the
    way, a resume of another scene or code is refused."""
    path, out = scene_file(tmp_path), tmp_path / "out"
    assert main(["scene", str(path), "--out", str(out), "--resume", "--quiet", *ARGS]) == 2
    assert "--resume: no checkpoint of an unfinished run of" in one_line_error(capsys)
    (tmp_path / "killer.py").write_text(KILLER)
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    proc = subprocess.run([sys.executable, str(tmp_path / "killer.py"), "scene", str(path), "--out", str(out),
                           "--quiet", *ARGS], capture_output=True, text=True, env=env)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    assert not out.exists()
    [ckpt] = checkpoint.find(out)
    groups, meta = checkpoint.read(ckpt)
    assert 40 < meta["step"] < meta["stepped"] and 0 < meta["frames"] < 33
    assert groups["record"]["trace"].shape[1] == meta["step"]

    assert main(["scene", str(path), "--out", str(out), "--resume", "--quiet", "--set", "source.amplitude=2",
                 *ARGS]) == 2
    line = one_line_error(capsys)
    assert line.startswith(f"taichigran: error: {ckpt}: a checkpoint of another scene (source.amplitude: 1.0 "
                           "there, 2.0 here)"), line
    code = checkpoints.code_version()
    monkeypatch.setattr(checkpoints, "code_version", lambda: {**code, "source": "0123456789abcdef"})
    assert main(["scene", str(path), "--out", str(out), "--resume", "--quiet", *ARGS]) == 2
    assert f"{ckpt}: a checkpoint of another code version (source: " in one_line_error(capsys)
    monkeypatch.undo()

    shutil.copytree(ckpt.parent, tmp_path / ".ref.new-left")        # as if a run of ref had been killed
    assert main(["scene", str(path), "--out", str(out), "--resume", "--quiet", *ARGS]) == 0
    # the checkpoint interval may change; a fresh run notes the checkpoint left and removes it at its end
    assert main(["scene", str(path), "--out", str(tmp_path / "ref"), "--quiet", "--set", "run.checkpoint_interval=0",
                 *ARGS]) == 0
    assert "--resume continues it" in capsys.readouterr().err
    assert_same_run(out, tmp_path / "ref")
    assert staging_folders(tmp_path) == []
    assert sorted(p.name for p in out.iterdir()) == ["energy.npz", "frames.npz", "summary.json", "traces.npz"]


@pytest.mark.parametrize("precision", ["f64", "f32"])
def test_launch_grouping_does_not_change_the_traces(precision):
    """Strips on two threads and on one (the CPU's launches: all steps between two stops in one) give
    the same bits, and so do fused launches of 4 steps (those left over between two stops one to a
    launch) and of one (a GPU's, run here on the CPU). Fused against strips, Taichi's fast math
    compiles the loops otherwise: equal to round-off only, so a checkpoint records the launch mode and
    a resume keeps it."""
    scene = make_scene(run={"precision": precision, "duration": 10e-6, "time_dispersion": "none"},
                       output={"energy_samples": 3, "frame_interval": 0.0}, boundary={"kind": "absorbing"})
    _, model, dt, dt_crit, steps, _ = prepare(scene)
    every = steps // 3                                  # steps between two stops: launches of 4, and of 1
    assert every > 4 and every % 4
    traces = []
    for threads in (2, 1):                              # strips a reach wide: several
        solver = Solver(model, scene.source, dt=dt, steps=steps, precision=precision, threads=threads,
                        dt_critical=dt_crit, strip_width=1)
        assert solver.strips.count > 4 and solver.strips.workers == threads
        traces.append(solver.run(energy_every=every).traces)
    for k in (4, 1):
        solver = Solver(model, scene.source, dt=dt, steps=steps, precision=precision, steps_per_launch=k,
                        dt_critical=dt_crit, fused=True)
        traces.append(solver.run(energy_every=every).traces)
    peak = np.abs(traces[0]).max()
    assert peak > 0 and np.array_equal(traces[0], traces[1]) and np.array_equal(traces[2], traces[3])
    if precision == "f64":
        assert np.abs(traces[2] - traces[0]).max() < 1e-13 * peak
