"""A sweep stops when asked (issue 11, item 2): Ctrl-C (SIGINT to the process group) ends its worker
processes within seconds and keeps the finished points, and a rerun resumes; the workers never outlive
their parent (kill -9). Real `python -m taichigran sweep` processes on tiny points."""
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from taichigran.backend import THREADS_ENV, cores
from taichigran.pipeline import sweep as sweep_mod
from taichigran.pipeline.pool import STOP_WAIT, WorkerPool

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="reads process states from /proc")

SCENE = """
name = "tiny"
[packing]
width = 7.0e-3
height = 7.0e-3
[boundary]
kind = "absorbing"
[source]
position = [3.5e-3, 3.5e-3]
[[receivers]]
position = [5.0e-3, 3.5e-3]
[output]
frame_interval = 0.0
"""
POINTS = 6


def start_sweep(tmp_path):
    """`sweep --workers 2` of POINTS tiny points (no fit), in a process group of its own."""
    (tmp_path / "tiny.toml").write_text(SCENE)
    durations = ", ".join(f"{12 + k}e-6" for k in range(POINTS))
    path = tmp_path / "s.toml"
    path.write_text(f'scene = "tiny.toml"\nout = "{tmp_path / "out"}"\nfit = false\n'
                    f'[grid]\n"run.duration" = [{durations}]\n')
    env = dict(os.environ, TAICHIGRAN_CACHE=str(tmp_path / "cache"),
               TI_OFFLINE_CACHE_FILE_PATH=str(tmp_path / "ticache"))   # Taichi's kernel cache, cold
    proc = subprocess.Popen([sys.executable, "-m", "taichigran", "sweep", str(path), "--workers", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True)
    return proc, path, tmp_path / "out"


def processes(**match) -> list[int]:
    """Live (not zombie) processes whose ppid or pgrp is as given."""
    found = []
    for d in Path("/proc").iterdir():
        try:
            state, ppid, pgrp = (d / "stat").read_text().rsplit(")", 1)[1].split()[:3]
        except (OSError, ValueError):
            continue
        fields = {"ppid": int(ppid), "pgrp": int(pgrp)}
        if state != "Z" and all(fields[k] == v for k, v in match.items()):
            found.append(int(d.name))
    return found


def wait_for(condition, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


def summaries(out: Path) -> dict:
    """The finished points (their record, point.json, written last) and their summary.json's mtime (a
    point cut short between the two counts as not finished, and a rerun runs it again)."""
    return {p.parent.name: p.stat().st_mtime_ns for p in (out / "points").glob("*/summary.json")
            if (p.parent / "point.json").is_file()}


def cache_unlocked(tmp_path: Path) -> bool:
    """No lock file left in the sweep's Taichi kernel cache (a worker killed while Taichi wrote it left
    one, and every later process warned and recompiled)."""
    return not list((tmp_path / "ticache").rglob("*.lock"))


def end_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def test_ctrl_c_stops_the_workers_and_a_rerun_resumes(tmp_path, monkeypatch):
    proc, path, out = start_sweep(tmp_path)
    try:
        assert wait_for(lambda: summaries(out), 180), "no point finished"
        os.killpg(proc.pid, signal.SIGINT)                       # Ctrl-C in the terminal
        try:
            _, err = proc.communicate(timeout=15)
        except subprocess.TimeoutExpired:
            pytest.fail("the sweep still runs 15 s after Ctrl-C")
        assert proc.returncode == 130 and "Traceback" not in err, err
        assert wait_for(lambda: not processes(pgrp=proc.pid), 5), "worker processes outlived Ctrl-C"
        assert cache_unlocked(tmp_path)
    finally:
        end_group(proc.pid)
    done = summaries(out)
    assert 1 <= len(done) < POINTS, "the workers ran every remaining point after Ctrl-C"
    monkeypatch.setenv("TAICHIGRAN_CACHE", str(tmp_path / "cache"))
    again = sweep_mod.run_sweep(path, workers=0, progress=False)           # the rerun resumes
    assert again["skipped"] + again["ran"] == POINTS and again["ran"] >= POINTS - len(done)
    assert again["skipped"] >= 1 and not again["failed"]
    kept = [r["point"] for r in json.loads((out / "table.json").read_text())["rows"] if r["action"] == "kept"]
    assert {k: summaries(out)[k] for k in kept} == {k: done[k] for k in kept}   # not run again


def test_the_workers_exit_when_the_parent_is_killed(tmp_path):
    proc, _, out = start_sweep(tmp_path)
    try:
        assert wait_for(lambda: summaries(out), 180), "no point finished"
        workers = processes(ppid=proc.pid)
        assert len(workers) >= 2
        os.kill(proc.pid, signal.SIGKILL)                        # the parent alone dies (OOM, kill -9)
        proc.wait()
        alive = lambda: [p for p in workers if p in processes(pgrp=proc.pid)]
        assert wait_for(lambda: not alive(), 10), f"workers {alive()} outlived their parent"
        assert cache_unlocked(tmp_path)
    finally:
        end_group(proc.pid)


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (s), from /proc."""
    fields = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def test_a_worker_deaf_to_sigterm_inside_a_long_call_is_killed_soon():
    """A worker inside one long call into C (as inside a Taichi launch) cannot run its SIGTERM handler
    until the call returns; `stop` ends it anyway, STOP_WAIT seconds later."""
    pool = WorkerPool(1)
    pool.executor.submit(hashlib.pbkdf2_hmac, "sha256", b"grains", b"salt", 10 ** 9)   # minutes
    workers = list(pool.executor._processes.values())
    try:
        assert wait_for(lambda: cpu_seconds(workers[0].pid) > 1.0, 60), "the worker never started its call"
        t0 = time.monotonic()
        pool.stop()                        # (the executor's own thread may reap the worker first: a moment)
        assert wait_for(lambda: not workers[0].is_alive(), 2) and time.monotonic() - t0 < STOP_WAIT + 5
        assert workers[0].exitcode == -signal.SIGKILL                    # the handler never ran
    finally:
        for w in workers:
            w.kill()


def test_an_idle_worker_ends_through_its_handler():
    """A worker waiting for its next task (its start-up done: it ran one) ends on SIGTERM through its
    handler (exit code 1; the signal's default action would give -SIGTERM), at once."""
    pool = WorkerPool(1)
    assert list(pool.map_unordered(abs, [-1])) == [1]
    workers = list(pool.executor._processes.values())
    t0 = time.monotonic()
    pool.stop()
    assert wait_for(lambda: not workers[0].is_alive(), 1) and time.monotonic() - t0 < STOP_WAIT
    assert [w.exitcode for w in workers] == [1]


def test_a_sweeps_workers_run_their_share_of_the_cores():
    """A sweep's worker processes share the cores: each runs `threads` of them where a run (a packing's
    relaxation too) asks for none (TAICHIGRAN_THREADS, `backend.default_threads`), and the sweep counts
    the cores this process may use."""
    with WorkerPool(2, threads=3) as pool:
        assert list(pool.map_unordered(os.getenv, [THREADS_ENV] * 2)) == ["3", "3"]
    with WorkerPool(1) as pool:
        assert list(pool.map_unordered(os.getenv, [THREADS_ENV])) == [os.environ.get(THREADS_ENV)]
    assert sweep_mod._pool(n_points=4 * cores(), workers=None, scheduler=None) == (cores(), 1)
    assert sweep_mod._pool(n_points=1, workers=None, scheduler=None) == (1, cores())


def test_a_sweep_counts_the_cores_it_may_use(monkeypatch):
    """A process held to one core (taskset, a container's CPU set) runs one worker of one thread,
    however many cores the machine has."""
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0})
    assert cores() == 1 and sweep_mod._pool(n_points=8, workers=None, scheduler=None) == (1, 1)
