"""Theory of the triangular lattice of disks joined by normal springs (paper Eqs. 5-11, PHYSICS.md).

m: grain mass (kg), k: normal stiffness Kn (N/m), a = D: grain spacing (m), f: frequency (Hz),
theta: propagation direction from +x (rad), bonds along 0, 60 and 120 degrees.
"""
from __future__ import annotations

import math

import numpy as np

BONDS = np.array([[math.cos(a), math.sin(a)] for a in (0.0, math.pi / 3, 2 * math.pi / 3)])


def disk_mass(diameter: float, density: float, thickness: float) -> float:
    """m = rho pi R^2 t (kg)."""
    return density * math.pi * (diameter / 2) ** 2 * thickness


def eq10_speeds(diameter: float, k: float, m: float, ks: float = 0.0) -> tuple[float, float]:
    """Eq. 10: long-wavelength vP = D sqrt(9 Kn / 8m), vS = D sqrt(3 Kn / 8m) (m/s). With tangential
    springs Ks (and free grain rotation) the lattice stiffens: vP = D sqrt(3 (3 Kn + Ks) / 8m),
    vS = D sqrt(3 (Kn + Ks) / 8m); Ks = 0 gives Eq. 10."""
    return (diameter * math.sqrt(3 * (3 * k + ks) / (8 * m)),
            diameter * math.sqrt(3 * (k + ks) / (8 * m)))


def eq11_coefficient(diameter: float, density: float, k: float) -> float:
    """Eq. 11 as printed: (2/3) pi R^2 rho sqrt(6 Kn / (2 pi R rho)) = sqrt(Kn m_sphere) (kg/s)."""
    r = diameter / 2
    return 2 / 3 * math.pi * r ** 2 * density * math.sqrt(6 * k / (2 * math.pi * r * density))


def matched_coefficient(k: float, m: float) -> float:
    """Impedance-matched dashpot of a chain end, c = sqrt(Kn m) with the model's own mass (kg/s)."""
    return math.sqrt(k * m)


def omega_max(k: float, m: float) -> float:
    """Highest angular frequency of the lattice, sqrt(6 k / m) at the M point (rad/s)."""
    return math.sqrt(6 * k / m)


def critical_dt(k: float, m: float) -> float:
    """Central-difference stability limit of the undamped lattice, 2 / omega_max (s)."""
    return 2 / omega_max(k, m)


def frequencies(q: np.ndarray, theta: float, k: float, m: float, a: float) -> np.ndarray:
    """Angular frequencies [len(q), 2] (longitudinal-like, transverse-like) for wavenumbers q (1/m)
    along direction theta, from D(q) = (2k/m) sum_j (1 - cos(a q.e_j)) e_j e_j^T."""
    q = np.atleast_1d(np.asarray(q, float))
    direction = np.array([math.cos(theta), math.sin(theta)])
    phase = a * q[:, None] * (BONDS @ direction)[None, :]           # [nq, 3]
    weight = 2 * k / m * (1 - np.cos(phase))                        # [nq, 3]
    dyn = np.einsum("qj,ja,jb->qab", weight, BONDS, BONDS)          # [nq, 2, 2]
    eig = np.linalg.eigvalsh(dyn)                                    # ascending
    return np.sqrt(np.maximum(eig[:, ::-1], 0.0))


def group_velocity(f: float, theta: float, k: float, m: float, a: float, branch: str = "P",
                   dt: float | None = None) -> dict:
    """Phase and group velocity (m/s) of the P-like (longitudinal) or S-like branch at frequency f,
    along theta. Returns nan where the branch does not reach f within the first zone.
    With `dt`, of the lattice as the central-difference scheme propagates it: a wave of frequency f
    has the wavenumber of the lattice frequency w_lat = (2 / dt) sin(w dt / 2), and its group
    velocity is (d w_lat / dq) / cos(w dt / 2)."""
    if dt is not None:
        w = 2 * math.pi * f
        if w * dt / 2 >= math.pi / 2:
            return {"phase": math.nan, "group": math.nan, "q": math.nan}
        lat = group_velocity(2 / dt * math.sin(w * dt / 2) / (2 * math.pi), theta, k, m, a, branch)
        return {"phase": w / lat["q"], "group": lat["group"] / math.cos(w * dt / 2), "q": lat["q"]}
    col = 0 if branch == "P" else 1
    q_edge = 4 * math.pi / (math.sqrt(3) * a)                       # beyond any zone boundary
    q = np.linspace(0, q_edge, 4001)[1:]
    w = frequencies(q, theta, k, m, a)[:, col]
    target = 2 * math.pi * f
    rising = np.nonzero((w[:-1] < target) & (w[1:] >= target) & (np.diff(w) > 0))[0]
    if len(rising) == 0:
        return {"phase": math.nan, "group": math.nan, "q": math.nan}
    lo, hi = q[rising[0]], q[rising[0] + 1]
    for _ in range(60):                                              # bisection for w(q) = target
        mid = 0.5 * (lo + hi)
        if frequencies(mid, theta, k, m, a)[0, col] < target:
            lo = mid
        else:
            hi = mid
    qs = 0.5 * (lo + hi)
    h = qs * 1e-5
    dw = frequencies(np.array([qs - h, qs + h]), theta, k, m, a)[:, col]
    return {"phase": target / qs, "group": (dw[1] - dw[0]) / (2 * h), "q": qs}
