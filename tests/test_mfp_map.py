"""The map of l against distance and frequency (analysis/mfp_map.py, viz/map_plot.py) from run folders."""
import json
import math

from taichigran.analysis import mfp_map
from taichigran.viz.map_plot import plot_map


def run_folder(path, frequency, ls, l_ext):
    path.mkdir()
    groups = [{"distance": d, "mean_free_path": l, "interval": [0.9 * l, 1.1 * l],
               "interval_realisations": [0.8 * l, 1.25 * l], "velocity": 958.0, "velocity_source": "coherent"}
              for d, l in ls]
    (path / "fit.json").write_text(json.dumps({"frequency": frequency, "groups": groups}))
    coherent = {"P": {"extinction_length": l_ext, "extinction_interval": [0.5 * l_ext, 2 * l_ext] if l_ext else
                      [1e-3, None], "finite": bool(l_ext)}}
    (path / "summary.json").write_text(json.dumps({"coherent": coherent}))
    return path


def test_rows_table_and_figure(tmp_path):
    a = run_folder(tmp_path / "a", 400e3, [(14e-3, 0.9e-3), (7e-3, 0.6e-3)], None)
    b = run_folder(tmp_path / "b", 150e3, [(7e-3, 1.0e-3)], 6e-3)
    rows = mfp_map.map_rows([a, b])
    assert [(r["frequency"], r["distance"]) for r in rows] == [(150e3, 7e-3), (400e3, 7e-3), (400e3, 14e-3)]
    assert mfp_map.spread(rows, 400e3) == 1.5 and math.isnan(mfp_map.spread(rows, 150e3))
    table = mfp_map.format_map(rows)
    assert "| 150 | 7.0 | 958 coherent | 1.00 | 0.90-1.10 | 0.80-1.25 | 6.00 (3.00-12.00) |" in table
    assert "no finite value (1.00-inf)" in table
    plot_map(tmp_path / "map.png", rows)
    assert (tmp_path / "map.png").stat().st_size > 10_000
