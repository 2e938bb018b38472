"""The time step as Taichi kernels: every field a kernel touches is an argument (the Model's arrays as
`fields.ModelFields`, the `State`, the `Record`), and what is known before the run is compiled in (`Scheme`).

One fused pass per step does, for every grain i at once (docs/model.md, 'Time integration',
'Semi-implicit damping', 'Energy, exactly'):
    F_i   = sum_s Kn s_is n_is [+ Ks slip_is t_is] - k_w u_i [+ F_src(t_n) at the source grain]
            s_is = n_is . (u_j - u_i) (bonded), or min(s_is, overlap_is) (contact law: a contact
            stretched past its rest overlap carries no force); slip = t.(u_j - u_i) - R_i th_i - R_j th_j;
            walls: -k_w u_i (bonded), or contacts too: Kn min(-n_e.u_i, overlap_e) n_e per touched edge e
    v_{n+1/2} = ((1 - a_i) v_{n-1/2} + dt/m_i F_i) / (1 + a_i),   a_i = c_i dt / 2 m_i
    u_{n+1}   = u_n + dt v_{n+1/2}        (and w, theta likewise with the torque, when Ks > 0)
    source_work += dt v_mid . F_src,  absorbed += dt c_i v_mid^2,  trace[r, n] = v_{n+1/2}
with v_mid = (v_{n-1/2} + v_{n+1/2}) / 2 and F_src(t_n) = amplitude r_n direction, r_n read from a
per-step table (the Ricker, or its pre-warped form: docs/time_dispersion.md). Forces are gathered per
grain (each contact listed from both sides), so the pass needs no atomics but for the tallies. Fusing
force, update, dashpots and source into one pass was chosen after measuring: it moves the fewest
bytes per grain-step (docs/benchmarks.md, 'Memory bandwidth'). The receivers' traces are written after
the grains' step (`record_traces`, or per strip): the pass then reads no per-grain receiver field.

Energy samples ride on the step: the step after sample n computes F(u_n) anyway, so it returns each
grain's K_{n-1/2} and P_{n-1/2} when asked (`grain_energy`), and the sample costs a few flops per
grain instead of a second force pass.

Passes: `fused_steps` (a GPU's: `count` steps per launch, each a parallel loop over the grains; the
CPU's launches step the same grains in strips, `taichigran.simulation.strips`), `energy` (the staggered K and P after
the last step), `forces` (the contact forces alone, for tests), `ricker_table` (the source table of
the Ricker, once before the run). A run from rest may step only the grains motion can have reached
(`awake`, `fields.wake_table`): those it skips are exactly at rest, so the run is the same bits.
`taichigran.simulation.reference` is the same scheme in NumPy; the tests hold them equal to round-off.
The argument objects are plain classes: `ti.data_oriented` would hook every attribute look-up, which
Taichi makes several of per argument at each launch (tens of microseconds a launch).
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import math
from dataclasses import dataclass

import numpy as np
import taichi as ti

from taichigran.simulation.hertz_law import hertz_law, hertz_slot

LATTICE_NORMALS = tuple((math.cos(s * math.pi / 3), math.sin(s * math.pi / 3)) for s in range(6))
WALL_NORMALS = ((-1.0, 0.0), (0.0, -1.0), (1.0, 0.0), (0.0, 1.0))   # grain to edge: left ... top
KIN, POT, U2, WORK, ABSORBED, OPEN = range(6)     # a grain's tallies of a step (`step_grain`)
TALLY = 6
WAKE = 32                                          # grains a block of the wake table (`awake`)


@dataclass(frozen=True, eq=False)
class Scheme:
    """What the kernels compile in: sizes, which physics a model has (each a branch compiled away
    when absent), the constants of the step and of the Ricker source (SI units)."""
    real: object                   # ti.f32 or ti.f64
    n: int                         # grains
    slots: int                     # contact slots per grain
    rotation: bool                 # tangential springs, theta and omega
    damped: bool                   # boundary dashpots or a damping layer
    walls: bool                    # rigid-wall springs
    contact_law: bool              # compression-only contacts (min(s, overlap))
    lattice: bool                  # slot s = direction s x 60 degrees: normals compiled in
    patterned: bool                # neighbours as i + offsets[pattern[i], s] (`fields.offset_patterns`)
    uniform_mass: bool             # dt / m compiled in
    multi_source: bool             # realisations side by side, one source grain each
    k_n: float                     # N/m
    k_s: float                     # N/m
    dt: float                      # s
    h_m0: float                    # dt / m of grain 0 (s/kg)
    m0: float                      # kg, mass of grain 0
    source_id: int
    frequency: float               # Hz
    delay: float                   # s
    amp_x: float                   # N, source amplitude times direction
    amp_y: float
    k_g: float = 0.0               # N/m, prestress stiffness -f0 / L (hertz; 0: the term compiled away)
    per_contact: bool = False      # springs k_n, k_t, k_g read per slot (compressed hertz packings)
    receivers: int = 0             # distinct receiver grains (trace rows)
    nonlinear: bool = False        # the Hertz law itself (per-contact packings): `hertz_slot`
    gpu: bool = False              # a GPU: the traces by a parallel loop (`record_traces`), the last
                                   # energy sample a parallel sum (`energy`)
    wake: bool = False             # blocks of grains stepped from their wake step on (`awake`)

    @property
    def paired(self) -> bool:
        """Linear springs on the lattice: opposite slots' normal forces computed as pairs."""
        return self.lattice and not self.contact_law and not self.per_contact

    @property
    def per_slot(self) -> bool:
        """Whether the pass visits each slot: for forces the pairs do not give (the contact law, shear
        springs, prestress, or normals read from memory)."""
        return not self.paired or self.rotation or self.k_g != 0.0

    @classmethod
    def of(cls, model, source, *, dt: float, precision: str, patterns=None, gpu: bool = False,
           wake: bool = False) -> "Scheme":
        """The constants of `model`'s step; `patterns`: its `fields.offset_patterns` (None: the table);
        `gpu`: the arch is a GPU; `wake`: a wake table (`fields.wake_table`) says where to step."""
        amp = np.asarray(source.direction) * source.amplitude
        return cls(real=ti.f32 if precision == "f32" else ti.f64, n=model.n,
                   slots=model.neighbour.shape[1],
                   rotation=model.rotation, damped=model.damped, walls=model.walls,
                   contact_law=model.contact_law == "contact",
                   lattice=model.lattice and model.neighbour.shape[1] == 6, patterned=patterns is not None,
                   uniform_mass=bool(np.all(model.mass == model.mass[0])),
                   multi_source=len(model.source_ids) > 1, k_n=model.k_n, k_s=model.k_s, dt=dt,
                   h_m0=float(dt / model.mass[0]), m0=float(model.mass[0]), source_id=int(model.source_id),
                   frequency=float(source.frequency), delay=float(source.delay),
                   amp_x=float(amp[0]), amp_y=float(amp[1]), k_g=float(model.k_g),
                   per_contact=model.per_contact, receivers=len(np.unique(model.receiver_ids)),
                   nonlinear=model.nonlinear, gpu=gpu, wake=wake)


# ---------------------------------------------------------------------------------------------
# Per grain


@ti.func
def contact_force(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
                  b: ti.i32, i: ti.i32, count_open: ti.template()):
    """Contact and wall force on grain i (N) and torque (N m), from state buffer b; and with the
    nonlinear Hertz law grain i's share of the contacts' potential energy (J; 0 otherwise)."""
    ui = state.u[b, i]
    f = ti.Vector([0.0, 0.0], dt=sc.real)
    tau = ti.cast(0.0, sc.real)
    pot = ti.cast(0.0, sc.real)
    opened = 0.0                               # contacts found open (counted with `count_open`)
    if ti.static(sc.paired):
        f = sc.k_n * paired_normal_force(sc, model, state, b, i, ui)
    for s in ti.static(range(sc.slots if sc.per_slot else 0)):
        j = neighbour(sc, model, i, s)
        if j != i:                             # an empty slot (j = i: du = 0) adds nothing
            n0 = ti.Vector([0.0, 0.0], dt=sc.real)
            if ti.static(sc.lattice):
                n0 = ti.Vector(LATTICE_NORMALS[s], dt=sc.real)
            else:
                n0 = model.normal[i, s]
            du = state.u[b, j] - ui
            closed = True
            if ti.static(sc.nonlinear):            # the Hertz law itself, prestress included (`hertz_slot`)
                fh, closed, ph = hertz_slot(model, i, j, s, n0, du)
                f += fh
                pot += 0.5 * ph                    # each contact sits in both grains' tables
                if ti.static(count_open):
                    if not closed and j > i:
                        opened += 1.0
            elif ti.static(not sc.paired):
                stretch = n0.dot(du)
                if ti.static(sc.contact_law):
                    if stretch > model.overlap[i, s]:
                        stretch = model.overlap[i, s]
                        if ti.static(count_open):
                            if j > i:              # each contact once (it sits in both grains' tables)
                                opened += 1.0
                if ti.static(sc.per_contact):
                    f += model.springs[i, s][0] * stretch * n0
                else:
                    f += sc.k_n * stretch * n0
            if ti.static(sc.rotation):
                t0 = ti.Vector([-n0[1], n0[0]])
                slip = t0.dot(du) - model.radius[i] * state.theta[b, i] - model.radius[j] * state.theta[b, j]
                if closed:                     # (nonlinear Hertz: an open contact has none either)
                    if ti.static(sc.nonlinear):
                        slip -= state.slip_ref[i, s]       # the slip since the contact last closed
                    if ti.static(sc.per_contact):
                        k_t = model.springs[i, s][1]
                        f += k_t * slip * t0
                        tau += model.radius[i] * k_t * slip
                        pot += 0.25 * k_t * slip * slip
                    else:
                        f += sc.k_s * slip * t0
                        tau += model.radius[i] * sc.k_s * slip
                else:
                    if ti.static(sc.nonlinear and count_open):    # stepping: it closes again unstrained
                        state.slip_ref[i, s] = slip
            if ti.static((sc.k_g != 0.0 or sc.per_contact) and not sc.nonlinear):   # prestress
                tg = ti.Vector([-n0[1], n0[0]])
                if ti.static(sc.per_contact):
                    f += model.springs[i, s][2] * tg.dot(du) * tg
                else:
                    f += sc.k_g * tg.dot(du) * tg
    if ti.static(sc.walls and not sc.contact_law and not sc.nonlinear):
        f -= model.wall_k[i] * ui
    if ti.static(sc.walls and sc.nonlinear):       # each wall contact under the Hertz law too
        for e in ti.static(range(4)):
            nw = ti.Vector(WALL_NORMALS[e], dt=sc.real)
            k, d0 = model.wall_edge_k[i][e], model.wall_overlap[i][e]
            dd = nw.dot(ui)                        # moving towards the wall deepens its overlap
            force, energy, _ = hertz_law(k, d0, dd)
            f -= force * nw
            pot += energy
            if ti.static(count_open):
                if k > 0 and d0 + dd <= 0:
                    opened += 1.0
    if ti.static(sc.walls and sc.contact_law):     # walls are contacts: they push, never pull
        for e in ti.static(range(4)):
            nw = ti.Vector(WALL_NORMALS[e], dt=sc.real)
            k, gap = model.wall_edge_k[i][e], -nw.dot(ui)            # gap: stretch away from the wall
            if k > 0 and gap > model.wall_overlap[i][e]:
                gap = model.wall_overlap[i][e]
                if ti.static(count_open):
                    opened += 1.0
            f += k * gap * nw
    return f, tau, pot, opened


@ti.func
def neighbour(sc: ti.template(), model: ti.template(), i: ti.i32, s: ti.template()):
    """The grain in slot s of grain i (i itself where the slot is empty)."""
    j = i
    if ti.static(sc.patterned):
        j = i + model.offsets[ti.cast(model.pattern[i], ti.i32), s]
    else:
        j = model.neighbour[i, s]
    return j


@ti.func
def paired_normal_force(sc: ti.template(), model: ti.template(), state: ti.template(), b: ti.i32, i: ti.i32, ui):
    """sum_s n_s (n_s . (u_j - u_i)) over the six lattice slots, as three pairs: opposite slots s and
    s + 3 have n_{s+3} = -n_s, so theirs is n_s (n_s . (u_j + u_j' - 2 u_i)), half the flops (an empty
    slot points to i itself and adds nothing either way). Linear springs only (m; times Kn: N)."""
    g = ti.Vector([0.0, 0.0], dt=sc.real)
    ui2 = 2.0 * ui
    for s in ti.static(range(3)):
        n0 = ti.Vector(LATTICE_NORMALS[s], dt=sc.real)
        uj = state.u[b, neighbour(sc, model, i, s)] + state.u[b, neighbour(sc, model, i, s + 3)]
        g += n0.dot(uj - ui2) * n0
    return g


@ti.func
def is_source(sc: ti.template(), model: ti.template(), i: ti.i32):
    hit = i == sc.source_id
    if ti.static(sc.multi_source):
        hit = model.source_flag[i] > 0
    return hit


@ti.func
def source_force(sc: ti.template(), model: ti.template(), n: ti.i32):
    """F_src(t_n) (N): the source table's r_n times amplitude and direction."""
    r = model.wavelet[n]
    return ti.Vector([sc.amp_x * r, sc.amp_y * r], dt=sc.real)


@ti.func
def step_grain(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
               n: ti.i32, i: ti.i32, sample: ti.template()):
    """Step n of grain i: force, leapfrog with the mid-step dashpot. Returns its tallies g (f64):
    g[KIN], g[POT], g[U2] its share of the energy before the step with `sample` (`grain_energy`, from
    the force it computes anyway; zeros without), g[WORK] dt v_mid . F_src, g[ABSORBED] dt c v_mid^2,
    g[OPEN] its contacts found open (the contact law, nonlinear Hertz: each contact once)."""
    b = n % 2
    f, tau, _, opened = contact_force(sc, model, state, record, b, i, True)
    g = ti.Vector([0.0] * TALLY, ti.f64)
    g[OPEN] = opened
    if ti.static(sample):
        e = grain_energy(sc, model, state, b, i, f, tau)
        g[KIN], g[POT], g[U2] = e[0], e[1], e[2]
    v_old = state.v[i]
    v_new, fs = new_velocity(sc, model, state, n, i, f)
    v_mid = 0.5 * (v_old + v_new)
    if ti.static(sc.damped):
        g[ABSORBED] = ti.cast(sc.dt * (model.damping[i] * v_mid * v_mid).sum(), ti.f64)
    if is_source(sc, model, i):
        g[WORK] = ti.cast(sc.dt * v_mid.dot(fs), ti.f64)
    state.v[i] = v_new
    state.u[1 - b, i] = state.u[b, i] + sc.dt * v_new
    if ti.static(sc.rotation):
        w_new = state.omega[i] + model.h_i[i] * tau
        state.omega[i] = w_new
        state.theta[1 - b, i] = state.theta[b, i] + sc.dt * w_new
    return g


@ti.func
def awake(sc: ti.template(), model: ti.template(), block: ti.i32, n: ti.i32):
    """Whether step n steps the WAKE grains of `block`: its wake-table entry is at or before n (before,
    they are exactly at rest: `fields.wake_table`); always without a table."""
    on = True
    if ti.static(sc.wake):
        on = model.wake[block] <= n
    return on


@ti.func
def add_tallies(record: ti.template(), g, sample: ti.template()):
    """A grain's tallies g (`step_grain`) into the record's running sums, from a parallel loop (Taichi
    keeps a sum of a 0-D field per thread); with `sample`, its energy into the sample's sums and
    |u| into the largest seen."""
    record.source_work[None] += g[WORK]
    record.absorbed[None] += g[ABSORBED]
    record.open_contact_steps[None] += g[OPEN]
    if ti.static(sample):
        add_energy(record, g)


@ti.func
def add_energy(record: ti.template(), e):
    record.kinetic[None] += e[KIN]
    record.potential[None] += e[POT]
    ti.atomic_max(record.max_displacement[None], ti.sqrt(e[U2]))


@ti.func
def new_velocity(sc: ti.template(), model: ti.template(), state: ti.template(), n: ti.i32, i: ti.i32, f):
    """(v_{n+1/2}, the source force F_src(t_n)) of grain i from its contact force f at step n: the
    leapfrog with the mid-step dashpot."""
    fs = ti.Vector([0.0, 0.0], dt=sc.real)
    if is_source(sc, model, i):
        fs = source_force(sc, model, n)
    v_old = state.v[i]
    hm = ti.cast(sc.h_m0, sc.real)
    if ti.static(not sc.uniform_mass):
        hm = model.h_m[i]
    v_new = v_old + hm * (f + fs)
    if ti.static(sc.damped):
        ai = model.a[i]
        v_new = ((1.0 - ai) * v_old + hm * (f + fs)) / (1.0 + ai)
    return v_new, fs


@ti.func
def record_traces(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(), n: ti.i32,
                  rows: ti.i32):
    """trace[r, n] = v_{n+1/2} of receiver grains r < rows, after step n: out of the grains' pass, which
    so reads no receiver field (the solver forms the mid-step mean, `Solver._result`). Fused launches
    on the CPU (tests) call it inside a branch, so it runs on one thread, not as a parallel task of
    its own (a task costs more than a few hundred receivers); on a GPU at the top of the kernel, a
    parallel loop (one GPU thread would walk thousands of receivers a step)."""
    for r in range(rows):
        record.trace[r, n] = state.v[model.receiver_grain[r]]


@ti.func
def grain_energy(sc: ti.template(), model: ti.template(), state: ti.template(), b: ti.i32, i: ti.i32, f, tau):
    """Grain i's K_{n-1/2} = 1/2 m v_{n-1/2}^2, P_{n-1/2} = -1/2 u_{n-1} . F(u_n) (J), u_{n-1} =
    u_n - dt v_{n-1/2}, and |u_n|^2 (m^2), as (K, P, |u|^2) in f64 for the caller to sum."""
    vi, ui = state.v[i], state.u[b, i]
    m = ti.cast(sc.m0, sc.real)
    if ti.static(not sc.uniform_mass):
        m = model.mass[i]
    kin = ti.cast(0.5 * m * vi.dot(vi), ti.f64)
    pot = ti.cast(-0.5 * (ui - sc.dt * vi).dot(f), ti.f64)
    if ti.static(sc.rotation):
        kin += ti.cast(0.5 * model.inertia[i] * state.omega[i] * state.omega[i], ti.f64)
        pot += ti.cast(-0.5 * (state.theta[b, i] - sc.dt * state.omega[i]) * tau, ti.f64)
    return ti.Vector([kin, pot, ti.cast(ui.dot(ui), ti.f64)], ti.f64)


@ti.func
def hertz_energy(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
                 b: ti.i32, i: ti.i32):
    """With the nonlinear Hertz law, grain i's K_{n-1/2} and P_{n-1/2} = (U(u_{n-1}) + U(u_n)) / 2 (J),
    its share of the contacts' own potential at the two states the buffers hold (a pass of its own
    before the step, which overwrites them): the leapfrog's energy to O(dt^2), as the law has no exact
    discrete one; and |u_n|^2 (m^2); as (K, P, |u|^2) in f64 for the caller to sum."""
    vi, ui = state.v[i], state.u[b, i]
    _, _, pot_now, _ = contact_force(sc, model, state, record, b, i, False)
    _, _, pot_before, _ = contact_force(sc, model, state, record, 1 - b, i, False)
    kin = 0.5 * model.mass[i] * vi.dot(vi)
    if ti.static(sc.rotation):
        kin += 0.5 * model.inertia[i] * state.omega[i] * state.omega[i]
    return ti.Vector([ti.cast(kin, ti.f64), ti.cast(0.5 * (pot_now + pot_before), ti.f64),
                      ti.cast(ui.dot(ui), ti.f64)], ti.f64)


@ti.func
def begin_sample(record: ti.template(), s: ti.i32):
    """Energy sample s opens: the sums zeroed, the tallies so far (source work, absorbed) noted."""
    record.kinetic[None] = 0.0
    record.potential[None] = 0.0
    record.series[s, 2] = record.source_work[None]
    record.series[s, 3] = record.absorbed[None]


@ti.func
def end_sample(record: ti.template(), s: ti.i32):
    record.series[s, 0] = record.kinetic[None]
    record.series[s, 1] = record.potential[None]


# ---------------------------------------------------------------------------------------------
# Passes


@ti.kernel
def fused_steps(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
                n0: ti.i32, count: ti.template(), period: ti.template(), s: ti.i32, grains: ti.i32):
    """Steps n0 ... n0 + count - 1, one parallel loop over the grains each (a GPU's launches). With
    `period` > 0, steps n0 + k for k a multiple of `period` also take energy samples s, s + 1, ...
    (of the state before them). `grains`: sc.n (0: compile only)."""
    for k in ti.static(range(count)):
        if ti.static(k in range(0, count * (period > 0), max(period, 1))):     # a sample step
            begin_sample(record, s + k // period)
            if ti.static(sc.nonlinear):        # the energy first, from both buffers (`hertz_energy`)
                for i in range(grains):
                    add_energy(record, hertz_energy(sc, model, state, record, (n0 + k) % 2, i))
            for i in range(grains):
                if awake(sc, model, i // WAKE, n0 + k):
                    add_tallies(record, step_grain(sc, model, state, record, n0 + k, i, ti.static(not sc.nonlinear)),
                                ti.static(not sc.nonlinear))
            end_sample(record, s + k // period)
        else:
            for i in range(grains):
                if awake(sc, model, i // WAKE, n0 + k):
                    add_tallies(record, step_grain(sc, model, state, record, n0 + k, i, False), False)
        if ti.static(sc.gpu):
            record_traces(sc, model, state, record, n0 + k, sc.receivers * ti.min(grains, 1))
        else:
            if grains > 0:
                record_traces(sc, model, state, record, n0 + k, sc.receivers)


@ti.kernel
def ricker_table(sc: ti.template(), model: ti.template()):
    """wavelet[n] = r(t_n - delay), the Ricker of the source frequency, delayed (run's precision)."""
    for n in model.wavelet:
        x = math.pi * sc.frequency * (n * sc.dt - sc.delay)
        model.wavelet[n] = (1.0 - 2.0 * x * x) * ti.exp(-x * x)


@ti.kernel
def energy(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
           n_done: ti.i32, s: ti.i32, grains: ti.i32):
    """Energy sample s, K_{n-1/2} and P_{n-1/2} after n_done steps (J), without stepping: the last
    sample of a run (the others come from the step that follows them, `grain_energy`). `grains`:
    sc.n (0: compile only). On the CPU one thread, in grain order: the same sums whatever the threads."""
    begin_sample(record, s)
    b = n_done % 2
    ti.loop_config(serialize=not sc.gpu)
    for i in range(grains):
        if ti.static(sc.nonlinear):
            add_energy(record, hertz_energy(sc, model, state, record, b, i))
        else:
            f, tau, _, _ = contact_force(sc, model, state, record, b, i, False)
            add_energy(record, grain_energy(sc, model, state, b, i, f, tau))
    end_sample(record, s)


@ti.kernel
def forces(sc: ti.template(), model: ti.template(), state: ti.template(), record: ti.template(),
           b: ti.i32, force: ti.template(), torque: ti.template()):
    """force [N] vec2 (N) and torque [N] (N m) of state buffer b, sources and dashpots left out."""
    for i in range(sc.n):
        f, tau, _, _ = contact_force(sc, model, state, record, b, i, False)
        force[i] = f
        torque[i] = tau
