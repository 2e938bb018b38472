"""Local worker processes for a sweep that stop when asked and never outlive their parent.

Ctrl-C in a terminal sends SIGINT to the whole process group. The workers ignore it: they are started
with SIGINT blocked (the parent holds it back while it starts them, as multiprocessing's resource
tracker does; the mask survives exec), and each ignores it before unblocking it, so a Ctrl-C during
their start-up is dropped there and delivered in the parent. The parent, on KeyboardInterrupt, cancels
the tasks not started and terminates the workers: a point cut short writes no record, so a rerun runs
it again. A worker whose parent dies (kill -9, out of memory)
exits too: on Linux the kernel sends it SIGTERM (prctl PR_SET_PDEATHSIG), and everywhere a thread
polls the parent's pid. Workers are spawned, not forked: Taichi's state is per process.

A worker ends on SIGTERM from a Python handler, which runs between two steps of the interpreter, never
inside a call into Taichi: Taichi writes its kernel cache under a lock file (ti.init saves what the
previous point compiled), and a worker killed in that write left the lock behind, so every later
Taichi process on the machine warned and compiled all its kernels again. As a worker exits, SIGTERM
is ignored (Python resets the handler, and Taichi then saves its cache as its objects go). A worker
inside a long launch cannot run the handler until the launch ends; `stop`, or the parent-watch thread
of an orphan, ends it STOP_WAIT seconds later (it is then computing, not writing the cache).
"""
from __future__ import annotations

import atexit
import contextlib
import ctypes
import multiprocessing
import os
import signal
import sys
import threading
import time
from concurrent.futures import ProcessPoolExecutor, as_completed

from taichigran.backend import THREADS_ENV

PR_SET_PDEATHSIG = 1          # linux/prctl.h
PARENT_POLL = 0.5             # s between a worker's looks at its parent
STOP_WAIT = 3.0               # s a stopped worker has to end on SIGTERM before SIGKILL


class WorkerPool:
    """``with WorkerPool(n) as pool: for result in pool.map_unordered(fn, items): ...``"""

    def __init__(self, n_proc: int, threads: int | None = None):
        """`n_proc` worker processes, each running `threads` CPU threads where a run asks for none
        ($TAICHIGRAN_THREADS: a packing's relaxation too, `backend.default_threads`)."""
        with _sigint_held():            # the executor starts multiprocessing's resource tracker here
            self.executor = ProcessPoolExecutor(max_workers=n_proc, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_worker_start, initargs=(os.getpid(), threads))

    def map_unordered(self, fn, items):
        """fn(item) for every item on the workers; the results as they come."""
        with _sigint_held():            # workers are spawned while tasks are submitted
            futures = [self.executor.submit(fn, item) for item in items]
        for f in as_completed(futures):
            yield f.result()

    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        if kind is None:
            self.executor.shutdown(wait=True)
        else:
            self.stop()

    def stop(self) -> None:
        """Cancel the tasks not started and end the workers now (Python < 3.14 has no public way): SIGTERM,
        then SIGKILL to a worker still alive STOP_WAIT seconds later (one inside a long Taichi launch,
        where its handler cannot run)."""
        workers = list((getattr(self.executor, "_processes", None) or {}).values())
        for w in workers:
            w.terminate()
        self.executor.shutdown(wait=False, cancel_futures=True)
        end = time.monotonic() + STOP_WAIT
        for w in workers:
            w.join(timeout=max(end - time.monotonic(), 0.0))
            if w.is_alive():
                w.kill()
                w.join(timeout=STOP_WAIT)


@contextlib.contextmanager
def _sigint_held():
    """SIGINT blocked in this thread while worker processes start (they inherit the mask); one that
    arrives meanwhile is delivered when the block ends, not lost."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)


def _worker_start(parent: int, threads: int | None = None) -> None:
    """In each worker, first: Ctrl-C is the parent's to handle (one held back since the start is dropped
    here); exit when the parent is gone; `threads` CPU threads where a run asks for none."""
    if threads:
        os.environ[THREADS_ENV] = str(threads)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _exit_now)
    atexit.register(signal.signal, signal.SIGTERM, signal.SIG_IGN)   # Python resets it as it exits, then
    # Taichi saves its cache as its objects go: SIGTERM ignored there (`stop` kills after STOP_WAIT)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True, name="parent-watch").start()


def _exit_now(signum, frame) -> None:
    """SIGTERM: exit at once, no clean-up (a point cut short writes no record), between the interpreter's
    steps of the main thread, so never in the middle of Taichi's cache write."""
    os._exit(1)


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:
        time.sleep(PARENT_POLL)
    os.kill(os.getpid(), signal.SIGTERM)   # ends the worker in its main thread (`_exit_now`) ...
    time.sleep(STOP_WAIT)                  # ... or, inside a long launch (no cache write then), here
    os._exit(1)
