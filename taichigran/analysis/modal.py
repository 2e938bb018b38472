"""The exact time-continuous answer of an undamped linear model to the Ricker source, by its modes: the
reference that time-stepped traces are measured against (docs/time_dispersion.md).

M u'' + K u = f(t), f = amplitude r(t - delay) direction on the source grain, at rest before the source.
With M^-1/2 K M^-1/2 = Phi diag(w_q^2) Phi^T, each mode answers as x'' + w_q^2 x = r(t - delay),
solved in closed form (`ricker_response`). Units: SI (m, s, kg, N); w in rad/s; velocities in m/s.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.special import wofz


def ricker_response(omega, t, frequency: float, delay: float) -> np.ndarray:
    """Velocity [Q, nt] (m/s per N/kg) of x'' + w^2 x = r(t - delay) for w = omega [Q] (rad/s) at
    times t [nt] (s), at rest before the source: v(t) = Re[e^{i w s} J(s)], s = t - delay,
    J(s) = int_{-inf}^s r(s') e^{-i w s'} ds'. With r = -g'' / 2b, g = exp(-b s^2), b = (pi f)^2:
    J = -[e^{-i w s} (g' + i w g) - w^2 G(s)] / 2b, and G(s) = int_{-inf}^s g e^{-i w s'} ds' through
    the Faddeeva function w(z), evaluated in its half plane of stability on either side of s = 0."""
    b = (math.pi * frequency) ** 2
    sb = math.sqrt(b)
    w = np.asarray(omega, float)[:, None]
    s = np.broadcast_to(np.asarray(t, float) - delay, (w.shape[0], len(t)))
    w = np.broadcast_to(w, s.shape)
    g = np.exp(-b * s ** 2)
    half = math.sqrt(math.pi) / (2 * sb) * np.exp(-b * s ** 2 - 1j * w * s)
    G = np.empty(s.shape, complex)
    late = s >= 0
    G[late] = (math.sqrt(math.pi / b) * np.exp(-w[late] ** 2 / (4 * b))
               - half[late] * wofz(1j * sb * s[late] - w[late] / (2 * sb)))
    G[~late] = half[~late] * wofz(-1j * sb * s[~late] + w[~late] / (2 * sb))
    J = -(np.exp(-1j * w * s) * (-2 * b * s * g + 1j * w * g) - w ** 2 * G) / (2 * b)
    return np.real(np.exp(1j * w * s) * J)


def modes(K, mass) -> tuple[np.ndarray, np.ndarray]:
    """Angular frequencies w [Q] (rad/s) and mass-scaled mode shapes M^-1/2 Phi [Q dofs, Q] of the
    stiffness K [Q, Q] (N/m, dense or sparse) with the masses `mass` [Q] (kg) per dof."""
    K = K.toarray() if hasattr(K, "toarray") else np.asarray(K)
    scale = 1 / np.sqrt(mass)
    lam, phi = np.linalg.eigh(K * np.outer(scale, scale))
    return np.sqrt(np.maximum(lam, 0.0)), phi * scale[:, None]


def modal_traces(omega, shapes, source_dofs, force, receiver_dofs, t, frequency: float,
                 delay: float) -> np.ndarray:
    """Velocities [len(receiver_dofs), nt] (m/s) at the dofs `receiver_dofs` for the force
    `force` [len(source_dofs)] (N) times r(t - delay) on the dofs `source_dofs`, from `modes`."""
    drive = shapes[np.asarray(source_dofs)].T @ np.asarray(force, float)       # [Q] modal force / sqrt(kg)
    return (shapes[np.asarray(receiver_dofs)] * drive) @ ricker_response(omega, t, frequency, delay)
