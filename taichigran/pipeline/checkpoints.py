"""Checkpoints of a long run and `scene SCENE --resume` (docs/checkpoints.md): the wiring between
run_scene, the one time loop (Solver.run's `start` and `on_stop`) and the file (io.checkpoint).

Every [run] checkpoint_interval seconds of wall time (0: never), at the first stop of the time loop
after that (an energy sample or a frame), the run's state, record, energy series and frames so far
go to checkpoint.npz in its staging folder, the hidden folder the run is written into before it is
swapped in whole (io.runfolder.Staging). A run that stops after one, for any reason but a blow-up,
keeps that folder; `--resume` takes it up again: it rebuilds the model, checks that the scene (but
for checkpoint_interval), the code, the model and its time step are those of the checkpoint (else
one line naming the file and what differs), cuts the frames back to the checkpoint's and goes on
from its step, through the same stops in the same launches: the traces are those of a run that was
never stopped, to the bit.
"""
from __future__ import annotations

import hashlib
import sys
import time
from pathlib import Path

import numpy as np
import taichi as ti

from taichigran.errors import SimulationError, UserError
from taichigran.io import checkpoint
from taichigran.io.frames import FrameWriter
from taichigran.io.runfolder import Staging, json_safe
from taichigran.simulation.state import Snapshot
from taichigran.version import __version__

PACKAGE = Path(__file__).resolve().parents[1]


def code_version() -> dict:
    """What the run's numbers depend on besides the scene: the package version, a digest of its
    source files and the Taichi version."""
    digest = hashlib.sha256()
    for path in sorted(PACKAGE.rglob("*.py")):
        digest.update(str(path.relative_to(PACKAGE)).encode() + b"\0" + path.read_bytes())
    return {"taichigran": __version__, "source": digest.hexdigest()[:16],
            "taichi": ".".join(map(str, ti.__version__))}


def scene_identity(scene) -> dict:
    """The resolved scene as a checkpoint must match it: all of it but [run] checkpoint_interval."""
    d = json_safe(scene.to_dict())
    d["run"].pop("checkpoint_interval", None)
    return d


def model_digest(model) -> str:
    """A digest of the model's arrays: the packing (a random one is rebuilt on resume), contacts, masses."""
    digest = hashlib.sha256()
    for a in (model.packing.xy, model.radius, model.mass, model.neighbour, model.normal, model.damping):
        digest.update(np.ascontiguousarray(a).tobytes())
    return digest.hexdigest()[:16]


def launches(solver) -> str:
    """How the steps are launched. Fused launches of K steps and of one give the same bits, but
    strips need not (Taichi's fast math compiles their loop otherwise: round-off, 1e-15 of the peak
    in f64), so a run resumes in the mode it was started in."""
    return "strips" if not solver.fused else f"parallel, {solver.K} steps fused"


class Checkpoints:
    """The checkpoints of one run of `scene` into the run folder `out`: `staging` (new, or the one a
    resumed run left), `frame_writer` and `run_args` for the time loop, `close` once it has ended,
    `abandon` when the run stops on an exception."""

    def __init__(self, scene, out: Path, staging: Staging, resumed=None, say=None):
        self.scene, self.out, self.staging, self.say = scene, Path(out), staging, say
        self.interval = scene.run.checkpoint_interval
        self.resumed = resumed                 # (path, groups, meta) of the checkpoint gone on from
        self.stale = []                        # checkpoints of earlier runs, removed when this one ends
        self.written = {"count": 0, "seconds": [], "bytes": 0, "step": None}
        self.solver = self.sink = None

    @classmethod
    def open(cls, scene, out, *, resume: bool, say) -> Checkpoints:
        """Before the run: with `resume`, the newest checkpoint of `out`, checked against `scene` and
        the code (UserError naming the file and what differs); without, a note on any left there.
        `say(text)` prints a progress line."""
        found = checkpoint.find(out)
        if not resume:
            ckpt = cls(scene, out, Staging(out), say=say)
            ckpt.stale = found
            if found:
                print(f"taichigran: note: {found[0]}: a checkpoint of an unfinished run of {out} "
                      f"({checkpoint.age(found[0])} old); --resume continues it; this run starts afresh "
                      "and removes it when its time loop ends", file=sys.stderr)
            return ckpt
        if not found:
            raise UserError(f"--resume: no checkpoint of an unfinished run of {out} (none in a staging folder "
                            f"{Staging.prefix(out)}* beside it); run without --resume")
        path = found[0]
        groups, meta = checkpoint.read(path)
        refuse_other(path, meta, scene)
        say(f"resuming from {path} ({checkpoint.age(path)} old): step {meta['step']} of {meta['stepped']}, "
            f"{meta['frames']} frames")
        return cls(scene, out, Staging(out, path.parent), resumed=(path, groups, meta), say=say)

    # --- the time loop

    def frame_writer(self, folder, count: int, n: int) -> FrameWriter:
        """The frames.npz writer: a new one, or when resuming, the killed run's cut to its checkpoint."""
        if self.resumed is None:
            return FrameWriter(folder, count, n)
        path, groups, meta = self.resumed
        try:
            return FrameWriter.resume(folder, count, n, meta["frames"], groups["frames"]["t"])
        except ValueError as err:
            raise UserError(f"{path}: the frames of its run do not match it ({err}); run without --resume") from None

    def run_args(self, solver, sink, progress) -> dict:
        """Solver.run's `start`, `on_stop` and `progress` for this run (the model checked against the
        checkpoint's when resuming)."""
        self.solver, self.sink = solver, sink
        self.identity = {"scene": scene_identity(self.scene), "code": code_version(),
                         "model": model_digest(solver.model), "dt": solver.dt, "steps": solver.steps,
                         "stepped": solver.stepped, "launches": launches(solver)}
        start = None
        if self.resumed is not None:
            path, groups, meta = self.resumed
            for key in ("model", "dt", "stepped", "launches"):
                if meta.get(key) != self.identity[key]:
                    raise UserError(f"{path}: a checkpoint of another run set-up ({key}: {meta.get(key)!r} there, "
                                    f"{self.identity[key]!r} here); run without --resume")
            start = Snapshot(meta["step"], groups["state"], groups["record"])
        self.last = time.monotonic()
        return {"start": start, "on_stop": self.on_stop if self.interval > 0 else None,
                "progress": lambda n, total: progress(n, total, self.progress_note())}

    def progress_note(self) -> str:
        """What the progress line says of checkpoints: where the run resumed, where the last one is."""
        notes = [f"resumed at step {self.resumed[2]['step']}"] if self.resumed else []
        if self.written["step"] is not None:
            notes.append(f"checkpoint at step {self.written['step']}")
        return ", ".join(notes)

    def on_stop(self, n: int):
        """At each stop of the time loop: a checkpoint when the interval has passed since the last."""
        if 0 < n < self.solver.stepped and time.monotonic() - self.last >= self.interval:
            self.write(n)
            self.last = time.monotonic()

    def write(self, n: int) -> Path:
        """checkpoint.npz of the run after step n (a stop), the frames so far flushed to disk first."""
        t0 = time.perf_counter()
        snap = self.solver.snapshot(n)
        frames = 0
        if self.sink is not None:
            self.sink.flush()
            frames = self.sink.done
        groups = {"state": snap.state, "record": snap.record,
                  "frames": {"t": self.sink.t[:frames] if self.sink is not None else np.zeros(0)}}
        path, size = checkpoint.write(self.staging.dir, groups,
                                      {**self.identity, "step": n, "frames": frames, "written": time.time()})
        w = self.written
        w["count"], w["step"], w["bytes"] = w["count"] + 1, n, size
        w["seconds"].append(time.perf_counter() - t0)
        return path

    # --- after the time loop

    def keeps_frames(self) -> bool:
        """Whether the frames written so far are to stay on an exception (a checkpoint counts them)."""
        return (self.staging.dir / checkpoint.NAME).is_file()

    def close(self, summary: dict):
        """The time loop has ended: no checkpoint in the run folder, none of earlier runs left; what
        was written into summary["checkpoints"]."""
        (self.staging.dir / checkpoint.NAME).unlink(missing_ok=True)
        for path in self.stale:
            Staging(self.out, path.parent).discard()
        sec = self.written["seconds"]
        summary["checkpoints"] = {
            "interval": self.interval, "written": self.written["count"], "bytes": self.written["bytes"],
            "write_seconds_mean": sum(sec) / len(sec) if sec else 0.0, "write_seconds_max": max(sec) if sec else 0.0,
            "resumed_from": None if self.resumed is None else {
                "file": str(self.resumed[0]), "step": self.resumed[2]["step"], "frames": self.resumed[2]["frames"]}}

    def abandon(self, err: BaseException):
        """The run stopped on `err`: its staging folder is kept where it holds a checkpoint (unless the
        run blew up: it would again), else removed."""
        path = self.staging.dir / checkpoint.NAME
        if isinstance(err, SimulationError) or not path.is_file():
            self.staging.discard()
            return
        step = self.written["step"] if self.written["step"] is not None else self.resumed[2]["step"]
        print(f"taichigran: {path}: the checkpoint at step {step} is kept; the same command with --resume "
              "goes on from it", file=sys.stderr)


def refuse_other(path, meta: dict, scene) -> None:
    """UserError naming `path` when its checkpoint is of another scene or another code."""
    for what, there, here in (("scene", meta.get("scene"), scene_identity(scene)),
                              ("code version", meta.get("code"), code_version())):
        diff = checkpoint.first_difference(there, here)
        if diff:
            key, a, b = diff
            raise UserError(f"{path}: a checkpoint of another {what} ({key}: {a!r} there, {b!r} here); "
                            "run without --resume to start afresh")
