"""Atomic output: every file of a run folder is written to a temporary name and renamed into place,
so a crash or an interrupted run never leaves a half-written file behind."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


def atomic_write(path: Path, write, mode: str = "wb") -> Path:
    """Call ``write(fh)`` on a temporary file beside `path`, then rename it to `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            write(fh)
        os.chmod(tmp, 0o666 & ~_UMASK)     # mkstemp makes 0600; a result file is for everyone
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def save_npz(path, **arrays) -> Path:
    """np.savez_compressed, atomically."""
    return atomic_write(path, lambda fh: np.savez_compressed(fh, **arrays))


def save_json(path, obj) -> Path:
    """JSON with indentation and a trailing newline, atomically; numpy scalars/arrays are converted."""
    text = json.dumps(obj, indent=2, default=_to_builtin) + "\n"
    return atomic_write(path, lambda fh: fh.write(text), mode="w")


def save_text(path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text), mode="w")


def save_figure(fig, path, **kwargs) -> Path:
    """Save a matplotlib figure atomically (format taken from the file name)."""
    fmt = Path(path).suffix.lstrip(".") or "png"
    return atomic_write(path, lambda fh: fig.savefig(fh, format=fmt, **kwargs))


def _to_builtin(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
