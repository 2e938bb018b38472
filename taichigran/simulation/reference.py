"""The NumPy reference stepper: the scheme of the kernels (docs/model.md, 'Time integration' and
'Semi-implicit damping'), leapfrog with the dashpots taken at the mid-step velocity, for real or
complex (Bloch) fields, in f64 or f32. The stiffness is anything with `K @ u`: a sparse matrix
(`Model.stiffness_matrix`, the Bloch strips of the absorption measurement), `Gather`, the contact
forces gathered over the neighbour table as the kernels gather them (the bench's NumPy throughput), or
`Hertz`, the nonlinear Hertz law's forces (not a matrix: `K @ x` is -F(x)).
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


class Hertz:
    """-F(x) of the nonlinear Hertz law (`kernels.hertz_slot`), computed per contact from the rest
    positions (not per slot from the normals, as the kernels do): x = [u (2N), theta (N)], the force
    on each contact's pair F(delta) along the current line of centres less its rest force along the
    rest normal, F = C max(delta, 0)^(3/2) with C = 2 k_n / (3 sqrt(delta_0)); the Mindlin spring k_t
    on the slip since the contact last closed (each call a step: an open contact's slip is noted);
    each wall contact under the same law. `K @ x` is -F(x), so `integrate` steps it like a stiffness
    matrix (give it wall_k = 0 and `inertia`)."""

    def __init__(self, model):
        p = model.packing
        self.n, self.dtype = model.n, np.dtype(np.float64)
        self.shape = (3 * model.n, 3 * model.n)
        self.a, self.b = p.contacts.T
        self.xy, self.r = p.xy, model.radius
        rest = p.xy[self.b] - p.xy[self.a]
        self.n0 = rest / np.linalg.norm(rest, axis=1)[:, None]
        self.d0, self.kn, self.kt = p.overlap, model.contact_k[:, 0], model.contact_k[:, 1]
        self.kw, self.dw0 = model.wall_edge_k, model.wall_overlap
        self.slip_ref = np.zeros(len(self.a))             # each contact's slip when it was last open
        self.normals = np.array([[-1.0, 0.0], [0.0, -1.0], [1.0, 0.0], [0.0, 1.0]])

    @staticmethod
    def law(k, d0, delta):
        """F(delta) and F(d0) (N) of the Hertz law through stiffness k at overlap d0."""
        c = np.where(k > 0, 2 * k / (3 * np.sqrt(np.maximum(d0, 1e-300))), 0.0)
        return c * np.maximum(delta, 0.0) ** 1.5, c * d0 ** 1.5

    def __matmul__(self, x):
        n, a, b = self.n, self.a, self.b
        u, theta = x[:2 * n].reshape(-1, 2), x[2 * n:]
        sep = self.xy[b] + u[b] - self.xy[a] - u[a]
        dist = np.linalg.norm(sep, axis=1)
        delta = self.r[a] + self.r[b] - dist
        big, f0 = self.law(self.kn, self.d0, delta)
        on_a = -big[:, None] * sep / dist[:, None] + f0[:, None] * self.n0
        t0 = np.stack([-self.n0[:, 1], self.n0[:, 0]], axis=1)
        slip = np.einsum("ck,ck->c", t0, u[b] - u[a]) - self.r[a] * theta[a] - self.r[b] * theta[b]
        closed = delta > 0
        ft = np.where(closed, self.kt * (slip - self.slip_ref), 0.0)
        self.slip_ref = np.where(closed, self.slip_ref, slip)     # an open contact closes again unstrained
        on_a += ft[:, None] * t0
        force, torque = np.zeros((n, 2)), np.zeros(n)
        np.add.at(force, a, on_a)
        np.add.at(force, b, -on_a)
        np.add.at(torque, a, self.r[a] * ft)
        np.add.at(torque, b, self.r[b] * ft)
        for e, nw in enumerate(self.normals):
            fw, fw0 = self.law(self.kw[:, e], self.dw0[:, e], self.dw0[:, e] + u @ nw)
            force -= (fw - fw0)[:, None] * nw
        return -np.concatenate([force.reshape(-1), torque])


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
