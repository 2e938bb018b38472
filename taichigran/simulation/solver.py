"""The time loop: Taichi fields for the state, one fused pass per time step, the energy budget.

State (per grain i): displacement u_i = x_i - x0_i from the rest position (m), so that f32 keeps waves
of 1e-9 m that absolute positions of 1e-2 m would lose; velocity v_i (m/s) at half steps; with shear
stiffness, rotation theta_i (rad) and spin w_i (rad/s). u is double-buffered (read step n, write
n + 1) so the force and the update of every grain fuse into one parallel pass without races.

Time integration, central differences (leapfrog) with the boundary dashpots c taken at the mid-step
velocity (semi-implicit, stable for any c):
    m (v_{n+1/2} - v_{n-1/2}) = dt [F(u_n) + F_src(t_n) - c (v_{n-1/2} + v_{n+1/2}) / 2]
    u_{n+1} = u_n + dt v_{n+1/2}
Contacts (linearised geometry, small vibrations): stretch s = n0.(u_j - u_i); force on i
Kn s n0 (bonded), or Kn min(s, overlap) n0 (contact law: the rest state with its overlap is the
working point, a contact stretched past its overlap carries no force). Tangential springs (Ks > 0):
slip t0.(u_j - u_i) - R_i theta_i - R_j theta_j.
Energy (exact for this scheme, PHYSICS.md): with K_{n+1/2} = 1/2 m v_{n+1/2}^2 and the staggered
potential P_{n+1/2} = -1/2 u_n . F(u_{n+1}), K + P changes each step by the source work
dt v_mid . F_src minus the absorbed dt c v_mid^2, v_mid = (v_{n-1/2} + v_{n+1/2}) / 2.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import math
import time
from dataclasses import dataclass, field

import numpy as np

from taichigran.backend import init_taichi
from taichigran.errors import SimulationError


@dataclass
class Result:
    t: np.ndarray                      # [nt] s, trace times t_n = n dt
    traces: np.ndarray                 # [n_receivers, nt, 2] m/s, mid-step velocity at t_n
    energy: dict                       # t, kinetic, potential, source_work, absorbed (J)
    frames: "dict | None"               # t, velocity [nf, N, 2], displacement [nf, N, 2]
    steps: int
    dt: float
    wall: dict = field(default_factory=dict)        # s per phase
    opened_contact_steps: int = 0      # contact-law only: contact-steps spent open
    max_displacement: float = 0.0      # m, largest |u| seen at the energy samples
    threads: "int | None" = None


class Solver:
    """Taichi fields and kernels for one model; `run` owns the time loop."""

    def __init__(self, model, source, *, dt: float, steps: int, precision: str = "f64",
                 arch: str = "cpu", steps_per_launch: int = 8, threads: "int | None" = None,
                 dt_critical: "float | None" = None, serial: bool = False):
        import taichi as ti

        t0 = time.perf_counter()
        self.arch = init_taichi(arch, precision, threads)
        self.model, self.source, self.dt, self.steps = model, source, dt, steps
        self.dt_critical = dt_critical
        self.serial = serial           # all steps between two stops in one single-threaded launch
        self.precision, self.threads = precision, threads
        self.K = steps_per_launch
        real = ti.f32 if precision == "f32" else ti.f64
        n, slots = model.neighbour.shape
        # receivers sharing a grain share its trace
        self.rec_grains, self.rec_index = np.unique(model.receiver_ids, return_inverse=True)
        n_rec = max(len(self.rec_grains), 1)
        rotation, damped, walls = model.rotation, model.damped, model.walls
        contact_law = model.contact_law == "contact"
        lattice = model.lattice and slots == 6
        lattice_normals = [[math.cos(s * math.pi / 3), math.sin(s * math.pi / 3)] for s in range(6)]
        uniform_mass = bool(np.all(model.mass == model.mass[0]))
        h_m0 = float(dt / model.mass[0])

        # --- state
        self.u = ti.Vector.field(2, real, shape=(2, n))
        self.v = ti.Vector.field(2, real, shape=n)
        if rotation:
            self.th = ti.field(real, shape=(2, n))
            self.w = ti.field(real, shape=n)
        # --- model (static)
        self.nbr = ti.field(ti.i32, shape=(n, slots))
        self.nbr.from_numpy(model.neighbour_or_self())
        self.nrm = None                # lattice: the normals are compile-time constants
        if not lattice:
            self.nrm = ti.Vector.field(2, real, shape=(n, slots))
            self.nrm.from_numpy(model.normal.astype(_np(precision)))
        self.m = ti.field(real, shape=n)
        self.m.from_numpy(model.mass.astype(_np(precision)))
        self.h_m = None                # uniform mass: dt / m is a compile-time constant
        if not uniform_mass:
            self.h_m = ti.field(real, shape=n)
            self.h_m.from_numpy((dt / model.mass).astype(_np(precision)))
        if contact_law:
            self.ov = ti.field(real, shape=(n, slots))
            self.ov.from_numpy(model.overlap.astype(_np(precision)))
        if rotation:
            self.rad = ti.field(real, shape=n)
            self.rad.from_numpy(model.radius.astype(_np(precision)))
            self.h_i = ti.field(real, shape=n)
            self.h_i.from_numpy((dt / model.inertia).astype(_np(precision)))
            self.inertia = ti.field(real, shape=n)
            self.inertia.from_numpy(model.inertia.astype(_np(precision)))
        if walls:
            self.kw = ti.Vector.field(2, real, shape=n)
            self.kw.from_numpy(model.wall_k.astype(_np(precision)))
        if damped:
            self.c = ti.Vector.field(2, real, shape=n)      # kg/s
            self.a = ti.Vector.field(2, real, shape=n)      # c dt / 2m
            self.c.from_numpy(model.damping.astype(_np(precision)))
            self.a.from_numpy((model.damping * dt / (2 * model.mass[:, None])).astype(_np(precision)))
        rec_slot = np.full(n, -1, np.int32)
        rec_slot[self.rec_grains] = np.arange(len(self.rec_grains), dtype=np.int32)
        multi_source = len(model.source_ids) > 1          # realisations: one source grain each
        if multi_source:
            self.src_flag = ti.field(ti.i32, shape=n)
            flag = np.zeros(n, np.int32)
            flag[model.source_ids] = 1
            self.src_flag.from_numpy(flag)
        self.rec_slot = ti.field(ti.i32, shape=n)
        self.rec_slot.from_numpy(rec_slot)
        self.trace = ti.Vector.field(2, real, shape=(n_rec, steps))
        # --- accumulators, f64 whatever the precision: source work, absorbed, open contacts, max |u|
        self.acc = ti.field(ti.f64, shape=4)
        self.kin = ti.field(ti.f64, shape=())
        self.pot = ti.field(ti.f64, shape=())

        k_n, k_s = model.k_n, model.k_s
        src_id, fsrc, delay = int(model.source_id), float(source.frequency), float(source.delay)
        amp = np.asarray(source.direction) * source.amplitude
        amp_x, amp_y = float(amp[0]), float(amp[1])
        dt_ = dt
        u, v, nbr, nrm = self.u, self.v, self.nbr, self.nrm
        h_m, m, acc, trace, rslot = self.h_m, self.m, self.acc, self.trace, self.rec_slot
        kin, pot = self.kin, self.pot
        src_flag = self.src_flag if multi_source else None
        th = self.th if rotation else None
        w = self.w if rotation else None
        ov = self.ov if contact_law else None
        rad = self.rad if rotation else None
        h_i = self.h_i if rotation else None
        inertia = self.inertia if rotation else None
        kw = self.kw if walls else None
        c = self.c if damped else None
        a = self.a if damped else None

        @ti.func
        def internal_force(b: ti.i32, i: ti.i32, count_open: ti.template()):
            """Contact (and wall) force on grain i (N) and torque (N m) from state buffer b."""
            ui = u[b, i]
            f = ti.Vector([0.0, 0.0], dt=real)
            tau = ti.cast(0.0, real)
            for s in ti.static(range(slots)):      # empty slots point to i itself, n0 = 0
                j = nbr[i, s]
                n0 = ti.Vector([0.0, 0.0], dt=real)
                if ti.static(lattice):
                    n0 = ti.Vector(lattice_normals[s], dt=real)
                else:
                    n0 = nrm[i, s]
                du = u[b, j] - ui
                stretch = n0.dot(du)
                if ti.static(contact_law):
                    if stretch > ov[i, s]:
                        stretch = ov[i, s]
                        if ti.static(count_open):
                            ti.atomic_add(acc[2], 1.0)
                f += k_n * stretch * n0
                if ti.static(rotation):
                    if j != i:                 # an empty slot has no tangential spring
                        t0 = ti.Vector([-n0[1], n0[0]])
                        slip = t0.dot(du) - rad[i] * th[b, i] - rad[j] * th[b, j]
                        f += k_s * slip * t0
                        tau += rad[i] * k_s * slip
            if ti.static(walls):
                f -= kw[i] * ui
            return f, tau

        @ti.func
        def is_source(i):
            hit = i == src_id
            if ti.static(multi_source):
                hit = src_flag[i] > 0
            return hit

        @ti.func
        def step_grain(n: ti.i32, i: ti.i32):
            b = n % 2
            f, tau = internal_force(b, i, True)
            fs = ti.Vector([0.0, 0.0], dt=real)
            if is_source(i):
                x = math.pi * fsrc * (n * dt_ - delay)
                r = (1.0 - 2.0 * x * x) * ti.exp(-x * x)
                fs = ti.Vector([amp_x * r, amp_y * r], dt=real)
                f += fs
            v_old = v[i]
            hm = ti.cast(h_m0, real)
            if ti.static(not uniform_mass):
                hm = h_m[i]
            v_new = v_old + hm * f
            if ti.static(damped):
                ai = a[i]
                v_new = ((1.0 - ai) * v_old + hm * f) / (1.0 + ai)
            v_mid = 0.5 * (v_old + v_new)
            if ti.static(damped):
                ci = c[i]
                if ci[0] + ci[1] > 0:
                    acc[1] += ti.cast(dt_ * (ci * v_mid * v_mid).sum(), ti.f64)
            if is_source(i):
                acc[0] += ti.cast(dt_ * v_mid.dot(fs), ti.f64)
            v[i] = v_new
            u[1 - b, i] = u[b, i] + dt_ * v_new
            if ti.static(rotation):
                w_old = w[i]
                w_new = w_old + h_i[i] * tau
                w[i] = w_new
                th[1 - b, i] = th[b, i] + dt_ * w_new
            r_slot = rslot[i]
            if r_slot >= 0:
                trace[r_slot, n] = v_mid

        @ti.kernel
        def advance(n0: ti.i32):
            for k in ti.static(range(self.K)):
                for i in range(n):
                    step_grain(n0 + k, i)

        @ti.kernel
        def advance1(n0: ti.i32):
            for i in range(n):
                step_grain(n0, i)

        @ti.kernel
        def advance_serial(n0: ti.i32, count: ti.i32):
            """`count` steps in one launch on one thread: small models, where launching a parallel
            task per step would cost more than the step itself (MEASURED.md)."""
            ti.loop_config(serialize=True)
            for k in range(count):
                for i in range(n):
                    step_grain(n0 + k, i)

        @ti.kernel
        def energy(n_done: ti.i32):
            """K_{n-1/2} and P_{n-1/2} = -1/2 u_{n-1} . F(u_n) after n_done steps; max |u|."""
            kin[None] = 0.0
            pot[None] = 0.0
            b = n_done % 2
            for i in range(n):
                f, tau = internal_force(b, i, False)
                vi = v[i]
                kin[None] += ti.cast(0.5 * m[i] * vi.dot(vi), ti.f64)
                pot[None] += ti.cast(-0.5 * (u[b, i] - dt_ * vi).dot(f), ti.f64)
                if ti.static(rotation):
                    kin[None] += ti.cast(0.5 * inertia[i] * w[i] * w[i], ti.f64)
                    pot[None] += ti.cast(-0.5 * (th[b, i] - dt_ * w[i]) * tau, ti.f64)
                ti.atomic_max(acc[3], ti.cast(u[b, i].norm(), ti.f64))

        self._advance, self._advance1, self._energy = advance, advance1, energy
        self._advance_serial = advance_serial
        self.setup_time = time.perf_counter() - t0

    def run(self, *, energy_every: int, frame_every: int = 0, progress=None, on_frame=None) -> Result:
        """Advance `steps` steps from rest. Energy samples every `energy_every` steps (also the
        blow-up check), wavefield frames every `frame_every` steps (0: none), each also handed to
        `on_frame(t, velocity, displacement)` (e.g. a live window)."""
        import taichi as ti

        steps, K = self.steps, self.K
        stops = set(range(0, steps + 1, max(energy_every, 1))) | {steps}
        if frame_every:
            stops |= set(range(0, steps + 1, frame_every))
        stops = sorted(stops)
        e_t, e_kin, e_pot, e_work, e_abs = [], [], [], [], []
        f_t, f_v, f_u = [], [], []
        t = time.perf_counter()            # field readers compile on first use: not loop time
        self.acc.to_numpy(), self.kin[None], self.pot[None]
        if frame_every:
            self.u.to_numpy(), self.v.to_numpy()
        readers = time.perf_counter() - t
        t_loop = time.perf_counter()
        n = 0
        first_launch = {}                  # compile + one launch of each kernel, kept out of the loop time

        def launch(kernel, name, arg):
            if name in first_launch:
                kernel(arg)
                return
            t = time.perf_counter()
            kernel(arg)
            ti.sync()
            first_launch[name] = time.perf_counter() - t

        for stop in stops:
            if self.serial and stop > n:
                t = time.perf_counter()
                self._advance_serial(n, stop - n)
                if "advance_serial" not in first_launch:
                    ti.sync()
                    first_launch["advance_serial"] = time.perf_counter() - t
                n = stop
            while stop - n >= K:
                launch(self._advance, "advance", n)
                n += K
            while n < stop:
                launch(self._advance1, "advance1", n)
                n += 1
            if n % max(energy_every, 1) == 0 or n == steps:
                launch(self._energy, "energy", n)
                acc = self.acc.to_numpy()
                kin, pot = float(self.kin[None]), float(self.pot[None])
                e_t.append((n - 0.5) * self.dt if n else 0.0)
                e_kin.append(kin); e_pot.append(pot); e_work.append(acc[0]); e_abs.append(acc[1])
                self._check(n, kin, pot, acc[0])
            if frame_every and n % frame_every == 0:
                b = n % 2
                f_t.append(n * self.dt)
                f_u.append(self.u.to_numpy()[b].astype(np.float32))
                f_v.append(self.v.to_numpy().astype(np.float32))
                if on_frame is not None:
                    on_frame(f_t[-1], f_v[-1], f_u[-1])
            if progress is not None:
                progress(n, steps)
        ti.sync()
        loop_time = time.perf_counter() - t_loop - sum(first_launch.values())
        acc = self.acc.to_numpy()
        traces = self.trace.to_numpy()[: len(self.rec_grains)][self.rec_index]
        energy = {"t": np.array(e_t), "kinetic": np.array(e_kin), "potential": np.array(e_pot),
                  "source_work": np.array(e_work), "absorbed": np.array(e_abs)}
        frames = None
        if frame_every:
            frames = {"t": np.array(f_t), "velocity": np.stack(f_v), "displacement": np.stack(f_u)}
        return Result(t=np.arange(steps) * self.dt, traces=traces, energy=energy, frames=frames,
                      steps=steps, dt=self.dt,
                      wall={"setup": self.setup_time,
                            "first_launches": sum(first_launch.values()) + readers,
                            "time_loop": loop_time},
                      opened_contact_steps=int(acc[2]), max_displacement=float(acc[3]),
                      threads=self.threads)

    def _check(self, n: int, kin: float, pot: float, work: float):
        """Stop a blow-up before it writes garbage. The discrete energy H = K + P equals the source
        work less the absorbed energy, and for each mode of frequency w, H >= K (1 - (w dt / 2)^2);
        so a stable run has K <= W / (1 - s^2), s = dt / dt_critical. Growth past that is a blow-up."""
        scale = max(abs(work), 1e-300)
        if not (math.isfinite(kin) and math.isfinite(pot)):
            raise SimulationError(f"non-finite energy at step {n} (t = {n * self.dt:.3e} s); "
                                  f"the time step is unstable: lower [run] dt_safety or time_step")
        s = min(self.dt / self.dt_critical, 0.999) if self.dt_critical else 0.0
        if kin > 1.05 * scale / (1 - s * s) + 1e-30:
            raise SimulationError(
                f"energy grew without a source at step {n} (t = {n * self.dt:.3e} s): kinetic "
                f"{kin:.3e} J against source work {work:.3e} J; the time step is unstable: lower "
                f"[run] dt_safety or time_step (now {self.dt:.3e} s)")


def _np(precision: str):
    return np.float32 if precision == "f32" else np.float64
