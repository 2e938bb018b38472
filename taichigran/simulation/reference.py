"""The NumPy reference stepper: the solver's scheme (docs/model.md, 'Time integration' and
'Semi-implicit damping') for real or complex (Bloch) fields, with a sparse stiffness matrix K.
The Taichi kernels of `taichigran.simulation.kernels` are tested against it to round-off; the plane-wave
absorption measurement and the bench's NumPy throughput use it."""
from __future__ import annotations

import numpy as np


def integrate(K, mass, damping, wall_k, dt: float, steps: int, u0=None, v0=None, *, record=(),
              n_record: int | None = None, force=None):
    """The solver's scheme in NumPy (complex allowed): per step n,
        v_{n+1/2} = ((1 - a) v_{n-1/2} + dt/m F_n) / (1 + a),  a = c dt / 2m,  F_n = -K u_n - k_w u_n
        u_{n+1} = u_n + dt v_{n+1/2}.
    u0 = u_0, v0 = v_{-1/2} [N, 2] (zero by default); force(n) -> [2N] external force at t_n.
    Returns {step: (u_n, v_n)} for the steps in `record` ([n_record, 2] each, v_n the mid-step
    average) and the final (u, v)."""
    n = len(mass)
    dtype = complex if np.iscomplexobj(K.data) or np.iscomplexobj(u0) else float
    u = np.zeros(2 * n, dtype) if u0 is None else np.asarray(u0, dtype).reshape(-1).copy()
    v = np.zeros(2 * n, dtype) if v0 is None else np.asarray(v0, dtype).reshape(-1).copy()
    mm = np.repeat(mass, 2)
    a = damping.reshape(-1) * dt / (2 * mm)
    h = dt / mm
    kw = wall_k.reshape(-1)
    walls = bool(np.any(kw))
    record = set(record)
    nr = 2 * (n if n_record is None else n_record)
    out = {}
    for step in range(steps):
        f = -(K @ u)
        if walls:
            f -= kw * u
        if force is not None:
            f += force(step)
        v_new = ((1 - a) * v + h * f) / (1 + a)
        if step in record:
            out[step] = (u[:nr].reshape(-1, 2).copy(), (0.5 * (v + v_new))[:nr].reshape(-1, 2))
        v = v_new
        u += dt * v
    return out, (u.reshape(-1, 2), v.reshape(-1, 2))
