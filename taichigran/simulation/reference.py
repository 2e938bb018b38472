"""The NumPy reference stepper: the scheme of the kernels (docs/model.md, 'Time integration' and
'Semi-implicit damping'), leapfrog with the dashpots taken at the mid-step velocity, for real or
complex (Bloch) fields, in f64 or f32. The stiffness is anything with `K @ u`: a sparse matrix
(`Model.stiffness_matrix`, the Bloch strips of the absorption measurement) or `Gather`, the contact
forces gathered over the neighbour table as the kernels gather them (the bench's NumPy throughput).
The tests hold the kernels of `taichigran.simulation.kernels` equal to it to round-off.
"""
from __future__ import annotations

import numpy as np


class Gather:
    """K @ u for a Model's normal springs, per grain over its contact slots as the kernels do it:
    (K u)_i = -k_n sum_s (n_is . (u_j - u_i)) n_is, in `dtype`. Bonded springs without rotation only
    (the walls are `integrate`'s wall_k). u, K @ u: [2N], (ux, uy) per grain."""

    def __init__(self, model, dtype=np.float64):
        if model.rotation or model.contact_law == "contact":
            raise ValueError("Gather: bonded normal springs only (no shear springs, no contact law)")
        self.dtype = np.dtype(dtype)
        self.shape = (2 * model.n, 2 * model.n)
        self.neighbour = model.neighbour_or_self()        # empty slots: the grain itself, normal 0
        self.normal = model.normal.astype(dtype)          # [N, S, 2]
        self.k_n = self.dtype.type(model.k_n)

    def __matmul__(self, u: np.ndarray) -> np.ndarray:
        u = u.reshape(-1, 2)
        du = u[self.neighbour] - u[:, None, :]            # [N, S, 2]
        stretch = np.einsum("nsk,nsk->ns", self.normal, du)
        return (-self.k_n * np.einsum("ns,nsk->nk", stretch, self.normal)).reshape(-1)


def integrate(K, mass, damping, wall_k, dt: float, steps: int, u0=None, v0=None, *, record=(),
              n_record: int | None = None, force=None, inertia=None):
    """The solver's scheme in NumPy: per step n,
        v_{n+1/2} = ((1 - a) v_{n-1/2} + dt/m F_n) / (1 + a),  a = c dt / 2m,  F_n = -K u_n - k_w u_n
        u_{n+1} = u_n + dt v_{n+1/2}.
    K [2N, 2N] (N/m; `Model.stiffness_matrix` holds the walls already: pass wall_k = 0 with it),
    mass [N] (kg), damping and wall_k [N, 2] (kg/s, N/m); u0 = u_0, v0 = v_{-1/2} [N, 2] (zero by
    default); force(n) -> [2N] external force at t_n (N). The fields take the type of K, u0 and v0
    (complex for Bloch fields; f32 where all are f32). With `inertia` [N] (kg m^2) the grains turn:
    K is [3N, 3N] (`Model.stiffness_matrix` with shear springs), u0 and v0 carry theta_0 and
    omega_{-1/2} after the 2N displacement dofs ([3N]), stepped alike without damping.
    Returns {step: (u_n, v_n)} for the steps in `record` ([n_record, 2] each, v_n the mid-step
    average) and the final (u, v) ([N, 2]; with `inertia` also the final theta and omega [N])."""
    n = len(mass)
    dtype = np.result_type(K.dtype, *(np.asarray(x).dtype for x in (u0, v0) if x is not None))
    real = np.finfo(dtype).dtype                          # the real type of dtype
    dof = 2 * n if inertia is None else 3 * n
    u = np.zeros(dof, dtype) if u0 is None else np.asarray(u0, dtype).reshape(-1).copy()
    v = np.zeros(dof, dtype) if v0 is None else np.asarray(v0, dtype).reshape(-1).copy()
    mm = np.repeat(mass, 2) if inertia is None else np.concatenate([np.repeat(mass, 2), inertia])
    a = (np.concatenate([damping.reshape(-1), np.zeros(dof - 2 * n)]) * dt / (2 * mm)).astype(real)
    h = (dt / mm).astype(real)
    kw = np.concatenate([wall_k.reshape(-1), np.zeros(dof - 2 * n)]).astype(real)
    damped, walls = bool(np.any(a)), bool(np.any(kw))
    record = set(record)
    nr = 2 * (n if n_record is None else n_record)
    out = {}
    for step in range(steps):
        f = -(K @ u)
        if walls:
            f -= kw * u
        if force is not None:
            f[:2 * n] += force(step)
        v_new = ((1 - a) * v + h * f) / (1 + a) if damped else v + h * f
        if step in record:
            out[step] = (u[:nr].reshape(-1, 2).copy(), (0.5 * (v + v_new))[:nr].reshape(-1, 2))
        v = v_new
        u += dt * v
    final = (u[:2 * n].reshape(-1, 2), v[:2 * n].reshape(-1, 2))
    return out, final if inertia is None else final + (u[2 * n:], v[2 * n:])
