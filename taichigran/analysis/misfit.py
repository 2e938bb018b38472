"""The forward problem of the inversion: the samples fitted, the envelopes modelled as sums of Eq. 2,
and their log misfit.

A trace (one receiver, or several whose energies were averaged) is modelled as sum_j w_j Ebar(d_j, t):
Ebar is Eq. 2 (`taichigran.analysis.rte`) averaged over the boxcar that smooths the data (N samples of
dt s; the front singularity integrated exactly), d_j (m) the distance of each receiver from the source
or, in a box, from each of the source's images, w_j the averaging weight times the wall reflectivity to
the power of the image's reflections (docs/model.md, "Method of images"). `Misfit` compares ln data
with ln model, the source terms ln W (and an absorption b, 1/s) solved linearly for each trial mean free
path l (m): variable projection (docs/model.md, "Variable projection"). The data are smoothed by the
same N-sample boxcar and decimated to 4 samples per window (`fit_samples`).
"""
from __future__ import annotations

import math

import numpy as np

from taichigran.analysis.envelope import moving_average
from taichigran.analysis.rte import box_images, cumulative_energy, window_energy_gl

_TINY = 1e-300          # floor of the model before its logarithm


def check_samples(t, energy):
    """t [nt] (s) uniform and increasing, energy as [n_traces, nt]; returns (t, energy, dt)."""
    t = np.asarray(t, float)
    E = np.asarray(energy, float)
    if E.ndim == 1:
        E = E[None, :]
    if E.ndim != 2:
        raise ValueError("energy must be [nt] or [n_traces, nt]")
    if t.ndim != 1 or t.size < 4 or E.shape[1] != t.size:
        raise ValueError(f"t [nt] and energy [..., nt] must match (got {t.shape} and {E.shape})")
    dt = float(np.mean(np.diff(t)))
    if not dt > 0 or np.max(np.abs(np.diff(t) - dt)) > 1e-6 * dt + 1e-15:
        raise ValueError("t must be uniformly spaced and increasing")
    return t, E, dt


def fit_samples(t, E, dt, n_smooth, front, window, n_linear):
    """The samples fitted: (times [n] s, log smoothed energy [n_traces, n], warnings).

    Smoothed by the N-sample moving average, inside the window (default: from the front at `front` s
    plus half the smoothing window to the end), where every trace is positive; every stride-th sample,
    4 per smoothing window (smoothed samples are correlated over N samples).
    """
    T = n_smooth * dt
    if window is None:
        window = (float(front + 0.5 * T + dt), float(t[-1]))
    t0, t1 = (float(x) for x in window)
    if not t1 > t0:
        raise ValueError(f"fit window ({t0:g}, {t1:g}) s is empty")
    smooth = moving_average(E, n_smooth)
    sel = (t >= t0) & (t <= t1) & np.all(np.isfinite(smooth), axis=0)
    pos = np.all(smooth > 0, axis=0)
    warn = []
    dropped = int(np.sum(sel & ~pos))
    sel &= pos
    if dropped:
        warn.append(f"{dropped} samples with non-positive smoothed energy left out of the fit")
    n = int(sel.sum())
    if n < n_linear + 3:
        raise ValueError(f"only {n} usable samples in the fit window ({t0:g}, {t1:g}) s")
    keep = np.flatnonzero(sel)[::sample_stride(n_smooth)]
    return t[keep], np.log(smooth[:, keep]), warn


def sample_stride(n_smooth):
    """Fit every stride-th sample: 4 per smoothing window of n_smooth samples."""
    return max(1, n_smooth // 4)


def trace_geometry(n_traces, velocity, t_max, distance, source, receiver, box, reflectivity):
    """(geometry, direct, kind): per trace the (distances [k] m, weights [k]) of the free-space
    responses it sums, the shortest direct distance of each trace [n_traces] (m), and "free" or "box".

    Free space: `distance` (m, scalar or one per trace; an entry may be an array of receivers averaged).
    Box: `source`, `receiver` ((x, y) m, one per trace or [k, 2] per averaged trace) and `box`
    ((width, height) m), the images the front reaches by t_max (s) at `velocity` (m/s), each weighted
    by `reflectivity` to the power of its wall reflections.
    """
    if distance is not None:
        return _free_geometry(n_traces, distance)
    if source is None or receiver is None or box is None:
        raise ValueError("give distance= (free space) or source=, receiver= and box= (box model)")
    return _box_geometry(n_traces, velocity * t_max, source, receiver, box, reflectivity)


def _free_geometry(n_traces, distance):
    geo, direct = [], []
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


def _box_geometry(n_traces, reach, source, receiver, box, reflectivity):
    geo, direct = [], []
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
            d, refl = box_images(xy, source, box, reach)
            ds.append(d)
            ws.append(float(reflectivity) ** refl / rk.shape[0])
            dmin = min(dmin, float(np.hypot(*(xy - np.asarray(source, float)))))
        d = np.concatenate(ds)
        if np.any(d <= 0):
            raise ValueError("a receiver coincides with the source or one of its images")
        geo.append((d, np.concatenate(ws)))
        direct.append(dmin)
    return geo, np.array(direct), "box"


class Misfit:
    """Log-energy misfit of one or several traces against a sum of free-space responses.

    Each trace k is modelled as sum_j w_kj Ebar(d_kj, t) where Ebar is Eq. 2 averaged over the data's
    smoothing boxcar (N samples of dt): one distance for a free-space receiver, the images for a box,
    several receivers averaged for a ring. The linear unknowns (ln W per fit or per trace, b) are the
    columns of A; Q spans them, so r - Q Q^T r is the residual with them solved (variable projection).
    """

    def __init__(self, t_fit, dt, n_smooth, y, geometry, velocity, fit_absorption, common_source,
                 cumulative=None):
        self.t = t_fit                  # [n] s
        # int_0^t G dt' of the transport model (s/m^2): Eq. 2's closed form, or a tabulated one with
        # the same signature (transport_mc.ElasticGreen.cumulative)
        self.cumulative = cumulative or cumulative_energy
        self.dt = dt
        self.n_smooth = n_smooth
        self.y = y                      # [n_traces, n] log data
        self.geometry = geometry        # list of (distances [k] m, weights [k])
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
        self.b0 = 0.0   # absorption (1/s) applied inside the smoothing window (taichigran.analysis.inversion)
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
                    acc += w[i:i + chunk] @ self.cumulative(dd, edges[None, :], l, self.v)
                else:
                    cells = window_energy_gl(dd, edges[None, :-1], edges[None, 1:], l, self.v, b0, points=8)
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


def autocorrelation_time(res, n_traces):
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
