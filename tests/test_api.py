"""The Python API (taichigran.run -> Run): the same run folder as the `scene` verb, dotted-key overrides
with Python values, fit and render on the run, the ObsPy export, and an `import taichigran` that stays
cheap."""
import subprocess
import sys

import numpy as np
import pytest

import taichigran
from taichigran.cli import main
from taichigran.errors import UserError
from taichigran.pipeline.api import Run

SHORT = {"run.duration": 12e-6, "source.frequency": 300e3}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return taichigran.run("rigid.toml", out=tmp_path_factory.mktemp("api") / "rigid", **SHORT)


def test_run_returns_the_run_folder_in_memory(run):
    assert run.summary["scene"]["source"]["frequency"] == 300e3            # the override is applied
    assert run.summary["scene"]["run"]["duration"] == 12e-6
    t, v = run.traces["t"], run.traces["velocity"]
    assert v.shape == (2, len(t), 2) and len(t) == run.summary["steps"]
    assert np.abs(v).max() > 0
    e = run.energy
    assert set(e) == {"t", "kinetic", "potential", "source_work", "absorbed"}
    error = e["source_work"] - (e["kinetic"] + e["potential"] + e["absorbed"])
    assert np.abs(error).max() / np.abs(e["source_work"]).max() < 1e-9
    assert (run.folder / "summary.json").is_file() and (run.folder / "frames.npz").is_file()
    assert Run.open(run.folder).summary == run.summary


def test_api_and_cli_give_the_same_traces(run, tmp_path):
    out = tmp_path / "cli"
    assert main(["scene", "rigid.toml", "--out", str(out), "--duration", "12e-6", "--set",
                 "source.frequency=300e3", "--no-render", "--quiet"]) == 0
    cli = Run.open(out)
    for key in ("t", "velocity", "receiver_distance"):
        assert np.array_equal(cli.traces[key], run.traces[key])
    assert np.array_equal(cli.energy["kinetic"], run.energy["kinetic"])


def test_default_folder_is_runs_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    r = taichigran.run("rigid.toml", **{"run.duration": 2e-6, "output.frame_interval": 0.0,
                                        "source.position": (12e-3, 5.4e-3)})  # a tuple, as Python has it
    assert r.folder.resolve() == (tmp_path / "runs" / "rigid").resolve()
    assert (tmp_path / "runs" / "rigid" / "traces.npz").is_file()
    assert r.summary["scene"]["source"]["position"] == [12e-3, 5.4e-3]


@pytest.mark.parametrize("overrides, needle", [
    ({"packing.width": -1.0}, "[packing] width: must be > 0"),
    ({"packing.wdth": 1.0}, "[packing] wdth: unknown key"),
    ({"duration": 1e-6}, "expected TABLE.KEY"),
    ({"receivers.position": [0, 0]}, "not a table that --set can change"),
])
def test_bad_overrides_raise_one_line_and_write_nothing(tmp_path, overrides, needle):
    with pytest.raises(UserError) as err:
        taichigran.run("rigid.toml", out=tmp_path / "o", **overrides)
    assert needle in str(err.value) and "\n" not in str(err.value)
    assert not (tmp_path / "o").exists()


def test_render_and_fit_do_what_the_verbs_do(run):
    paths = run.render(snapshot_times=[6e-6], movie=False)
    assert len(paths) == 1 and paths[0].name.startswith("snapshot_vmag_6") and paths[0].is_file()
    result = run.fit(model="free", velocity="eq10")
    assert (run.folder / "fit.json").is_file() and (run.folder / "fit.png").is_file()
    assert [g["name"] for g in result["groups"]] == ["left, 9 mm", "right, 9 mm"]


def test_to_obspy(run, tmp_path):
    pytest.importorskip("obspy", reason="ObsPy not installed: pip install -e '.[obspy]' to test the export")
    import obspy

    st = run.to_obspy()
    t, v = run.traces["t"], run.traces["velocity"]
    assert len(st) == 2 * len(v)
    assert [tr.id for tr in st[:2]] == ["TG.R1..HHX", "TG.R1..HHY"]
    for k, tr in enumerate(st):
        assert tr.stats.npts == len(t) and tr.stats.delta == pytest.approx(run.summary["dt"], rel=1e-12)
        assert np.array_equal(tr.data, v[k // 2, :, k % 2])
        assert tr.stats.distance == pytest.approx(9e-3, rel=0.05)            # receivers 9 mm away
    assert st[0].stats.starttime == obspy.UTCDateTime(0)
    path = tmp_path / "traces.mseed"
    st.write(str(path), format="MSEED")                                      # a seismologists' format
    back = obspy.read(str(path))
    assert len(back) == len(st) and np.allclose(back[3].data, st[3].data)
    assert back[3].stats.sampling_rate == pytest.approx(1 / run.summary["dt"], rel=1e-6)


def test_import_taichigran_stays_cheap():
    code = "import sys, taichigran; print(sorted(m for m in ('numpy', 'taichi', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    assert callable(taichigran.run)
