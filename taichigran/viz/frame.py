"""The figure around a wavefield image: what a run's snapshots, movie frames and live window show.

The look of the `compare` figure (Liu & Hu, Fig. 4(a)/(b)), drawn without matplotlib so that a movie
frame costs about a millisecond: axes in mm with ticks, the source (blue star) and the receivers (green
triangles) marked, a title with the run, the field and the time, and a colour bar with its label, its
ticks and its top value. Everything stays a palette image (uint8 indices into ``ColourScale.palette``,
``taichigran.viz.raster``): the chrome (axes, labels, bar) is drawn once per movie, anti-aliased text
quantised to paper / grey / ink; per frame the wavefield image is pasted in, the markers stamped on it
and the time written into the title.

Layout in px, with fs the font size (about 1/50 of the image's longer side, 16 px at the default 800):
title band above the image; y tick labels and "y (mm)" at the left; x tick labels and "x (mm)" below;
at the right a gap, the colour bar (as tall as the image), its tick labels and its label. Positions in m
on the grains' frame are mapped to pixels by the raster (``Raster.to_pixel``); axis values in mm.
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from taichigran.viz.raster import GREY, INK, N_COLOURS, RECEIVER, SOURCE, STRIP, ColourScale

SUPERSCRIPT = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


@lru_cache(maxsize=16)
def font(px: int):
    """DejaVu Sans (matplotlib's own font, so the frames read like the figures) at `px` pixels."""
    from matplotlib import font_manager
    from PIL import ImageFont

    try:
        return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), px)
    except OSError:
        return ImageFont.load_default(size=px)


def power_of_ten(e: int) -> str:
    return "10" + str(e).translate(SUPERSCRIPT)


def bar_labels(scale: ColourScale) -> tuple[list, str, str]:
    """(ticks [(text, position 0..1)], the bar's label, the top value as text) of a colour scale.
    Linear scales show their values in units of a power of ten named in the label (like matplotlib's
    offset text); a log scale labels its decades."""
    name, unit = scale.label.split(" (")[0], scale.label.split(" (")[-1].rstrip(")")
    if scale.kind == "log":
        ticks = [(power_of_ten(round(math.log10(v))), pos) for v, pos in scale.ticks()]
        e = math.floor(math.log10(scale.vmax))
        return ticks, f"{name} ({unit}, log scale)", f"{scale.vmax / 10 ** e:.2g}×{power_of_ten(e)}"
    e = math.floor(math.log10(max(abs(scale.vmin), abs(scale.vmax))))
    factor = 1.0 if -2 <= e <= 3 else 10.0 ** e
    ticks = [(f"{round(v / factor, 6):g}", pos) for v, pos in scale.ticks()]
    label = f"{name} ({unit})" if factor == 1 else f"{name} ({power_of_ten(e)} {unit})"
    return ticks, label, f"{scale.vmax / factor:.3g}"


def axis_ticks(lo_mm: float, hi_mm: float, bins: int) -> list[float]:
    """Round tick values (mm) inside lo..hi."""
    from matplotlib.ticker import MaxNLocator

    return [float(v) for v in MaxNLocator(max(2, bins)).tick_values(lo_mm, hi_mm)
            if lo_mm - 1e-9 <= v <= hi_mm + 1e-9]


def _quantise(lum: np.ndarray) -> np.ndarray:
    """An anti-aliased grey image (uint8, 255 paper, 0 ink) as palette indices: paper, grey, ink."""
    out = np.full(lum.shape, STRIP, np.uint8)
    out[lum < 200] = GREY
    out[lum < 90] = INK
    return out


class FrameComposer:
    """Frames of a movie around the raster's images: ``compose(image, t)`` -> uint8 [H, W] palette
    indices (H, W even, ``shape``), image the raster's uint8 [h, w] (``Raster.index_image``), t in s.

    scale: the movie's ColourScale; raster: the Raster (its extent and px per m place axes and
    markers); source_xy [2] and receiver_xy [n, 2] m, marked when given; title: what the title says
    before the time (e.g. the run's name)."""

    def __init__(self, scale: ColourScale, raster, *, source_xy=None, receiver_xy=None, title: str = ""):
        from PIL import Image, ImageDraw

        self.scale, self.raster = scale, raster
        h, w = raster.shape
        self.font_px = fs = max(12, round(max(h, w) / 50))
        self._font = font(fs)
        self._xticks, self._yticks = self._axis_ticks(fs)
        ticks, self._bar_label, top = bar_labels(scale)
        measure = ImageDraw.Draw(Image.new("L", (1, 1)))
        text_w = lambda s: int(math.ceil(measure.textlength(s, font=self._font)))  # noqa: E731
        ylab_w = max(text_w(t) for _, t in self._yticks)
        bar_w = max([text_w(t) for t, _ in ticks] + [text_w(top)])
        self.x0 = round(0.3 * fs) + round(1.3 * fs) + ylab_w + round(0.7 * fs)     # image's left edge
        self.y0 = round(2.0 * fs)                                                  # image's top edge
        self._bar = (self.x0 + w + fs, self.x0 + w + fs + round(1.1 * fs))        # bar columns
        width = self._bar[1] + round(0.6 * fs) + bar_w + round(0.5 * fs) + round(1.5 * fs)
        height = self.y0 + h + round(0.5 * fs) + 2 * round(1.25 * fs) + round(0.3 * fs)
        self.shape = (height + height % 2, width + width % 2)
        self.canvas = self._chrome(title, ticks, top)
        self._markers(source_xy, receiver_xy)

    # -- drawn once: the chrome and the markers -----------------------------------------------------

    def _axis_ticks(self, fs):
        """[(column or row in the image, label)] of the x and y ticks (values in mm)."""
        x0, y0, x1, y1 = (v * 1e3 for v in self.raster.extent)
        h, w = self.raster.shape
        ppmm = self.raster.px_per_m / 1e3
        xs = [(round((v - x0) * ppmm), f"{v:g}") for v in axis_ticks(x0, x1, w // (5 * fs))]
        ys = [(round((y1 - v) * ppmm), f"{v:g}") for v in axis_ticks(y0, y1, h // (2 * fs))]
        return xs, ys

    def _chrome(self, title, ticks, top) -> np.ndarray:
        """The frame without its image: text (anti-aliased, then quantised), axes box and ticks, the
        colour bar, each as palette indices."""
        from PIL import Image, ImageDraw

        fs, (h, w), x0, y0 = self.font_px, self.raster.shape, self.x0, self.y0
        H, W = self.shape
        lum = Image.new("L", (W, H), 255)
        draw = ImageDraw.Draw(lum)
        f = self._font
        draw.text((x0, round(1.0 * fs)), title, fill=0, font=f, anchor="ls")
        tick = round(0.35 * fs)
        for col, text in self._xticks:
            draw.text((x0 + col, y0 + h + tick + round(0.2 * fs)), text, fill=0, font=f, anchor="mt")
        for row, text in self._yticks:
            draw.text((x0 - tick - round(0.25 * fs), y0 + row), text, fill=0, font=f, anchor="rm")
        draw.text((x0 + w // 2, y0 + h + round(1.6 * fs)), "x (mm)", fill=0, font=f, anchor="mt")
        self._rotated(lum, "y (mm)", round(0.3 * fs), y0 + h // 2)
        b0, b1 = self._bar
        top_row = y0
        draw.text((b1 + round(0.6 * fs), top_row), top, fill=0, font=f, anchor="lm")
        bar_ticks = []
        for text, pos in ticks:
            row = y0 + round((1.0 - pos) * (h - 1))
            if row - top_row >= 1.1 * fs:              # the top value has its own label
                draw.text((b1 + round(0.6 * fs), row), text, fill=0, font=f, anchor="lm")
                bar_ticks.append(row)
        self._rotated(lum, self._bar_label, W - round(1.5 * fs), y0 + h // 2)
        out = _quantise(np.asarray(lum))
        rows = np.arange(h)
        out[y0:y0 + h, b0:b1] = np.minimum(((1.0 - (rows + 0.5) / h) * N_COLOURS).astype(np.int32),
                                           N_COLOURS - 1).astype(np.uint8)[:, None]
        for (r0, c0, r1, c1) in ((y0 - 1, x0 - 1, y0 + h, x0 + w), (y0 - 1, b0 - 1, y0 + h, b1)):
            out[r0, c0:c1 + 1] = out[r1, c0:c1 + 1] = INK      # boxes around the image and the bar
            out[r0:r1 + 1, c0] = out[r0:r1 + 1, c1] = INK
        for col, _ in self._xticks:
            out[y0 + h:y0 + h + tick, x0 + min(col, w - 1)] = INK
        for row, _ in self._yticks:
            out[y0 + min(row, h - 1), x0 - tick:x0] = INK
        for row in [top_row, *bar_ticks]:
            out[row, b1:b1 + tick] = INK
        return out

    def _rotated(self, lum, text, left, centre_row):
        """`text` turned 90 degrees (reading upwards), its left edge at `left`, centred on `centre_row`."""
        from PIL import Image, ImageDraw

        box = ImageDraw.Draw(lum).textbbox((0, 0), text, font=self._font)
        tile = Image.new("L", (box[2] + 2, box[3] + 2), 255)
        ImageDraw.Draw(tile).text((1, 1), text, fill=0, font=self._font)
        tile = tile.rotate(90, expand=True)
        lum.paste(tile, (left, max(0, centre_row - tile.height // 2)))

    def _markers(self, source_xy, receiver_xy):
        """Flat pixel indices and palette values of the markers, stamped on every frame: receivers
        as green triangles outlined in ink, the source as a blue star outlined in paper (as in Fig. 4)."""
        from PIL import Image, ImageDraw

        layer = Image.new("P", (self.shape[1], self.shape[0]), 0)
        draw = ImageDraw.Draw(layer)
        r = 0.45 * self.font_px
        if receiver_xy is not None and len(receiver_xy):
            cols, rows = self.raster.to_pixel(np.asarray(receiver_xy, float).reshape(-1, 2))
            for c, q in zip(cols + self.x0, rows + self.y0):
                draw.polygon([(c, q - r), (c - 0.9 * r, q + 0.6 * r), (c + 0.9 * r, q + 0.6 * r)],
                             fill=RECEIVER, outline=INK)
        if source_xy is not None:
            c, q = (float(v) + o for v, o in zip(self.raster.to_pixel(np.asarray(source_xy, float)),
                                                 (self.x0, self.y0)))
            star = [(c + (1.5 if k % 2 == 0 else 0.6) * r * math.sin(k * math.pi / 5),
                     q - (1.5 if k % 2 == 0 else 0.6) * r * math.cos(k * math.pi / 5)) for k in range(10)]
            draw.polygon(star, fill=SOURCE, outline=STRIP)
        stamp = np.asarray(layer)
        self._stamp_at = np.flatnonzero(stamp)
        self._stamp = stamp.ravel()[self._stamp_at]

    # -- per frame ---------------------------------------------------------------------------------

    def _time(self, t: float) -> np.ndarray:
        """The title's time, right-aligned over the image's right edge, as palette indices."""
        from PIL import Image, ImageDraw

        fs = self.font_px
        tile = Image.new("L", (12 * fs, self.y0 - 2), 255)       # above the box's top line
        ImageDraw.Draw(tile).text((tile.width - 1, round(1.0 * fs)), f"t = {t * 1e6:.2f} µs", fill=0,
                                  font=self._font, anchor="rs")
        return _quantise(np.asarray(tile))

    def compose(self, image, t=None) -> np.ndarray:
        """The frame of `image` (uint8 [h, w] from Raster.index_image) at time `t` (s)."""
        h, w = self.raster.shape
        out = self.canvas.copy()
        out[self.y0:self.y0 + h, self.x0:self.x0 + w] = image
        out.ravel()[self._stamp_at] = self._stamp
        if t is not None:
            tile = self._time(t)
            right = self.x0 + w
            left = max(0, right - tile.shape[1])
            out[:tile.shape[0], left:right] = tile[:, tile.shape[1] - (right - left):]
        return out
