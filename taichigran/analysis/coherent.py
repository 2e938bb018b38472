"""The coherent field: wave speeds and the extinction length of the packing itself (issue 16, items 2-3).

The coherent field is the ensemble average of the wavefield at a fixed place: what survives the
average is the wave of the effective medium, whose amplitude in 2D falls as

    |C(r, f)| = A(theta, f) r^(-1/2) exp(-r / (2 l_ext))                                (1)

beyond geometric spreading (Sato & Fehler, "Seismic wave propagation and scattering", the
coherent-wave attenuation), and whose phase advances as k(f) r with k = 2 pi f / v_phase. l_ext (m)
is the extinction length, scattering and absorption together: the coherent term of Eq. 2 falls as
exp(-r / l), so without absorption l_ext is the RTE's mean free path l, measured with no RTE.

Method, per wave (P: the radial velocity on rays within 22.5 degrees of the force, S: the
transverse velocity on rays within 22.5 degrees of its normal; or, where the receivers make rings of
8 or more around the source and the packing is random (statistically isotropic: a lattice with
vacancies is not, at 300-400 kHz), one station per ring, its receivers
projected on the radiation pattern, which averages over the ring too; steps 1-2 are in
`taichigran.analysis.stations`). Arrays: t [nt] (s), traces [n_realisations, nt] of one station (one
receiver of a ring, the same place in every realisation).

1. Each station's traces are band-passed (zero-phase Gaussian, sd 0.35 f0, f0 the source
   frequency in Hz), windowed around the coherent arrival (the peak of the averaged envelope between
   the source delay plus r / v_high and r / v_low, the stations of one ring together): 2 periods
   before and after, plus 5 % and 25 % of the travel time for dispersion, cosine ramps of half a
   period, ending before the first wall echo in a rigid box; then Fourier transformed on a grid f
   in [0.7, 1.25] f0.
2. Each realisation's receiver grain sits at its own distance r_k from its source grain: its
   spectrum is moved to the station's mean distance rbar by exp(i 2 pi f (r_k - rbar) / v_align)
   (r_k / rbar)^(1/2) before the average C(f). The spread of the realisations gives the noise of the
   average, sigma^2 / N; a station counts where |C(f0)| >= snr_min sigma / sqrt(N).
3. Phase psi(f) of C exp(i 2 pi f (delay + rbar / v_ref)) unwrapped along f from 0.7 f0, and across
   the stations of a ray at 0.7 f0 (v_ref: the group velocity there, where phase and group speeds
   nearly agree, so adjacent stations differ by less than half a cycle). Then, fitted over the
   stations with one intercept per ray: 1 / v_phase = 1 / v_ref - (d psi / d r) / omega0. The group
   velocity: the slope of the arrival time (the peak of the averaged envelope band-passed at f0, sd
   0.2 f0, as `arrivals.pick`) against distance.
4. ln(|C(f0)| rbar^(1/2)) = a_ray - r / (2 l_ext), with |C|^2 debiased by the noise sigma^2 / N.

Intervals: jackknife over realisations (`taichigran.analysis.uncertainty`), the station choice and
reference speeds held fixed. A perfect lattice (one realisation, `deterministic`) has no noise, no
interval and no finite l_ext: any decay it shows (anisotropy and the near field at 400 kHz) is
reported as the method's floor.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from taichigran.analysis.arrivals import first_reflection_distance
from taichigran.analysis.stations import F_LOW, arrivals, average, collect, station_table
from taichigran.analysis.uncertainty import jackknife

GROUP_BAND = 0.2             # the phase needs the wave above the noise up to (1 + this) f0
DECAY_MIN = 0.1              # deterministic field: less amplitude decay than this is no extinction


@dataclass(frozen=True)
class CoherentWave:
    """Speeds (m/s) and extinction length (m) of one wave of the coherent field, with intervals."""

    wave: str
    frequency: float
    phase_velocity: float
    phase_velocity_interval: tuple
    group_velocity: float
    group_velocity_interval: tuple
    extinction_length: float
    extinction_interval: tuple
    finite: bool
    n_realisations: int
    stations: tuple = ()        # (distance m, azimuth deg (NaN: a projected ring), snr at f0, used) per station
    notes: tuple = ()
    projected: bool = False     # stations are rings projected on the radiation pattern (stations.py)

    def to_dict(self) -> dict:
        def num(x):
            return None if x is None or not math.isfinite(x) else float(x)
        return {"wave": self.wave, "frequency": num(self.frequency),
                "phase_velocity": num(self.phase_velocity),
                "phase_velocity_interval": [num(x) for x in self.phase_velocity_interval],
                "group_velocity": num(self.group_velocity),
                "group_velocity_interval": [num(x) for x in self.group_velocity_interval],
                "extinction_length": num(self.extinction_length),
                "extinction_interval": [num(x) for x in self.extinction_interval],
                "finite": bool(self.finite), "n_realisations": int(self.n_realisations),
                "stations": [{"distance": num(d), "azimuth_deg": num(a), "snr": num(s), "used": bool(u)}
                             for d, a, s, u in self.stations],
                "notes": list(self.notes), "rings_projected": bool(self.projected)}


NAN2 = (math.nan, math.nan)


def _phase(st, c, v_ref, delay):
    """Reduced phase psi [s, nf] of C exp(i 2 pi f (delay + rbar / v_ref)), unwrapped along f and
    across the stations of each ray (ordered by distance) at the lowest frequency."""
    psi = np.unwrap(np.angle(c * np.exp(2j * math.pi * st.freqs * (delay + st.rbar[:, None] / v_ref))), axis=1)
    for k in np.unique(st.ray):
        idx = np.flatnonzero(st.ray == k)
        idx = idx[np.argsort(st.rbar[idx])]
        for a, b in zip(idx[:-1], idx[1:]):
            psi[b] -= 2 * math.pi * round((psi[b, 0] - psi[a, 0]) / (2 * math.pi))
    return psi


def _delay_slope(psi, freqs, f_lo, f_hi):
    """d psi / d omega (s) [s] by a straight line through psi over f_lo <= f <= f_hi."""
    sel = (freqs >= f_lo - 1e-9 * f_lo) & (freqs <= f_hi + 1e-9 * f_hi)
    w = 2 * math.pi * freqs[sel]
    w = w - w.mean()
    p = psi[:, sel]
    return (p - p.mean(axis=1, keepdims=True)) @ w / (w @ w)


def _estimate(st, keep, choice, v_ref, v_align, delay, deterministic):
    """(alpha = 1 / (2 l_ext) in 1/m, 1 / v_phase, 1 / v_group in s/m) from realisations `keep`
    on the stations chosen (choice = (amplitude mask, phase mask)). NaN where not enough stations."""
    c, noise = average(st, keep, v_align)
    f0 = st.freqs[st.i0]
    a2 = np.abs(c[:, st.i0]) ** 2 - noise[:, st.i0]
    use_a = choice[0] & (a2 > 0)
    alpha = math.nan
    if use_a.sum() > len(np.unique(st.ray[use_a])) and _fits_slope(st.rbar[use_a], st.ray[use_a]):
        y = 0.5 * np.log(a2[use_a] * st.rbar[use_a])
        nz = noise[use_a, st.i0]
        w = None if deterministic or np.any(nz <= 0) else a2[use_a] / nz
        alpha = -_slope(y, st.rbar[use_a], st.ray[use_a], w)
    use_p = choice[1]
    s_ph = s_gr = math.nan
    if use_p.any():
        psi = _phase(st, c, v_ref, delay)[use_p]
        r, ray = st.rbar[use_p], st.ray[use_p]
        if _fits_slope(r, ray):
            s_ph = 1.0 / v_ref - _slope(psi[:, st.i0], r, ray) / (2 * math.pi * f0)
    use_g = choice[0]
    if use_g.any():
        t_arr = arrivals(st.t, st.banded[:, keep].mean(axis=1), st.ring, st.search)[use_g]
        r, ray = st.rbar[use_g], st.ray[use_g]
        if _fits_slope(r, ray):
            s_gr = _slope(t_arr, r, ray)
        else:       # one distance per ray: the travel time from the source delay
            s_gr = float(np.mean((t_arr - delay) / r))
    return alpha, s_ph, s_gr


def _choose(st, c, noise, snr_min):
    """Stations where the coherent wave stands above the averaging noise: |C(f0)| >= snr_min
    sigma / sqrt(N) for the amplitude, and >= snr_min / 2 all the way down the band for the phase."""
    with np.errstate(divide="ignore", invalid="ignore"):
        snr = np.where(noise > 0, np.abs(c) / np.sqrt(noise), np.inf)
    amp = snr[:, st.i0] >= snr_min
    top = int(np.searchsorted(st.freqs, (1 + GROUP_BAND) * st.freqs[st.i0]))
    return (amp, amp & (snr[:, :top + 1].min(axis=1) >= 0.5 * snr_min)), snr[:, st.i0]


def _reference_speeds(st, choice, v_guess, delay, n):
    """v_ref: the group velocity between F_LOW and F_LOW + 0.2 f0 (phase and group nearly agree
    there), from the guess's reduced phase; v_align: the phase velocity at f0 found with it."""
    f0 = st.freqs[st.i0]
    c, _ = average(st, np.arange(n), v_guess)
    use = choice[1]
    v_ref = v_guess
    if use.any() and _fits_slope(st.rbar[use], st.ray[use]):
        psi = _phase(st, c, v_guess, delay)[use]
        tau = _delay_slope(psi, st.freqs, F_LOW * f0, (F_LOW + 0.2) * f0)
        s = 1.0 / v_guess - _slope(tau, st.rbar[use], st.ray[use])
        if s > 0 and 0.5 * v_guess < 1 / s < 2 * v_guess:
            v_ref = 1.0 / s
    _, s_ph, _ = _estimate(st, np.arange(n), choice, v_ref, v_ref, delay, True)
    v_align = 1.0 / s_ph if s_ph > 0 and 0.5 * v_ref < 1 / s_ph < 2 * v_ref else v_ref
    return v_ref, v_align


def _slope(y, r, ray, w=None):
    """Common slope of y against r over stations, one intercept per ray (weighted least squares)."""
    a = np.column_stack([(ray == k).astype(float) for k in np.unique(ray)] + [r])
    sw = np.sqrt(np.ones(len(y)) if w is None else w)
    return float(np.linalg.lstsq(a * sw[:, None], y * sw, rcond=None)[0][-1])


def _fits_slope(r, ray):
    """A common slope needs a ray with two distances more than 10 % apart."""
    return any(np.ptp(r[ray == k]) > 0.1 * r[ray == k].max() for k in np.unique(ray))


def _speed(s, spread):
    """Speed 1 / s (m/s) and its interval from the jackknife of the slowness s (s/m)."""
    if not (math.isfinite(s) and s > 0):
        return math.nan, NAN2
    lo, hi = spread.interval
    return 1.0 / s, ((1.0 / hi, 1.0 / lo) if math.isfinite(lo) and lo > 0 else NAN2)


def _extinction(alpha, spread, span, deterministic, confidence=0.95):
    """l_ext = 1 / (2 alpha) (m), its interval, whether it is finite, and a note when it is not.
    Deterministic (a perfect lattice): never finite; the note gives the apparent decay."""
    if not math.isfinite(alpha):
        return math.nan, NAN2, False, "fewer than two distances on a ray above the noise: no l_ext"
    if deterministic:       # a perfect lattice does not scatter: any decay is the method's floor
        if alpha * span < DECAY_MIN:
            bound = span / (2 * DECAY_MIN)
            return math.inf, (bound, math.inf), False, (
                f"the coherent amplitude decays by less than {DECAY_MIN:.0%} beyond 2D spreading over "
                f"{span * 1e3:.3g} mm: no scattering, no finite l_ext (l_ext > {bound * 1e3:.3g} mm)")
        return math.inf, NAN2, False, (
            f"a perfect lattice does not scatter, so no finite l_ext; its coherent amplitude still falls "
            f"by {1 - math.exp(-alpha * span):.0%} beyond 2D spreading over {span * 1e3:.3g} mm (as if "
            f"l_ext = {0.5e3 / alpha:.3g} mm: anisotropy, near field and window, the floor of the method here)")
    lo, hi = spread.interval
    if not math.isfinite(lo):
        return (1 / (2 * alpha) if alpha > 0 else math.inf), NAN2, alpha > 0, None
    if lo > 0:
        return 1 / (2 * alpha), (1 / (2 * hi), 1 / (2 * lo)), True, None
    bound = 1 / (2 * hi) if hi > 0 else 0.0
    return (1 / (2 * alpha) if alpha > 0 else math.inf), (bound, math.inf), False, (
        f"no decay beyond 2D spreading at {confidence:.0%} confidence: no finite l_ext "
        f"(l_ext > {bound * 1e3:.3g} mm)")


def coherent_wave(t, velocity, table, unit, distance, *, wave, frequency, delay, speeds, t_end,
                  deterministic=False, snr_min=2.5, confidence=0.95, v_guess=None, radius=None) -> CoherentWave:
    """One wave of the coherent field; arguments as `measure` (table from `station_table`, unit the
    [m + 1, 2] station directions then the force direction, t_end [m] the last usable time, s;
    radius [m] the asked distances, m: rings of them are projected, `stations.rings`)."""
    f0 = float(frequency)
    n = table.shape[0]
    empty = dict(wave=wave, frequency=f0, phase_velocity=math.nan, phase_velocity_interval=NAN2,
                 group_velocity=math.nan, group_velocity_interval=NAN2, extinction_length=math.nan,
                 extinction_interval=NAN2, finite=False, n_realisations=n)
    if n < 2 and not deterministic:
        return CoherentWave(**empty, notes=("one realisation of a disordered packing: the coherent "
                                            "field needs an ensemble",))
    st = collect(t, velocity, table, unit, distance, wave, f0, delay, speeds, t_end,
                 radius=radius)
    if st is None:
        return CoherentWave(**empty, notes=(f"no {wave} station shows a coherent arrival (an envelope peak "
                                            "where the direct wave can arrive): the coherent wave is below "
                                            "the averaging noise, no receiver lies on its rays, or a wall "
                                            "echo comes first",))
    v_guess = float(v_guess) if v_guess else math.sqrt(speeds[0] * speeds[1])
    choice, snr = _choose(st, *average(st, np.arange(n), v_guess), snr_min)
    v_ref, v_align = _reference_speeds(st, choice, v_guess, delay, n)
    cache = {}

    def part(i):
        def est(keep):
            key = tuple(int(k) for k in keep)
            if key not in cache:
                cache[key] = _estimate(st, np.asarray(keep), choice, v_ref, v_align, delay, deterministic)
            return cache[key][i]
        return est

    spreads = [jackknife(part(i), n, confidence=confidence, log=(i > 0)) for i in range(3)]
    alpha, s_ph, s_gr = (sp.value for sp in spreads)
    v_ph, v_ph_int = _speed(s_ph, spreads[1])
    v_gr, v_gr_int = _speed(s_gr, spreads[2])
    span = float(np.ptp(st.rbar[choice[0]])) if choice[0].any() else 0.0
    l_ext, l_int, finite, note = _extinction(alpha, spreads[0], span, deterministic, confidence)
    notes = [note] if note else []
    if not choice[0].any():
        notes.append(f"the coherent {wave} wave is below {snr_min:g} times the averaging noise at every station")
    stations = tuple((float(d), math.nan if ring else float(np.degrees(a)), float(s), bool(u))
                     for d, a, s, u, ring in zip(st.rbar, st.azimuth, snr, choice[0], st.projected))
    return CoherentWave(**{**empty, "phase_velocity": v_ph, "phase_velocity_interval": v_ph_int,
                           "group_velocity": v_gr, "group_velocity_interval": v_gr_int,
                           "extinction_length": l_ext, "extinction_interval": l_int, "finite": finite},
                        stations=stations, notes=tuple(notes), projected=bool(st.projected.any()))


def measure(t, velocity, *, realisation, receiver_xy, receiver_distance, source_xy, direction, frequency,
            delay, speeds, box=None, deterministic=False, isotropic=False, snr_min=2.5, confidence=0.95) -> dict:
    """P and S of the coherent field from traces [n_traces, nt, 2] (m/s) at times t [nt] (s).

    realisation [n_traces]: which realisation each trace is (the same receivers in each);
    receiver_xy [n_traces, 2] (m, as asked, for the direction); receiver_distance [n_traces] (m, from
    the trace's own source grain); source_xy (m), direction: the source force; frequency (Hz) and
    delay (s) of the Ricker source; speeds {"P": (v_low, v_high), "S": ...} (m/s) bracket each wave's
    group velocity over the band (the window); box (x0, y0, x1, y1) m for rigid walls, whose first
    echo (at the fastest speed) ends the window; deterministic: one realisation of a perfect lattice
    is its own ensemble; isotropic: the packing is statistically isotropic (random, not a lattice),
    so rings of receivers are projected on the radiation pattern (`stations.rings`). Returns
    {"P": CoherentWave, "S": CoherentWave}.
    """
    t = np.asarray(t, float)
    velocity = np.asarray(velocity, float)
    table = station_table(realisation)
    xy = np.asarray(receiver_xy, float)[table[0]]
    rel = xy - np.asarray(source_xy, float)
    unit = rel / np.linalg.norm(rel, axis=1)[:, None]
    force = np.asarray(direction, float) / np.linalg.norm(direction)
    v_fast = max(hi for _, hi in speeds.values())
    t_end = np.full(len(xy), np.inf)
    if box is not None:
        t_end = np.array([delay + first_reflection_distance(source_xy, p, box) / v_fast - 1.2 / frequency
                          for p in xy])
    distance = np.asarray(receiver_distance, float)
    radius = np.linalg.norm(rel, axis=1) if isotropic and not deterministic else None
    return {w: coherent_wave(t, velocity, table, np.vstack([unit, force]), distance, wave=w, frequency=frequency,
                             delay=delay, speeds=speeds[w], t_end=t_end, deterministic=deterministic,
                             snr_min=snr_min, confidence=confidence, radius=radius)
            for w in ("P", "S") if w in speeds}
