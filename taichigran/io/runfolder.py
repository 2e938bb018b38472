"""The run folder (README, "Run folder"): reading its files back, checked, with one-line errors."""
from __future__ import annotations

import fnmatch
import hashlib
import json
import math
import os
import shutil
import tempfile
import zipfile
from pathlib import Path

import numpy as np

from taichigran.errors import UserError
from taichigran.io.atomic import save_json, save_npz
from taichigran.io.frames import open_frames
from taichigran.io.paths import check_folder, not_a_run_folder

FRAME_KEYS = ("t", "velocity", "displacement", "xy", "radius", "boundary", "source_id",
              "receiver_ids", "box")
# traces.npz: t [nt] s, velocity [n, nt, 2] m/s of the n receiver grains, receiver_grain_xy [n, 2] m (each
# realisation in its own frame), receiver_group [n] (index into the scene's receivers), receiver_distance
# [n] m from the source, source_xy [2] m; also receiver_xy, receiver_ids, realisation, source_id, frequency
TRACE_KEYS = ("t", "velocity", "receiver_grain_xy", "receiver_group", "receiver_distance", "source_xy")
ENERGY_KEYS = ("t", "kinetic", "potential", "source_work", "absorbed")
ARRAY_FILES = {"traces.npz": TRACE_KEYS, "energy.npz": ENERGY_KEYS, "frames.npz": FRAME_KEYS}
# what a run folder may hold (README, "Run folder"); ".*": temporary files of atomic writes
RUN_FILES = ("traces.npz", "energy.npz", "frames.npz", "summary.json", "fit.json", "fit.png", "fit_*.json",
             "fit_*.png", "pictures.json", "snapshot_*.png", "movie_*", "viewer.html", "wavefield.pvd", "vtk",
             "packing.png", ".*")


# ----------------------------------------------------------------------------------------------
# Writing a run: one run per folder, the new one staged beside the old and swapped in whole


def check_new_run_folder(out) -> Path:
    """`out` can take a new run, checked before any work: a folder that can be written (io.paths),
    and if it exists, a run folder (only RUN_FILES: it is replaced as a whole, so nothing else of
    the user's may be in it)."""
    out = check_folder(out, "--out")
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise UserError(f"--out {out}: is the current folder (or holds it), which a run cannot replace; "
                        "give a folder of its own, e.g. runs/NAME")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir()
                         if not any(fnmatch.fnmatch(p.name, pat) for pat in RUN_FILES))
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise UserError(f"--out {out}: holds {foreign[0]!r}{more}, which no run writes; a new run "
                            "replaces its folder as a whole, so give a new folder or a run folder")
    check_folder(out.absolute().parent, "--out")       # the swap renames out within its parent
    return out


class Staging:
    """A new run written into a hidden sibling of its folder `out` (``.<name>.new-*``), then swapped
    in whole by `commit` (the old run moved aside and deleted), or removed by `discard`; a reader of
    `out` sees the old run or the new one, never a mixture. A killed run leaves its staging folder;
    `unfinished(out)` lists them, and `Staging(out, folder)` takes one up again (a run resumed from the
    checkpoint kept there, docs/checkpoints.md)."""

    def __init__(self, out, folder=None):
        self.out = Path(out)
        if folder is not None:
            self.dir = Path(folder)
            return
        self.out.absolute().parent.mkdir(parents=True, exist_ok=True)
        self.dir = Path(tempfile.mkdtemp(prefix=self.prefix(self.out), dir=self.out.absolute().parent))
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(self.dir, 0o777 & ~umask)  # mkdtemp makes 0700; a run folder is for sharing

    @staticmethod
    def prefix(out) -> str:
        return f".{Path(out).name}.new-"

    @classmethod
    def unfinished(cls, out) -> list[Path]:
        """The staging folders beside `out`: of runs being written, or left by killed ones."""
        parent, prefix = Path(out).absolute().parent, cls.prefix(out)
        if not parent.is_dir():
            return []
        return sorted(p for p in parent.iterdir() if p.name.startswith(prefix) and p.is_dir())

    def commit(self) -> Path:
        """Swap the staged run in for the old one (if any); returns `out`."""
        old = None
        if self.out.exists():
            old = Path(tempfile.mkdtemp(prefix=f".{self.out.name}.old-", dir=self.dir.parent))
            os.replace(self.out, old)          # onto the empty folder just made
        try:
            os.replace(self.dir, self.out)
        except BaseException:
            if old is not None:
                os.replace(old, self.out)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        return self.out

    def discard(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)


PICTURES = "pictures.json"


def pictures_record(run_dir, source: str = "frames.npz") -> dict:
    """pictures.json of `run_dir` for the present bytes of `source`: {"made_from": {source: digest},
    "files": {name: how it was drawn}}. A record made from other bytes (frames replaced since) has its
    pictures deleted, since they show another run, and starts empty."""
    run_dir = Path(run_dir)
    made = {source: digest(run_dir / source)}
    try:
        record = json.loads((run_dir / PICTURES).read_text())
    except (OSError, ValueError):
        record = None
    if isinstance(record, dict) and record.get("made_from") == made and isinstance(record.get("files"), dict):
        return record
    for name in (record.get("files") or {}) if isinstance(record, dict) else ():
        rel = Path(str(name))
        if not rel.is_absolute() and ".." not in rel.parts:
            (run_dir / rel).unlink(missing_ok=True)
    return {"made_from": made, "files": {}}


def save_pictures(run_dir, record: dict, drawn: dict) -> Path:
    """Add `drawn` ({path: how it was drawn}) to `record` and write it as pictures.json."""
    run_dir = Path(run_dir)
    record["files"].update({str(Path(p).relative_to(run_dir)): json_safe(how) for p, how in drawn.items()})
    return save_json(run_dir / PICTURES, record)


def record_pictures(run_dir, drawn: dict) -> Path:
    """Add pictures drawn from the present frames.npz ({path: how}) to pictures.json."""
    return save_pictures(run_dir, pictures_record(run_dir), drawn)


def digest(path) -> str:
    """sha256 of a file's bytes, "sha256:<hex>": which traces (frames) a fit (picture) was made from."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return "sha256:" + h.hexdigest()


def write_arrays(run_dir, name: str, **arrays) -> Path:
    """Write the array file `name` of a run folder (traces.npz, energy.npz or frames.npz) atomically,
    in the order given; the arrays its readers need (ARRAY_FILES[name]) must be among them."""
    missing = [k for k in ARRAY_FILES[name] if k not in arrays]
    if missing:
        raise ValueError(f"{name}: missing array(s) {', '.join(missing)}")
    return save_npz(Path(run_dir) / name, **arrays)


def load_npz(path, keys, lazy=()) -> dict:
    """The arrays ``keys`` of an .npz file as a dict; UserError naming the file if it is missing,
    unreadable or lacks a key. The arrays named in `lazy` are read frame by frame where they are
    stored uncompressed (io.frames.FrameArray)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise not_a_run_folder(path.parent)
    if not path.is_file():
        raise UserError(f"{path}: not found (is {path.parent} a finished run folder?)")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise UserError(f"{path}: missing array(s) {', '.join(missing)}; "
                                f"expected {', '.join(keys)}")
            if lazy:
                return open_frames(path, lazy)
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise UserError(f"{path}: not a readable .npz file ({err})") from None


def load_frames(run_dir, *, lazy: bool = False) -> dict:
    """frames.npz of ``run_dir``, checked for consistent shapes. `lazy`: velocity and displacement
    as io.frames.FrameArray, read from disk a frame (or a block of frames) at a time, for renderers
    that should hold a few frames and not the run's."""
    path = Path(run_dir) / "frames.npz"
    if not path.exists() and (path.parent / "traces.npz").is_file():
        raise UserError(f"{path.parent}: the run saved no frames ([output] frame_interval = 0), so there is "
                        "nothing to draw; run its scene again with --set output.frame_interval=1e-6")
    f = load_npz(path, FRAME_KEYS, lazy=("velocity", "displacement") if lazy else ())
    nf, n = len(f["t"]), len(f["xy"])
    want = {"velocity": (nf, n, 2), "displacement": (nf, n, 2), "xy": (n, 2), "radius": (n,),
            "boundary": (n,), "box": (4,)}
    for k, shape in want.items():
        if f[k].shape != shape:
            raise UserError(f"{path}: array {k} has shape {f[k].shape}, expected {shape} "
                            f"(nf={nf} frames, N={n} grains)")
    if nf == 0 or n == 0:
        raise UserError(f"{path}: holds {nf} frames of {n} grains; nothing to draw")
    return f


def load_traces(run_dir) -> dict:
    """traces.npz of ``run_dir`` (TRACE_KEYS at least), checked: t [nt] s and velocity [n, nt, 2] m/s
    of at least one receiver."""
    path = Path(run_dir) / "traces.npz"
    tr = load_npz(path, TRACE_KEYS)
    t, vel = tr["t"], tr["velocity"]
    if t.ndim != 1 or vel.ndim != 3 or vel.shape[1:] != (t.size, 2):
        raise UserError(f"{path}: velocity must be [n_receivers, nt, 2] with t [nt] (got "
                        f"{vel.shape} and {t.shape})")
    if vel.shape[0] == 0:
        raise UserError(f"{path}: the run has no receivers")
    return tr


def load_summary(run_dir) -> dict:
    """summary.json of ``run_dir`` as written by ``taichigran.pipeline.run_scene``."""
    return _load_json(Path(run_dir) / "summary.json")


def load_fit(run_dir, name: str = "fit") -> dict:
    """fit.json (or <name>.json) of ``run_dir`` as written by ``taichigran.analysis.fit_run.fit_run``."""
    return _load_json(Path(run_dir) / f"{name}.json")


def fit_names(run_dir) -> list:
    """The fits a run folder holds: "fit" (fit.json), then each fit_<model> in name order."""
    run = Path(run_dir)
    return [p.stem for p in [run / "fit.json", *sorted(run.glob("fit_*.json"))] if p.is_file()]


def _load_json(path: Path) -> dict:
    """A JSON object from a run folder; UserError naming the file if it is missing or not one."""
    if not path.parent.is_dir():
        raise not_a_run_folder(path.parent)
    if not path.is_file():
        raise UserError(f"{path}: not found (is {path.parent} a finished run folder?)")
    try:
        obj = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise UserError(f"{path}: not valid JSON ({err})") from None
    if not isinstance(obj, dict):
        raise UserError(f"{path}: must hold a JSON object")
    return obj


def json_safe(obj):
    """obj made strict JSON: NaN and inf become None, tuples lists, numpy arrays and scalars builtins."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj
