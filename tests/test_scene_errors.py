"""Bad input: one line that names the file, the key and what is allowed; exit 2; nothing written."""
import subprocess
import sys

import pytest

from taichigran.cli import main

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
    (GOOD.replace("width = 10e-3", 'width = "wide"'), "[packing] width: must be a number"),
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
