"""`python -m taichigran absorption`: how much of a plane wave each absorbing boundary takes, against
incidence angle and frequency (issue 5; PHYSICS.md, "The absorbing boundary").

Method. A strip of the scene's triangular lattice, one lattice period wide along the boundary face with
Bloch-periodic sides (u(x + P t) = u(x) exp(i q_t P)), so that a plane wave of any tangential
wavenumber q_t, i.e. any incidence angle, is exact and laterally infinite, at the cost of 2 grains per
lattice spacing of depth. The face is either the left edge (normal x, along a bond) or the bottom edge
(normal y, perpendicular to the bonds). The boundary under test is built by the same code a scene
uses (`taichigran.layer`, the dashpot rule of `taichigran.model`) on that face; the other end is free.

The initial state is a Gaussian packet of one lattice eigenmode (P-like or S-like branch of
D(q) = (2k/m) sum_j (1 - cos(a q.e_j)) e_j e_j^T) of centre frequency f and phase direction theta from
the face normal, moving into the face:
    u(x, t) = p A(xi - v_g,xi t) exp(i (q.x - omega t)),   A(xi) = exp(-(xi - xi_c)^2 / (2 sigma^2)),
xi the depth into the region, sigma = `sigma_wavelengths` wavelengths 2 pi / |q|, p the polarisation,
v_g the group velocity, omega the leapfrog's own frequency. The reflected field is the difference
between that run and a reference run in a strip whose region continues beyond the face far enough that
nothing comes back in time; its energy, kinetic 1/2 m |v|^2 plus potential 1/2 k |n.(u_j - u_i)|^2 of
the region's grains and contacts, is maximal once everything reflected has left the face. So

    absorbed = 1 - E_reflected / E_incident          (energy, all reflected modes, P and S)
    |R|      = sqrt(E_reflected / E_incident)        (amplitude reflection coefficient, rms)

The time stepping is the solver's scheme (leapfrog, damping semi-implicit in velocity) written in
NumPy for complex Bloch fields; `integrate` is checked against the Taichi solver in the tests.
`receiver1` reproduces the paper's own measurement (Fig. 3, Receiver 1) with the Taichi solver.
Units SI; angles in degrees on the command line.
"""
from __future__ import annotations

import csv
import io
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from taichigran.config import scene as scene_mod
from taichigran.config.scene import Run
from taichigran.errors import UserError
from taichigran.geometry import layer as layer_mod
from taichigran.geometry import packing as packing_mod
from taichigran.io.atomic import save_figure, save_json, save_text
from taichigran.physics import absorber
from taichigran.physics import lattice as theory
from taichigran.pipeline.run_scene import simulate
from taichigran.progress import Progress
from taichigran.simulation.reference import integrate

KINDS = ("rigid", "dashpot", "eq11", "layer")
FACES = ("x", "y")
WAVES = ("P", "S")
PAPER_EFFICIENCY = 0.9211        # Fig. 4(c)
# The rigid face reflects all the energy that reaches it: a measurement whose rigid run returns less
# than 1 - CLOSURE_TOLERANCE of the packet's energy in time (packets straddling a band edge, where
# part of the spectrum is slow or evanescent) is repeated with narrower-band packets, and flagged
# unreliable and left out of worst cases if still off.
CLOSURE_TOLERANCE = 0.02
# Time step of the plane-wave runs, as a fraction of the critical step: the boundaries' absorption hardly
# depends on it (against 0.1, the scenes' default: dashpot within 0.15, Eq. 11 within 0.4, the layer
# within 0.0003 percentage points at 100-600 kHz), and 0.5 is 5 times cheaper.
MEASURE_DT_SAFETY = 0.5
RETRY_SIGMA = (3.0, 8.0)         # such a measurement is repeated with packets this much longer


def _dt_safety(value):
    """The scenes' default [run] dt_safety unless given."""
    if value is not None:
        return value
    return Run().dt_safety


@dataclass(frozen=True)
class Grains:
    """Table 1 grains (SI)."""
    diameter: float = 0.70e-3
    density: float = 2650.0
    k_n: float = 3.0e9
    thickness: float = 1.0

    @property
    def mass(self) -> float:
        return theory.disk_mass(self.diameter, self.density, self.thickness)


# ----------------------------------------------------------------------------------------------
# Lattice plane waves


def _dynamical(q: np.ndarray, k: float, m: float, a: float) -> np.ndarray:
    """D(q) [..., 2, 2] (1/s^2) for wavevectors q [..., 2] (1/m)."""
    phase = a * q @ theory.BONDS.T                                  # [..., 3]
    w = 2 * k / m * (1 - np.cos(phase))
    return np.einsum("...j,ja,jb->...ab", w, theory.BONDS, theory.BONDS)


def _omega(q: np.ndarray, branch: int, k: float, m: float, a: float):
    """Angular frequency (rad/s) and polarisation of branch 0 (P-like, upper) or 1 (S-like)."""
    lam, vec = np.linalg.eigh(_dynamical(np.asarray(q, float), k, m, a))
    col = 1 - branch                                                 # eigh: ascending
    return np.sqrt(np.maximum(lam[..., col], 0.0)), vec[..., :, col]


def _group(q: np.ndarray, branch: int, k: float, m: float, a: float) -> np.ndarray:
    h = 1e-6 / a
    g = np.zeros(2)
    for c in range(2):
        dq = np.zeros(2)
        dq[c] = h
        g[c] = (_omega(q + dq, branch, k, m, a)[0] - _omega(q - dq, branch, k, m, a)[0]) / (2 * h)
    return g


def _normal_roots(q_t: float, omega: float, branch: int, normal: np.ndarray, tangent: np.ndarray,
                  k: float, m: float, a: float, into: bool) -> list:
    """Wavevectors q = q_n normal + q_t tangent of `branch` at `omega`, with the group velocity along
    -normal (into the face, `into`) or +normal (reflected, away from it). First zone only."""
    q_edge = 4 * math.pi / (math.sqrt(3) * a)
    qn = np.linspace(-q_edge, q_edge, 4001)
    qs = qn[:, None] * normal + q_t * tangent
    w = _omega(qs, branch, k, m, a)[0] - omega
    roots = []
    for s in np.nonzero(np.sign(w[:-1]) != np.sign(w[1:]))[0]:
        lo, hi = qn[s], qn[s + 1]
        flo = w[s]
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            fm = _omega(mid * normal + q_t * tangent, branch, k, m, a)[0] - omega
            if np.sign(fm) == np.sign(flo):
                lo, flo = mid, fm
            else:
                hi = mid
        q = 0.5 * (lo + hi) * normal + q_t * tangent
        vg = _group(q, branch, k, m, a)
        if (vg @ normal < 0) == into and abs(vg @ normal) > 0:
            roots.append((q, vg))
    return roots


@dataclass(frozen=True)
class Wave:
    """The incident plane wave: wavevector q (1/m), polarisation p, group velocity vg (m/s),
    omega (rad/s), theta (deg, phase direction from the face normal), and the reflected modes'
    slowest normal group speed (m/s)."""
    q: np.ndarray
    p: np.ndarray
    vg: np.ndarray
    omega: float
    theta: float
    v_out_min: float


def face_geometry(face: str):
    """Outward normal of the face under test, its tangent, the Bloch period (m) in units of D,
    and the lattice spacing along the normal (in D)."""
    if face == "x":      # left edge: normal -x (along a bond); period 2 rows = sqrt(3) D along y
        return np.array([-1.0, 0.0]), np.array([0.0, 1.0]), math.sqrt(3), 1.0
    return np.array([0.0, -1.0]), np.array([1.0, 0.0]), 1.0, math.sqrt(3) / 2   # bottom edge


def plane_wave(frequency: float, theta_deg: float, wave: str, face: str, g: Grains) -> Wave | None:
    """The incident mode, or None where the lattice has no such propagating wave (the S branch
    perpendicular to the bonds stops at 386 kHz, both branches along the bonds near 580 kHz)."""
    k, m, a = g.k_n, g.mass, g.diameter
    out_n, tangent, _, _ = face_geometry(face)
    branch = WAVES.index(wave)
    omega = 2 * math.pi * frequency
    th = math.radians(theta_deg)
    direction = math.cos(th) * out_n + math.sin(th) * tangent       # into the face
    q_edge = 4 * math.pi / (math.sqrt(3) * a)
    qm = np.linspace(0, q_edge, 4001)[1:]
    w = _omega(qm[:, None] * direction, branch, k, m, a)[0]
    rising = np.nonzero((w[:-1] < omega) & (w[1:] >= omega))[0]
    if len(rising) == 0:
        return None
    lo, hi = qm[rising[0]], qm[rising[0] + 1]
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if _omega(mid * direction, branch, k, m, a)[0] < omega:
            lo = mid
        else:
            hi = mid
    q = 0.5 * (lo + hi) * direction
    vg = _group(q, branch, k, m, a)
    if vg @ out_n <= 0:            # energy would not travel into the face
        return None
    p = _omega(q, branch, k, m, a)[1]
    q_t = float(q @ tangent)
    outs = [abs(vg_r @ out_n) for b in (0, 1)
            for _, vg_r in _normal_roots(q_t, omega, b, -out_n, tangent, k, m, a, into=False)]
    v_out = min(outs) if outs else float(abs(vg @ out_n))
    return Wave(q=q, p=p, vg=vg, omega=omega, theta=theta_deg, v_out_min=v_out)


# ----------------------------------------------------------------------------------------------
# The strip


@dataclass
class Strip:
    """A Bloch strip: `ext` (layer.Extended: region grains first), K [2N, 2N] complex stiffness
    (dof ux, uy per grain), K_region (region contacts only), mass [N], damping [N, 2] (kg/s),
    wall_k [N, 2] (N/m), xi [N] (m, depth into the region from the face)."""
    ext: object
    K: sp.csr_matrix
    K_region: sp.csr_matrix
    mass: np.ndarray
    damping: np.ndarray
    wall_k: np.ndarray
    xi: np.ndarray

    @property
    def n_region(self) -> int:
        return self.ext.n_region


def _bloch_stiffness(xy: np.ndarray, radius: np.ndarray, contacts: np.ndarray, k: float,
                     shift: np.ndarray, phase: float, keep=None) -> sp.csr_matrix:
    """K with the contacts of `xy` plus those to the images at +shift (factor exp(i phase))."""
    n = len(xy)
    reach = 2 * radius.max() * (1 + packing_mod.CONTACT_TOLERANCE)
    img = cKDTree(xy + shift).query_ball_tree(cKDTree(xy), r=reach) if len(xy) else []
    wi, wj = [], []
    for j, near in enumerate(img):           # image of j (at xy[j] + shift) touches i
        for i in near:
            wi.append(i); wj.append(j)
    wi, wj = np.array(wi, np.int64), np.array(wj, np.int64)
    i = np.concatenate([contacts[:, 0], wi])
    j = np.concatenate([contacts[:, 1], wj])
    fac = np.concatenate([np.ones(len(contacts)), np.full(len(wi), np.exp(1j * phase))])
    d = np.concatenate([xy[contacts[:, 1]] - xy[contacts[:, 0]], xy[wj] + shift - xy[wi]])
    if keep is not None:
        ok = keep[i] & keep[j]
        i, j, fac, d = i[ok], j[ok], fac[ok], d[ok]
    nrm = d / np.linalg.norm(d, axis=1)[:, None]
    rows, cols, vals = [], [], []
    for a in range(2):
        for b in range(2):
            kk = k * nrm[:, a] * nrm[:, b]
            rows += [2 * i + a, 2 * j + a, 2 * i + a, 2 * j + a]
            cols += [2 * i + b, 2 * j + b, 2 * j + b, 2 * i + b]
            vals += [kk.astype(complex), kk.astype(complex), -kk * fac, -kk * np.conj(fac)]
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(2 * n, 2 * n))


def strip(face: str, depth: float, kind: str, g: Grains, q_t: float = 0.0, *, layer_grains: int = 0,
          layer_damping: float = absorber.DEFAULT_DAMPING, layer_power: float = absorber.DEFAULT_POWER,
          extension: int = 0, periods: int = 1) -> Strip:
    """A Bloch strip whose region reaches `depth` (m) from the face, with boundary `kind` on the face
    (rigid, dashpot, eq11, layer, or "reference": `extension` undamped lattice spacings beyond it),
    `periods` lattice periods wide (1 for the measurement; more to check the Bloch sides)."""
    D = g.diameter
    out_n, tangent, period_d, spacing_d = face_geometry(face)
    cells = max(int(math.ceil(depth / (spacing_d * D))) + 1, 4)
    if face == "x":
        region = packing_mod.hexagonal((cells + 0.5 + 1e-6) * D,
                                       (1 + 1e-6) * D + (2 * periods - 1) * math.sqrt(3) / 2 * D, D)
        side = "left"
    else:
        region = packing_mod.hexagonal((periods + 0.5 + 1e-6) * D,
                                       (1 + 1e-6) * D + (cells - 1) * math.sqrt(3) / 2 * D, D)
        side = "bottom"
    grow = {"layer": layer_grains, "reference": extension}.get(kind, 0)
    ext = layer_mod.extend(region, grow, D, sides=(side,))
    p = ext.packing
    assert ext.n_region == (2 if face == "x" else 1) * cells * periods, "lattice periods of the strip"

    n = p.n
    mass = np.full(n, g.mass)
    shift = tangent * period_d * D * periods
    phase = q_t * period_d * D * periods
    K = _bloch_stiffness(p.xy, p.radius, p.contacts, g.k_n, shift, phase)
    keep = np.zeros(n, bool)
    keep[: ext.n_region] = True
    K_region = _bloch_stiffness(p.xy, p.radius, p.contacts, g.k_n, shift, phase, keep=keep)
    damping = np.zeros((n, 2))
    wall_k = np.zeros((n, 2))
    e = layer_mod.SIDES.index(side)
    ax = 0 if face == "x" else 1
    gaps = p.edge_gaps()[:, e]
    if kind == "rigid":
        wall_k[gaps <= packing_mod.CONTACT_TOLERANCE * p.radius, ax] = g.k_n
    elif kind in ("dashpot", "eq11"):
        outer = gaps <= p.radius * (1 + 1e-3)
        if kind == "dashpot":
            c_n = theory.matched_coefficient(g.k_n, g.mass)
            c_t = c_n / math.sqrt(3)
        else:
            c_n = c_t = theory.eq11_coefficient(D, g.density, g.k_n)
        damping[outer, ax] = c_n
        damping[outer, 1 - ax] = c_t
    elif kind == "layer":
        damping = layer_mod.damping(ext, mass, g.k_n, layer_damping, layer_power)[0]
    elif kind != "reference":
        raise ValueError(kind)
    face_line = ext.inner[0] if face == "x" else ext.inner[1]
    xi = (p.xy[:, 0] if face == "x" else p.xy[:, 1]) - face_line
    return Strip(ext=ext, K=K, K_region=K_region, mass=mass, damping=damping, wall_k=wall_k, xi=xi)


def _energy(s: Strip, u: np.ndarray, v: np.ndarray) -> float:
    nr = s.n_region
    uu = u.reshape(-1)
    pad = np.zeros(s.K_region.shape[0], complex)
    pad[: uu.size] = uu
    pot = 0.5 * np.real(np.vdot(pad, s.K_region @ pad))
    kin = 0.5 * np.sum(s.mass[:nr, None] * np.abs(v) ** 2)
    return float(kin + pot)


def measure(frequency: float, theta: float, wave: str, face: str, kinds, g: Grains = Grains(), *,
            layer_grains: int | None = None, layer_damping: float | None = None,
            layer_power: float = absorber.DEFAULT_POWER, sigma_wavelengths: float = 1.0,
            dt_safety: float | None = None, periods: int = 1, real: bool = False) -> dict:
    """Energy absorbed (fraction) and |R| of each boundary kind for one incident plane wave (the layer:
    the scene defaults for a 400 kHz source unless given; a dict kind {kind, label, layer_*} overrides).
    Returns {"theta": actual phase angle (deg), "kinds": {kind: {absorbed, R}}, ...}, or
    {"propagates": False} where the lattice carries no such wave."""
    w = plane_wave(frequency, theta, wave, face, g)
    if w is None:
        return {"propagates": False}
    grains0, damping0 = absorber.defaults(400e3, g.diameter, g.k_n, g.mass)   # Table 1's source
    layer_grains = grains0 if layer_grains is None else layer_grains
    layer_damping = damping0 if layer_damping is None else layer_damping
    D = g.diameter
    out_n, tangent, period_d, spacing_d = face_geometry(face)
    q_t = float(w.q @ tangent)
    vp, vs = theory.eq10_speeds(D, g.k_n, g.mass)
    v_max = 1.05 * vp
    v_in = float(w.vg @ out_n)
    v_slow = max(w.v_out_min, 0.2 * vs)
    sigma = sigma_wavelengths * 2 * math.pi / float(np.linalg.norm(w.q))
    xi_c = 6 * sigma
    L = max([layer_grains] + [k.get("layer_grains", 0) for k in kinds if not isinstance(k, str)]
            + [1]) * spacing_d * D
    t_b = 1.1 * ((xi_c + 6 * sigma) / v_in + (2 * L + 3 * sigma) / v_slow)
    depth = max(xi_c + 7 * sigma, v_max * t_b / 2 + sigma)
    ext_cells = int(math.ceil((v_max * t_b / 2 + 2 * sigma) / (spacing_d * D)))
    dt = (MEASURE_DT_SAFETY if dt_safety is None else dt_safety) * theory.critical_dt(g.k_n, g.mass)
    steps = int(math.ceil(t_b / dt)) + 1
    t_a = xi_c / v_in
    frames = sorted({0} | set(np.linspace(int(t_a / dt), steps - 1, 40).astype(int).tolist()))
    omega_d = 2 / dt * math.asin(min(w.omega * dt / 2, 1.0))

    def initial(s: Strip):
        xy = s.ext.packing.xy
        ph = np.exp(1j * (xy @ w.q))
        env0 = np.exp(-((s.xi - xi_c) ** 2) / (2 * sigma ** 2))
        xi_prev = s.xi - (-v_in) * (-dt)            # A(xi - v_xi t) at t = -dt, v_xi = -v_in
        envp = np.exp(-((xi_prev - xi_c) ** 2) / (2 * sigma ** 2))
        u0 = (env0 * ph)[:, None] * w.p
        up = (envp * ph * np.exp(1j * omega_d * dt))[:, None] * w.p
        if real:                        # a real field: needs q_t commensurate with the strip's width
            u0, up = u0.real, up.real
        return u0, (u0 - up) / dt

    def run(s: Strip):
        u0, v0 = initial(s)
        rec, _ = integrate(s.K, s.mass, s.damping, s.wall_k, dt, steps, u0, v0, record=frames,
                           n_record=s.n_region)
        return rec

    ref_strip = strip(face, depth, "reference", g, q_t, extension=ext_cells, periods=periods)
    ref = run(ref_strip)
    e_inc = _energy(ref_strip, *ref[0])
    out = {"propagates": True, "theta": float(math.degrees(math.atan2(abs(q_t), float(w.q @ out_n)))),
           "q": w.q.tolist(), "group_velocity": w.vg.tolist(), "sigma": sigma, "steps": steps,
           "dt": dt, "grains_reference": ref_strip.ext.packing.n, "incident_energy": e_inc,
           "kinds": {}}
    kinds = list(kinds)
    if "rigid" not in kinds:
        kinds = ["rigid"] + kinds
    e_rigid = None
    for kind in kinds:
        spec = {"kind": kind} if isinstance(kind, str) else dict(kind)
        label = spec.pop("label", spec["kind"])
        opts = {"layer_grains": layer_grains, "layer_damping": layer_damping, "layer_power": layer_power}
        opts.update({k: v for k, v in spec.items() if k != "kind"})
        s = strip(face, depth, spec["kind"], g, q_t, periods=periods, **opts)
        assert s.n_region == ref_strip.n_region
        rec = run(s)
        e_ref = max(_energy(s, rec[f][0] - ref[f][0], rec[f][1] - ref[f][1]) for f in frames if f > 0)
        if label == "rigid":              # energy-conserving: reflects all that arrives
            e_rigid = e_ref
            out["closure"] = e_ref / e_inc
            out["reliable"] = abs(e_ref / e_inc - 1) < CLOSURE_TOLERANCE
        ratio = e_ref / e_rigid
        out["kinds"][label] = {"absorbed": 1 - ratio, "R": math.sqrt(max(ratio, 0.0)),
                               "grains_added": s.ext.packing.n - s.n_region}
    return out


# ----------------------------------------------------------------------------------------------
# The table


def table(kinds=("dashpot", "eq11", "layer"), frequencies=(100e3, 200e3, 300e3, 400e3, 500e3, 600e3),
          angles=(0, 10, 20, 30, 40, 50, 60, 70), waves=WAVES, faces=FACES, g: Grains = Grains(), *,
          layer_grains: int | None = None, layer_damping: float | None = None,
          layer_power: float = absorber.DEFAULT_POWER, sigma_wavelengths: float = 1.0,
          dt_safety: float | None = None, progress=None) -> dict:
    """`measure` over every face x wave x frequency x angle; rows ready for JSON/CSV, and the
    worst case of each kind over 0-60 degrees (reliable rows only)."""
    grains0, damping0 = absorber.defaults(400e3, g.diameter, g.k_n, g.mass)   # Table 1's source
    layer_grains = grains0 if layer_grains is None else layer_grains
    layer_damping = damping0 if layer_damping is None else layer_damping
    rows = []
    cases = [(fc, wv, f, a) for fc in faces for wv in waves for f in frequencies for a in angles]
    t0 = time.perf_counter()
    for n, (fc, wv, f, a) in enumerate(cases):
        sw = sigma_wavelengths
        r = measure(f, a, wv, fc, kinds, g, layer_grains=layer_grains, layer_damping=layer_damping,
                    layer_power=layer_power, sigma_wavelengths=sw, dt_safety=dt_safety)
        for factor in RETRY_SIGMA:                   # near a band edge: narrower bands
            if not r["propagates"] or r["reliable"]:
                break
            sw = factor * sigma_wavelengths
            r = measure(f, a, wv, fc, kinds, g, layer_grains=layer_grains, layer_damping=layer_damping,
                        layer_power=layer_power, sigma_wavelengths=sw, dt_safety=dt_safety)
        base = {"face": fc, "wave": wv, "frequency": f, "angle_requested": a, "sigma_wavelengths": sw}
        if not r["propagates"]:
            rows += [dict(base, kind=k, angle=None, absorbed=None, R=None, reliable=False, closure=None,
                          note="no propagating wave of this branch, frequency and direction")
                     for k in ["rigid", *kinds]]
        else:
            for k, v in r["kinds"].items():
                rows.append(dict(base, kind=k, angle=r["theta"], absorbed=v["absorbed"], R=v["R"],
                                 reliable=bool(r["reliable"]), closure=r["closure"],
                                 grains_added_per_cell=v["grains_added"],
                                 note="" if r["reliable"] else "band edge: rigid check off by "
                                 f"{abs(1 - r['closure']) * 100:.1f} %"))
        if progress is not None:
            progress(n + 1, len(cases), f"{wv} {f / 1e3:g} kHz {a:g} deg face {fc}")
    worst = {}
    for k in ["rigid", *kinds]:
        for label, lo, hi in (("normal", 0, 0), ("0-60 deg", 0, 60), ("all angles", 0, 90)):
            ok = [r for r in rows if r["kind"] == k and r["reliable"] and lo <= r["angle_requested"] <= hi]
            if ok:
                w = min(ok, key=lambda r: r["absorbed"])
                worst.setdefault(k, {})[label] = {key: w[key] for key in
                                                  ("absorbed", "R", "face", "wave", "frequency", "angle")}
    return {"rows": rows, "worst": worst, "layer": {"grains": layer_grains, "damping": layer_damping,
                                                    "power": layer_power},
            "sigma_wavelengths": sigma_wavelengths,
            "dt_safety": MEASURE_DT_SAFETY if dt_safety is None else dt_safety}


def _csv(rows) -> str:
    keys = ("face", "wave", "frequency", "angle_requested", "angle", "kind", "absorbed_percent", "R",
            "reliable", "closure", "note")
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(keys)
    for r in rows:
        w.writerow([r["face"], r["wave"], f"{r['frequency']:g}", f"{r['angle_requested']:g}",
                    "" if r["angle"] is None else f"{r['angle']:.2f}", r["kind"],
                    "" if r["absorbed"] is None else f"{100 * r['absorbed']:.6f}",
                    "" if r["R"] is None else f"{r['R']:.3e}", int(r["reliable"]),
                    "" if r["closure"] is None else f"{r['closure']:.4f}", r["note"]])
    return buf.getvalue()


def figure(result: dict, path: Path):
    """Absorbed energy against incidence angle: one panel per wave x boundary kind, one colour per
    frequency, face x solid and face y dashed, on a 'nines' axis (90, 99, 99.9 ... %)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result["rows"] if r["kind"] != "rigid"]
    kinds = list(dict.fromkeys(r["kind"] for r in rows))
    waves = list(dict.fromkeys(r["wave"] for r in rows))
    freqs = sorted({r["frequency"] for r in rows})
    cmap = plt.get_cmap("viridis")
    fig, axes = plt.subplots(len(waves), len(kinds), figsize=(4.2 * len(kinds), 3.6 * len(waves)),
                             squeeze=False, sharey=True)
    nines = lambda a: -np.log10(np.maximum(1 - np.asarray(a, float), 1e-8)) + 0.0
    for i, wv in enumerate(waves):
        for j, k in enumerate(kinds):
            ax = axes[i, j]
            for c, f in enumerate(freqs):
                for face, style in (("x", "-"), ("y", "--")):
                    sel = [r for r in rows if r["kind"] == k and r["wave"] == wv and r["frequency"] == f
                           and r["face"] == face and r["absorbed"] is not None and r["reliable"]]
                    if not sel:
                        continue
                    ax.plot([r["angle"] for r in sel], nines([r["absorbed"] for r in sel]), style,
                            marker=".", color=cmap(c / max(len(freqs) - 1, 1)),
                            label=f"{f / 1e3:g} kHz" if face == "x" else None)
            ax.axhline(nines(PAPER_EFFICIENCY), color="crimson", lw=1)
            ax.text(1, nines(PAPER_EFFICIENCY), " paper 92.11 %", color="crimson", va="bottom", fontsize=8)
            ax.set_title(f"{k}, incident {wv}" + (f" ({result['layer']['grains']} grains)" if k == "layer"
                                                  else ""), fontsize=10)
            ax.set_xlabel("incidence angle (deg from the normal)")
            ax.set_xlim(0, 90)
            ax.set_yticks(range(9))
            ax.set_yticklabels(["0", "90", "99", "99.9", "99.99", "99.999", "99.9999", "99.99999",
                                "99.999999"])
            ax.set_ylim(0, 8.2)
            ax.grid(alpha=0.3)
            if j == 0:
                ax.set_ylabel("energy absorbed (%, log of the rest)")
    axes[0, 0].legend(fontsize=7, title="solid: face x, dashed: y", title_fontsize=7)
    fig.suptitle("Plane-wave packets into each boundary (Table 1 grains, energy, all reflected modes)",
                 fontsize=11)
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
    plt.close(fig)


# ----------------------------------------------------------------------------------------------
# The paper's measurement: Receiver 1 of Fig. 3


def receiver1(kinds=("rigid", "absorbing", "eq11", "layer"), *, size: float = 40e-3, distance: float = 7e-3,
              duration: float = 60e-6, layer_grains: int | None = None, layer_damping: float | None = None,
              layer_power: float | None = None, progress: bool = False) -> dict:
    """Fig. 3/4(c): the 400 kHz Ricker source at the centre of a size x size packing of Table 1 grains
    and Receiver 1 `distance` to its +x side, for each boundary kind (Taichi solver, `simulate`). The
    reflected wave is the trace minus that of a rigid domain grown by whole lattice periods so far that
    nothing comes back within `duration`. Efficiency, as the paper's 92.11 %:
        energy:    1 - sum |v_refl(kind)|^2 / sum |v_refl(rigid)|^2   (over the whole trace)
        amplitude: 1 - max |v_refl(kind)| / max |v_refl(rigid)|"""

    D = Grains().diameter
    row2 = math.sqrt(3) * D
    vp = theory.eq10_speeds(D, Grains().k_n, Grains().mass)[0]
    grow = 1.05 * vp * duration / 2 + D
    gx, gy = D * math.ceil(grow / D), row2 * math.ceil(grow / row2)
    # one step for all runs (walls and layer shift omega_max a little): the scenes' default dt_safety
    dt = _dt_safety(None) * theory.critical_dt(Grains().k_n, Grains().mass)

    def run(kind, dashpot="matched", sx=0.0, sy=0.0, w=size, h=size):
        c = (size / 2 + sx, size / 2 + sy)
        boundary = {"kind": kind, "dashpot": dashpot}
        if kind == "layer":
            for key, value in (("layer_grains", layer_grains), ("layer_damping", layer_damping),
                               ("layer_power", layer_power)):
                if value is not None:
                    boundary[key] = value
        raw = {"name": f"receiver1-{kind}-{dashpot}", "packing": {"width": w, "height": h},
               "boundary": boundary, "source": {"frequency": 400e3, "position": list(c)},
               "receivers": [{"position": [c[0] + distance, c[1]]}],
               "run": {"duration": duration, "time_step": dt}, "output": {"frame_interval": 0.0}}
        sim = simulate(scene_mod.parse(raw, where="receiver1"), progress=progress)
        return sim.result.traces[0], sim.summary

    ref, ref_summary = run("rigid", sx=gx, sy=gy, w=size + 2 * gx, h=size + 2 * gy)
    out = {"size": size, "distance": distance, "duration": duration, "frequency": 400e3,
           "reference_grains": ref_summary["grains"], "kinds": {}}
    refl = {}
    for k in kinds:
        kind, dashpot = ("absorbing", "eq11") if k == "eq11" else (k, "matched")
        trace, summary = run(kind, dashpot)
        refl[k] = trace - ref
        out["kinds"][k] = {"grains": summary["grains"],
                           "layer_grains_added": summary.get("layer_grains_added", 0),
                           "boundary_model": summary["boundary_model"],
                           "wall_time": summary["wall_time"]["simulation_total"]}
    e_rigid = float(np.sum(refl["rigid"] ** 2)) if "rigid" in refl else None
    a_rigid = float(np.max(np.abs(refl["rigid"]))) if "rigid" in refl else None
    for k in kinds:
        r = out["kinds"][k]
        r["reflected_energy"] = float(np.sum(refl[k] ** 2))
        if e_rigid:
            r["absorbed_energy"] = 1 - r["reflected_energy"] / e_rigid
            r["absorbed_amplitude"] = 1 - float(np.max(np.abs(refl[k]))) / a_rigid
    out["direct_energy"] = float(np.sum(ref ** 2))
    return out


# ----------------------------------------------------------------------------------------------
# Command line


def _within(option: str, values, lo: float, hi: float, unit: str):
    for v in values:
        if not (lo <= v <= hi):
            raise UserError(f"{option} {v:g}: must lie in [{lo:g}, {hi:g}] {unit}")
    return tuple(values)


def replot(json_path: Path, out: Path, csv_path: Path | None = None) -> tuple[str, list]:
    """Redraw OUT/absorption.png and the CSV from a table written before (no runs)."""
    try:
        result = json.loads(Path(json_path).read_text())
        result["rows"], result["layer"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise UserError(f"{json_path}: --replot needs a table written by this verb ({err})") from None
    paths = [save_text(csv_path or out / "absorption.csv", _csv(result["rows"]))]
    figure(result, out / "absorption.png")
    return format_result(result), paths + [out / "absorption.png"]


def measure_boundaries(*, boundaries=None, frequencies=None, angles=None, waves="both", faces="both",
                       layer_grains=None, layer_damping=None, layer_power=absorber.DEFAULT_POWER,
                       dt_safety=None, quick=False, receiver_1=True, out=Path("media"), json_path=None,
                       csv_path=None, progress=True) -> tuple[str, list]:
    """The `absorption` verb: measure, write JSON, CSV and absorption.png into `out`; returns the
    printed table and the paths written. Frequencies in Hz, angles in degrees."""
    g = Grains()
    f_max = theory.omega_max(g.k_n, g.mass) / (2 * math.pi)
    kinds = tuple(dict.fromkeys(boundaries or ("dashpot", "eq11", "layer")))
    freqs = (100e3, 400e3, 600e3) if quick else tuple(100e3 * k for k in range(1, 7))
    angles_ = (0, 30, 60) if quick else tuple(range(0, 80, 10))
    if frequencies:
        freqs = _within("--frequencies", frequencies, 1.0, f_max, "Hz")
        if min(freqs) < 0.02 * f_max:
            raise UserError(f"--frequencies {min(freqs):g}: below {0.02 * f_max:g} Hz the packets get "
                            "too long to run here (wavelengths of over 200 grains)")
    if angles:
        angles_ = _within("--angles", angles, 0.0, 85.0, "degrees")
    waves_ = ("P",) if quick and waves == "both" else (WAVES if waves == "both" else (waves,))
    faces_ = FACES if faces == "both" else (faces,)
    if layer_grains is not None and not (1 <= layer_grains <= 400):
        raise UserError(f"--layer-grains {layer_grains}: must lie in [1, 400]")
    if layer_damping is not None and not (math.isfinite(layer_damping) and layer_damping >= 0):
        raise UserError(f"--layer-damping {layer_damping:g}: must be >= 0")
    if not (math.isfinite(layer_power) and layer_power > 0):
        raise UserError(f"--layer-power {layer_power:g}: must be > 0")
    if dt_safety is not None and not (0 < dt_safety < 1):
        raise UserError(f"--dt-safety {dt_safety:g}: must lie in (0, 1) (1 is the stability limit)")
    for opt, path in (("--json", json_path), ("--csv", csv_path), ("--out", out)):
        if path is not None and path.exists() and (path.is_dir() != (opt == "--out")):
            raise UserError(f"{path}: {opt} must be {'a folder' if opt == '--out' else 'a file'}")
    report = Progress("absorption", progress)
    result = table(kinds, freqs, angles_, waves_, faces_, g, layer_grains=layer_grains,
                   layer_damping=layer_damping, layer_power=layer_power,
                   dt_safety=dt_safety, progress=report)
    result["units"] = "frequency Hz, angle deg (phase direction from the face normal), absorbed: " \
                      "fraction of the incident energy, R = sqrt(reflected / incident energy)"
    result["method"] = __doc__.split("Method. ")[1].split("\n\n")[0].replace("\n", " ")
    if receiver_1:
        report.say("Receiver 1 of Fig. 3 (Taichi runs)")
        result["receiver1"] = receiver1(duration=40e-6 if quick else 60e-6,
                                        layer_grains=layer_grains, layer_damping=layer_damping,
                                        layer_power=layer_power)
    paths = [save_json(json_path or out / "absorption.json", result),
             save_text(csv_path or out / "absorption.csv", _csv(result["rows"]))]
    figure(result, out / "absorption.png")
    paths.append(out / "absorption.png")
    return format_result(result), paths


def format_result(result: dict) -> str:
    lines = [f"energy absorbed, worst case over faces x/y, P/S and the frequencies asked "
             f"(layer: {result['layer']['grains']} grains, gamma_max {result['layer']['damping']:g} "
             f"sqrt(Kn/m), p = {result['layer']['power']:g}):"]
    for k, w in result["worst"].items():
        parts = []
        for label, v in w.items():
            parts.append(f"{label} {100 * v['absorbed']:.4f} % ({v['wave']} {v['frequency'] / 1e3:g} kHz "
                         f"{v['angle']:.0f} deg face {v['face']})")
        lines.append(f"  {k:8s} " + "; ".join(parts))
    r1 = result.get("receiver1")
    if r1:
        lines.append(f"Receiver 1 of Fig. 3 ({r1['distance'] * 1e3:g} mm from a 400 kHz source, "
                     f"{r1['duration'] * 1e6:g} us): reflected wave absorbed, against the rigid box "
                     f"(paper: 92.11 %)")
        for k, v in r1["kinds"].items():
            if k != "rigid" and "absorbed_energy" in v:
                lines.append(f"  {k:9s} energy {100 * v['absorbed_energy']:.4f} % (reflected "
                             f"{1 - v['absorbed_energy']:.2e} of the rigid box's), amplitude "
                             f"{100 * v['absorbed_amplitude']:.4f} %  ({v['grains']} grains)")
    return "\n".join(lines)
