"""`bench` and `absorption` write into output folders of their own (runs/bench/, runs/absorption/), so a
checkout's committed figures in media/ change only when asked (`--out media`); every output path of
theirs is checked before any work starts: one line, exit 2, nothing written (issue 11, items 9 and 8)."""
import json
from pathlib import Path

import pytest

from taichigran.cli import main
from taichigran.pipeline import absorption, bench

TINY = ["--frequencies", "400e3", "--angles", "0", "--waves", "P", "--faces", "x", "--boundary", "dashpot",
        "--no-receiver1", "--quiet"]
NOTHING = ["--skip", "throughput", "accuracy", "scenes", "scale"]   # bench: run no part, write the JSON


def test_bench_writes_into_runs_bench_unless_told_media(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["bench", *NOTHING]) == 0
    assert json.loads((tmp_path / "runs" / "bench" / "bench.json").read_text())["arch"] == "cpu"
    assert not (tmp_path / "media").exists()                      # before issue 11: media/bench.json
    assert main(["bench", *NOTHING, "--out", "media"]) == 0
    assert (tmp_path / "media" / "bench.json").is_file()


def test_absorption_writes_into_runs_absorption_unless_told_media(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["absorption", *TINY]) == 0
    written = {p.name for p in (tmp_path / "runs" / "absorption").iterdir()}
    assert written == {"absorption.json", "absorption.csv", "absorption.png"}
    assert not (tmp_path / "media").exists()


def test_bench_keeps_skipped_parts_only_from_a_bench_like_it(tmp_path, capsys):
    """--skip keeps the parts of the last bench.json; not those measured on another arch or --quick."""
    out = tmp_path / "b"
    out.mkdir()
    scenes = [{"scene": "rigid.toml", "cache": "cold", "process_wall": 9.0, "phases": {}}]
    (out / "bench.json").write_text(json.dumps({"arch": "cpu", "quick": True, "scenes": scenes}))
    assert main(["bench", *NOTHING, "--out", str(out), "--quick"]) == 0
    assert json.loads((out / "bench.json").read_text())["scenes"] == scenes
    assert main(["bench", *NOTHING, "--out", str(out)]) == 0                   # not --quick: not kept
    assert "scenes" not in json.loads((out / "bench.json").read_text())
    assert "not kept" in capsys.readouterr().err
    (out / "bench.json").write_text("{not json")                              # unreadable: said, not kept
    assert main(["bench", *NOTHING, "--out", str(out)]) == 0


@pytest.fixture
def no_work(monkeypatch):
    def work(*args, **kwargs):
        raise AssertionError("work started before the output paths were checked")
    monkeypatch.setattr(bench, "run", work)
    monkeypatch.setattr(absorption, "table", work)
    monkeypatch.setattr(absorption, "receiver1_scene", work)


@pytest.mark.parametrize("args, needle", [
    (["bench", "--out", "{file}"], "is a file, not a folder"),
    (["bench", "--out", "{file}/sub"], "is a file, so no folder"),
    (["bench", "--json", "{dir}"], "is a folder"),
    (["bench", "--json", "{file}/bench.json"], "file is a file, not a folder"),
    (["bench", "--chart", "{dir}"], "is a folder"),
    (["bench", "--chart", "{dir}/chart.xyz"], "not an image format"),
    (["bench", "--out", "/proc/taichigran_bench"], "not writable"),
    (["absorption", *TINY, "--out", "{file}"], "is a file, not a folder"),
    (["absorption", *TINY, "--out", "{file}/sub"], "is a file, so no folder"),
    (["absorption", *TINY, "--json", "{dir}"], "is a folder"),
    (["absorption", *TINY, "--csv", "{file}/t.csv"], "file is a file, not a folder"),
    (["absorption", "--replot", "{table}", "--out", "{file}/sub"], "is a file, so no folder"),
    (["absorption", "--replot", "{table}", "--csv", "{dir}"], "is a folder"),
    (["absorption", "--packing", "rigid.toml", "--out", "{file}"], "is a file, not a folder"),
    (["absorption", "--packing", "rigid.toml", "--json", "{dir}"], "is a folder"),
])
def test_output_path_mistakes_fail_in_one_line_before_any_work(tmp_path, capsys, no_work, args, needle):
    if args[-1].startswith("/proc") and not Path("/proc").is_dir():
        pytest.skip("needs /proc: a folder no one can write into")
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("x")
    (tmp_path / "table.json").write_text(json.dumps({"rows": [], "layer": {}, "worst": {}}))
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    paths = {"file": tmp_path / "file", "dir": tmp_path / "dir", "table": tmp_path / "table.json"}
    assert main([a.format(**paths) for a in args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0] and "Traceback" not in err[0], err
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before        # nothing written
