"""The CPU's launches: all the steps between two stops in one launch, the grains in strips of
consecutive indices that the threads take step by step (docs/benchmarks.md, 'Strips of grains').

Taichi's CPU pool runs each parallel loop as a job whose end the host waits for, so fused launches
(`kernels.fused_steps`, a GPU's) wake the workers and the host once a step: on this 2-core machine
that cost more than a step of 1e5 grains. Here a launch is one task a worker; the items (step n,
strip s) are taken in order from a counter, and (n, s) starts once strips s - 1, s, s + 1 have done
step n - 1, which covers what it reads (the neighbours' u_n) and what it overwrites (the buffer of
u_{n-1} they read). A worker waits only on items taken before its own, by running workers: no
deadlock, and one worker steps in order. Every sum has one order (grains within a strip, then strips),
whatever the thread count.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import numpy as np
import taichi as ti

from taichigran.backend import CPU_TASK
from taichigran.simulation.kernels import (
    ABSORBED,
    KIN,
    OPEN,
    POT,
    TALLY,
    U2,
    WAKE,
    WORK,
    awake,
    hertz_energy,
    step_grain,
)

STRIP_GRAINS = 1024        # grains a strip (`Strips`), two strips at least: a step of it outlasts the
MOST_STRIPS = 64           # items' hand-over (docs/benchmarks.md, 'Workers on cores of their own')
ONE_THREAD_BELOW = 512     # grains: below, a model's steps take one thread (its strips' steps are too short)


class Strips:
    """The grains in `count` strips of `width` consecutive indices, for `strip_steps`, the CPU's
    launches: wide enough that a grain's neighbours lie in its own strip or the next ones (`reach`, the
    largest |j - i| of a contact), and n / STRIP_GRAINS of them, at least two and at most MOST_STRIPS.
    `workers` tasks (at most one a strip) take the items (step, strip) in turn; `rows` [count + 1]
    i32: strip t's receivers are the trace rows rows[t] ... rows[t + 1] - 1 (`receiver_grains`,
    sorted); `single`: one strip (the nonlinear Hertz law, whose energy reads both buffers of the
    neighbours before the step). The scheduling's fields: claim [1] (items taken), done [count] (each
    strip's last step done), tally [count] vec3 f64 (its source work and absorbed energy in this
    launch, J, and its contact-steps spent open), part [count + 1, count] vec4 f64 (a ring of energy
    samples: each strip's K, P and its source work and absorbed energy before the step, J) and
    arrived [count + 1] (the strips in each)."""

    def __init__(self, n: int, reach: int, receiver_grains: np.ndarray, workers: int,
                 width: "int | None" = None, single: bool = False):
        if single:
            width = n
        elif width is None:
            width = -(-n // min(MOST_STRIPS, max(2, n // STRIP_GRAINS)))
        self.width = max(int(width), int(reach), 1)
        self.count = -(-n // self.width)
        self.workers = max(min(int(workers), self.count), 1)     # one strip: one worker
        starts = np.append(np.arange(self.count) * self.width, n)
        self.rows = ti.field(ti.i32, shape=self.count + 1)
        self.rows.from_numpy(np.searchsorted(receiver_grains, starts).astype(np.int32))
        self.claim = ti.field(ti.i32, shape=1)
        self.done = ti.field(ti.i32, shape=self.count)
        self.part = ti.Vector.field(4, ti.f64, shape=(self.count + 1, self.count))
        self.arrived = ti.field(ti.i32, shape=self.count + 1)
        self.tally = ti.Vector.field(3, ti.f64, shape=self.count)


@ti.kernel
def strip_steps(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
                strips: ti.template(), n0: ti.i32, every: ti.i32, count: ti.i32):
    """Steps n0 ... n0 + count - 1 on the CPU in one launch, an energy sample at each step n that
    `every` divides: the grains in strips (`Strips`), each step of each strip an item that
    `strips.workers` tasks take in turn, (n, s) once strips s - 1, s, s + 1 have done step n - 1."""
    ti.loop_config(serialize=True)
    for t in range(strips.count + 1):
        strips.arrived[t] = 0
        if t < strips.count:
            strips.done[t] = n0 - 1
            strips.tally[t] = ti.Vector([0.0, 0.0, 0.0], ti.f64)
    strips.claim[0] = 0
    for w in range(strips.workers * CPU_TASK):     # one task a worker (`backend.CPU_TASK`)
        while w % CPU_TASK == 0:
            item = ti.atomic_add(strips.claim[0], 1)
            if item >= count * strips.count:
                break
            n, t = n0 + item // strips.count, item % strips.count
            for near in range(ti.max(t - 1, 0), ti.min(t + 2, strips.count)):
                while ti.atomic_add(strips.done[near], 0) < n - 1:      # spin: its last step done
                    pass
            strip_step(sc, model, state, record, strips, n, t, every)
            ti.atomic_add(strips.done[t], 1)
    ti.loop_config(serialize=True)
    for t in range(strips.count):              # the strips' tallies, in strip order
        record.source_work[None] += strips.tally[t][0]
        record.absorbed[None] += strips.tally[t][1]
        record.open_contact_steps[None] += strips.tally[t][2]


@ti.func
def strip_step(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
               strips: ti.template(), n: ti.i32, t: ti.i32, every: ti.i32):
    """Step n of strip t's grains, summed in registers; its receivers' traces; its share of energy
    sample n // every (if `every` divides n), summed in strip order (`strip_sample`), so the sums do
    not depend on which worker took which strip."""
    lo, hi = t * strips.width, ti.min((t + 1) * strips.width, sc.n)
    g = ti.Vector([0.0] * TALLY, ti.f64)
    if n % every == 0:
        u2 = ti.cast(0.0, ti.f64)
        if ti.static(sc.nonlinear):            # one strip (`Strips`): the energy first, from both buffers
            for i in range(lo, hi):
                e = hertz_energy(sc, model, state, record, n % 2, i)
                g[KIN] += e[0]
                g[POT] += e[1]
                u2 = ti.max(u2, e[2])
        g, u2 = step_range(sc, model, state, record, n, lo, hi, g, u2, ti.static(not sc.nonlinear))
        g[U2] = u2
        strip_sample(record, strips, t, n // every, g)
    else:
        g, _ = step_range(sc, model, state, record, n, lo, hi, g, 0.0, False)
    strips.tally[t][0] += g[WORK]
    strips.tally[t][1] += g[ABSORBED]
    strips.tally[t][2] += g[OPEN]
    for r in range(strips.rows[t], strips.rows[t + 1]):
        record.trace[r, n] = state.v[model.receiver_grain[r]]


@ti.func
def step_range(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(), n: ti.i32,
               lo: ti.i32, hi: ti.i32, g, u2, sample: ti.template()):
    """Step n of grains lo ... hi - 1 in the blocks motion has reached (`kernels.awake`), their tallies
    added to g and, with `sample`, their largest |u|^2 to u2 (in grain order)."""
    for blk in range(lo // WAKE, (hi + WAKE - 1) // WAKE):
        if awake(sc, model, blk, n):
            for i in range(ti.max(blk * WAKE, lo), ti.min(blk * WAKE + WAKE, hi)):
                gi = step_grain(sc, model, state, record, n, i, sample)
                if ti.static(sample):
                    u2 = ti.max(u2, gi[U2])
                g += gi
    return g, u2


@ti.func
def strip_sample(record: ti.template(), strips: ti.template(), t: ti.i32, s: ti.i32, g):
    """Strip t's energy g (and its tallies before the step) into sample s: its part into a ring slot
    of its own, and the last strip to arrive sums the parts in strip order from the launch's tallies.
    No strip waits; a slot is free again before any strip reaches the sample count + 1 samples on: a
    strip starts step m only once every strip d away has done step m - d, so by then every strip, the
    reducer of the slot's last sample included, has done that sample's step."""
    slot = s % (strips.count + 1)
    before = strips.tally[t]
    strips.part[slot, t] = ti.Vector([g[KIN], g[POT], before[0], before[1]])
    ti.atomic_max(record.max_displacement[None], ti.sqrt(g[U2]))
    if ti.atomic_add(strips.arrived[slot], 1) == strips.count - 1:
        acc = ti.Vector([0.0, 0.0, record.source_work[None], record.absorbed[None]], ti.f64)
        for k in range(strips.count):
            acc += strips.part[slot, k]
        for c in ti.static(range(4)):
            record.series[s, c] = acc[c]
        strips.arrived[slot] = 0
