"""The one Taichi initialiser and the choice of arch (cpu, gpu, cuda, vulkan).

Taichi is imported inside these functions, so that modules which only parse, analyse or draw never
load it. Its start-up lines are kept off stdout, which carries a verb's results.
"""
from __future__ import annotations

import contextlib
import io
import os

from taichigran.errors import UserError

ARCH_NAMES = ("cpu", "gpu", "cuda", "vulkan")
CPU_ARCHS = ("x64", "arm64")           # what `init_taichi` returns when it runs on the CPU
CPU_TASK = 512     # the CPU backend's largest block of a parallel loop: in `range(workers * CPU_TASK)`
                   # each multiple of CPU_TASK, a worker, falls in a task of its own
THREADS_ENV = "TAICHIGRAN_THREADS"     # the CPU threads of a run that asks for none (`default_threads`)
MOST_THREADS = 1024


def _taichi():
    os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "false")   # keep stdout for our summary
    import taichi as ti

    return ti


def init_taichi(arch: str = "cpu", precision: str = "f64", threads: int | None = None) -> str:
    """(Re)initialise Taichi for one run on `threads` CPU threads (None: `default_threads`); returns
    the arch Taichi actually uses."""
    ti = _taichi()
    archs = {"cpu": ti.cpu, "gpu": ti.gpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
    threads = threads or default_threads()
    fp = ti.f32 if precision == "f32" else ti.f64
    before = _threads()
    with contextlib.redirect_stdout(io.StringIO()):                 # "[Taichi] Starting on arch"
        ti.init(arch=archs[arch], default_fp=fp, log_level=ti.WARN, cpu_max_num_threads=threads)
    if running()[0] in CPU_ARCHS and threads == len(_core_ids()) > 1:   # a thread a core, ours alone
        # Taichi 1.7 starts its compile threads, then the pool (ids rise as threads start; one started
        # meanwhile by another thread of ours could be taken for the pool's: none does so)
        _pin(sorted(_threads() - before)[-threads:])
    return running()[0]


def default_threads() -> int:
    """The CPU threads of a run that asks for none: $TAICHIGRAN_THREADS (a sweep's worker processes,
    which share the cores, set it to their share), else one a core this process may use."""
    value = os.environ.get(THREADS_ENV, "").strip()
    if not value:
        return cores()
    if not (value.isascii() and value.isdecimal()) or not 1 <= int(value) <= MOST_THREADS:
        raise UserError(f"{THREADS_ENV}={value!r}: a whole number of CPU threads from 1 to {MOST_THREADS}")
    return int(value)


def cores() -> int:
    """How many cores this process may use (its affinity; the machine's where that is unknown)."""
    return len(_core_ids()) or os.cpu_count() or 1


def _core_ids() -> list[int]:
    """The cores this process (its main thread) may run on, where threads can be pinned (Linux)."""
    try:
        return sorted(os.sched_getaffinity(os.getpid()))
    except (AttributeError, OSError):
        return []


def _threads() -> set[int]:
    """This process's threads (Linux ids; empty where /proc is missing)."""
    try:
        return {int(t) for t in os.listdir("/proc/self/task")}
    except OSError:
        return set()


def _pin(threads: list[int]) -> None:
    """Each of Taichi's CPU pool threads (the last `threads` ti.init starts: tests/test_strips.py
    checks that they are the ones a launch runs on) to one core of this process's in turn. A CPU
    launch's workers spin while they wait on a neighbour strip (simulation/strips.py): woken together
    they may land on one core, and there they took 1.3-2.5 x one worker's time until the kernel moved
    one away (docs/benchmarks.md, 'Workers on cores of their own'). Only where Taichi runs a thread
    a core: with more threads, two pinned to one core could take the same launch's tasks and never
    part; processes that share the cores (a sweep's workers) would all pin to the first ones.
    Threads that ended meanwhile are skipped."""
    ids = _core_ids()
    for k, t in enumerate(threads):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(t, {ids[k % len(ids)]})


def running() -> tuple[str, int]:
    """(the arch Taichi runs on, e.g. "x64" or "cuda"; its CPU threads) as it was last initialised."""
    cfg = _taichi().lang.impl.current_cfg()
    return str(cfg.arch).split(".")[-1], int(cfg.cpu_max_num_threads)


def cpu_workers(threads: int | None = None) -> int:
    """How many workers a launch of one task a worker may have: no more than Taichi's CPU threads
    (`threads`, or all it runs with) nor the cores this process may use (a waiting worker spins)."""
    return max(1, min(threads or running()[1], cores()))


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
