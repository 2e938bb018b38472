"""Two-dimensional radiative transfer (paper Section 2.1, Eqs. 2-4): the solutions, free space and a box.

Eq. 2 (Sato 1993, Paasschens 1997) is the exact energy density of isotropic scattering in 2D for an
impulsive point source of energy W at the origin, here with W = 1:

    E(r, t) = exp(-v t / l) / (2 pi v r) delta(t - r / v)                       (coherent term)
            + exp((sqrt(v^2 t^2 - r^2) - v t) / l) / (2 pi l sqrt(v^2 t^2 - r^2)) H(t - r / v)
                                                                               (diffuse term)

times exp(-b t) for intrinsic absorption. Variables: r (m) distance from the source, t (s) time after
the source, l (m) scattering mean free path, v (m/s) transport velocity, b (1/s) intrinsic absorption
(b = omega / Q_i), E (1/m^2) energy per unit area per unit source energy. The dimensionless form
(Eqs. 3-4) is E with l = v = 1: gamma = r / l, tau = v t / l, epsilon = E l^2 / W.

The exponent is evaluated as -r^2 / (l (s + v t)) with s = sqrt(v^2 t^2 - r^2), which is never
positive, so nothing overflows at late times. The diffuse term has an integrable 1/sqrt singularity at
the front; sampled data are compared with the model integrated over each sample or smoothing window
(`window_energy`, `smoothed_energy_density`), never with point values of the model. The time integral
has a closed form: with t = (r / v) cosh u, E dt = exp(-(r / l) e^-u) du / (2 pi l v), so

    int_{r/v}^{t} E_diffuse dt' = [E1(r^2 / (l (v t + s))) - E1(r / l)] / (2 pi l v)

(E1 the exponential integral); with absorption the same u-integral is done by Gauss-Legendre.

A rectangle with specular walls (`box_energy_density`) is solved exactly by the method of images
(docs/model.md, "Method of images"). The inversion of envelopes for l is `taichigran.analysis.inversion`.
"""
from __future__ import annotations

import math

import numpy as np
from scipy import special

TWO_PI = 2.0 * math.pi
# Gauss-Legendre rules in u: 24 points for a window, 8 for the short spans between window edges
_GAUSS_LEGENDRE = {24: np.polynomial.legendre.leggauss(24), 8: np.polynomial.legendre.leggauss(8)}
_TINY = 1e-300


def check_params(mean_free_path, velocity, absorption=0.0):
    """(l m, v m/s, b 1/s) as floats; ValueError unless l, v > 0 and b >= 0, all finite."""
    l, v, b = float(mean_free_path), float(velocity), float(absorption)
    if not (l > 0 and math.isfinite(l)):
        raise ValueError(f"mean_free_path must be a positive finite length in m, got {mean_free_path!r}")
    if not (v > 0 and math.isfinite(v)):
        raise ValueError(f"velocity must be a positive finite speed in m/s, got {velocity!r}")
    if not (b >= 0 and math.isfinite(b)):
        raise ValueError(f"absorption must be >= 0 (1/s), got {absorption!r}")
    return l, v, b


def _out(x, scalar):
    return float(x) if scalar else x


def energy_density(r, t, mean_free_path, velocity, absorption=0.0):
    """Diffuse term of Eq. 2 with W = 1 (1/m^2).

    r (m) and t (s) broadcast against each other. Zero before and at the front (H(0) = 0), finite
    everywhere, no overflow at any time. Times absorption exp(-absorption * t), absorption in 1/s.
    """
    l, v, b = check_params(mean_free_path, velocity, absorption)
    scalar = np.ndim(r) == 0 and np.ndim(t) == 0
    r, t = np.broadcast_arrays(np.abs(np.asarray(r, float)), np.asarray(t, float))
    vt = v * t
    inside = vt > r
    out = np.zeros(r.shape)
    ri, vti = r[inside], vt[inside]
    s = np.maximum(np.sqrt((vti - ri) * (vti + ri)), _TINY)
    expo = -ri * ri / (l * (s + vti)) - b * t[inside]
    out[inside] = np.exp(expo) / (TWO_PI * l * s)
    return _out(out, scalar)


def coherent_weight(r, mean_free_path, velocity, absorption=0.0):
    """Coherent term of Eq. 2 integrated over time at distance r (s/m^2).

    The coherent term is ``coherent_weight(r) * delta(t - r / v)``: the direct wave, attenuated by
    scattering (exp(-r / l)) and absorption (exp(-b r / v)), spread over a circle (1 / (2 pi v r)).
    """
    l, v, b = check_params(mean_free_path, velocity, absorption)
    scalar = np.ndim(r) == 0
    r = np.abs(np.asarray(r, float))
    with np.errstate(divide="ignore"):
        out = np.exp(-r / l - b * r / v) / (TWO_PI * v * r)
    return _out(out, scalar)


def coherent_fraction(t, mean_free_path, velocity, absorption=0.0):
    """Coherent energy integrated over the plane at time t: exp(-v t / l - b t) (dimensionless).

    With the plane integral of `energy_density` (1 - exp(-v t / l) without absorption) it adds up to
    exp(-b t): Eq. 2 conserves energy.
    """
    l, v, b = check_params(mean_free_path, velocity, absorption)
    scalar = np.ndim(t) == 0
    t = np.asarray(t, float)
    out = np.where(t >= 0, np.exp(-v * np.maximum(t, 0) / l - b * np.maximum(t, 0)), 0.0)
    return _out(out, scalar)


def cumulative_energy(r, t, l, v, coherent=True):
    """int_0^t E(r, t') dt' without absorption (s/m^2), closed form via E1; r > 0 (m) and t (s)
    broadcast, l and v unchecked floats."""
    vt = v * t
    inside = vt > r
    out = np.zeros(np.broadcast(r, t).shape)
    r_b, vt_b = np.broadcast_arrays(r, vt)
    ri, vti = r_b[inside], vt_b[inside]
    s = np.sqrt((vti - ri) * (vti + ri))
    x = ri * ri / (l * (vti + s))
    out[inside] = (special.exp1(x) - special.exp1(ri / l)) / (TWO_PI * l * v)
    if coherent:
        with np.errstate(divide="ignore", over="ignore"):
            out[inside] += np.exp(-ri / l) / (TWO_PI * v * ri)
    return out


def window_energy_gl(r, t0, t1, l, v, b, coherent=True, points=24):
    """int_{t0}^{t1} E dt (s/m^2) with absorption b (1/s), by a `points`-point (24 or 8) Gauss-Legendre
    rule in u, t = (r / v) cosh u, where the integrand is smooth; arrays broadcast, floats unchecked."""
    nodes, weights = _GAUSS_LEGENDRE[points]
    r, t0, t1 = np.broadcast_arrays(r, t0, t1)
    ua = np.arccosh(np.maximum(v * t0 / r, 1.0))
    ub = np.arccosh(np.maximum(v * t1 / r, 1.0))
    half = 0.5 * (ub - ua)
    mid = 0.5 * (ub + ua)
    u = mid[..., None] + half[..., None] * nodes
    rr = r[..., None]
    f = np.exp(-(rr / l) * np.exp(-u) - b * (rr / v) * np.cosh(u))
    out = half * (f @ weights) / (TWO_PI * l * v)
    if coherent:
        ta = r / v
        hit = (t0 < ta) & (t1 >= ta)
        out = out + np.where(hit, np.exp(-r / l - b * ta) / (TWO_PI * v * r), 0.0)
    return out


def window_energy(r, t0, t1, mean_free_path, velocity, absorption=0.0, coherent=True):
    """Eq. 2 integrated over time from t0 to t1 (s/m^2); the coherent delta counts when t0 < r/v <= t1.

    r (m, > 0), t0, t1 (s) broadcast. Exact (closed form via E1) without absorption; with absorption a
    24-point Gauss-Legendre rule in u = arccosh(v t / r), where the integrand is smooth.
    """
    l, v, b = check_params(mean_free_path, velocity, absorption)
    scalar = all(np.ndim(a) == 0 for a in (r, t0, t1))
    r = np.abs(np.asarray(r, float))
    if np.any(r <= 0):
        raise ValueError("window_energy needs distances r > 0 (the source point itself is singular)")
    t0 = np.asarray(t0, float)
    t1 = np.asarray(t1, float)
    if b == 0.0:
        out = cumulative_energy(r, t1, l, v, coherent) - cumulative_energy(r, t0, l, v, coherent)
    else:
        out = window_energy_gl(r, t0, t1, l, v, b, coherent)
    return _out(out, scalar)


def smoothed_energy_density(r, t, mean_free_path, velocity, window, absorption=0.0, coherent=True):
    """Eq. 2 averaged over a centred boxcar of `window` seconds: (1/T) int_{t-T/2}^{t+T/2} E dt' (1/m^2).

    This is the model that matches data smoothed by a centred moving average of T seconds (a moving
    average of N samples spaced dt is a boxcar of T = N dt over the cell averages). The coherent
    delta is included unless coherent=False.
    """
    window = float(window)
    if not window > 0:
        raise ValueError(f"window must be a positive duration in s, got {window!r}")
    t = np.asarray(t, float)
    e = window_energy(r, t - 0.5 * window, t + 0.5 * window, mean_free_path, velocity, absorption, coherent)
    return e / window


# --------------------------------------------------------------------------------------------------
# Bounded media: the method of images


def box_images(receiver, source, box, max_distance):
    """Images of `source` in the rectangle [0, W] x [0, H] within `max_distance` (m) of `receiver`.

    Returns (distance [k] in m, reflections [k] int), the direct path included (0 reflections).
    Images: x_m = m W + (x_s if m even else W - x_s), likewise in y; |m| + |n| wall reflections.
    """
    width, height = (float(x) for x in box)
    xs, ys = (float(x) for x in source)
    xr, yr = (float(x) for x in receiver)
    if not (width > 0 and height > 0):
        raise ValueError(f"box must be (width, height) > 0 in m, got {box!r}")
    for name, (x, y) in (("source", (xs, ys)), ("receiver", (xr, yr))):
        if not (0 <= x <= width and 0 <= y <= height):
            raise ValueError(f"{name} ({x:g}, {y:g}) m lies outside the box [0, {width:g}] x [0, {height:g}] m")
    mx = int(math.ceil(max_distance / width)) + 1
    my = int(math.ceil(max_distance / height)) + 1
    m = np.arange(-mx, mx + 1)
    n = np.arange(-my, my + 1)
    x_img = m * width + np.where(m % 2 == 0, xs, width - xs)
    y_img = n * height + np.where(n % 2 == 0, ys, height - ys)
    dist = np.hypot(xr - x_img[:, None], yr - y_img[None, :])
    refl = np.abs(m)[:, None] + np.abs(n)[None, :]
    keep = dist <= max_distance
    return dist[keep], refl[keep]


def box_energy_density(receiver, t, mean_free_path, velocity, source, box, reflectivity=1.0,
                       absorption=0.0, window=None, coherent=True):
    """Eq. 2 in a rectangle with specular walls, by the method of images (1/m^2).

    receiver, source: (x, y) in m inside box = (width, height) m, corner at the origin. t [nt] (s).
    Each wall reflection multiplies an image by `reflectivity` (energy ratio, 0..1). Only images that
    the front has reached (distance <= v max(t)) are summed. window=None: the diffuse term at the
    sample times (point values); window=T (s): the boxcar average of `smoothed_energy_density`,
    coherent deltas included unless coherent=False. With reflectivity 1 and no absorption the energy
    tends to 1 / (width * height) at late times.
    """
    l, v, b = check_params(mean_free_path, velocity, absorption)
    scalar = np.ndim(t) == 0
    t = np.atleast_1d(np.asarray(t, float))
    reach = v * (t.max() + (0.5 * float(window) if window else 0.0))
    dist, refl = box_images(receiver, source, box, reach)
    weight = float(reflectivity) ** refl
    out = np.zeros(t.shape)
    chunk = max(1, int(2e6 // max(t.size, 1)))
    for i in range(0, dist.size, chunk):
        d = dist[i:i + chunk, None]
        if window is None:
            e = energy_density(d, t[None, :], l, v, b)
        else:
            e = smoothed_energy_density(np.maximum(d, 1e-300), t[None, :], l, v, window, b, coherent)
        out += weight[i:i + chunk] @ e
    return _out(out[0], True) if scalar else out
