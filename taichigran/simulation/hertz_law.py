"""The Hertz law itself, for the kernels' pass (`simulation.kernels.contact_force`, `[material]
nonlinear = true`; docs/contacts.md, 'The nonlinear law'): one contact slot's force and potential from
the exact distance, and the law about a working point that walls and slots share.
"""
# no `from __future__ import annotations` here: Taichi reads kernel annotations as objects

import taichi as ti


@ti.func
def hertz_law(k, d0, dd):
    """The Hertz law about a working point of stiffness k (N/m) at overlap d0 (m), for an overlap change
    dd (m): F(delta) = C max(delta, 0)^(3/2) with C = 2 k / (3 sqrt d0), so that F'(d0) = k; returns
    F(d0 + dd) - F(d0) (N), the potential U(d0 + dd) - U(d0) - F(d0) dd (J, U = 2/5 C delta^(5/2)) and F(d0),
    as F(d0) d0 g(dd / d0), g(x) = ((1 + x)^(5/2) - 1 - 5/2 x) / (5/2), by its series where |x| is
    small (the difference would lose the digits of a wave of 1e-12 m on a 1e-6 m overlap). 0 where k = 0."""
    d0s = ti.max(d0, 1e-30)
    c = 2.0 * k / (3.0 * ti.sqrt(d0s))
    f0 = c * d0 * ti.sqrt(d0)
    dp = ti.max(d0 + dd, 0.0)
    x = dd / d0s
    g = 0.4 * (dp * dp * ti.sqrt(dp) / (d0s * d0s * ti.sqrt(d0s)) - 1.0) - x
    if ti.abs(x) < 1e-2:                       # (1 + x)^(5/2) = 1 + 5/2 x + 15/8 x^2 + 5/16 x^3 - 5/128 x^4 + ...
        g = x * x * (0.75 + x * (0.125 - x * 0.015625))
    return c * dp * ti.sqrt(dp) - f0, f0 * d0 * g, f0


@ti.func
def hertz_slot(model: ti.template(), i, j, s: ti.template(), n0, du):
    """Slot s of grain i under the Hertz law itself (docs/contacts.md, 'The nonlinear law'): the overlap
    from the exact distance |L0 n0 + du| (L0 = R_i + R_j - delta0 the rest separation, delta0 the slot's
    working-point overlap), the force F(delta) along the current line of centres less the rest force
    F(delta0) n0 (`hertz_law`: its linearisation is the slot's k_n along n0 and the prestress
    -F(delta0) / L0 across it). The changes of distance from the dot products, without a difference of
    lengths: dist - L0 = (2 L0 n0.du + du.du) / (dist + L0). Returns (force on i (N), closed, the
    contact's potential (J): hertz_law's plus the rest force's F(delta0) (n0.du - (dist - L0)))."""
    d0 = model.overlap[i, s]
    rest = model.radius[i] + model.radius[j] - d0
    sep = rest * n0 + du
    dist = ti.max(sep.norm(), 1e-30)
    q, w = n0.dot(du), du.dot(du)
    stretch = (2.0 * rest * q + w) / (dist + rest)             # dist - L0: the overlap falls by it
    k = model.springs[i, s][0]
    extra, energy, f0 = hertz_law(k, d0, -stretch)
    force = -(extra + f0) * sep / dist + f0 * n0
    return force, d0 - stretch > 0, energy + f0 * (q * stretch - w) / (dist + rest)
