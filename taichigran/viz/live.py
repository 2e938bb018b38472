"""A live window on a running simulation (``scene ... --show``), where a display exists.

``LiveView.open(box, xy, radius)`` returns a view, or None after one line on stderr when there is no
display (DISPLAY and WAYLAND_DISPLAY unset: "no display: rendering off-screen") or the window cannot
be opened. ``view.update(t, velocity, displacement)`` draws one frame (t in s; velocity [N, 2] m/s;
displacement [N, 2] m) with the same rasteriser and colours as ``render``; the colour scale's top
follows the largest value seen so far (in quarter-decade steps). Keys: space pauses (``update``
then waits), n or the right arrow steps one frame while paused, f switches field (vmag, vx, vy,
umag), Esc or closing the window stops drawing (the run goes on). ``close()`` closes the window.
The window is Taichi's ``ti.GUI`` (X11; no Vulkan needed). GGUI was measured and left out: with
software Vulkan it took 60 ms (1e4 grains) to 180 ms (1e5) per 1024 px frame, against 5-8 ms here.
"""
from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

from taichigran.backend import ensure_taichi
from taichigran.viz.frame import FrameComposer
from taichigran.viz.raster import ColourScale, Raster, field_values, frame_extent

LIVE_FIELDS = ("vmag", "vx", "vy", "umag")


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


class LiveView:
    def __init__(self, gui, raster):
        self.gui = gui
        self.raster = raster
        self.field = "vmag"
        self.paused = False
        self.closed = False
        self._top = {}
        self._composer = None
        self._key = None
        self._step = False

    @classmethod
    def open(cls, box, xy, radius, size: int = 800, title: str = "taichigran"):
        """A window of ``size`` px (longer side) on the grains ``xy`` [N, 2], ``radius`` [N] (m) in
        ``box`` (x0, y0, x1, y1, m); None with a one-line message where there is no display."""
        if not has_display():
            print("no display: rendering off-screen", file=sys.stderr)
            return None

        try:
            raster = Raster(xy, radius, frame_extent(xy, radius, box), size)
            ti = ensure_taichi()
            h, w = FrameComposer(ColourScale.for_field("vmag", None, vmax=1.0), raster).shape
            gui = ti.GUI(title, res=(w, h), show_gui=True, fast_gui=False)
        except Exception as err:  # a display variable without a usable display
            print(f"no usable display ({type(err).__name__}): rendering off-screen", file=sys.stderr)
            return None
        return cls(gui, raster)

    def _scale(self, values):

        top = float(np.max(np.abs(values))) if len(values) else 0.0
        if top > 0:
            top = 10.0 ** (math.ceil(4 * math.log10(top)) / 4)
        top = max(top, self._top.get(self.field, 0.0))
        if top <= 0:
            top = 1.0
        key = (self.field, top)
        if key != self._key:
            self._top[self.field] = top
            sc = ColourScale.for_field(self.field, None, vmax=top)
            self._composer = FrameComposer(sc, self.raster)
            self._palette = sc.palette()
            self._key = key
        return self._composer.scale

    def _events(self):
        for e in self.gui.get_events(self.gui.PRESS):
            if e.key in (self.gui.ESCAPE, self.gui.EXIT):
                self.close()
            elif e.key == self.gui.SPACE:
                self.paused = not self.paused
            elif e.key in ("n", self.gui.RIGHT):
                self._step = True
            elif e.key == "f":
                self.field = LIVE_FIELDS[(LIVE_FIELDS.index(self.field) + 1) % len(LIVE_FIELDS)]

    def update(self, t, velocity, displacement):
        """Draw the frame at time ``t`` (s); while paused, keep the window alive until resumed."""

        if self.closed:
            return
        self._events()
        while True:
            vals = field_values(self.field, np.asarray(velocity), np.asarray(displacement))
            sc = self._scale(vals)
            frame = self._composer.compose(self.raster.index_image(sc.index(vals)), t)
            rgb = self._palette[frame]
            self.gui.set_image(np.ascontiguousarray(rgb[::-1].transpose(1, 0, 2)))
            self.gui.show()
            if not self.paused or self.closed or self._step:
                self._step = False
                return
            time.sleep(0.03)
            self._events()

    def close(self):
        if not self.closed:
            self.closed = True
            try:
                self.gui.close()
            except Exception:
                pass
