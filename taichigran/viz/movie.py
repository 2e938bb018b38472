"""Seeing the wavefield: snapshots and movies of a run's frames, off-screen (Liu & Hu, Fig. 4(a)/(b)).

``render_run`` reads ``frames.npz`` of a run folder (``t`` [nf] s; ``velocity``, ``displacement``
[nf, N, 2] m/s and m; ``xy`` [N, 2] m, rest positions; ``radius`` [N] m; ``boundary`` [N]; ``box`` [4]
m) and writes, into the same folder:

- ``snapshot_<field>_<t in us>us.png``: one frame as a figure (palette PNG): axes in mm, source and
  receivers marked, the run, field and time in the title, a colour bar (``taichigran.viz.frame``);
- ``movie_<field>.gif|.mp4|.png`` (the ``.png`` movie is an animated PNG), encoded in a background
  thread while the frames are coloured;
- with ``vtk=True``: ``wavefield.pvd`` and ``vtk/wavefield_<k>.vtu`` (``taichigran.io.vtk``).

Fields: ``vmag`` |v| (default), ``vx``, ``vy`` (m/s); ``umag`` |u|, ``ux``, ``uy`` (m). The colour scale
is fixed over the whole movie so that decay shows: linear from 0 to the 99.5th percentile of all
frames for magnitudes (the wavefront stands out; ``scale="log"``, 3 decades, shows the faint coda),
symmetric linear for signed components (``taichigran.viz.raster``). pictures.json records the
frames.npz they were drawn from (``taichigran.io.runfolder.pictures_record``).
``compare_runs`` (paper Fig. 4) lives in ``taichigran.viz.figures``, ``LiveView`` in
``taichigran.viz.live``. Writing the same run with the same options gives the same bytes (PNG, GIF).
"""
from __future__ import annotations

import importlib.util
import os
import queue
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from taichigran.errors import UserError
from taichigran.io.atomic import atomic_write
from taichigran.io.paths import check_run_folder
from taichigran.io.runfolder import load_frames, load_summary, pictures_record, save_pictures
from taichigran.io.vtk import require_meshio, write_vtk_series
from taichigran.viz.frame import FrameComposer
from taichigran.viz.raster import FIELDS, ColourScale, Raster, field_values, frame_extent

FORMATS = ("gif", "mp4", "png")
MIN_FPS, MAX_FPS = 0.01, 100.0     # frames per second a GIF delay (1..65535 centiseconds) can hold


def time_label(t: float) -> str:
    """Time in µs for file names: 1.25e-05 -> '12.5'."""
    return f"{t * 1e6:.2f}".rstrip("0").rstrip(".")


def _frame_indices(t, times, path):
    """Index of the frame nearest each requested time (s); times off the record are an error."""
    t = np.asarray(t, float)
    half = 0.5 * (np.median(np.diff(t)) if len(t) > 1 else 0.0)
    out = []
    for tk in times:
        if not (t[0] - half - 1e-15 <= tk <= t[-1] + half + 1e-15):
            raise UserError(f"{path}: snapshot time {tk:g} s is outside the frames "
                            f"({t[0]:g} .. {t[-1]:g} s)")
        k = int(np.argmin(np.abs(t - tk)))
        if k not in out:
            out.append(k)
    return out


def scale_samples(frames, field, max_values=20_000_000):
    """Field values of (a stride of) all frames, for the movie's fixed colour scale."""

    nf, n = frames["velocity"].shape[:2]
    stride = max(1, int(np.ceil(nf * n / max_values)))
    return np.concatenate([field_values(field, frames["velocity"][k], frames["displacement"][k])
                           for k in range(0, nf, stride)])


def _pil(frame, palette):
    from PIL import Image

    img = Image.fromarray(frame, "P")
    img.putpalette(palette.ravel().tolist())
    return img


def save_png(path, frame, palette) -> Path:
    """A palette frame uint8 [H, W] as a palette PNG, atomically."""

    img = _pil(frame, palette)
    return atomic_write(path, lambda fh: img.save(fh, format="PNG"))


def have_ffmpeg() -> bool:
    return importlib.util.find_spec("imageio_ffmpeg") is not None


class MovieWriter:
    """Encode palette frames into ``path`` (.gif, .mp4 or animated .png) in a background thread.

    ``put(frame)`` queues a frame (uint8 [H, W] palette indices); ``close()`` waits for the encoder,
    moves the finished file into place and returns its path. GIF and APNG keep the frames as palette
    images (exact colours, no dithering) and are written on close; MP4 (libx264, yuv420p, crf 23) is
    streamed to ffmpeg as frames arrive.
    """

    def __init__(self, path, palette, fps: float = 20):
        self.path = Path(path)
        self.fmt = self.path.suffix.lstrip(".")
        self.palette = palette
        self.fps = float(fps)
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.stem}.", suffix=self.path.suffix,
                                         dir=self.path.parent)
        os.close(fd)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self._tmp, 0o666 & ~umask)  # mkstemp makes 0600; a movie is for sharing
        self._queue = queue.Queue(maxsize=16)
        self._error = None
        self._ended = False
        self.count = 0
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    def put(self, frame):
        if self._error is not None:
            self._fail()
        self._queue.put(frame)
        self.count += 1

    def _work(self):
        try:
            if self.fmt == "mp4":
                import imageio.v2 as imageio

                writer = imageio.get_writer(self._tmp, format="FFMPEG", mode="I", fps=self.fps,
                                            codec="libx264", pixelformat="yuv420p", quality=None,
                                            macro_block_size=2, ffmpeg_log_level="error",
                                            output_params=["-crf", "23", "-preset", "veryfast"])
                try:
                    while (frame := self._next()) is not None:
                        writer.append_data(self.palette[frame])
                finally:
                    writer.close()
            else:
                images = []
                while (frame := self._next()) is not None:
                    images.append(_pil(frame, self.palette))
                if images:
                    ms = int(round(1000.0 / self.fps))
                    fmt = "GIF" if self.fmt == "gif" else "PNG"
                    extra = {"optimize": False} if fmt == "GIF" else {}
                    images[0].save(self._tmp, format=fmt, save_all=True, append_images=images[1:],
                                   duration=ms, loop=0, **extra)
        except BaseException as err:  # reported by put/close in the caller's thread
            self._error = err
            while not self._ended:  # drain until close/abort, so that put() never blocks
                self._next()

    def _next(self):
        frame = self._queue.get()
        self._ended = frame is None
        return frame

    def _fail(self):
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)
        raise UserError(f"{self.path}: movie encoding failed ({self._error})")

    def close(self) -> Path:
        self._queue.put(None)
        self._thread.join()
        if self._error is not None:
            self._fail()
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self):
        self._queue.put(None)
        self._thread.join()
        if os.path.exists(self._tmp):
            os.unlink(self._tmp)


def render_run(run_dir, *, field="vmag", fmt="gif", fps=20, size=800, snapshot_times=None,
               vtk=False, progress=True, scale=None, vmax=None, cmap=None, movie=True,
               every=1) -> list[Path]:
    """Snapshots and a movie of the frames in ``run_dir`` (see the module docstring).

    snapshot_times: times in s (the nearest frame is drawn); default: 1/10, 1/4, 1/2 and the end of
    the record. fmt: "gif", "mp4" (needs imageio-ffmpeg; otherwise a one-line note and a GIF) or
    "png" (animated PNG). size: the longer side of the wavefield image in px (axes, title and colour
    bar around it: 800 px gives frames about 1000 px wide). scale: "linear", "log" or "symmetric"
    (default by field); vmax: top of the scale;
    cmap: a matplotlib colour map. every: the movie takes every ``every``-th frame (smaller files).
    movie=False: snapshots only. Returns the paths written.
    """
    run_dir = check_run_folder(run_dir, "render")
    _check_options(fmt, fps, every, vtk)
    frames = load_frames(run_dir, lazy=True)   # frames read from disk as drawn (io.frames)
    record = pictures_record(run_dir)      # pictures.json: which frames.npz the pictures show
    t = frames["t"]
    if snapshot_times is None:
        snapshot_times = [t[0] + q * (t[-1] - t[0]) for q in (0.1, 0.25, 0.5, 1.0)]
    snaps = _frame_indices(t, snapshot_times, run_dir / "frames.npz")
    sc = ColourScale.for_field(field, scale_samples(frames, field), scale=scale, vmax=vmax,
                               cmap=cmap)
    raster = Raster(frames["xy"], frames["radius"],
                    frame_extent(frames["xy"], frames["radius"], frames["box"]), size)
    composer = FrameComposer(sc, raster, source_xy=frames["xy"][int(frames["source_id"])],
                             receiver_xy=frames["xy"][np.asarray(frames["receiver_ids"], int)],
                             title=_title(run_dir, field))
    writer = None
    if movie:
        if fmt == "mp4" and not have_ffmpeg():
            print("render: MP4 needs imageio-ffmpeg (pip install imageio-ffmpeg); writing a GIF",
                  file=sys.stderr)
            fmt = "gif"
        writer = MovieWriter(run_dir / f"movie_{field}.{fmt}", sc.palette(), fps)
    movie_ks = set(range(0, len(t), int(every))) if movie else set()
    how = {"field": field, "scale": sc.kind, "vmin": sc.vmin, "vmax": sc.vmax, "cmap": sc.cmap, "size": size}
    written = []
    try:
        _draw_frames(run_dir, frames, field, composer, snaps, movie_ks, writer, progress, written)
        if vtk:
            written += write_vtk_series(run_dir, frames, progress=progress)
    except BaseException:
        if writer is not None:
            writer.abort()
        raise
    finally:                               # what was drawn, even when interrupted
        save_pictures(run_dir, record, {p: how for p in written})
    return written


def _check_options(fmt, fps, every, vtk) -> None:
    """One-line errors for impossible options, before anything is drawn."""
    if fmt not in FORMATS:
        raise UserError(f"movie format {fmt!r} is not known; choose one of {', '.join(FORMATS)}")
    if not MIN_FPS <= fps <= MAX_FPS:
        raise UserError(f"--fps {fps:g}: give {MIN_FPS:g} to {MAX_FPS:g} frames per second (a GIF counts "
                        "a frame's delay in 1/100 s, 1 to 65535 of them)")
    if int(every) != every or every < 1:
        raise UserError(f"--every {every}: give a whole number of frames >= 1")
    if vtk:
        require_meshio()  # one line on how to install it


def _title(run_dir: Path, field: str) -> str:
    """The frames' title before the time: the run's name and boundary (summary.json), the field."""
    try:
        scene = load_summary(run_dir)["scene"]
        name = f"{scene['name']} ({scene['boundary']['kind']} boundary)"
    except (UserError, KeyError, TypeError):
        name = run_dir.name
    return f"{name}: {FIELDS[field][0]}"


def _draw_frames(run_dir, frames, field, comp, snaps, movie_ks, writer, progress, written) -> None:
    """Colour each frame that a snapshot or the movie needs: snapshots saved as PNG, movie frames
    queued to `writer` (closed at the end), each file appended to `written` once it is complete; a
    frame counter on a terminal, one summary line in a log."""
    t = frames["t"]
    sc, raster = comp.scale, comp.raster
    palette = sc.palette()
    ks = sorted(movie_ks | set(snaps)) if movie_ks else snaps
    t0 = time.perf_counter()
    live = progress and sys.stderr.isatty()
    shown = busy = 0.0
    for n_done, k in enumerate(ks, 1):
        a = time.perf_counter()
        vals = field_values(field, frames["velocity"][k], frames["displacement"][k])
        frame = comp.compose(raster.index_image(sc.index(vals)), t[k])
        busy += time.perf_counter() - a
        if k in snaps:
            written.append(save_png(run_dir / f"snapshot_{field}_{time_label(t[k])}us.png", frame, palette))
        if writer is not None and k in movie_ks:
            writer.put(frame)
        if live and (time.perf_counter() - shown > 0.2 or n_done == len(ks)):
            shown = time.perf_counter()
            print(f"\rrender: frame {n_done}/{len(ks)}", end="", file=sys.stderr, flush=True)
    if writer is not None:
        written.append(writer.close())
    if progress:
        h, w = comp.shape
        print(f"{chr(13) if live else ''}render: {len(ks)} frames of {raster.n} grains at {w}x{h} px, "
              f"{1e3 * busy / max(len(ks), 1):.1f} ms/frame to colour, "
              f"{time.perf_counter() - t0:.1f} s in all", file=sys.stderr)
