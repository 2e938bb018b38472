"""Disk rasteriser and colour scales for wavefield frames (off-screen, no display, no GPU needed).

A frame is drawn in two steps:

1. ``Raster`` (once per movie): a Taichi kernel loops over the grains and, for each pixel of a grain's
   bounding square whose centre lies inside the disk, stores the grain index (``ti.atomic_max``, so
   overlapping contacts resolve to the same grain on every run). Grains are drawn at their rest
   positions ``xy``: displacements (~1e-6 m) are far below a pixel (~1e-4 m).
2. Per frame: each grain's value (``field_values``) is mapped by a ``ColourScale`` to an index into a
   256-entry palette (``N_COLOURS`` colour-map entries + background, paper, ink and marker colours),
   then gathered into the pixel image. ``taichigran.viz.frame`` puts axes, markers, title and colour
   bar around it. Frames stay palette images (uint8 [H, W]) until written: GIF and PNG take them as
   they are, MP4 gets ``palette[frame]`` (uint8 [H, W, 3]).

Units: positions and radii in m, velocities in m/s, displacements in m, time in s. Pixel (row j,
column i) has its centre at x = x0 + (i + 0.5) / px_per_m, y = y1 - (j + 0.5) / px_per_m (row 0 at the
top, y up as in the paper's figures).
"""
# no "from __future__ import annotations": Taichi reads the kernel annotations as objects

import math
from dataclasses import dataclass

import numpy as np

from taichigran.backend import ensure_taichi
from taichigran.errors import UserError

FIELDS = {
    # name: (label, unit, signed)
    "vmag": ("|v|", "m/s", False),
    "vx": ("v_x", "m/s", True),
    "vy": ("v_y", "m/s", True),
    "umag": ("|u|", "m", False),
    "ux": ("u_x", "m", True),
    "uy": ("u_y", "m", True),
}
N_COLOURS = 250          # palette entries 0..249: the colour map, low to high
BACKGROUND = 250         # pores and the area outside the packing
STRIP = 251              # the paper around the image (viz.frame)
INK = 252                # text, axes and tick marks
GREY = 253               # the edges of anti-aliased text
SOURCE = 254             # the source marker
RECEIVER = 255           # the receiver markers
BACKGROUND_RGB = (150, 150, 150)
STRIP_RGB = (255, 255, 255)
INK_RGB = (0, 0, 0)
GREY_RGB = (140, 140, 140)
SOURCE_RGB = (65, 105, 225)    # royal blue, as in the compare figure
RECEIVER_RGB = (50, 205, 50)   # lime green
MAX_SIZE = 16384         # px, longest image side: 2.7e8 pixels, far inside int32 indices and GIF's 65535


_KERNELS = {}


def _raster_kernel():
    """The disk kernel, built on first use (Taichi is imported only here)."""
    if "ids" not in _KERNELS:
        import taichi as ti

        @ti.kernel
        def raster_ids(cx: ti.types.ndarray(), cy: ti.types.ndarray(), r: ti.types.ndarray(),
                       ids: ti.types.ndarray()):
            h, w = ids.shape[0], ids.shape[1]
            for g in range(cx.shape[0]):
                x, y, rr = cx[g], cy[g], r[g]
                i0 = ti.max(int(ti.floor(x - rr)), 0)
                i1 = ti.min(int(ti.floor(x + rr)), w - 1)
                j0 = ti.max(int(ti.floor(y - rr)), 0)
                j1 = ti.min(int(ti.floor(y + rr)), h - 1)
                for j in range(j0, j1 + 1):
                    for i in range(i0, i1 + 1):
                        dx = i + 0.5 - x
                        dy = j + 0.5 - y
                        if dx * dx + dy * dy <= rr * rr:
                            ti.atomic_max(ids[j, i], g)
                # a grain smaller than a pixel still owns the pixel under its centre
                ic, jc = int(ti.floor(x)), int(ti.floor(y))
                if 0 <= ic < w and 0 <= jc < h:
                    ti.atomic_max(ids[jc, ic], g)

        _KERNELS["ids"] = raster_ids
    return _KERNELS["ids"]


def frame_extent(xy, radius, box=None):
    """Drawn area (x0, y0, x1, y1) in m: the box, widened to hold every disk."""
    xy = np.asarray(xy, float)
    r = np.asarray(radius, float)
    lo = (xy - r[:, None]).min(axis=0)
    hi = (xy + r[:, None]).max(axis=0)
    if box is not None:
        box = np.asarray(box, float)
        lo = np.minimum(lo, box[:2])
        hi = np.maximum(hi, box[2:])
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def check_size(size) -> int:
    """The longer image side in px, 16 .. MAX_SIZE, else a one-line UserError with the limits."""
    size = int(size)
    if size < 16:
        raise UserError(f"--size {size}: too small (16 px at least)")
    if size > MAX_SIZE:
        raise UserError(f"--size {size}: larger than the rasteriser draws, at most {MAX_SIZE} px (the "
                        "longer side: its pixel indices are int32 and a GIF side stops at 65535 px)")
    return size


class Raster:
    """Which grain covers which pixel, for grains fixed at ``xy`` [N, 2] (m) with ``radius`` [N] (m).

    ``size`` is the longer side of the image in pixels; the shorter side keeps the aspect ratio and is
    rounded to an even number (MP4 needs even sides). ``ids`` [H, W] int32 holds the grain index of
    each pixel, N for background.
    """

    def __init__(self, xy, radius, extent=None, size: int = 512, arch: str = "cpu"):
        xy = np.asarray(xy, np.float64)
        radius = np.asarray(radius, np.float64)
        if xy.ndim != 2 or xy.shape[1] != 2 or radius.shape != (len(xy),) or len(xy) == 0:
            raise UserError(f"grain arrays have shapes xy {xy.shape}, radius {radius.shape}; "
                            "need xy [N, 2] and radius [N] with N > 0")
        size = check_size(size)
        self.n = len(xy)
        self.extent = tuple(extent) if extent is not None else frame_extent(xy, radius)
        x0, y0, x1, y1 = self.extent
        width, height = x1 - x0, y1 - y0
        self.px_per_m = size / max(width, height)
        if width >= height:
            w, h = size, max(2, 2 * round(height * self.px_per_m / 2))
        else:
            w, h = max(2, 2 * round(width * self.px_per_m / 2)), size
        self.shape = (h, w)
        cx, cy = self.to_pixel(xy)
        r = (radius * self.px_per_m).astype(np.float32)
        ids = np.full(self.shape, -1, np.int32)
        ensure_taichi(arch)
        _raster_kernel()(cx.astype(np.float32), cy.astype(np.float32), r, ids)
        ids[ids < 0] = self.n
        self.ids = ids
        self._gather = ids.astype(np.intp)   # native-width indices: the per-frame gather twice as fast

    def to_pixel(self, xy):
        """Continuous pixel coordinates (column, row) of points ``xy`` [..., 2] (m)."""
        xy = np.asarray(xy, np.float64)
        x0, _, _, y1 = self.extent
        return (xy[..., 0] - x0) * self.px_per_m, (y1 - xy[..., 1]) * self.px_per_m

    def index_image(self, grain_index) -> np.ndarray:
        """Palette image uint8 [H, W] from each grain's palette index ``grain_index`` [N] (uint8)."""
        lut = np.empty(self.n + 1, np.uint8)
        lut[: self.n] = grain_index
        lut[self.n] = BACKGROUND
        return lut[self._gather]


def field_values(field: str, velocity, displacement) -> np.ndarray:
    """One frame's value per grain [N] (float32) for ``field`` from velocity and displacement [N, 2]."""
    if field == "vmag":
        return np.hypot(velocity[:, 0], velocity[:, 1])
    if field == "umag":
        return np.hypot(displacement[:, 0], displacement[:, 1])
    if field in ("vx", "vy"):
        return np.asarray(velocity[:, "xy".index(field[1])])
    if field in ("ux", "uy"):
        return np.asarray(displacement[:, "xy".index(field[1])])
    raise UserError(f"field {field!r} is not known; choose one of {', '.join(FIELDS)}")


@dataclass(frozen=True)
class ColourScale:
    """Map values to palette indices 0..N_COLOURS-1.

    kind: "linear" (magnitudes: 0..vmax), "log" (vmin..vmax on a log axis, below vmin and zero at
    the bottom) or "symmetric" (signed components: -vmax..vmax, zero in the middle).
    """

    kind: str
    vmin: float
    vmax: float
    cmap: str
    label: str = ""

    @classmethod
    def for_field(cls, field, samples, *, scale=None, vmax=None, cmap=None, percentile=99.5,
                  decades=3.0):
        """Scale for ``field`` fixed over a movie: the top is the ``percentile`` of |samples| (all
        frames, all grains) unless ``vmax`` is given; magnitudes default to a linear scale from 0
        (the wavefront stands out, as in the compare figure; a log scale spanning ``decades`` shows
        the faint coda instead but flattens the front), signed components to a symmetric one."""
        if field not in FIELDS:
            raise UserError(f"field {field!r} is not known; choose one of {', '.join(FIELDS)}")
        name, unit, signed = FIELDS[field]
        if scale is None:
            scale = "symmetric" if signed else "linear"
        if scale not in ("log", "linear", "symmetric"):
            raise UserError(f"colour scale {scale!r} is not known; choose log, linear or symmetric")
        if signed and scale == "log":
            raise UserError(f"field {field} is signed; a log scale needs a magnitude (vmag, umag)")
        if vmax is None:
            a = np.abs(np.asarray(samples, np.float64).ravel())
            a = a[np.isfinite(a)]
            vmax = float(np.percentile(a, percentile)) if a.size else 0.0
            if vmax <= 0.0:
                vmax = float(a.max()) if a.size and a.max() > 0 else 1.0
        vmax = float(vmax)
        if not vmax > 0:
            raise UserError(f"colour scale maximum {vmax} must be > 0")
        vmin = {"log": vmax * 10.0 ** -decades, "linear": 0.0, "symmetric": -vmax}[scale]
        if cmap is None:
            cmap = "RdBu_r" if scale == "symmetric" else "inferno"
        return cls(scale, vmin, vmax, cmap, f"{name} ({unit})")

    def normalise(self, values) -> np.ndarray:
        """Position of ``values`` on the colour axis, 0..1 (float64, clipped; NaN -> 0)."""
        v = np.asarray(values, np.float64)
        if self.kind == "log":
            with np.errstate(divide="ignore", invalid="ignore"):
                s = np.log10(np.maximum(v, 0.0) / self.vmin) / math.log10(self.vmax / self.vmin)
        else:
            s = (v - self.vmin) / (self.vmax - self.vmin)
        return np.nan_to_num(np.clip(s, 0.0, 1.0), nan=0.0)

    def index(self, values) -> np.ndarray:
        """Palette index uint8 of ``values``."""
        return np.minimum((self.normalise(values) * N_COLOURS).astype(np.int32),
                          N_COLOURS - 1).astype(np.uint8)

    def palette(self) -> np.ndarray:
        """uint8 [256, 3]: the colour map sampled at the centres of N_COLOURS bins, then the
        background, paper, ink, grey and marker colours."""
        import matplotlib

        cm = matplotlib.colormaps.get(self.cmap)
        if cm is None:
            raise UserError(f"colour map {self.cmap!r} is not a matplotlib colour map")
        pal = np.zeros((256, 3), np.uint8)
        rgba = cm((np.arange(N_COLOURS) + 0.5) / N_COLOURS)
        pal[:N_COLOURS] = np.round(rgba[:, :3] * 255).astype(np.uint8)
        pal[BACKGROUND], pal[STRIP], pal[INK] = BACKGROUND_RGB, STRIP_RGB, INK_RGB
        pal[GREY], pal[SOURCE], pal[RECEIVER] = GREY_RGB, SOURCE_RGB, RECEIVER_RGB
        return pal

    def ticks(self):
        """(value, position 0..1) pairs for the colour bar."""
        if self.kind == "log":
            lo, hi = math.ceil(math.log10(self.vmin) - 1e-9), math.floor(math.log10(self.vmax) + 1e-9)
            vals = [10.0 ** k for k in range(lo, hi + 1)]
        else:
            from matplotlib.ticker import MaxNLocator

            vals = [v for v in MaxNLocator(5, symmetric=self.kind == "symmetric")
                    .tick_values(self.vmin, self.vmax) if self.vmin - 1e-12 <= v <= self.vmax + 1e-12]
        return [(v, float(self.normalise(v))) for v in vals]
