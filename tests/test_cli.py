"""The bundled scenes end to end through the CLI (reduced duration), and the run folder they write."""
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from taichigran.cli import main
from taichigran.config import scene as scene_mod
from taichigran.config import sweep as sweep_mod

# Every bundled scene with the README's command (pictures and fit included), shortened for CI: 10 us
# instead of 100, and the 64-realisation ensembles as 2 realisations (building 64 packings is 25-45 s).
SHORT = {"paper_absorbing_64.toml": ["--set", "run.realisations=2"],
         "paper_map.toml": ["--set", "run.realisations=2"],
         "glass_random_pressure_mfp.toml": ["--set", "run.realisations=1"]}
SCENES = [name for name in scene_mod.bundled_scenes() if not name.startswith("sweep_")]


def test_every_bundled_file_is_a_scene_or_a_sweep():
    sweeps = [name for name in scene_mod.bundled_scenes() if name.startswith("sweep_")]
    assert len(SCENES) >= 7 and sweeps
    for name in sweeps:            # a sweep file: its points run through `sweep` (tests/test_sweep.py)
        sweep = sweep_mod.load(scene_mod.resolve(name))
        assert sweep.points() and scene_mod.load(sweep.scene)


@pytest.mark.parametrize("name", SCENES)
def test_bundled_scene_runs_clean_and_writes_its_folder(tmp_path, capsys, name):
    out = tmp_path / "run"
    code = main(["scene", name, "--out", str(out), "--duration", "10e-6", "--quiet", *SHORT.get(name, [])])
    printed, err = capsys.readouterr()
    assert code == 0, err
    assert "error" not in err and "Traceback" not in err
    assert "grains" in printed and "measured" in printed and "balance error" in printed
    scene = scene_mod.load(name)
    summary = json.loads((out / "summary.json").read_text())
    tr = np.load(out / "traces.npz")
    en = np.load(out / "energy.npz")
    n_rec = len(tr["receiver_ids"])
    assert tr["velocity"].shape == (n_rec, len(tr["t"]), 2)
    assert summary["steps"] == len(tr["t"])
    assert summary["energy"]["balance_error_relative"] < 1e-9
    assert summary["scene"]["run"]["duration"] == 10e-6               # the override is recorded
    assert en["source_work"][-1] > 0 and len(en["t"]) == len(en["kinetic"])
    assert (out / "fit.json").is_file() == (scene.fit is not None)
    frames = (out / "frames.npz").is_file()
    assert frames == bool(list(out.glob("movie_vmag.*"))) == bool(list(out.glob("snapshot_vmag_*.png")))
    assert frames or "no pictures" not in err                        # --quiet: no note either
    if frames:
        fr = np.load(out / "frames.npz")
        assert fr["velocity"].shape[1:] == (len(fr["xy"]), 2) and len(fr["xy"]) <= summary["grains"]
    if name in ("rigid.toml", "absorbing.toml"):
        assert n_rec == (2 if name == "rigid.toml" else 16) and frames
        assert summary["theory"]["vp_eq10"] == pytest.approx(1273.4, rel=1e-4)
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_bundled_scenes_resolve_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name in ("rigid.toml", "rigid", "absorbing.toml"):
        path = scene_mod.resolve(name)
        assert path.is_file() and path.name.startswith(name.split(".")[0])
    assert "rigid.toml" in scene_mod.bundled_scenes()


def test_blow_up_stops_the_run_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["scene", "rigid.toml", "--out", str(out), "--set", "run.dt_safety=1.2",
                 "--no-render", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 3 and len(err) == 1 and "unstable" in err[0]
    assert not out.exists()


INTERRUPT_WHILE_IMPORTING = """
import runpy, sys
class CtrlC:                      # Ctrl-C while the command line imports NumPy
    def find_spec(self, name, path=None, target=None):
        if name == "numpy":
            raise KeyboardInterrupt
sys.meta_path.insert(0, CtrlC())
sys.argv = ["taichigran", "rte", sys.argv[1]]
runpy.run_module("taichigran", run_name="__main__", alter_sys=True)
"""


def test_ctrl_c_while_starting_is_one_line(tmp_path):
    proc = subprocess.run([sys.executable, "-c", INTERRUPT_WHILE_IMPORTING, str(tmp_path / "rte.png")],
                          capture_output=True, text=True)
    err = proc.stderr.strip().splitlines()
    assert proc.returncode == 130 and len(err) == 1 and "interrupted" in err[0], proc.stderr
    assert not (tmp_path / "rte.png").exists()


@pytest.mark.parametrize("delay", [0.3, 0.45, 0.5, 0.55, 0.7])
def test_ctrl_c_soon_after_the_start_is_one_line(tmp_path, delay):
    """A real SIGINT a fraction of a second in: still importing on most machines, else running; either
    way. A scene run (several seconds, pictures included) so that a loaded machine waking this test late
    still interrupts it: one line for the interrupt (after the header, if it came), no traceback, and
    the run folder whole (its summary written) or absent. Several delays: on this machine the one at
    0.5-0.55 s landed in Taichi's kernel decorator, whose bare `except` swallowed it, and the run went on
    to the end (exit 0)."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "taichigran", "scene", "rigid.toml", "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    err = proc.communicate(timeout=60)[1]
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1].startswith("taichigran: interrupted"), err
    assert not out.exists() or (out / "summary.json").exists()


def test_a_closed_stdout_is_no_traceback(tmp_path):
    """`... | head -1` closes stdout before the last lines: exit quietly (141, as a shell reports it)."""
    proc = subprocess.Popen([sys.executable, "-m", "taichigran", "rte", str(tmp_path / "rte.png")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    proc.stdout.close()                                  # the reader has gone before anything is printed
    err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 141 and "Traceback" not in err and "BrokenPipe" not in err, err
