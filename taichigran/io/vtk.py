"""ParaView output: the frames of a run as a ``.vtu`` series (one unstructured grid of vertex cells per
frame, written by meshio) with a ``.pvd`` index that carries the physical time of each frame (s).

Points are the grains' rest positions (x, y, 0) in m. Point data per frame: ``velocity`` [N, 3] (m/s),
``displacement`` [N, 3] (m, apply ParaView's *Warp By Vector* to see it), ``speed`` |v| (m/s),
``radius`` (m, for *Point Gaussian* scaling), ``boundary`` (0 interior, 1 absorbing, 2 rigid wall),
``marker`` (0 grain, 1 source, 2 receiver).
"""
from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from taichigran.errors import UserError
from taichigran.io.atomic import save_text

INSTALL_HINT = "VTK output needs meshio: pip install meshio"


def require_meshio():
    """The meshio module, or a UserError saying how to install it."""
    try:
        import meshio
    except ImportError:
        raise UserError(INSTALL_HINT) from None
    return meshio


def _pad3(a):
    a = np.asarray(a)
    return np.concatenate([a, np.zeros(a.shape[:-1] + (1,), a.dtype)], axis=-1)


def write_vtk_series(out_dir, frames, name: str = "wavefield", progress: bool = False) -> list[Path]:
    """Write ``<out_dir>/<name>.pvd`` and ``<out_dir>/vtk/<name>_<k>.vtu`` for each frame.

    ``frames``: mapping with ``t`` [nf] (s), ``velocity``/``displacement`` [nf, N, 2], ``xy`` [N, 2],
    ``radius`` [N], ``boundary`` [N], ``source_id``, ``receiver_ids`` (the frames.npz arrays).
    Returns the .pvd path followed by the .vtu paths. Every file is written atomically.
    """
    meshio = require_meshio()
    out_dir = Path(out_dir)
    sub = out_dir / "vtk"
    sub.mkdir(parents=True, exist_ok=True)
    t = np.asarray(frames["t"], float)
    xy = np.asarray(frames["xy"], float)
    n = len(xy)
    points = _pad3(xy)
    cells = [("vertex", np.arange(n, dtype=np.int64)[:, None])]
    marker = np.zeros(n, np.int8)
    marker[np.asarray(frames["receiver_ids"], int).ravel()] = 2
    marker[int(frames["source_id"])] = 1
    static = {"radius": np.asarray(frames["radius"], np.float32),
              "boundary": np.asarray(frames["boundary"], np.int8), "marker": marker}
    paths = []
    for k in range(len(t)):
        v = np.asarray(frames["velocity"][k], np.float32)
        u = np.asarray(frames["displacement"][k], np.float32)
        point_data = {"velocity": _pad3(v), "displacement": _pad3(u),
                      "speed": np.hypot(v[:, 0], v[:, 1]), **static}
        path = sub / f"{name}_{k:05d}.vtu"
        fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=".vtu", dir=sub)
        os.close(fd)
        try:
            meshio.write(tmp, meshio.Mesh(points, cells, point_data=point_data), file_format="vtu")
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
        paths.append(path)
        if progress and sys.stderr.isatty():
            print(f"\rvtk: frame {k + 1}/{len(t)}", end="", file=sys.stderr, flush=True)
    if progress:
        print(f"{chr(13) if sys.stderr.isatty() else ''}vtk: {len(t)} frames -> {out_dir / name}.pvd",
              file=sys.stderr)
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for tk, path in zip(t, paths):
        rel = path.relative_to(out_dir).as_posix()
        lines.append(f'    <DataSet timestep="{tk:.9e}" group="" part="0" file={quoteattr(rel)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    pvd = save_text(out_dir / f"{name}.pvd", "\n".join(lines))
    return [pvd] + paths


def read_pvd(path) -> list[tuple[float, Path]]:
    """(time in s, .vtu path) of each data set listed in a .pvd index."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as err:
        raise UserError(f"{path}: not a readable .pvd index ({err})") from None
    return [(float(d.get("timestep")), path.parent / d.get("file")) for d in root.iter("DataSet")]
