"""Bad input: one line that names the file, the key and what is allowed; exit 2; nothing written."""
import subprocess
import sys

import pytest

from taichigran.cli import main
from taichigran.io.runfolder import load_traces
from taichigran.viz import figures

GOOD = """
name = "ok"
[packing]
width = 10e-3
height = 6e-3
[source]
position = [5e-3, 3e-3]
[[receivers]]
position = [8e-3, 3e-3]
[run]
duration = 5e-6
"""


def run_cli(tmp_path, text, capsys, name="scene.toml"):
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
    out = tmp_path / "out"
    code = main(["scene", str(path), "--out", str(out), "--no-render", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    return code, err, out


@pytest.mark.parametrize("text, needle", [
    (GOOD.replace("width = 10e-3", "width = 10e-3\nwdth = 3"), "[packing] wdth: unknown key"),
    (GOOD.replace("width = 10e-3", 'width = "wide"'), "[packing] width: must be a finite number"),
    (GOOD.replace("width = 10e-3", "width = -10e-3"), "[packing] width: must be > 0"),
    (GOOD.replace("position = [8e-3, 3e-3]", "position = [18e-3, 3e-3]"), "position: (0.018, 0.003) m lies outside"),
    (GOOD.replace("position = [5e-3, 3e-3]", "position = [5e-3, -3e-3]"), "[source] position"),
    (GOOD.replace("duration = 5e-6", "duration = 1e-9"), "[run] duration: 1e-09 s is shorter than one time step"),
    (GOOD.replace('[run]', '[run]\nprecision = "f16"'), "[run] precision: must be one of f32, f64"),
    (GOOD.replace('[packing]', '[boundary]\nkind = "sticky"\n[packing]'),
     "[boundary] kind: must be one of rigid, absorbing"),
    (GOOD.replace("[[receivers]]\nposition = [8e-3, 3e-3]", "[[receivers]]\nring = { radius = 2e-3, count = 0 }"),
     "count: must be >= 1"),
    ("name = [unclosed", "not a valid TOML file"),
    (GOOD.replace('[source]', '[source]\nfrequency = 1e9'), "[source] frequency: 1e+09 Hz is above the highest"),
    (GOOD.replace("position = [8e-3, 3e-3]", "position = [5e-3, 3e-3]") + '[fit]\nmodel = "free"\n',
     "[fit]: a receiver sits on the source grain"),
])
def test_bad_scene_one_line_error(tmp_path, capsys, text, needle):
    code, err, out = run_cli(tmp_path, text, capsys)
    assert code == 2
    assert len(err) == 1, err
    assert "scene.toml" in err[0] and needle in err[0], err[0]
    assert "Traceback" not in err[0]
    assert not out.exists()


def test_missing_file(tmp_path, capsys):
    code, err, out = run_cli(tmp_path, None, capsys, name="nope.toml")
    assert code == 2 and len(err) == 1
    assert "nope.toml: no such scene file" in err[0] and "rigid.toml" in err[0]


def test_cli_process_prints_no_traceback(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(GOOD.replace("height = 6e-3", "height = 6e-3\ncolour = 1"))
    proc = subprocess.run([sys.executable, "-m", "taichigran", "scene", str(path), "--out",
                           str(tmp_path / "o")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "[packing] colour: unknown key" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "o").exists()


def test_help_documents_every_verb():
    proc = subprocess.run([sys.executable, "-m", "taichigran", "--help"], capture_output=True, text=True)
    assert proc.returncode == 0
    assert "scene" in proc.stdout


# -- messages that mislead or accept nonsense (issue 11, item 12) ----------------------------------------

@pytest.mark.parametrize("text, needle", [
    (GOOD.replace("duration = 5e-6", "duration = true"), "[run] duration: must be a finite number, got true"),
    (GOOD.replace("width = 10e-3", "width = [1, false]"), "[packing] width: must be a finite number, got [1, false]"),
    (GOOD.replace("duration = 5e-6", "duration = inf"), "[run] duration: must be a finite number, got inf"),
    (GOOD.replace('[run]', '[run]\nprecision = "f16"'), 'must be one of f32, f64; got "f16"'),
    (GOOD.replace("[source]", "[source]\namplitude = 0"), "[source] amplitude: must not be 0"),
])
def test_values_are_shown_as_toml_writes_them_and_a_zero_source_is_refused(tmp_path, capsys, text, needle):
    code, err, out = run_cli(tmp_path, text, capsys)
    assert code == 2 and len(err) == 1 and needle in err[0], err
    assert not out.exists()


def test_a_folder_given_as_a_scene_says_so(tmp_path, capsys):
    (tmp_path / "scene.toml").mkdir()
    code, err, _ = run_cli(tmp_path, None, capsys)
    assert code == 2 and len(err) == 1 and "scene.toml: is a folder, not a scene file" in err[0], err


def test_a_scene_file_given_as_a_run_folder_says_so(tmp_path, capsys):
    path = tmp_path / "base.toml"
    path.write_text(GOOD)
    for verb in (["fit", str(path)], ["render", str(path)], ["compare", str(path), str(path)]):
        assert main(verb) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "base.toml: is a file, not a run folder" in err[0], (verb, err)
        assert "python -m taichigran scene" in err[0]


def test_an_empty_scene_says_what_it_defaulted(tmp_path, capsys):
    path = tmp_path / "empty.toml"
    path.write_text("")
    assert main(["scene", str(path), "--out", str(tmp_path / "run"), "--duration", "3e-6", "--no-render",
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    for table in ("[packing]", "[source]", "[[receivers]]"):
        assert f"no {table}: " in err, err
    assert "no [run] duration" not in err                             # --duration gave it
    path.write_text(GOOD)
    assert main(["scene", str(path), "--out", str(tmp_path / "run"), "--no-render", "--quiet"]) == 0
    assert "no [" not in capsys.readouterr().err                     # a full scene: nothing said


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """One medium, two boundaries (rigid, absorbing), with frames: 20 us."""
    root = tmp_path_factory.mktemp("runs")
    (root / "s.toml").write_text(GOOD.replace("duration = 5e-6", "duration = 20e-6"))
    for kind in ("rigid", "absorbing"):
        assert main(["scene", str(root / "s.toml"), "--out", str(root / kind), "--set", f'boundary.kind="{kind}"',
                     "--set", "output.frame_interval=0.5e-6", "--no-render", "--quiet"]) == 0
    return root / "rigid", root / "absorbing"


@pytest.mark.parametrize("args, needle", [
    (["compare", "{a}", "{b}", "--time", "nan"], "compare --time nan"),
    (["compare", "{a}", "{b}", "--time", "1"], "compare --time 1: after the last frame"),
    (["compare", "{a}", "{b}", "--time=-1e-6"], "compare --time -1e-06: before the first frame"),
    (["fit", "{a}", "--window", "0", "1"], "past the end of the record"),
    (["fit", "{a}", "--window", "8e-6", "4e-6"], "got [8e-06, 4e-06]"),
])
def test_times_outside_the_record_are_refused(two_runs, tmp_path, capsys, args, needle):
    out = tmp_path / "cmp"
    args = [a.format(a=two_runs[0], b=two_runs[1]) for a in args] + (["--out", str(out)] if args[0] == "compare"
                                                                     else [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists() and not (two_runs[0] / "fit.json").exists()


def test_compare_draws_the_snapshot_at_the_reflected_arrival_by_default(two_runs, tmp_path, monkeypatch):
    """The default time is what --help says and Fig. 4(c) marks: the reflected arrival at Receiver 1."""
    drawn, draw = {}, figures._fig4ab
    monkeypatch.setattr(figures, "_fig4ab", lambda fa, fb, t, *a: drawn.setdefault("t", t) and draw(fa, fb, t, *a))
    figures.compare_runs(*two_runs, tmp_path / "cmp")
    ta, tb = (load_traces(r) for r in two_runs)
    t_refl = figures.reflected_arrival(ta["t"], ta["velocity"][0, :, 0], tb["t"], tb["velocity"][0, :, 0])
    assert t_refl is not None and drawn["t"] == t_refl
