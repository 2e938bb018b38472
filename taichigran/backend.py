"""The one Taichi initialiser and the choice of arch (cpu, gpu, cuda, vulkan).

Taichi is imported inside these functions, so that modules which only parse, analyse or draw never
load it. Its start-up lines are kept off stdout, which carries a verb's results.
"""
from __future__ import annotations

import contextlib
import io
import os

ARCH_NAMES = ("cpu", "gpu", "cuda", "vulkan")
CPU_ARCHS = ("x64", "arm64")           # what `init_taichi` returns when it runs on the CPU
CPU_TASK = 512     # the CPU backend's largest block of a parallel loop: in `range(workers * CPU_TASK)`
                   # each multiple of CPU_TASK, a worker, falls in a task of its own


def _taichi():
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")   # keep stdout for our summary
    import taichi as ti

    return ti


def init_taichi(arch: str = "cpu", precision: str = "f64", threads: int | None = None) -> str:
    """(Re)initialise Taichi for one run; returns the arch Taichi actually uses."""
    ti = _taichi()
    archs = {"cpu": ti.cpu, "gpu": ti.gpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
    kwargs = {}
    if threads is not None:
        kwargs["cpu_max_num_threads"] = threads
    fp = ti.f32 if precision == "f32" else ti.f64
    before = _threads()
    with contextlib.redirect_stdout(io.StringIO()):                 # "[Taichi] Starting on arch"
        ti.init(arch=archs[arch], default_fp=fp, log_level=ti.WARN, **kwargs)
    if running()[1] >= len(_cores()) > 1:          # the process has its cores to itself
        _pin(sorted(_threads() - before))
    return running()[0]


def _threads() -> set[int]:
    """This process's threads (Linux ids; empty where /proc is missing)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _cores() -> list[int]:
    """The cores this process may run on, where threads can be pinned (Linux); else none."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_setaffinity") else []


def _pin(threads: list[int]) -> None:
    """Each thread that ti.init started (its CPU pool, in order, and its compile threads) to one core
    of this process's in turn. A CPU launch's workers spin while they wait on a neighbour strip
    (simulation/strips.py): woken together they may land on one core, and there they took 1.3-2.5 x
    one worker's time until the kernel moved one away (docs/benchmarks.md, 'Workers on cores of
    their own'). Only where Taichi runs as many threads as the process has cores: processes that
    share the cores (a sweep's workers, `threads` < cores) would all pin to the first ones. Threads
    that ended meanwhile are skipped."""
    cores = _cores()
    for k, t in enumerate(threads if len(cores) > 1 else []):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(t, {cores[k % len(cores)]})


def running() -> tuple[str, int]:
    """(the arch Taichi runs on, e.g. "x64" or "cuda"; its CPU threads) as it was last initialised."""
    cfg = _taichi().lang.impl.current_cfg()
    return str(cfg.arch).split(".")[-1], int(cfg.cpu_max_num_threads)


def cpu_workers(threads: int | None = None) -> int:
    """How many workers a launch of one task a worker may have: no more than Taichi's CPU threads
    (`threads`, or all it runs with) nor the cores this process may use (a waiting worker spins)."""
    return max(1, min(threads or running()[1], len(os.sched_getaffinity(0))))


def ensure_taichi(arch: str = "cpu"):
    """Initialise Taichi on `arch` unless it already runs (then its arch is kept); returns ``ti``."""
    ti = _taichi()
    from taichi.lang import impl

    if impl.get_runtime().prog is None:
        with contextlib.redirect_stdout(io.StringIO()):
            ti.init(arch=getattr(ti, arch), log_level=ti.WARN)
    return ti


def resolve_arch(arch: str) -> str:
    """The arch a run will really use: `arch`, or "cpu" where its backend is missing (Taichi
    would fall back to the CPU anyway; knowing it first lets small models take the one-thread path)."""
    if arch == "cpu":
        return arch
    ti = _taichi()
    from taichi.lang.misc import is_arch_supported

    wanted = {"cuda": [ti.cuda], "vulkan": [ti.vulkan], "gpu": [ti.cuda, ti.vulkan, ti.metal, ti.opengl]}[arch]
    return arch if any(is_arch_supported(a) for a in wanted) else "cpu"
