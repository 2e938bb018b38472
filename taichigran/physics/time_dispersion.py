"""Exact time-dispersion transforms of the leapfrog scheme (Koene et al. 2018, GJI 213, 169-180;
derivation in docs/time_dispersion.md).

The solver steps a linear model by u_{n+1} - 2 u_n + u_{n-1} = dt^2 M^-1 (-K u_n + f_n). Every mode then
responds at the discrete angular frequency w~ exactly as the time-continuous model responds at

    W(w~) = (2 / dt) sin(w~ dt / 2)            (rad/s), w~ in [0, pi / dt] -> W in [0, 2 / dt].

Forward transform (before the run): the source table f_n whose spectrum at w~ is the true source
spectrum at W(w~). Inverse transform (after the run): the true trace spectrum at w is the recorded one
at w~(w) = (2 / dt) arcsin(w dt / 2), divided by cos(w~ dt / 2) for the solver's trace (the mean of the
two half-step velocities). The inverse is band-limited by a smooth taper between the model's highest
frequency omega_max (above it no mode exists) and 2 / dt (above it the scheme has no W); what the
true trace holds above 2 / dt, the evanescent response to the source there, is lost.

Units: t, dt, delay in s; w, W, omega_max in rad/s; spectra as dt sum_n x_n exp(-i w t_n) (unit of x
times s). Traces [..., nt] with the time axis last.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

SILENT = 1e-13                         # of its peak: the source's spectrum above its band is nothing
CHUNK = 16     # traces transformed at a time: 192 traces' first call 6-8 against 12-31 ms (docs/time_dispersion.md)


def warped(omega_tilde, dt: float):
    """W(w~) = (2 / dt) sin(w~ dt / 2): the continuous frequency that the scheme computes at w~."""
    return 2 / dt * np.sin(np.asarray(omega_tilde) * dt / 2)


def unwarped(omega, dt: float):
    """w~(w) = (2 / dt) arcsin(w dt / 2), the inverse of `warped` for 0 <= w <= 2 / dt."""
    return 2 / dt * np.arcsin(np.clip(np.asarray(omega) * dt / 2, -1.0, 1.0))


def ricker_spectrum(omega, frequency: float, delay: float = 0.0):
    """Fourier transform of the Ricker r(t - delay) of physics/wavelet.py:
    R(w) = sqrt(pi) w^2 / (2 b^(3/2)) exp(-w^2 / 4b) exp(-i w delay), b = (pi f)^2 (s)."""
    w = np.asarray(omega, float)
    b = (math.pi * frequency) ** 2
    return math.sqrt(math.pi) * w ** 2 / (2 * b ** 1.5) * np.exp(-w ** 2 / (4 * b) - 1j * w * delay)


def band_taper(omega_tilde, dt: float, omega_max: float, start: float = 0.0):
    """Smooth (C-infinity) step in w~: 1 up to w~(omega_max) + start (pi / dt - w~(omega_max)),
    0 from pi / dt on."""
    lo, hi = unwarped(omega_max, dt), math.pi / dt
    lo += start * (hi - lo)
    return smooth_step((np.asarray(omega_tilde, float) - lo) / max(hi - lo, 1e-300))


def smooth_step(x):
    """1 for x <= 0, 0 for x >= 1, C-infinity between: e^(-1/(1-x)) / (e^(-1/(1-x)) + e^(-1/x))."""
    x = np.clip(np.asarray(x, float), 0.0, 1.0)
    with np.errstate(divide="ignore", over="ignore"):
        a = np.where(x < 1, np.exp(-1 / np.maximum(1 - x, 1e-300)), 0.0)
        b = np.where(x > 0, np.exp(-1 / np.maximum(x, 1e-300)), 0.0)
    return a / (a + b)


def dtft(x: np.ndarray, dt: float, omega: np.ndarray, t0: float = 0.0, spread: int = 10) -> np.ndarray:
    """X(w) = dt sum_n x_n exp(-i w (t0 + n dt)) at any frequencies w [K] for x [..., nt] (`Gridding`)."""
    x = np.asarray(x, float)
    rows = x.reshape(-1, x.shape[-1])
    return Gridding.of(x.shape[-1], dt, omega, t0, spread)(rows).T.reshape(x.shape[:-1] + (len(omega),))


@dataclass(frozen=True)
class Gridding:
    """The DTFT X(w) = dt sum_n x_n exp(-i w (t0 + n dt)) of records of nt samples at frequencies w [K],
    by Gaussian gridding (Greengard & Lee 2004, SIAM Rev. 46, 443-454): with m = n - nt/2, sum_m x_m
    e^{-i m th} = sum_m (x_m e^{tau m^2}) e^{-tau m^2} e^{-i m th}, and e^{-tau m^2} is the Fourier
    series of a Gaussian of th; so X is the FFT of the deconvolved samples (`pre`, each at index m of
    a twice longer record, m < 0 wrapped) smoothed by that Gaussian over 2 `spread` grid points about
    each th = w dt (`smooth`, a sparse [K, size] matrix), times `post`. Relative error about 1e-10."""
    size: int
    at: np.ndarray          # [nt] the index of sample n in the padded record: (n - nt/2) mod size
    pre: np.ndarray         # [nt] e^{tau m^2}
    smooth: sp.csr_matrix   # [K, size] the Gaussian's weights
    post: np.ndarray        # [K] complex: the Gaussian's scale, dt and the phase of t0 + m dt

    @classmethod
    def of(cls, nt: int, dt: float, omega: np.ndarray, t0: float = 0.0, spread: int = 10) -> Gridding:
        half, size = nt // 2, _fft_size(2 * nt)
        ratio = size / nt
        tau = math.pi * spread / (nt ** 2 * ratio * (ratio - 0.5))
        m = np.arange(nt) - half
        omega = np.asarray(omega, float)
        theta = np.mod(omega * dt, 2 * np.pi)
        near = np.floor(theta * size / (2 * np.pi)).astype(np.int64)[:, None] + np.arange(1 - spread, spread + 1)
        weight = np.exp(-(theta[:, None] - 2 * np.pi * near / size) ** 2 / (4 * tau))
        rows = np.arange(0, weight.size + 1, 2 * spread)                   # 2 spread weights a frequency
        smooth = sp.csr_matrix((weight.ravel(), np.mod(near, size).ravel(), rows), shape=(len(theta), size))
        post = dt * math.pi / (size * math.sqrt(math.pi * tau)) * np.exp(-1j * (theta * half + omega * t0))
        return cls(size, np.mod(m, size), np.exp(tau * m ** 2), smooth, post)

    def __call__(self, rows: np.ndarray) -> np.ndarray:
        """The spectra [K, m] (complex) of the records `rows` [m, nt]; best a few rows at a time
        (`CHUNK`): the FFT's grid then stays in cache."""
        padded = np.zeros((len(rows), self.size))
        padded[:, self.at] = rows * self.pre
        grid = np.ascontiguousarray(np.fft.fft(padded).T)         # [size, m]: re and im side by side
        return (self.smooth @ grid.view(float)).view(complex) * self.post[:, None]


@dataclass(frozen=True)
class TimeDispersion:
    """The forward and inverse transform of one run with a Ricker source of centre `frequency` (Hz)
    and `delay` (s): time step dt (s) and the model's highest angular frequency omega_max (rad/s,
    below 2 / dt). The run records `extra_steps` steps past the ones kept; `correct` returns those kept."""
    dt: float
    omega_max: float
    frequency: float
    delay: float
    taper_start: float = 0.5           # of the band w~(omega_max) .. pi / dt where the inverse taper starts
    tail_periods: float = 2.0          # source periods recorded past the kept steps, then tapered off
    pad: int = 8                       # zero-padding factor of the inverse transform

    @classmethod
    def of(cls, dt: float, omega_max: float, source) -> TimeDispersion:
        """The transforms for a run of step dt (s) of a model of highest frequency omega_max (rad/s)
        driven by a scene's Ricker `source` (its frequency and delay)."""
        return cls(dt, omega_max, source.frequency, source.delay)

    @property
    def damping_factor(self) -> float:
        """1 / cos(w~_0 dt / 2), w~_0 the discrete frequency of the source's centre (W(w~_0) = 2 pi f):
        the mid-step dashpot acts at W as c cos(w~ dt / 2), so a run scaled by this damps as c at
        the centre frequency (docs/time_dispersion.md, 'Where it is not exact'). The clamp only guards
        a source above the step's band, which a scene's checks refuse."""
        return 1 / math.sqrt(1 - min(math.pi * self.frequency * self.dt, 0.99) ** 2)

    @property
    def delay_steps(self) -> int:
        """n_d: the run's pre-warped wavelet is centred on step n_d = ceil(delay / dt)."""
        return math.ceil(self.delay / self.dt - 1e-9)

    @property
    def extra_steps(self) -> int:
        return self.delay_steps - math.floor(self.delay / self.dt) + math.ceil(
            self.tail_periods / (self.frequency * self.dt))

    def source_table(self, steps: int) -> np.ndarray:
        """Forward transform: the pre-warped Ricker f_n [steps] (dimensionless, peak about 1) at
        t_n = n dt, with spectrum R(W(w~)) exp(-i w~ n_d dt), R that of the zero-delay Ricker.
        R(W(w~)) is smooth and periodic in w~ and n_d is whole, so f_n needs no taper; f_n for n < 0
        is dropped (its size: docs/time_dispersion.md)."""
        n_fft = _fft_size(2 * (steps + self.delay_steps))
        wt = 2 * np.pi * np.fft.rfftfreq(n_fft, self.dt)
        pulse = np.fft.irfft(ricker_spectrum(warped(wt, self.dt), self.frequency), n_fft) / self.dt
        return np.roll(pulse, self.delay_steps)[:steps]       # centred on n = 0, moved to n_d

    def correct(self, traces: np.ndarray, steps: int, velocity: str = "mean") -> np.ndarray:
        """Inverse transform: the time-continuous traces [..., steps] at t_n = n dt from the recorded
        ones [..., nt], nt = steps + extra_steps. velocity "mean": the solver's trace
        (v_{n-1/2} + v_{n+1/2}) / 2 at t_n, spectrum cos(w~ dt / 2) V(W); "half": v_{n+1/2} at
        (n + 1/2) dt, spectrum V(W). Samples past `steps` are tapered off before transforming."""
        x = np.asarray(traces, float)
        lead, nt = x.shape[:-1], x.shape[-1]
        rows = x.reshape(-1, nt)
        window = smooth_step((np.arange(nt) - steps) / (nt - steps)) if nt > steps else 1.0
        n_fft = _fft_size(self.pad * nt)
        w = 2 * np.pi * np.fft.rfftfreq(n_fft, self.dt)
        wt = unwarped(w, self.dt)
        taper = np.where(w < 2 / self.dt, band_taper(wt, self.dt, self.omega_max, self.taper_start), 0.0)
        source = abs(ricker_spectrum(w, self.frequency))
        quiet = (source < SILENT * source.max()) & (w > 2 * np.pi * self.frequency)
        live = np.nonzero((taper > 0) & ~quiet)[0]      # above the source's band the record holds nothing
        wt = wt[live]
        if velocity == "mean":
            grid, gain = Gridding.of(nt, self.dt, wt), 1 / np.cos(wt * self.dt / 2)
        elif velocity == "half":
            grid, gain = Gridding.of(nt, self.dt, wt, t0=self.dt / 2), 1.0
        else:
            raise ValueError(f"velocity {velocity!r}: 'mean' or 'half'")
        gain = gain * taper[live] * np.exp(1j * (wt * self.delay_steps * self.dt - w[live] * self.delay))
        out = np.empty((len(rows), steps))
        full = np.zeros((min(CHUNK, len(rows)), len(w)), complex)
        for a in range(0, len(rows), CHUNK):          # a few traces at a time: all in cache
            chunk = rows[a:a + CHUNK]
            full[:len(chunk), live] = (grid(chunk * window) * gain[:, None]).T
            out[a:a + CHUNK] = np.fft.irfft(full[:len(chunk)], n_fft)[:, :steps]
        return out.reshape(lead + (steps,)) / self.dt


def _fft_size(n: int) -> int:
    """The next even 2^a 3^b 5^c at or above n."""
    best = 2 ** math.ceil(math.log2(max(n, 2)))
    for p3 in (1, 3, 9, 27):
        for p5 in (1, 5, 25):
            m = p3 * p5
            k = 2 ** max(math.ceil(math.log2(max(n / m, 1))), 1)
            if k * m >= n:
                best = min(best, k * m)
    return best
