"""Two-dimensional radiative transfer (paper Section 2.1, Eqs. 2-4) and the mean-free-path inversion.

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
(PHYSICS.md, bounded media). `fit` inverts envelopes for l by variable projection (Qopen's method).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import optimize, special, stats

from taichigran.analysis.envelope import moving_average, smoothing_samples

TWO_PI = 2.0 * math.pi
_GL_NODES, _GL_WEIGHTS = np.polynomial.legendre.leggauss(24)
_GL8 = np.polynomial.legendre.leggauss(8)     # for the short spans between window edges
_TINY = 1e-300


def _check_params(mean_free_path, velocity, absorption=0.0):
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
    l, v, b = _check_params(mean_free_path, velocity, absorption)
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
    l, v, b = _check_params(mean_free_path, velocity, absorption)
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
    l, v, b = _check_params(mean_free_path, velocity, absorption)
    scalar = np.ndim(t) == 0
    t = np.asarray(t, float)
    out = np.where(t >= 0, np.exp(-v * np.maximum(t, 0) / l - b * np.maximum(t, 0)), 0.0)
    return _out(out, scalar)


def _cumulative_free(r, t, l, v, coherent=True):
    """int_0^t E(r, t') dt' without absorption (s/m^2); r > 0. Broadcasting arrays."""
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


def _window_gl(r, t0, t1, l, v, b, coherent=True, rule=None):
    """int_{t0}^{t1} E dt with absorption by Gauss-Legendre in u, t = (r / v) cosh u."""
    nodes, weights = rule if rule is not None else (_GL_NODES, _GL_WEIGHTS)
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
    l, v, b = _check_params(mean_free_path, velocity, absorption)
    scalar = all(np.ndim(a) == 0 for a in (r, t0, t1))
    r = np.abs(np.asarray(r, float))
    if np.any(r <= 0):
        raise ValueError("window_energy needs distances r > 0 (the source point itself is singular)")
    t0 = np.asarray(t0, float)
    t1 = np.asarray(t1, float)
    if b == 0.0:
        out = _cumulative_free(r, t1, l, v, coherent) - _cumulative_free(r, t0, l, v, coherent)
    else:
        out = _window_gl(r, t0, t1, l, v, b, coherent)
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
    l, v, b = _check_params(mean_free_path, velocity, absorption)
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


# --------------------------------------------------------------------------------------------------
# Inversion


@dataclass(frozen=True, eq=False)
class Fit:
    """Result of `fit`. Lengths in m, times in s, absorption in 1/s.

    mean_free_path is NaN (and interval (NaN, NaN)) when there is no result: the optimum ran to a
    search bound (`at_bound`; `best` keeps where it stopped), or no multiple scattering is resolved
    (flag "no_scattering": the best l exceeds the distance and the interval reaches 10 times it or
    the search bound). misfit is the rms of the log-energy
    residual (natural log units). `flags` are short codes, `warnings` the sentences to show a user.
    """

    mean_free_path: float
    interval: tuple
    absorption: float
    absorption_interval: tuple
    misfit: float
    at_bound: bool
    model: str
    velocity: float
    window: tuple
    smoothing: float
    n_points: int
    n_independent: float
    best: float
    bounds: tuple
    log_source: tuple
    warnings: tuple = ()
    flags: tuple = ()
    velocity_interval: tuple | None = None
    profile: tuple = field(default=(), repr=False)      # (l grid [m], misfit sum of squares)
    t: np.ndarray = field(default=None, repr=False)     # fit sample times [n] (s)
    data: np.ndarray = field(default=None, repr=False)  # smoothed data [n_traces, n] (as given)
    model_curve: np.ndarray = field(default=None, repr=False)  # fitted model [n_traces, n]

    @property
    def ok(self) -> bool:
        """True when there is a mean free path to report (not at a bound, scattering resolved)."""
        return not self.at_bound and math.isfinite(self.mean_free_path)

    def to_dict(self) -> dict:
        """JSON-ready summary (NaN and inf become None)."""
        def num(x):
            return None if x is None or not math.isfinite(x) else float(x)
        return {
            "mean_free_path": num(self.mean_free_path),
            "interval": [num(self.interval[0]), num(self.interval[1])],
            "absorption": num(self.absorption),
            "absorption_interval": [num(x) for x in self.absorption_interval],
            "misfit": num(self.misfit),
            "at_bound": bool(self.at_bound),
            "best": num(self.best),
            "bounds": [num(x) for x in self.bounds],
            "model": self.model,
            "velocity": num(self.velocity),
            "velocity_interval": None if self.velocity_interval is None
            else [num(x) for x in self.velocity_interval],
            "window": [num(x) for x in self.window],
            "smoothing": num(self.smoothing),
            "n_points": int(self.n_points),
            "n_independent": num(self.n_independent),
            "log_source": [num(x) for x in self.log_source],
            "flags": list(self.flags),
            "warnings": list(self.warnings),
        }


class _Problem:
    """Log-energy misfit of one or several traces against a sum of free-space responses.

    Each trace k is modelled as sum_j w_kj Ebar(d_kj, t) where Ebar is Eq. 2 averaged over the data's
    smoothing boxcar (N samples of dt): one distance for a free-space receiver, the images for a box,
    several receivers averaged for a ring.
    """

    def __init__(self, t_fit, dt, n_smooth, y, geometry, velocity, fit_absorption, common_source):
        self.t = t_fit
        self.dt = dt
        self.n_smooth = n_smooth
        self.y = y                      # [n_traces, n] log data
        self.geometry = geometry        # list of (distances [k], weights [k])
        self.v = velocity
        n_tr, n = y.shape
        cols = []
        if common_source:
            cols.append(np.ones(n_tr * n))
        else:
            for k in range(n_tr):
                c = np.zeros((n_tr, n))
                c[k] = 1.0
                cols.append(c.ravel())
        if fit_absorption:
            cols.append(-np.tile(t_fit, n_tr))
        self.A = np.stack(cols, axis=1)
        self.Q, _ = np.linalg.qr(self.A)
        self.p = self.A.shape[1]
        self.T = n_smooth * dt
        self.b0 = 0.0   # absorption (1/s) applied inside the smoothing window (see fit)
        # window edges lie on the half-sample grid; keep each needed edge once
        e0 = t_fit[0] - 0.5 * self.T
        i_lo = np.rint((t_fit - 0.5 * self.T - e0) / dt).astype(int)
        need = np.unique(np.concatenate([i_lo, i_lo + n_smooth]))
        self.edges = (e0 + dt * need, np.searchsorted(need, i_lo), np.searchsorted(need, i_lo + n_smooth))

    def model(self, l):
        """Smoothed model [n_traces, n] (1/m^2) for mean free path l."""
        out = np.empty(self.y.shape)
        # boxcar over [t - T/2, t + T/2]: cumulative energy on the grid of window edges (spacing dt,
        # shared by neighbouring windows), differenced N samples apart
        # (with absorption b0 inside the window: exp(b0 t) int G exp(-b0 t') dt', cell by cell)
        edges, i_lo, i_hi = self.edges
        b0 = self.b0
        # an image at distance d adds at most exp(-d^2 / (2 l v t)) (diffuse) and exp(-d / l)
        # (coherent) to the sum: beyond d^2 = 120 l v t_max both are below e^-60, left out
        d_keep = math.sqrt(120.0 * l * self.v * edges[-1])
        for k, (d, w) in enumerate(self.geometry):
            if d.size > 1 and d.max() > d_keep:
                near = d <= d_keep
                d, w = d[near], w[near]
            acc = np.zeros(edges.size)
            chunk = max(1, int((1e6 if b0 == 0 else 1.5e5) // edges.size))
            for i in range(0, d.size, chunk):
                dd = d[i:i + chunk, None]
                if b0 == 0:
                    acc += w[i:i + chunk] @ _cumulative_free(dd, edges[None, :], l, self.v)
                else:
                    cells = _window_gl(dd, edges[None, :-1], edges[None, 1:], l, self.v, b0, rule=_GL8)
                    acc[1:] += w[i:i + chunk] @ np.cumsum(cells, axis=1)
            out[k] = (acc[i_hi] - acc[i_lo]) / self.T
            if b0:
                out[k] *= np.exp(b0 * self.t)
        return out

    def residual(self, l):
        m = np.log(np.maximum(self.model(l), _TINY))
        r = (self.y - m).ravel()
        return r - self.Q @ (self.Q.T @ r), m

    def misfit(self, log_l):
        r, _ = self.residual(math.exp(log_l))
        return float(r @ r)

    def linear(self, l):
        m = np.log(np.maximum(self.model(l), _TINY))
        theta, *_ = np.linalg.lstsq(self.A, (self.y - m).ravel(), rcond=None)
        return theta, m


def _autocorrelation_time(res, n_traces):
    """Integrated autocorrelation time (samples) of the residual, averaged over traces."""
    taus = []
    for r in res.reshape(n_traces, -1):
        r = r - r.mean()
        n = r.size
        var = r @ r
        if n < 4 or var <= 0:
            taus.append(1.0)
            continue
        f = np.fft.rfft(r, 2 * n)
        acf = np.fft.irfft(f * np.conj(f))[:n] / var
        tau = 1.0
        for k in range(1, n // 2):
            if acf[k] <= 0:
                break
            tau += 2 * acf[k]
        taus.append(min(tau, n / 3))
    return float(np.mean(taus))


def _as_traces(energy):
    e = np.asarray(energy, float)
    if e.ndim == 1:
        e = e[None, :]
    if e.ndim != 2:
        raise ValueError("energy must be [nt] or [n_traces, nt]")
    return e


def _geometry(n_traces, velocity, t_max, distance, source, receiver, box, reflectivity):
    """List of (distances, weights) per trace, and the direct distance of each trace."""
    geo, direct = [], []
    if distance is not None:
        d = distance
        if isinstance(d, (int, float, np.number)) or (isinstance(d, np.ndarray) and d.ndim == 0):
            d = [float(d)] * n_traces
        elif isinstance(d, np.ndarray) and d.ndim == 1 and n_traces == 1 and d.size > 1:
            d = [d]
        if len(d) != n_traces:
            raise ValueError(f"{len(d)} distances for {n_traces} traces")
        for dk in d:
            dk = np.atleast_1d(np.asarray(dk, float))
            if np.any(dk <= 0):
                raise ValueError("distances must be > 0 m")
            geo.append((dk, np.full(dk.size, 1.0 / dk.size)))
            direct.append(float(dk.min()))
        return geo, np.array(direct), "free"
    if source is None or receiver is None or box is None:
        raise ValueError("give distance= (free space) or source=, receiver= and box= (box model)")
    rec = receiver
    if isinstance(rec, (list, tuple)) and len(rec) == 2 and all(np.ndim(x) == 0 for x in rec):
        rec = [rec] * n_traces
    elif isinstance(rec, np.ndarray):
        if rec.ndim == 1:
            rec = [rec] * n_traces
        elif rec.ndim == 2 and n_traces == 1 and rec.shape[0] != 1:
            rec = [rec]
    if len(rec) != n_traces:
        raise ValueError(f"{len(rec)} receivers for {n_traces} traces")
    for rk in rec:
        rk = np.asarray(rk, float).reshape(-1, 2)
        ds, ws, dmin = [], [], math.inf
        for xy in rk:
            d, refl = box_images(xy, source, box, velocity * t_max)
            ds.append(d)
            ws.append(float(reflectivity) ** refl / rk.shape[0])
            dmin = min(dmin, float(np.hypot(*(xy - np.asarray(source, float)))))
        d = np.concatenate(ds)
        if np.any(d <= 0):
            raise ValueError("a receiver coincides with the source or one of its images")
        geo.append((d, np.concatenate(ws)))
        direct.append(dmin)
    return geo, np.array(direct), "box"


def fit(t, energy, *, velocity, distance=None, source=None, receiver=None, box=None, window=None,
        smoothing=None, fit_absorption=False, reflectivity=1.0, bounds=None, common_source=True,
        confidence=0.95) -> Fit:
    """Invert energy envelopes for the scattering mean free path with Eq. 2.

    t [nt] (s, uniform spacing dt); energy [nt] or [n_traces, nt] (any unit: the source strength W
    is fitted), raw (unsmoothed) envelopes: they are smoothed here by a centred moving average of
    `smoothing` s (rounded to an odd number N of samples; None: no smoothing) and the model by the
    identical boxcar of N dt, so data and model are smoothed alike (the model's front singularity is
    integrated exactly). Geometry: `distance` (m, scalar or one per trace; an entry may be an array
    of receivers whose energies were averaged) for free space, or `source`, `receiver` ((x, y) m, one
    per trace or [k, 2] per averaged trace) and `box` ((width, height) m, corner at the origin, walls
    of energy `reflectivity`) for the method of images. `velocity` (m/s) is the transport velocity;
    a pair (v_low, v_high) fits it too (then the window default uses v_low).

    window (t0, t1) s: the samples fitted; default from the front at the farthest receiver plus half
    the smoothing window (the coherent spike excluded) to the end of the record. Points where the
    smoothed data are not positive are dropped.

    Method (variable projection, as Qopen): residual ln E_data - ln W - ln E_model(l) + b t; ln W (one
    per fit with common_source, else one per trace) and, with fit_absorption, b (1/s) are solved by
    linear least squares for each trial l, and the misfit (sum of squared log residuals) is minimised
    over ln l: a 41-point scan of `bounds` (default 1e-3 of the shortest distance to 100 times the
    longest of distance and v * window length) and a bounded Brent search around the best point. The
    interval is where the misfit stays below S_min + chi2_1(confidence) s^2 tau, with s^2 the residual
    variance and tau the residual's integrated autocorrelation time (correlated samples count once).
    An optimum within 2 % (in l) of a bound is at_bound: no result (NaN), flagged. Flags: at_bound,
    no_scattering (upper bound, or l > distance with an interval reaching 10 times the distance: no
    result either), single_scattering (l > distance), short_window (< 3 mean free times or < 5
    smoothing windows), interval_open, poorly_constrained (interval wider than a factor 2),
    multiple_minima, negative_absorption; with a fitted velocity also velocity_fitted,
    velocity_at_bound (no result), velocity_unconstrained.
    """
    t = np.asarray(t, float)
    E = _as_traces(energy)
    if t.ndim != 1 or t.size < 4 or E.shape[1] != t.size:
        raise ValueError(f"t [nt] and energy [..., nt] must match (got {t.shape} and {E.shape})")
    dt = float(np.mean(np.diff(t)))
    if not dt > 0 or np.max(np.abs(np.diff(t) - dt)) > 1e-6 * dt + 1e-15:
        raise ValueError("t must be uniformly spaced and increasing")
    if np.ndim(velocity) == 1 or isinstance(velocity, tuple):
        return _fit_velocity(t, E, tuple(float(x) for x in velocity), distance=distance, source=source,
                             receiver=receiver, box=box, window=window, smoothing=smoothing,
                             fit_absorption=fit_absorption, reflectivity=reflectivity, bounds=bounds,
                             common_source=common_source, confidence=confidence)
    v = float(velocity)
    _check_params(1.0, v)
    n_smooth = smoothing_samples(smoothing, dt)
    T = n_smooth * dt
    geo, direct, kind = _geometry(E.shape[0], v, t[-1] + T, distance, source, receiver, box, reflectivity)
    if window is None:
        window = (float(direct.max() / v + 0.5 * T + dt), float(t[-1]))
    t0, t1 = (float(x) for x in window)
    if not t1 > t0:
        raise ValueError(f"fit window ({t0:g}, {t1:g}) s is empty")
    smooth = moving_average(E, n_smooth)
    sel = (t >= t0) & (t <= t1) & np.all(np.isfinite(smooth), axis=0)
    pos = np.all(smooth > 0, axis=0)
    warn, flags = [], []
    dropped = int(np.sum(sel & ~pos))
    sel &= pos
    if dropped:
        warn.append(f"{dropped} samples with non-positive smoothed energy left out of the fit")
    n = int(sel.sum())
    p_lin = (1 if common_source else E.shape[0]) + int(bool(fit_absorption))
    if n < p_lin + 3:
        raise ValueError(f"only {n} usable samples in the fit window ({t0:g}, {t1:g}) s")
    # smoothed samples are correlated over N samples: fit every stride-th (4 per smoothing window)
    stride = max(1, n_smooth // 4)
    keep = np.flatnonzero(sel)[::stride]
    tf = t[keep]
    y = np.log(smooth[:, keep])
    prob = _Problem(tf, dt, n_smooth, y, geo, v, fit_absorption, common_source)

    if bounds is None:
        bounds = (1e-3 * direct.min(), 1e2 * max(direct.max(), v * (tf[-1] - tf[0])))
    lo, hi = math.log(bounds[0]), math.log(bounds[1])
    grid = np.linspace(lo, hi, 41)

    def search():
        s_grid = np.array([prob.misfit(x) for x in grid])
        k = int(np.nanargmin(s_grid))
        res = optimize.minimize_scalar(prob.misfit, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]),
                                       method="bounded", options={"xatol": 1e-9})
        x_best, s_min = float(res.x), float(res.fun)
        if s_grid[k] < s_min:
            x_best, s_min = float(grid[k]), float(s_grid[k])
        return s_grid, k, x_best, s_min

    s_grid, k, x_best, s_min = search()
    if fit_absorption:
        # the linear term -b t treats absorption as constant over a smoothing window; put the fitted
        # b inside the window integral and refit until it settles (exact for the smoothed model)
        for _ in range(3):
            b_now = float(prob.linear(math.exp(x_best))[0][-1])
            if n_smooth == 1 or b_now <= 0 or abs(b_now - prob.b0) <= 1e-4 * b_now:
                break
            prob.b0 = b_now
            s_grid, k, x_best, s_min = search()
    l_best = math.exp(x_best)
    at_lo = x_best - lo < 0.02
    at_hi = hi - x_best < 0.02

    r_best, _ = prob.residual(l_best)
    # a boxcar of N samples correlates the residual over at least N samples
    tau = max(_autocorrelation_time(r_best, E.shape[0]), n_smooth / stride)
    dof = max(y.size - prob.p - 1, 1)
    s2 = s_min / dof
    delta = stats.chi2.ppf(confidence, 1) * s2 * tau + 1e-12 * max(s_min, 1e-30)
    level = s_min + max(delta, 1e-24)

    def side(direction):
        idx = k
        while 0 <= idx + direction < grid.size:
            idx += direction
            if s_grid[idx] > level:
                inner = x_best if abs(grid[idx] - x_best) > 0 else grid[idx - direction]
                try:
                    return math.exp(optimize.brentq(lambda x: prob.misfit(x) - level, inner, grid[idx],
                                                    xtol=1e-5)), False
                except ValueError:
                    return math.exp(grid[idx]), False
        return math.exp(grid[-1] if direction > 0 else grid[0]), True

    (low, open_lo), (high, open_hi) = side(-1), side(+1)
    low, high = min(low, l_best), max(high, l_best)
    # other local minima of the scan that are nearly as good
    loc = [i for i in range(1, grid.size - 1) if s_grid[i] <= s_grid[i - 1] and s_grid[i] <= s_grid[i + 1]
           and abs(i - k) > 2 and s_grid[i] < level]
    theta, m_best = prob.linear(l_best)
    b_fit = float(theta[-1]) if fit_absorption else 0.0
    if fit_absorption:
        cov = np.linalg.inv(prob.A.T @ prob.A) * s2 * tau
        sb = math.sqrt(max(cov[-1, -1], 0.0)) * math.sqrt(stats.chi2.ppf(confidence, 1))
        b_int = (b_fit - sb, b_fit + sb)
    else:
        b_int = (0.0, 0.0)
    log_w = tuple(float(x) for x in theta[:prob.p - int(bool(fit_absorption))])
    misfit = math.sqrt(s_min / y.size)
    n_ind = y.shape[1] / tau
    duration = float(tf[-1] - tf[0])

    at_bound = bool(at_lo or at_hi)
    if at_hi:
        flags += ["at_bound", "no_scattering"]
        warn.append(f"no scattering detected: the fit ran to its upper bound (l > {bounds[1]:.3g} m); "
                    "the envelope shows no multiple scattering, so no mean free path is reported")
    elif at_lo:
        flags.append("at_bound")
        warn.append(f"the fit ran to its lower bound (l < {bounds[0]:.3g} m): the envelope does not look "
                    "like Eq. 2 (window before the arrivals, or noise); no mean free path is reported")
    elif l_best > direct.min() and (open_hi or high > 10 * direct.max()):
        at_bound = False
        flags.append("no_scattering")
        warn.append(f"no scattering detected: the best mean free path ({l_best:.3g} m) exceeds "
                    f"the distance ({direct.min():.3g} m) and the misfit allows l up to "
                    f"{'the search bound' if open_hi else f'{high:.3g} m'}; no mean free path is reported")
    else:
        if l_best > direct.min():
            flags.append("single_scattering")
            warn.append(f"mean free path {l_best:.3g} m exceeds the source-receiver distance "
                        f"{direct.min():.3g} m: single-scattering regime, l is poorly constrained")
        n_windows = (duration + dt) / T
        if duration < 3 * l_best / v or n_windows < 5:
            flags.append("short_window")
            warn.append(f"short fit window: {duration:.3g} s is {duration * v / l_best:.3g} mean free "
                        f"times and {n_windows:.3g} smoothing windows (want >= 3 and >= 5)")
        if open_lo or open_hi:
            flags.append("interval_open")
            warn.append("the misfit stays within the interval threshold up to a search bound: "
                        "the interval is open")
        if high / low > 2:
            flags.append("poorly_constrained")
            warn.append(f"interval spans a factor {high / low:.3g}: poorly constrained")
        if loc:
            flags.append("multiple_minima")
            warn.append("the misfit has other minima within the interval threshold: "
                        f"near l = {', '.join(f'{math.exp(grid[i]):.3g}' for i in loc)} m")
    if fit_absorption and b_fit < 0:
        flags.append("negative_absorption")
        warn.append(f"fitted absorption is negative ({b_fit:.3g} 1/s): energy decays slower than Eq. 2 "
                    "allows (boundary reflections? wrong velocity?)")

    no_result = at_bound or "no_scattering" in flags
    return Fit(
        mean_free_path=math.nan if no_result else l_best,
        interval=(math.nan, math.nan) if no_result else (low, high),
        absorption=b_fit, absorption_interval=b_int, misfit=misfit, at_bound=at_bound, model=kind,
        velocity=v, window=(float(tf[0]), float(tf[-1])), smoothing=T if n_smooth > 1 else 0.0,
        n_points=int(y.size), n_independent=float(n_ind), best=l_best, bounds=tuple(bounds),
        log_source=log_w, warnings=tuple(warn), flags=tuple(flags),
        profile=(np.exp(grid), s_grid), t=tf, data=np.exp(y),
        model_curve=np.exp(m_best + (np.asarray([theta[0]]) if common_source else theta[:E.shape[0], None])
                           - (b_fit * tf if fit_absorption else 0.0)),
    )


def _fit_velocity(t, E, vbounds, *, window, smoothing, **kw):
    """Fit l and v: bounded search over ln v of the profile misfit min_l S(l, v) (same samples)."""
    v_lo, v_hi = vbounds
    if not 0 < v_lo < v_hi:
        raise ValueError(f"velocity bounds must be 0 < low < high m/s, got {vbounds}")
    if window is None:
        probe = fit(t, E, velocity=v_lo, window=None, smoothing=smoothing, **kw)
        window = (probe.window[0], float(t[-1]))
    cache = {}

    def run(x):
        if x not in cache:
            cache[x] = fit(t, E, velocity=math.exp(x), window=window, smoothing=smoothing, **kw)
        return cache[x]

    def score(x):
        return run(x).misfit

    grid = np.linspace(math.log(v_lo), math.log(v_hi), 9)
    vals = [score(x) for x in grid]
    k = int(np.argmin(vals))
    res = optimize.minimize_scalar(score, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, 8)]),
                                   method="bounded", options={"xatol": 1e-4})
    best = run(float(res.x))
    x_best = float(res.x)
    if vals[k] < best.misfit:
        x_best = float(grid[k])
        best = run(x_best)
    # velocity interval from the misfit profile (same threshold as for l: chi2_1 s^2 tau)
    n = best.n_points
    conf = kw.get("confidence", 0.95)
    s_min = best.misfit ** 2 * n
    level = s_min * (1 + stats.chi2.ppf(conf, 1) * (n / best.n_independent) / max(n - 3, 1)) + 1e-24

    def excess(x):
        return score(x) ** 2 * n - level

    ends, open_end = [], False
    for direction, edge in ((-1, 0), (+1, grid.size - 1)):
        outside = [i for i in (range(k - 1, -1, -1) if direction < 0 else range(k + 1, grid.size))
                   if excess(grid[i]) > 0]
        if outside:
            try:
                ends.append(math.exp(optimize.brentq(excess, x_best, grid[outside[0]], xtol=1e-4)))
            except ValueError:
                ends.append(math.exp(grid[outside[0]]))
        else:
            ends.append(math.exp(grid[edge]))
            open_end = True
    warn, flags = list(best.warnings), list(best.flags) + ["velocity_fitted"]
    at_bound = best.at_bound
    lo_b, hi_b = math.log(v_lo), math.log(v_hi)
    if x_best - lo_b < 0.02 or hi_b - x_best < 0.02:
        flags.append("velocity_at_bound")
        warn.append(f"the fitted velocity ran to a bound of ({v_lo:.4g}, {v_hi:.4g}) m/s: no result")
        at_bound = True
    elif open_end:
        flags.append("velocity_unconstrained")
        warn.append("the misfit barely changes with the velocity over the range searched: the data "
                    "constrain v l, not v and l apart")
    lbest = best.mean_free_path if not at_bound else math.nan
    return Fit(**{**best.__dict__, "warnings": tuple(warn), "flags": tuple(flags), "at_bound": at_bound,
                  "mean_free_path": lbest, "interval": best.interval if not at_bound else (math.nan, math.nan),
                  "velocity_interval": (min(ends[0], best.velocity), max(ends[1], best.velocity))})


# --------------------------------------------------------------------------------------------------
# Figure 1 and the `rte` verb
