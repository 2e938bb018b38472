"""Where results go: scene names that are names, output paths checked before any work starts (one
line, exit 2, nothing written), and a run folder that holds one run (issue 11, items 6, 7, 8)."""
import os

import pytest
from conftest import TINY_SCENE, scene_file

from taichigran.cli import main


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
    assert "name:" in err and (name in err or name.replace("\\", "\\\\") in err)   # as given or escaped
    assert files_under(tmp_path) == before            # nothing written, inside runs/ or outside it
    assert not os.path.exists("/tmp/absolute_escape")
    assert main(["packing", str(path)]) == 2          # the packing verb names its folder the same way
    one_line_error(capsys)
    assert files_under(tmp_path) == before


# -- item 8: every output path checked before any work starts ---------------------------------------

@pytest.fixture
def no_work(monkeypatch):
    """Make the work itself fail loudly: a check that comes after it shows as this error."""
    from taichigran.pipeline import inspect_packing, run_scene

    def work(*args, **kwargs):
        raise AssertionError("the work started before the output path was checked")

    monkeypatch.setattr(run_scene, "simulate", work)
    monkeypatch.setattr(inspect_packing, "build_packing", work)


def read_only(monkeypatch, folder):
    """`folder` reads as not writable (os.access), as a read-only folder does to a user who is not root."""
    real = os.access

    def access(path, mode, *args, **kwargs):
        if mode & os.W_OK and str(os.path.abspath(path)).startswith(str(folder)):
            return False
        return real(path, mode, *args, **kwargs)

    monkeypatch.setattr(os, "access", access)


def test_scene_out_under_a_file_is_refused_before_the_run(tmp_path, capsys, no_work):
    (tmp_path / "notes.txt").write_text("mine")
    path = scene_file(tmp_path)
    for out in (tmp_path / "notes.txt", tmp_path / "notes.txt" / "run"):
        before = files_under(tmp_path)
        assert main(["scene", str(path), "--out", str(out), "--quiet"]) == 2
        assert "notes.txt" in one_line_error(capsys)
        assert files_under(tmp_path) == before


def test_scene_out_read_only_is_refused_before_the_run(tmp_path, monkeypatch, capsys, no_work):
    path = scene_file(tmp_path)
    locked = tmp_path / "locked"
    locked.mkdir()
    read_only(monkeypatch, locked)
    assert main(["scene", str(path), "--out", str(locked / "run"), "--quiet"]) == 2
    assert "not writable" in one_line_error(capsys)
    assert files_under(locked) == []


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a chmod-read-only folder; the os.access "
                    "case above covers the check")
def test_scene_out_chmod_read_only(tmp_path, capsys, no_work):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        assert main(["scene", str(scene_file(tmp_path)), "--out", str(locked / "run"), "--quiet"]) == 2
        assert "not writable" in one_line_error(capsys)
    finally:
        locked.chmod(0o755)


def test_render_and_fit_on_a_read_only_run_folder(tmp_path, monkeypatch, capsys):
    from test_render import make_run

    run, _ = make_run(tmp_path / "r", nf=3)
    before = files_under(run)
    read_only(monkeypatch, run)
    for argv in (["render", str(run), "--size", "48", "--quiet"], ["fit", str(run)],
                 ["render", str(run), "--format", "html", "--quiet"]):
        assert main(argv) == 2, argv
        assert "not writable" in one_line_error(capsys), argv
        assert files_under(run) == before


@pytest.mark.parametrize("target, needle", [("somedir", "is a folder"), ("pk.xyz", "not an image format"),
                                            ("pk", "not an image format"),
                                            ("notes.txt/pk.png", "notes.txt is a file")])
def test_packing_and_rte_output_mistakes(tmp_path, monkeypatch, capsys, no_work, target, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "somedir").mkdir()
    (tmp_path / "notes.txt").write_text("mine")
    before = files_under(tmp_path)
    assert main(["packing", "rigid.toml", "--out", target]) == 2
    assert needle in one_line_error(capsys)
    assert main(["rte", target]) == 2
    assert needle in one_line_error(capsys)
    assert files_under(tmp_path) == before


def test_compare_out_is_checked_before_drawing(tmp_path, monkeypatch, capsys):
    from test_render import make_run

    from taichigran.viz import figures

    a, _ = make_run(tmp_path / "a", nf=3)
    b, _ = make_run(tmp_path / "b", nf=3, kind="absorbing", reflect=0.05)
    (tmp_path / "notes.txt").write_text("mine")
    monkeypatch.setattr(figures, "load_frames", lambda *a: (_ for _ in ()).throw(AssertionError("drew")))
    before = files_under(tmp_path)
    assert main(["compare", str(a), str(b), "--out", str(tmp_path / "notes.txt" / "cmp")]) == 2
    assert "notes.txt" in one_line_error(capsys)
    assert files_under(tmp_path) == before


# -- item 6: a run folder holds one run -------------------------------------------------------------

def fitted_scene(folder, boundary="rigid"):
    path = folder / f"fitted_{boundary}.toml"
    path.write_text(TINY_SCENE.format(name="fitted").replace('kind = "rigid"', f'kind = "{boundary}"')
                    + '\n[fit]\nmodel = "free"\n')
    return path


def test_a_rerun_replaces_the_whole_run_folder(tmp_path, capsys):
    from taichigran.io.runfolder import digest, load_fit

    out = tmp_path / "run"
    assert main(["scene", str(fitted_scene(tmp_path)), "--out", str(out), "--quiet"]) == 0
    first = set(files_under(out))
    assert {"fit.json", "fit.png", "movie_vmag.gif", "pictures.json"} <= first
    assert load_fit(out)["made_from"] == {"traces.npz": digest(out / "traces.npz")}
    pictures = __import__("json").loads((out / "pictures.json").read_text())
    assert pictures["made_from"] == {"frames.npz": digest(out / "frames.npz")}
    assert {p.name for p in out.glob("snapshot_*.png")} | {"movie_vmag.gif", "viewer.html"} \
        == set(pictures["files"])
    capsys.readouterr()
    # another boundary, neither fit nor pictures: none of the first run's files may stay
    assert main(["scene", str(fitted_scene(tmp_path, "absorbing")), "--out", str(out), "--no-fit",
                 "--no-render", "--quiet"]) == 0
    assert files_under(out) == ["energy.npz", "frames.npz", "summary.json", "traces.npz"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []   # no staging left


def test_an_interrupted_rerun_leaves_one_run(tmp_path, monkeypatch, capsys):
    from taichigran.pipeline import run_scene

    out = tmp_path / "run"
    assert main(["scene", str(scene_file(tmp_path)), "--out", str(out), "--quiet"]) == 0
    old = {name: (out / name).read_bytes() for name in files_under(out)}
    real_write = run_scene.write_arrays

    def write_then_interrupt(folder, name, **arrays):   # Ctrl-C after traces.npz, before the rest
        real_write(folder, name, **arrays)
        raise KeyboardInterrupt

    monkeypatch.setattr(run_scene, "write_arrays", write_then_interrupt)
    faster = ["--set", "source.frequency=300e3", "--quiet"]
    assert main(["scene", str(scene_file(tmp_path)), "--out", str(out), *faster]) == 130
    assert {name: (out / name).read_bytes() for name in files_under(out)} == old   # the old run, whole
    monkeypatch.setattr(run_scene, "write_arrays", real_write)

    def interrupt(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(run_scene, "render_run", interrupt)                 # Ctrl-C while drawing
    assert main(["scene", str(scene_file(tmp_path)), "--out", str(out), *faster]) == 130
    assert files_under(out) == ["energy.npz", "frames.npz", "summary.json", "traces.npz"]
    assert (out / "traces.npz").read_bytes() != old["traces.npz"]
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_out_that_is_the_current_folder_is_refused(tmp_path, monkeypatch, capsys, no_work):
    here = tmp_path / "empty"
    here.mkdir()
    monkeypatch.chdir(here)
    for out in (".", str(here), ".."):
        assert main(["scene", str(scene_file(tmp_path)), "--out", out, "--quiet"]) == 2
        assert "current folder" in one_line_error(capsys)
    assert here.is_dir() and files_under(here) == []


def test_out_holding_other_files_is_not_replaced(tmp_path, capsys, no_work):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    assert main(["scene", str(scene_file(tmp_path)), "--out", str(out), "--quiet"]) == 2
    assert "thesis.tex" in one_line_error(capsys)
    assert (out / "thesis.tex").read_text() == "years of work"


def test_pictures_of_other_frames_are_removed(tmp_path):
    from test_render import make_run

    from taichigran.viz.movie import render_run

    run, _ = make_run(tmp_path / "r", nf=4)
    render_run(run, size=48, progress=False)
    assert (run / "movie_vmag.gif").exists()
    make_run(run, nf=5)                                   # new frames.npz in the same folder
    written = render_run(run, size=48, progress=False, movie=False, snapshot_times=[0.0])
    assert [p.name for p in written] == ["snapshot_vmag_0us.png"]
    assert sorted(p.name for p in run.glob("*.png")) + sorted(p.name for p in run.glob("*.gif")) \
        == ["snapshot_vmag_0us.png"]                        # the movie and snapshots of the old frames went


def test_an_interrupted_render_records_what_it_drew(tmp_path, monkeypatch):
    """Ctrl-C during `render`: the snapshots already drawn are in pictures.json with how they were
    drawn (here the log scale), not listed under the earlier render's options."""
    import json

    from test_render import make_run

    from taichigran.viz import movie

    run, _ = make_run(tmp_path / "r", nf=4)
    movie.render_run(run, size=48, progress=False, snapshot_times=[0.0, 12e-6])
    real = movie.save_png
    calls = []

    def interrupt_at_the_second(*args):      # Ctrl-C once the first snapshot is written
        if calls:
            raise KeyboardInterrupt
        calls.append(real(*args))
        return calls[-1]

    monkeypatch.setattr(movie, "save_png", interrupt_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        movie.render_run(run, size=48, progress=False, snapshot_times=[0.0, 12e-6], scale="log")
    files = json.loads((run / "pictures.json").read_text())["files"]
    assert files["snapshot_vmag_0us.png"]["scale"] == "log"          # redrawn before the interrupt
    assert files["snapshot_vmag_12us.png"]["scale"] == "linear"       # still the first render's
    assert files["movie_vmag.gif"]["scale"] == "linear" and not list(run.glob(".*"))
