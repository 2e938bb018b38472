"""The map of l against distance, frequency and model (analysis/mfp_map.py, viz/map_plot.py) from run
folders holding one fit per model."""
import json
import math

from taichigran.analysis import mfp_map
from taichigran.viz.map_plot import plot_map


def write_fit(path, name, model, frequency, ls):
    groups = [{"distance": d, "mean_free_path": l, "interval": [0.9 * l, 1.1 * l], "misfit": 0.02,
               "interval_realisations": [0.8 * l, 1.25 * l], "velocity": 958.0, "velocity_source": "coherent group"}
              for d, l in ls]
    (path / f"{name}.json").write_text(json.dumps({"frequency": frequency, "primary_model": model,
                                                   "groups": groups}))


def run_folder(path, frequency, ls, l_ext, lattice=None):
    path.mkdir()
    write_fit(path, "fit", "free", frequency, ls)
    if lattice:
        write_fit(path, "fit_lattice", "lattice", frequency, lattice)
    coherent = {"P": {"extinction_length": l_ext, "extinction_interval": [0.5 * l_ext, 2 * l_ext] if l_ext else
                      [1e-3, None], "finite": bool(l_ext)}}
    (path / "summary.json").write_text(json.dumps({"coherent": coherent}))
    return path


def test_rows_table_and_figure(tmp_path):
    a = run_folder(tmp_path / "a", 400e3, [(14e-3, 0.9e-3), (7e-3, 0.6e-3), (21e-3, 1.2e-3)], None,
                   lattice=[(7e-3, 2.5e-3), (14e-3, 2.6e-3), (21e-3, 2.4e-3), (5e-3, 2.0e-3)])
    b = run_folder(tmp_path / "b", 150e3, [(7e-3, 1.0e-3)], 6e-3)
    rows = mfp_map.map_rows([a, b])
    assert [(r["frequency"], r["model"], r["distance"]) for r in rows][:5] == [
        (150e3, "free", 7e-3), (400e3, "free", 7e-3), (400e3, "free", 14e-3), (400e3, "free", 21e-3),
        (400e3, "lattice", 5e-3)]
    assert mfp_map.spread(rows, 400e3) == 2.0 and math.isnan(mfp_map.spread(rows, 150e3))
    assert math.isclose(mfp_map.spread(rows, 400e3, "lattice"), 1.3)
    assert math.isclose(mfp_map.spread(rows, 400e3, "lattice", mfp_map.PROTOCOL_DISTANCES), 2.6 / 2.4)
    table = mfp_map.format_map(rows)
    assert ("| 150 | free | 7.0 | 958 coherent group | 1.00 | 0.90-1.10 | 0.80-1.25 | 0.020 | 6.00 (3.00-12.00) |"
            in table)
    assert "no finite value (1.00-inf)" in table
    assert "| 400 | lattice | 1.30 | 1.08 |" in mfp_map.format_spreads(rows)
    plot_map(tmp_path / "map.png", rows)
    assert (tmp_path / "map.png").stat().st_size > 10_000
