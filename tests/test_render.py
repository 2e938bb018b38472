"""Rendering: rasteriser, colour scales, snapshots, movies, VTK, Fig. 4 comparison, live-view fallback.

All headless (no DISPLAY), on synthetic run folders built from a small triangular lattice.
"""
import importlib.util
import json

import imageio.v3 as iio
import numpy as np
import pytest

from taichigran import cli
from taichigran.errors import UserError
from taichigran.io.runfolder import load_frames
from taichigran.viz.movie import render_run
from taichigran.viz.raster import N_COLOURS, ColourScale, Raster, field_values

D = 0.7e-3  # grain diameter (m)
C = 300.0   # pulse speed of the synthetic wave (m/s)


def lattice(nx=14, ny=10, d=D):
    """Triangular lattice: centres [N, 2] (m), radii [N] (m), box (x0, y0, x1, y1) (m)."""
    j, i = np.divmod(np.arange(nx * ny), nx)
    xy = np.stack([(i + 0.5 * (j % 2) + 0.5) * d, (j * np.sqrt(3) / 2 + 0.5) * d], axis=1)
    box = np.array([0.0, 0.0, (nx + 0.5) * d, ((ny - 1) * np.sqrt(3) / 2 + 1) * d])
    return xy, np.full(len(xy), d / 2), box


def make_run(path, nf=6, kind="rigid", reflect=1.0, nx=14, ny=10):
    """A run folder with frames.npz (an expanding ring pulse), traces.npz and summary.json; the
    reflection off the right wall (amplitude ``reflect``) reaches Receiver 1 after the direct pulse."""
    path.mkdir(parents=True, exist_ok=True)
    xy, r, box = lattice(nx, ny)
    n = len(xy)
    src = int(np.argmin(np.hypot(*(xy - box.reshape(2, 2).mean(0)).T)))
    t = np.linspace(0.0, 12e-6, nf)
    dist = np.hypot(*(xy - xy[src]).T)
    unit = (xy - xy[src]) / np.maximum(dist, 1e-12)[:, None]
    amp = 1e-3 * np.exp(-(((dist[None] - C * t[:, None]) / (1.5 * D)) ** 2))
    vel = (amp[..., None] * unit[None]).astype(np.float32)
    vel[:, src] = 0.0  # a quiet grain: zero velocity renders at the bottom of the scale
    disp = (np.cumsum(vel, axis=0) * (t[1] - t[0])).astype(np.float32)
    boundary = np.zeros(n, np.int8)
    edge = (xy[:, 0] < D) | (xy[:, 0] > box[2] - D) | (xy[:, 1] < D) | (xy[:, 1] > box[3] - D)
    boundary[edge] = 2 if kind == "rigid" else 1
    rec = np.array([int(np.argmin(np.hypot(*(xy - xy[src] - [3 * D, 0]).T))),
                    int(np.argmin(np.hypot(*(xy - xy[src] - [0, 2 * D]).T)))])
    np.savez_compressed(path / "frames.npz", t=t, velocity=vel, displacement=disp, xy=xy, radius=r,
                        boundary=boundary, source_id=src, receiver_ids=rec, box=box)
    tt = np.linspace(0, 40e-6, 400)
    d1 = dist[rec[0]]
    wall = 2 * (box[2] - xy[src, 0]) - d1
    pulse = lambda tc: np.exp(-(((tt - tc) / 1e-6) ** 2))  # noqa: E731
    vx = 1e-3 * (pulse(d1 / C) + reflect * pulse(wall / C))
    tv = np.zeros((2, len(tt), 2))
    tv[0, :, 0] = vx
    np.savez_compressed(path / "traces.npz", t=tt, velocity=tv, receiver_xy=xy[rec],
                        receiver_grain_xy=xy[rec], receiver_ids=rec, receiver_group=[0, 0],
                        receiver_distance=dist[rec], source_xy=xy[src], source_id=src,
                        frequency=1e5)
    (path / "summary.json").write_text(json.dumps({"scene": {"name": kind, "boundary": {"kind": kind}},
                                                   "box": box.tolist()}))
    return path, wall / C


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("rigid") / "rigid")[0]


def centre_pixels(raster, xy):
    col, row = raster.to_pixel(xy)
    return np.floor(row).astype(int), np.floor(col).astype(int)


def test_raster_has_requested_size():
    xy, r, box = lattice()
    wide = Raster(xy, r, tuple(box), size=96)
    assert wide.shape[1] == 96 and wide.shape[0] % 2 == 0 and wide.shape[0] < 96
    square = Raster(xy, r, (0.0, 0.0, 0.02, 0.02), size=64)
    assert square.shape == (64, 64)
    tall = Raster(xy[:, ::-1], r, (0.0, 0.0, box[3], box[2]), size=80)
    assert tall.shape[0] == 80 and tall.shape[1] < 80


def test_centre_pixel_carries_grain_value(run):
    f = load_frames(run)
    k = 3
    raster = Raster(f["xy"], f["radius"], tuple(f["box"]), size=256)
    for field in ("vmag", "vx", "umag"):
        vals = field_values(field, f["velocity"][k], f["displacement"][k])
        sc = ColourScale.for_field(field, vals)
        img = sc.palette()[raster.index_image(sc.index(vals))]
        rows, cols = centre_pixels(raster, f["xy"])
        got = img[rows, cols].astype(int)
        import matplotlib

        want = np.round(matplotlib.colormaps[sc.cmap](sc.normalise(vals))[:, :3] * 255)
        # one colour-map bin (1/250 of the axis) at most between the pixel and the exact colour
        step = np.abs(np.diff(sc.palette()[:N_COLOURS].astype(int), axis=0)).max()
        assert np.abs(got - want).max() <= step + 1, field
        assert (img[rows, cols] == sc.palette()[sc.index(vals)]).all()


def test_zero_velocity_is_bottom_of_scale(run):
    f = load_frames(run)
    raster = Raster(f["xy"], f["radius"], tuple(f["box"]), size=128)
    vals = field_values("vmag", f["velocity"][2], f["displacement"][2])
    sc = ColourScale.for_field("vmag", vals)
    idx = raster.index_image(sc.index(vals))
    src = int(f["source_id"])
    assert vals[src] == 0.0
    rows, cols = centre_pixels(raster, f["xy"][src:src + 1])
    assert idx[rows[0], cols[0]] == 0
    assert (sc.palette()[0] == np.round(np.array(
        __import__("matplotlib").colormaps[sc.cmap](0.5 / N_COLOURS)[:3]) * 255)).all()
    # a symmetric scale puts zero in the middle instead
    sym = ColourScale.for_field("vx", f["velocity"][2][:, 0])
    assert abs(int(sym.index(0.0)) - N_COLOURS // 2) <= 1


@pytest.mark.parametrize("fmt", ["gif", "png", "mp4"])
def test_movie_has_all_frames(tmp_path, fmt):
    if fmt == "mp4" and importlib.util.find_spec("imageio_ffmpeg") is None:
        pytest.skip("imageio-ffmpeg not installed: MP4 falls back to GIF")
    run, _ = make_run(tmp_path / "r", nf=7)
    paths = render_run(run, fmt=fmt, size=64, progress=False, fps=10)
    movie = run / f"movie_vmag.{fmt}"
    assert movie in paths
    if fmt == "mp4":
        import imageio.v2 as imageio

        with imageio.get_reader(movie, format="FFMPEG") as rd:
            assert rd.count_frames() == 7
    else:
        frames = iio.imread(movie, index=None)
        assert frames.shape[0] == 7
        render_run(run, fmt=fmt, size=64, progress=False, fps=10, every=3)
        assert iio.imread(movie, index=None).shape[0] == 3  # frames 0, 3, 6
    assert not list(run.glob(".*"))  # no temporary files left behind


def test_snapshots_are_reproducible(tmp_path):
    run, _ = make_run(tmp_path / "r", nf=5)
    first = render_run(run, size=96, progress=False, snapshot_times=[6e-6])
    snap = run / "snapshot_vmag_6us.png"
    assert snap in first
    data = {p: p.read_bytes() for p in first}
    second = render_run(run, size=96, progress=False, snapshot_times=[6e-6])
    assert first == second
    assert all(p.read_bytes() == data[p] for p in second)
    img = iio.imread(snap)
    f = load_frames(run)
    h, w = Raster(f["xy"], f["radius"], tuple(f["box"]), size=96).shape
    assert w == 96 and img.shape[0] > h and img.shape[1] > w  # axes, title and colour bar around it
    # the snapshot is the movie frame at that time
    movie = iio.imread(run / "movie_vmag.gif", index=None)
    assert np.array_equal(movie[2][..., :3], img[..., :3])


def test_default_snapshots_and_field_options(tmp_path):
    run, _ = make_run(tmp_path / "r", nf=5)
    paths = render_run(run, field="vx", size=64, progress=False, movie=False)
    names = sorted(p.name for p in paths)
    assert names == ["snapshot_vx_0us.png", "snapshot_vx_12us.png", "snapshot_vx_3us.png",
                     "snapshot_vx_6us.png"]  # nearest frames to 1/10, 1/4, 1/2, 1 of the record
    with pytest.raises(UserError, match="outside the frames"):
        render_run(run, size=64, progress=False, snapshot_times=[1.0])
    with pytest.raises(UserError, match="field"):
        render_run(run, field="speed", progress=False)
    with pytest.raises(UserError, match="format"):
        render_run(run, fmt="avi", progress=False)


def test_broken_run_folders_are_user_errors(tmp_path):
    with pytest.raises(UserError, match="no such run folder"):
        render_run(tmp_path / "missing", progress=False)
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="frames.npz: not found"):
        render_run(tmp_path / "empty", progress=False)
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "frames.npz").write_bytes(b"not a zip")
    with pytest.raises(UserError, match="not a readable .npz"):
        render_run(bad, progress=False)
    np.savez(bad / "frames.npz", t=np.zeros(2))
    with pytest.raises(UserError, match="missing array"):
        render_run(bad, progress=False)
    run, _ = make_run(tmp_path / "r", nf=3)
    with np.load(run / "frames.npz") as z:
        arrays = dict(z)
    arrays["velocity"] = arrays["velocity"][:, :-1]
    np.savez(run / "frames.npz", **arrays)
    with pytest.raises(UserError, match="velocity has shape"):
        render_run(run, progress=False)


def test_missing_optional_packages_say_so(tmp_path, monkeypatch, capsys):
    import sys

    from taichigran.viz import movie as render

    run, _ = make_run(tmp_path / "r", nf=3)
    monkeypatch.setattr(render, "have_ffmpeg", lambda: False)
    paths = render_run(run, fmt="mp4", size=48, progress=False, snapshot_times=[0.0])
    assert run / "movie_vmag.gif" in paths and not (run / "movie_vmag.mp4").exists()
    assert "imageio-ffmpeg" in capsys.readouterr().err
    monkeypatch.setitem(sys.modules, "meshio", None)  # import meshio now fails
    with pytest.raises(UserError, match="pip install meshio"):
        render_run(run, vtk=True, progress=False)


def test_live_view_without_display(monkeypatch, capsys):
    from taichigran.viz.live import LiveView

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    xy, r, box = lattice()
    assert LiveView.open(box, xy, r) is None
    assert capsys.readouterr().err.strip() == "no display: rendering off-screen"


def test_vtk_series_reads_back(tmp_path):
    meshio = pytest.importorskip("meshio", reason="meshio not installed: --vtk says how to")
    from taichigran.io.vtk import read_pvd

    run, _ = make_run(tmp_path / "r", nf=4)
    paths = render_run(run, size=48, progress=False, vtk=True, movie=False, snapshot_times=[0.0])
    pvd = run / "wavefield.pvd"
    assert pvd in paths
    f = load_frames(run)
    series = read_pvd(pvd)
    assert np.allclose([t for t, _ in series], f["t"], rtol=1e-8, atol=0)
    for k, (_, vtu) in enumerate(series):
        mesh = meshio.read(vtu)
        assert mesh.points.shape == (len(f["xy"]), 3)
        assert np.allclose(mesh.points[:, :2], f["xy"])
        assert np.array_equal(mesh.point_data["velocity"][:, :2], f["velocity"][k])
        assert mesh.point_data["marker"][int(f["source_id"])] == 1


def test_compare_runs_fig4(tmp_path):
    from taichigran.viz.figures import compare_runs, receiver_one, reflected_arrival

    rigid, t_wall = make_run(tmp_path / "rigid", nf=6, kind="rigid", reflect=1.0)
    absorbing, _ = make_run(tmp_path / "absorbing", nf=6, kind="absorbing", reflect=0.05)
    with np.load(rigid / "traces.npz") as a, np.load(absorbing / "traces.npz") as b:
        assert receiver_one(a["receiver_grain_xy"], a["source_xy"]) == 0
        t_refl = reflected_arrival(a["t"], a["velocity"][0, :, 0], b["t"], b["velocity"][0, :, 0])
    assert t_refl == pytest.approx(t_wall, abs=2.5e-6)  # the onset, before the reflected peak
    assert t_refl < t_wall
    paths = compare_runs(rigid, absorbing, tmp_path / "cmp")
    assert [p.name for p in paths] == ["fig4ab_wavefield.png", "fig4c_receiver1.png"]
    assert all(iio.imread(p).shape[0] > 300 for p in paths)
    with pytest.raises(UserError, match="traces.npz: not found"):
        (absorbing / "traces.npz").unlink()
        compare_runs(rigid, absorbing, tmp_path / "cmp")


def test_cli_verbs(tmp_path, capsys):
    run, _ = make_run(tmp_path / "r", nf=3)
    assert cli.main(["render", str(run), "--size", "48", "--format", "png", "--quiet",
                     "--times", "0,1.2e-5"]) == 0
    out = capsys.readouterr().out.split()
    assert sorted(out) == sorted(str(run / n) for n in
                                 ("snapshot_vmag_0us.png", "snapshot_vmag_12us.png", "movie_vmag.png"))


LIVE_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, sys.argv[1])
from test_render import lattice
from taichigran.viz.live import LiveView
xy, r, box = lattice()
view = LiveView.open(box, xy, r, size=200)
vel = np.zeros((len(xy), 2), np.float32)
vel[:, 0] = np.linspace(0.0, 1e-3, len(xy))
grabbed, show = [], view.gui.show
def grab_and_show():  # ti.GUI clears its canvas in show(): grab the image just before
    grabbed.append(view.gui.get_image()[..., :3].copy())
    show()
view.gui.show = grab_and_show
view.update(1e-6, vel, vel)
shown = grabbed[-1]                                 # [W, H, 3] in 0..1, y up
frame = view._palette[view._composer.compose(
    view.raster.index_image(view._composer.scale.index(np.hypot(vel[:, 0], vel[:, 1]))), 1e-6)]
assert shown.shape[:2] == frame.shape[1::-1], (shown.shape, frame.shape)
assert np.abs(shown * 255 - frame[::-1].transpose(1, 0, 2)).max() <= 1.0
view.close()
print("live ok")
"""


def test_live_view_on_a_virtual_display(tmp_path):
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    if shutil.which("xvfb-run") is None:
        pytest.skip("xvfb-run not installed (apt-get install xvfb): the windowed path is not tried")
    script = tmp_path / "live.py"
    script.write_text(LIVE_SCRIPT)
    out = subprocess.run(["xvfb-run", "-a", sys.executable, str(script), str(Path(__file__).parent)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "live ok" in out.stdout, out.stderr[-2000:]


def test_size_beyond_the_rasteriser_is_refused(tmp_path):
    """--size 100000 segfaulted in the Taichi kernel (int32 pixel indices); now one line with the limit.
    Run in a child with 3 GB of address space: the old code died allocating its pixel map."""
    import resource
    import subprocess
    import sys

    from taichigran.viz.raster import MAX_SIZE

    run, _ = make_run(tmp_path / "r", nf=2)
    before = sorted(p.name for p in run.iterdir())

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))

    out = subprocess.run([sys.executable, "-m", "taichigran", "render", str(run), "--size", "100000",
                          "--quiet"], capture_output=True, text=True, timeout=120, preexec_fn=limit)
    err = out.stderr.strip().splitlines()
    assert out.returncode == 2 and len(err) == 1, out.stderr[-2000:]
    assert "--size 100000" in err[0] and str(MAX_SIZE) in err[0]
    assert sorted(p.name for p in run.iterdir()) == before
    with pytest.raises(UserError, match=str(MAX_SIZE)):
        Raster(*lattice()[:2], size=MAX_SIZE + 1)


def test_a_run_without_frames_says_so(tmp_path, capsys):
    """A finished run with frame_interval = 0 has traces but no frames.npz: not 'a finished run folder?'."""
    run, _ = make_run(tmp_path / "r", nf=2)
    (run / "frames.npz").unlink()
    assert cli.main(["render", str(run), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "saved no frames" in err and "frame_interval" in err


def frame_parts(run, size=800, **options):
    """The snapshot at 6 us as palette indices, its composer, and where the raster image sits in it."""
    from PIL import Image

    from taichigran.viz.frame import FrameComposer
    from taichigran.viz.movie import scale_samples

    render_run(run, size=size, progress=False, snapshot_times=[6e-6], movie=False, **options)
    png = Image.open(run / "snapshot_vmag_6us.png")
    f = load_frames(run)
    raster = Raster(f["xy"], f["radius"], tuple(f["box"]), size=size)
    sc = ColourScale.for_field("vmag", scale_samples(f, "vmag"), **options)
    comp = FrameComposer(sc, raster, source_xy=f["xy"][int(f["source_id"])],
                         receiver_xy=f["xy"][f["receiver_ids"]])
    return np.array(png), comp, raster, f, sc


def test_snapshots_read_like_a_figure(tmp_path):
    """Issue 11 item 13: axes in mm, source and receivers marked, time and field in the title, a
    colour bar with labels, about 1000 px wide at the default size."""
    from taichigran.viz.raster import INK, RECEIVER, SOURCE, STRIP

    run, _ = make_run(tmp_path / "r", nf=5)
    idx, comp, raster, f, sc = frame_parts(run)
    h, w = raster.shape
    assert idx.shape == comp.shape and 900 <= idx.shape[1] <= 1100 and idx.shape[0] > h + 3 * comp.font_px
    assert comp.font_px >= 14                                   # text a person can read
    inner = idx[comp.y0:comp.y0 + h, comp.x0:comp.x0 + w]
    drawn = raster.index_image(sc.index(field_values("vmag", f["velocity"][2], f["displacement"][2])))
    stamped = np.isin(inner, (SOURCE, RECEIVER)) | ((inner == INK) & (drawn != INK)) | (inner == STRIP)
    assert np.array_equal(inner[~stamped], drawn[~stamped])    # the wavefield, exactly, under the markers
    col, row = raster.to_pixel(f["xy"][int(f["source_id"])])
    assert inner[int(row), int(col)] == SOURCE                  # the source star on its grain
    for xy in f["xy"][f["receiver_ids"]]:
        c, r = raster.to_pixel(xy)
        assert RECEIVER in inner[int(r) - 3:int(r) + 4, int(c) - 3:int(c) + 4]
    assert (idx[:comp.y0 - 1] == INK).sum() > 50                 # a title with the time
    assert (idx[comp.y0 + h + 2:, comp.x0:comp.x0 + w] == INK).sum() > 100   # x ticks and labels
    assert (idx[comp.y0:comp.y0 + h, :comp.x0 - 2] == INK).sum() > 100       # y ticks and labels
    # the colour bar: the whole colour map from top to bottom, labelled at the right
    b0, b1 = comp._bar
    bar = idx[comp.y0:comp.y0 + h, (b0 + b1) // 2]
    assert bar[0] == N_COLOURS - 1 and bar[-1] == 0 and np.all(np.diff(bar.astype(int)) <= 0)
    assert (idx[comp.y0:comp.y0 + h, b1 + 2:] == INK).sum() > 200


def test_colour_bar_labels_and_default_scale():
    from taichigran.viz.frame import bar_labels

    lin = ColourScale.for_field("vmag", np.linspace(0, 2.87e-5, 1000), percentile=100)
    assert lin.kind == "linear" and lin.vmin == 0            # magnitudes: the wavefront stands out
    ticks, label, top = bar_labels(lin)
    assert label == "|v| (10⁻⁵ m/s)" and top == "2.87" and ticks[0][0] == "0"
    log = ColourScale.for_field("vmag", np.linspace(0, 2.87e-5, 1000), percentile=100, scale="log")
    ticks, label, top = bar_labels(log)
    assert label == "|v| (m/s, log scale)" and top == "2.9×10⁻⁵"   # the top of the bar labelled
    assert [t for t, _ in ticks] == ["10⁻⁷", "10⁻⁶", "10⁻⁵"]
    assert ColourScale.for_field("ux", np.linspace(-1, 1, 9)).kind == "symmetric"


def test_movie_frames_stay_fast(tmp_path):
    """A frame around the image costs about a millisecond (issue 11 item 13: the movie stays cheap)."""
    import time

    run, _ = make_run(tmp_path / "r", nf=5)
    _, comp, raster, f, sc = frame_parts(run)
    image = raster.index_image(sc.index(field_values("vmag", f["velocity"][2], f["displacement"][2])))
    t0 = time.perf_counter()
    for k in range(50):
        comp.compose(image, 1e-6 * k)
    assert (time.perf_counter() - t0) / 50 < 0.02             # s per frame, loaded 2-core machine


@pytest.mark.parametrize("fps", [1e-6, 1e6, 0.0])
def test_frame_rates_a_movie_cannot_hold_are_refused_first(tmp_path, capsys, fps):
    """--fps 1e-6 failed in the GIF encoder after every frame was drawn; 1e6 wrote a 0-delay GIF."""
    run, _ = make_run(tmp_path / "r", nf=2)
    before = sorted(p.name for p in run.iterdir())
    assert cli.main(["render", str(run), "--fps", str(fps), "--size", "48", "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--fps" in err[0] and "100" in err[0]
    assert sorted(p.name for p in run.iterdir()) == before
