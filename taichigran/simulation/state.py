"""What a time step changes, as Taichi fields (the Model beside it holds what does not change).

`State`, per grain i of N, in the run's precision:
    u      [2, N] vec2   m      displacement u_i = x_i - x0_i from the rest position, double-buffered:
                                step n reads u[n % 2] and writes u[(n + 1) % 2], so that the force and
                                the update of every grain fuse into one parallel pass without races
                                (displacements, not positions: f32 keeps waves of 1e-9 m that absolute
                                positions of 1e-2 m would lose; docs/model.md, 'Displacements, not positions')
    v      [N] vec2      m/s    velocity at half steps: v_{n-1/2} before step n, v_{n+1/2} after it
    theta  [2, N]        rad    rotation, double-buffered like u     } only with tangential springs
    omega  [N]           rad/s  spin at half steps                   } (Ks > 0)
    slip_ref [N, S]      m      nonlinear Hertz with turning grains: each slot's slip when its contact
                                was last open (its tangential spring starts afresh when it closes)

`Record`, what the pass writes down as it goes:
    trace  [R, steps] vec2  m/s  v_{n+1/2} of each receiver grain after step n (the solver forms the mid-step mean)
    the tallies, each a () f64 field whatever the precision (a 0-D field: Taichi sums it per thread
    and then once, where an entry of a 1-D field takes an atomic per grain, 20 times slower at 1e5
    grains), read by name (`Record.read`):
        source_work         J    sum over steps of dt v_mid . F_src
        absorbed            J    sum over steps of dt c v_mid^2 (boundary dashpots and layer)
        open_contact_steps  -    contact-steps spent open (contact law only)
        max_displacement    m    largest |u| seen at the energy samples
    kinetic, potential  () f64  J    the running sums of an energy sample (docs/model.md, 'Discrete
                                     energy of the leapfrog'); fields of their own, apart from the tallies
    series [steps + 2, 4] f64   J    energy sample s: kinetic, potential, source work, absorbed, as the
                                     step that follows it computes them (room for a sample every step)

Both give their fields as NumPy arrays by name (`arrays`) and take them back (`load`): a checkpoint
(docs/checkpoints.md) is these arrays after step n (the energy series with them), the traces cut to
their first n steps.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

from dataclasses import dataclass

import numpy as np
import taichi as ti

TALLIES = ("source_work", "absorbed", "open_contact_steps", "max_displacement")


@dataclass
class Snapshot:
    """A run after `step` steps, all it needs to go on (Solver.run's `start`): the State's and the
    Record's fields by name (State.arrays, Record.arrays; the energy series is the Record's)."""
    step: int
    state: dict
    record: dict


def _fields(obj) -> dict:
    """The Taichi fields among the attributes of `obj`, by name."""
    return {name: f for name, f in vars(obj).items() if isinstance(f, ti.Field)}


def _load(obj, arrays: dict, cut: "dict | None" = None):
    """Each field of `obj` from its array in `arrays` (those in `cut` into their leading entries,
    the rest of the field zero, as a fresh one is)."""
    for name, f in _fields(obj).items():
        a = arrays[name]
        if cut and name in cut:
            full = np.zeros(f.shape + a.shape[len(f.shape):], a.dtype)
            full[:, : a.shape[1]] = a
            a = full
        f.from_numpy(a)


class State:
    """u, v (and theta, omega when `rotation`) of `n` grains in precision `real` (ti.f32 or ti.f64)."""

    def __init__(self, n: int, real, rotation: bool, slip_slots: int = 0):
        self.u = ti.Vector.field(2, real, shape=(2, n))
        self.v = ti.Vector.field(2, real, shape=n)
        if rotation:
            self.theta = ti.field(real, shape=(2, n))
            self.omega = ti.field(real, shape=n)
        if slip_slots:
            self.slip_ref = ti.field(real, shape=(n, slip_slots))

    def displacement(self, n_done: int) -> np.ndarray:
        """[N, 2] m, u_n after n_done steps."""
        return self.u.to_numpy()[n_done % 2]

    def velocity(self) -> np.ndarray:
        """[N, 2] m/s, the last half-step velocity."""
        return self.v.to_numpy()

    def arrays(self) -> dict:
        """u, v (theta, omega) as NumPy arrays, both buffers of the double-buffered ones."""
        return {name: f.to_numpy() for name, f in _fields(self).items()}

    def load(self, arrays: dict):
        _load(self, arrays)


class Record:
    """Receiver traces ([n_receivers, steps], at least one row), the running tallies and the last
    energy sample."""

    def __init__(self, n_receivers: int, steps: int, real):
        self.trace = ti.Vector.field(2, real, shape=(max(n_receivers, 1), steps))
        for name in TALLIES:
            setattr(self, name, ti.field(ti.f64, shape=()))
        self.kinetic = ti.field(ti.f64, shape=())
        self.potential = ti.field(ti.f64, shape=())
        self.series = ti.field(ti.f64, shape=(steps + 2, 4))

    def read(self) -> dict:
        """The tallies and the last energy sample by name (J, m, count: floats)."""
        out = {name: float(getattr(self, name)[None]) for name in TALLIES}
        out.update(kinetic=float(self.kinetic[None]), potential=float(self.potential[None]))
        return out

    def arrays(self, steps: int) -> dict:
        """The fields as NumPy arrays by name, the traces of the first `steps` steps only."""
        out = {name: f.to_numpy() for name, f in _fields(self).items()}
        out["trace"] = out["trace"][:, :steps]
        return out

    def load(self, arrays: dict):
        _load(self, arrays, cut={"trace"})
