"""Output paths, checked before any work starts: a folder results can go into, an image file name.

Each check raises a one-line UserError naming the option and the path, so a mistake in where the
results go costs nothing (no simulation run for nothing, nothing half-written). Writable means both
``os.access`` and a trial temporary file: root passes the permission bits, not a read-only mount.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

from taichigran.errors import UserError


def writable(folder: Path) -> bool:
    """Whether files can be created in the existing folder `folder` (a trial file, removed at once)."""
    if not os.access(folder, os.W_OK | os.X_OK):
        return False
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError:
        return False
    return True


def nearest_existing(path: Path) -> Path:
    """`path` or the nearest of its parents that exists (what a mkdir -p would start from)."""
    path = Path(path).absolute()
    for candidate in (path, *path.parents):
        if candidate.exists():
            return candidate
    return Path(path.anchor)


def check_folder(path, what: str = "--out", given=None) -> Path:
    """A folder to write into: an existing writable folder, or one that can be created (the nearest
    existing folder above it is writable). Nothing is created here. `given`: the path the user gave,
    for the message (default `path`)."""
    path = Path(path)
    given = path if given is None else given
    if path.exists() and not path.is_dir():
        raise UserError(f"{what} {given}: {'is a file' if given == path else f'{path} is a file'}, "
                        "not a folder")
    base = nearest_existing(path)
    if not base.is_dir():
        raise UserError(f"{what} {given}: {base} is a file, so no folder can be made under it")
    if not writable(base):
        raise UserError(f"{what} {given}: {base} is not writable (permissions or a read-only file system)")
    return path


def not_a_run_folder(path) -> UserError:
    """The one-line error for a run folder that is not there: nothing, or a file (a scene file, maybe)."""
    path = Path(path)
    if not path.exists():
        return UserError(f"{path}: no such run folder")
    hint = f"; to run the scene: python -m taichigran scene {path}" if path.suffix == ".toml" else ""
    return UserError(f"{path}: is a file, not a run folder (the folder a scene's run writes){hint}")


def check_run_folder(run_dir, what: str) -> Path:
    """An existing run folder that `what` (e.g. "render") writes into: a folder, and writable."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise not_a_run_folder(run_dir)
    if not writable(run_dir):
        raise UserError(f"{run_dir}: the run folder is not writable (permissions or a read-only file "
                        f"system), so {what} cannot write its files there")
    return run_dir


def check_file(path, what: str, example: str = "table.json") -> Path:
    """A file to write (a table, JSON): not a folder, in a folder that can hold it. Nothing is created."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a folder; give a file name, e.g. {path / example}")
    check_folder(path.parent, what, given=path)
    return path


def image_formats() -> tuple[str, ...]:
    """File suffixes matplotlib writes (png, pdf, svg, jpg, ...), without the dot."""
    from matplotlib.backend_bases import FigureCanvasBase

    return tuple(sorted(FigureCanvasBase.get_supported_filetypes()))


def check_image(path, what: str) -> Path:
    """An image file to write: not a folder, a suffix matplotlib knows, a folder that can hold it."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{what} {path}: is a folder; give an image file name, e.g. {path / 'figure.png'}")
    suffix = path.suffix.lower().lstrip(".")
    formats = image_formats()
    if suffix not in formats:
        raise UserError(f"{what} {path}: {'.' + suffix if suffix else 'no suffix'} is not an image format "
                        f"matplotlib writes; end the name in one of .{', .'.join(formats)}")
    check_folder(path.parent, what, given=path)
    return path
