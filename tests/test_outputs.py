"""Where results go: scene names that are names, output paths checked before any work starts (one
line, exit 2, nothing written), and a run folder that holds one run (issue 11, items 6, 7, 8)."""
import os

import pytest

from taichigran.cli import main

SCENE = """
name = '{name}'
[packing]
width = 6e-3
height = 4e-3
[source]
position = [3e-3, 2e-3]
[[receivers]]
position = [5e-3, 2e-3]
[run]
duration = 4e-6
[output]
frame_interval = 1e-6
"""


def scene_file(folder, name="tiny"):
    path = folder / f"{name.replace('/', '_').strip('.') or 'dot'}.toml"
    path.write_text(SCENE.format(name=name))
    return path


def one_line_error(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "Traceback" not in err[0]
    return err[0]


def files_under(folder):
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# -- item 7: the scene name is a name, not a path ------------------------------------------------

@pytest.mark.parametrize("name", ["../../escape", "/tmp/absolute_escape", "a/b", "..", ".", ".hidden",
                                  "back\\slash"])
def test_scene_name_with_a_path_is_refused(tmp_path, monkeypatch, capsys, name):
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    monkeypatch.chdir(work)
    path = scene_file(tmp_path, name)
    before = files_under(tmp_path)
    assert main(["scene", str(path), "--no-render", "--quiet"]) == 2
    err = one_line_error(capsys)
    assert "name" in err and repr(name) in err
    assert files_under(tmp_path) == before            # nothing written, inside runs/ or outside it
    assert not os.path.exists("/tmp/absolute_escape")
    assert main(["packing", str(path)]) == 2          # the packing verb names its folder the same way
    one_line_error(capsys)
    assert files_under(tmp_path) == before
