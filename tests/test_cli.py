"""The bundled scenes end to end through the CLI (reduced duration), and the run folder they write."""
import json

import numpy as np
import pytest

from taichigran.cli import main
from taichigran.config import scene as scene_mod


@pytest.mark.parametrize("name", ["rigid.toml", "absorbing.toml"])
def test_bundled_scene_runs_and_writes_its_folder(tmp_path, capsys, name):
    out = tmp_path / "run"
    code = main(["scene", name, "--out", str(out), "--duration", "12e-6", "--no-render", "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "grains" in printed and "measured" in printed and "balance error" in printed
    summary = json.loads((out / "summary.json").read_text())
    tr = np.load(out / "traces.npz")
    en = np.load(out / "energy.npz")
    fr = np.load(out / "frames.npz")
    n_rec = len(tr["receiver_ids"])
    assert n_rec == (2 if name == "rigid.toml" else 16)
    assert tr["velocity"].shape == (n_rec, len(tr["t"]), 2)
    assert summary["steps"] == len(tr["t"]) and summary["grains"] == fr["xy"].shape[0]
    assert fr["velocity"].shape[1:] == (summary["grains"], 2)
    assert summary["energy"]["balance_error_relative"] < 1e-9
    assert summary["scene"]["run"]["duration"] == 12e-6               # the override is recorded
    assert summary["theory"]["vp_eq10"] == pytest.approx(1273.4, rel=1e-4)
    assert en["source_work"][-1] > 0 and len(en["t"]) == len(en["kinetic"])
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
