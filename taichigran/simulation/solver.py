"""The one time loop: a Model and its source, stepped by the kernels of
`taichigran.simulation.kernels` over a `State`, with the energy budget checked as it goes.

Time integration, central differences (leapfrog) with the boundary dashpots c taken at the mid-step
velocity (semi-implicit, stable for any c; docs/model.md, 'Time integration', 'Semi-implicit damping'):
    m (v_{n+1/2} - v_{n-1/2}) = dt [F(u_n) + F_src(t_n) - c (v_{n-1/2} + v_{n+1/2}) / 2]
    u_{n+1} = u_n + dt v_{n+1/2}
Energy (exact for this scheme, docs/model.md, 'Discrete energy of the leapfrog'): with
K_{n+1/2} = 1/2 m v_{n+1/2}^2 and the staggered potential P_{n+1/2} = -1/2 u_n . F(u_{n+1}), K + P
changes each step by the source work dt v_mid . F_src minus the absorbed dt c v_mid^2,
v_mid = (v_{n-1/2} + v_{n+1/2}) / 2.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import math
import time
from dataclasses import dataclass, field

import numpy as np
import taichi as ti

from taichigran.backend import CPU_ARCHS, cpu_workers, init_taichi, running
from taichigran.errors import SimulationError
from taichigran.simulation import kernels
from taichigran.simulation.fields import ModelFields, index_reach, offset_patterns, stepped_share, wake_table
from taichigran.simulation.kernels import Scheme
from taichigran.simulation.state import Record, Snapshot, State
from taichigran.simulation.strips import Strips, strip_steps

CHECKS = 64                            # blow-up checks (and energy read-backs) a run, at most
CHECK_GRAIN_STEPS = 10_000_000         # and at least this many grain-steps apart (some 0.1 s of stepping)
WAKE_WORTH = 0.75                      # a run from rest stepping more of its grain-steps steps them all
                                       # (84 % stepped gave no measurable gain: docs/benchmarks.md)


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
    raw_traces: "np.ndarray | None" = None  # [n_receivers, stepped, 2] m/s as stepped, when corrected
    stepped_share: float = 1.0         # of the grain-steps: the rest skipped as at rest (`fields.wake_table`)


class Solver:
    """One model stepped from rest; `run` owns the time loop. Fields: `state` (u, v, theta, omega),
    `fields` (the model's arrays), `record` (traces and tallies); compile-time constants: `scheme`.
    With `correction` (a physics.time_dispersion.TimeDispersion) the source is its pre-warped table,
    `stepped` = steps + its extra steps are run, the damping is scaled by its `damping_factor`
    (`damping_scale`), and the traces come back corrected to `steps`.
    `from_rest`: its run starts with the state at rest as built (a scene's run, or its resumption
    from a checkpoint): a step then steps only the blocks of grains that motion can have reached
    (`fields.wake_table`), the same bits as stepping them all, where that skips at least 1 -
    WAKE_WORTH of the grain-steps (`stepped_share`: the share stepped)."""

    def __init__(self, model, source, *, dt: float, steps: int, precision: str = "f64",
                 arch: str = "cpu", steps_per_launch: int = 8, threads: "int | None" = None,
                 dt_critical: "float | None" = None, fused: "bool | None" = None, correction=None,
                 strip_width: "int | None" = None, from_rest: bool = False):
        t0 = time.perf_counter()
        self.arch = init_taichi(arch, precision, threads)
        self.model, self.source, self.dt, self.steps = model, source, dt, steps
        self.dt_critical = dt_critical
        # launches of K steps, each a parallel loop over the grains (a GPU's); else (the CPU's) all
        # steps between two stops in one launch, strips of grains handed to the threads (`Strips`)
        self.fused = self.arch not in CPU_ARCHS if fused is None else fused
        if not self.fused and self.arch not in CPU_ARCHS:
            raise ValueError(f"Solver: strips are the CPU's launches; on {self.arch} the steps are fused")
        self.precision = precision
        self.threads = running()[1] if self.arch in CPU_ARCHS else threads     # as Taichi runs them
        self.K = steps_per_launch
        self.correction = correction
        self.stepped = steps + (correction.extra_steps if correction else 0)
        wake = wake_table(model, self.stepped) if from_rest else None
        self.stepped_share = 1.0 if wake is None else stepped_share(wake, model.n, self.stepped)
        if self.stepped_share > WAKE_WORTH:    # too few grain-steps skipped to carry a table
            wake, self.stepped_share = None, 1.0
        patterns = offset_patterns(model)
        self.scheme = Scheme.of(model, source, dt=dt, precision=precision, patterns=patterns,
                                gpu=self.arch not in CPU_ARCHS, wake=wake is not None)
        self.state = State(model.n, self.scheme.real, model.rotation,
                           slip_slots=self.scheme.slots if self.scheme.nonlinear and model.rotation else 0)
        self.damping_scale = correction.damping_factor if correction is not None and model.damped else 1.0
        self.fields = ModelFields(model, self.scheme, patterns, self.damping_scale, wake)
        if not self.fused:
            self.strips = Strips(model.n, index_reach(model, patterns), self.fields.receiver_grains,
                                 cpu_workers(threads), width=strip_width, single=self.scheme.nonlinear)
        self.record = Record(len(self.fields.receiver_grains), self.stepped, self.scheme.real)
        self.fields.upload_wavelet(self.scheme, self.stepped,
                                   correction.source_table(self.stepped) if correction else None)
        self._first_launch = {}        # pass variant -> its compile (s), kept out of the loop time
        self._at_rest = True           # the state as built (`run` from it, or from a snapshot of such a run)
        self.setup_time = time.perf_counter() - t0

    # --- the passes (thin launchers of `kernels`)

    def fused_steps(self, n0: int, count: int, period: int = 0, every: int = 1):
        """Steps n0 ... n0 + count - 1 in one parallel launch (count: K or 1); with `period`, steps
        n0, n0 + period, ... of it also take their energy samples (n0 // every, ...)."""
        self._launch(kernels.fused_steps, (count, period), n0, count, period, n0 // every, self.model.n)

    def strip_steps(self, n0: int, count: int, every: int):
        """Steps n0 ... n0 + count - 1 in one launch of strips, sampling the energy where `every`
        divides the step."""
        self._launch(strip_steps, (), self.strips, n0, every, count)

    def energy(self, n_done: int, s: int):
        """Energy sample s after n_done steps, with no step to carry it (the last one)."""
        self._launch(kernels.energy, (), n_done, s, self.model.n)

    def _launch(self, kernel, variant: tuple, *args):
        """Launch a pass on this solver's fields. The first launch of a variant (its compile-time
        arguments) is preceded by one that does no work (no grains, or no steps): it compiles the
        pass, or loads it from the offline cache, timed apart from the loop (`first_launches`)."""
        args = (self.scheme, self.fields, self.state, self.record, *args)
        key = (kernel.__name__, *variant)
        if key not in self._first_launch:
            t = time.perf_counter()
            kernel(*args[:-1], 0)                   # the last argument: grains, or steps, to do
            ti.sync()
            self._first_launch[key] = time.perf_counter() - t
        kernel(*args)

    # --- the time loop

    def run(self, *, energy_every: int, frame_every: int = 0, progress=None, on_frame=None,
            frame_sink=None, start: "Snapshot | None" = None, on_stop=None) -> Result:
        """Advance `stepped` steps. Energy samples every `energy_every` steps and after the last, taken
        by the step that follows each (kernels.grain_energy), checked for a blow-up at most CHECKS
        times a run and CHECK_GRAIN_STEPS apart (a small model runs in one launch). Wavefield frames
        every `frame_every` steps up to `steps` (0: none), each also handed to `on_frame(t, velocity,
        displacement)` (e.g. a live window). With `frame_sink` (io.frames.FrameWriter: `add(t,
        velocity, displacement)`) the frames go there as they are made and the Result holds none;
        else they are kept in memory. `start` (a `snapshot` taken at a stop of a run of the same
        model and stops; frames then only to a `frame_sink` holding those before it): go on from its
        step, the same steps in the same launches as a run from rest. `on_stop(n)` after each stop
        (e.g. a checkpoint: `snapshot(n)`). A second run of a solver `from_rest` goes on from a
        moving state: it steps every grain."""
        if self.scheme.wake and not self._at_rest and start is None:
            self.fields.wake.fill(0)
            self.stepped_share = 1.0
        self._at_rest = False
        every = self.sample_period(energy_every)
        n_samples = -(-self.stepped // every) + 1           # steps 0, every, ... below stepped; the end
        check_every = max(every, -(-self.stepped // CHECKS), CHECK_GRAIN_STEPS // self.model.n)
        stops = set(range(0, self.stepped + 1, check_every)) | {self.stepped}
        if frame_every:
            stops |= set(range(0, self.steps + 1, frame_every))
        frames = {"t": [], "velocity": [], "displacement": []}
        readers = self._compile_readers(frame_every)
        n = self._restore(start, frame_every and frame_sink is None) if start is not None else 0
        checked = 0                                          # samples checked (a resumed run: again)
        first_before = sum(self._first_launch.values())
        t_loop = time.perf_counter()
        for stop in sorted(s for s in stops if s > n or start is None):
            n = self._advance(n, stop, every)
            if n == self.stepped:
                self.energy(n, n_samples - 1)
            if n % check_every == 0 or n == self.stepped:
                done = n_samples if n == self.stepped else -(-n // every)   # samples taken so far
                checked = self._check_series(checked, done, every)
            if frame_every and n % frame_every == 0 and n <= self.steps:
                self._sample_frame(n, frame_sink or frames, on_frame)
            if on_stop is not None:
                on_stop(n)
            if progress is not None:
                progress(n, self.stepped)
        ti.sync()
        first = sum(self._first_launch.values()) - first_before
        wall = {"setup": self.setup_time, "first_launches": first + readers,
                "time_loop": time.perf_counter() - t_loop - first}
        series = self._series(every, n_samples)
        return self._result(series, frames if frame_every and frame_sink is None else None, wall)

    def sample_period(self, energy_every: int) -> int:
        """Steps between energy samples: `energy_every` in a launch of strips; in launches of K steps,
        a divisor of K below K and a multiple of K above (the nearest below `energy_every`: at most
        twice the samples asked), so that every launch samples at fixed places in it."""
        every = max(energy_every, 1)
        if not self.fused:
            return every
        if every >= self.K:
            return every - every % self.K
        return max(d for d in range(1, every + 1) if self.K % d == 0)

    def snapshot(self, n: int) -> Snapshot:
        """The run after step n (a stop of `run`): what `run(start=...)` goes on from."""
        return Snapshot(n, self.state.arrays(), self.record.arrays(n))

    def _restore(self, start: Snapshot, frames_in_memory: bool) -> int:
        if frames_in_memory:
            raise ValueError("Solver.run: a run from a snapshot keeps its frames in a frame_sink only")
        self.state.load(start.state)
        self.record.load(start.record)
        return start.step

    def _compile_readers(self, frame_every: int) -> float:
        """Field readers compile on first use: done before the loop, not counted as loop time."""
        t = time.perf_counter()
        self.record.read(), self.record.series.to_numpy()
        if frame_every:
            self.state.displacement(0), self.state.velocity()
        return time.perf_counter() - t

    def _advance(self, n: int, stop: int, every: int) -> int:
        """Steps n ... stop - 1: one launch of strips, or launches of K steps and then single steps,
        each taking the energy samples that fall in it (every < K divides K: `sample_period`)."""
        if not self.fused and stop > n:
            self.strip_steps(n, stop - n, every)
            return stop
        while n < stop:
            to_sample = -n % every                          # steps to the next sample step
            if stop - n >= self.K and (to_sample >= self.K or to_sample == 0):
                self.fused_steps(n, self.K, 0 if to_sample else min(every, self.K), every)
                n += self.K
            else:
                self.fused_steps(n, 1, 1 if to_sample == 0 else 0, every)
                n += 1
        return n

    def _check_series(self, checked: int, done: int, every: int) -> int:
        """Check energy samples checked ... done - 1 for a blow-up; returns done."""
        if done > checked:
            rows = self.record.series.to_numpy()[checked:done]
            for s, (kin, pot, work, _) in enumerate(rows, start=checked):
                self._check(min(s * every, self.stepped), kin, pot, work)
        return done

    def _series(self, every: int, n_samples: int) -> dict:
        """The energy budget (J) at t = (n - 1/2) dt of each sample step n (0 at n = 0)."""
        rows = self.record.series.to_numpy()[:n_samples]
        n = np.minimum(np.arange(n_samples) * every, self.stepped)
        return {"t": np.where(n > 0, (n - 0.5) * self.dt, 0.0), "kinetic": rows[:, 0],
                "potential": rows[:, 1], "source_work": rows[:, 2], "absorbed": rows[:, 3]}

    def _sample_frame(self, n: int, frames, on_frame):
        """Frame n (float32) into `frames`: the lists of a run kept in memory, or a frame sink."""
        t = n * self.dt
        u = self.state.displacement(n).astype(np.float32)
        v = self.state.velocity().astype(np.float32)
        if isinstance(frames, dict):
            for name, value in (("t", t), ("displacement", u), ("velocity", v)):
                frames[name].append(value)
        else:
            frames.add(t, v, u)
        if on_frame is not None:
            on_frame(t, v, u)

    def _result(self, series: dict, frames: "dict | None", wall: dict) -> Result:
        tally = self.record.read()
        half = self.record.trace.to_numpy()[: len(self.fields.receiver_grains)][self.fields.receiver_index]
        traces = mid_step(half)
        raw = None
        if self.correction is not None:    # the inverse transform: [R, stepped, 2] -> [R, steps, 2]
            t = time.perf_counter()
            raw, traces = traces, self.correction.correct(traces.transpose(0, 2, 1), self.steps).transpose(0, 2, 1)
            wall["time_dispersion"] = time.perf_counter() - t
        if frames is not None:
            frames = {"t": np.array(frames["t"]), "velocity": np.stack(frames["velocity"]),
                      "displacement": np.stack(frames["displacement"])}
        return Result(t=np.arange(self.steps) * self.dt, traces=traces, raw_traces=raw,
                      energy=series, frames=frames,
                      steps=self.steps, dt=self.dt, wall=wall,
                      opened_contact_steps=int(tally["open_contact_steps"]),
                      max_displacement=tally["max_displacement"], threads=self.threads,
                      stepped_share=self.stepped_share)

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


def mid_step(half: np.ndarray) -> np.ndarray:
    """The mid-step velocity (v_{n-1/2} + v_{n+1/2}) / 2 at t_n [R, nt, 2] from the recorded v_{n+1/2}
    [R, nt, 2] (m/s); the run starts at rest, v_{-1/2} = 0."""
    mid = half.copy()                      # in place: one copy of the traces, not three
    mid[:, 1:] += half[:, :-1]
    mid *= 0.5
    return mid
