"""The coherent field (analysis/coherent.py) on synthetic ensembles of known speeds and extinction.

Each realisation's trace is the coherent wave of Eq. (1) of coherent.py plus noise: a Ricker source
spectrum propagated with the dispersion of a chain of spacing a (omega = omega_max sin(k a / 2)),
spread as r^-1/2 and damped as exp(-r / 2 l_ext), radial for P and transverse for S with the
cos/sin radiation pattern of a point force; the noise is band-limited and independent per
realisation (the incoherent field). Each realisation's grains sit at their own distance (jitter).
"""
import functools
import math

import numpy as np
import pytest

from taichigran.analysis import coherent, stations
from taichigran.analysis.arrivals import band_pass

F0, DELAY, A = 400e3, 3e-6, 0.7e-3           # Hz, s, m
DT, NT = 0.05e-6, 900                         # s
T = np.arange(NT) * DT
WAVES = {"P": (800e3, 8e-3), "S": (600e3, 5e-3)}   # omega_max / 2 pi (Hz) and l_ext (m)
RINGS = (3e-3, 5e-3, 7e-3, 10e-3)
AZIMUTHS = np.radians([0, 90, 180, 270])
SPEEDS = {"P": (1200.0, 1900.0), "S": (800.0, 1350.0)}


def chain(f, f_max):
    """Phase and group velocity (m/s) of the chain at f (Hz)."""
    k = 2 / A * math.asin(f / f_max)
    return 2 * math.pi * f / k, A * math.pi * f_max * math.cos(k * A / 2)


@functools.cache
def wave(r, f_max, l_ext):
    """Coherent velocity trace [nt] at distance r (m): Ricker spectrum, chain dispersion, spreading
    and extinction."""
    nfft = 8192
    f = np.fft.rfftfreq(nfft, DT)
    ricker = f ** 2 / F0 ** 3 * np.exp(-(f / F0) ** 2)
    k = np.zeros_like(f)
    prop = f < 0.97 * f_max
    k[prop] = 2 / A * np.arcsin(f[prop] / f_max)
    spec = np.where(prop, ricker, 0.0) * np.exp(-2j * np.pi * f * DELAY - 1j * k * r)
    return np.fft.irfft(spec, nfft)[:NT] / math.sqrt(r) * math.exp(-r / (2 * l_ext)) * 1e6


def ensemble(n, noise, seed=0, jitter=0.3e-3, damped=True, waves=("P", "S"), azimuths=AZIMUTHS):
    """Traces [n * m, nt, 2] and their run-folder columns for n realisations of len(RINGS) x
    len(azimuths) stations."""
    rng = np.random.default_rng(seed)
    xy, dist, real, vel = [], [], [], []
    for k in range(n):
        for r in RINGS:
            for th in azimuths:
                u = np.array([math.cos(th), math.sin(th)])
                rk = round(r + jitter * int(rng.integers(-1, 2)), 12)
                v = np.zeros((NT, 2))
                for w in waves:
                    f_max, l_ext = WAVES[w]
                    pattern = math.cos(th) if w == "P" else -math.sin(th)
                    comp = u if w == "P" else np.array([-u[1], u[0]])
                    v += pattern * wave(rk, f_max, l_ext if damped else math.inf)[:, None] * comp
                v += noise * band_pass(T, rng.standard_normal((NT, 2)), F0, 0.3)
                xy.append(r * u)
                dist.append(rk)
                real.append(k)
                vel.append(v)
    return np.array(vel), dict(realisation=np.array(real), receiver_xy=np.array(xy),
                               receiver_distance=np.array(dist), source_xy=(0.0, 0.0), direction=(1.0, 0.0))


def measure(vel, cols, **kw):
    return coherent.measure(T, vel, **cols, frequency=F0, delay=DELAY, speeds=SPEEDS, **kw)


def test_deterministic_field_recovers_speeds_and_extinction():
    """No noise (two identical realisations): what is left is the window's cut of the dispersed
    pulse (S here is at 2/3 of its chain's top frequency, as dispersive as the DEM lattice at
    400 kHz): l_ext within 3 %."""
    vel, cols = ensemble(2, 0.0, jitter=0.0)
    res = measure(vel, cols)
    for w, (f_max, l_ext) in WAVES.items():
        v_ph, v_gr = chain(F0, f_max)
        c = res[w]
        assert c.phase_velocity == pytest.approx(v_ph, rel=5e-3), w
        assert c.group_velocity == pytest.approx(v_gr, rel=2e-2), w
        assert c.extinction_length == pytest.approx(l_ext, rel=3e-2), w
        assert c.finite and not c.notes


def test_ensemble_with_noise_and_jitter_covers_the_truth():
    vel, cols = ensemble(24, 0.5, seed=4)
    res = measure(vel, cols)
    for w, (f_max, l_ext) in WAVES.items():
        v_ph, v_gr = chain(F0, f_max)
        c = res[w]
        assert c.n_realisations == 24
        assert c.phase_velocity_interval[0] <= v_ph <= c.phase_velocity_interval[1], (w, c)
        assert c.group_velocity_interval[0] <= v_gr <= c.group_velocity_interval[1], (w, c)
        assert c.extinction_interval[0] <= l_ext <= c.extinction_interval[1], (w, c)
        assert c.phase_velocity == pytest.approx(v_ph, rel=0.03), w
        assert c.extinction_length == pytest.approx(l_ext, rel=0.3), w
        assert c.finite
        assert any(s[3] for s in c.stations)


def test_jackknife_intervals_cover_in_most_ensembles():
    """16 independent ensembles of 12 realisations: each 95 % interval should hold the truth in
    about 15 of 16 (13 or more: a binomial 95 % would see 13 or fewer in 5 % of such runs)."""
    v_ph, v_gr = chain(F0, WAVES["P"][0])
    hits = np.zeros(3, int)
    for seed in range(16):
        vel, cols = ensemble(12, 0.4, seed=100 + seed, waves=("P",))
        c = measure(vel, cols)["P"]
        for i, (lo_hi, truth) in enumerate(((c.phase_velocity_interval, v_ph), (c.group_velocity_interval, v_gr),
                                            (c.extinction_interval, WAVES["P"][1]))):
            hits[i] += bool(lo_hi[0] <= truth <= lo_hi[1])
    assert np.all(hits >= 12), hits


def test_alignment_removes_the_jitter_loss():
    """Without moving each realisation to the station's mean distance the jitter (a third of a
    wavelength) would wash the average out and shorten l_ext; with it l_ext is the noise-free one."""
    vel, cols = ensemble(9, 0.0, seed=1, jitter=0.7e-3, waves=("P",))
    c = measure(vel, cols)["P"]
    assert c.extinction_length == pytest.approx(WAVES["P"][1], rel=0.05)


def test_perfect_lattice_has_no_finite_extinction_length():
    vel, cols = ensemble(1, 0.0, jitter=0.0, damped=False, waves=("P",))
    c = measure(vel, cols, deterministic=True)["P"]
    assert not c.finite
    assert math.isinf(c.extinction_length)
    assert c.extinction_interval[0] > 10e-3          # a lower bound only
    assert any("no finite l_ext" in n for n in c.notes)
    assert c.phase_velocity == pytest.approx(chain(F0, WAVES["P"][0])[0], rel=5e-3)
    # a deterministic field that does decay (here by construction; in the DEM lattice at 400 kHz
    # by anisotropy and the near field) is still no extinction: the note gives the floor
    vel, cols = ensemble(1, 0.0, jitter=0.0, waves=("P",))
    c = measure(vel, cols, deterministic=True)["P"]
    assert not c.finite and math.isinf(c.extinction_length)
    assert "as if l_ext = 8" in c.notes[0]


def test_undamped_ensemble_gives_a_lower_bound_only():
    vel, cols = ensemble(16, 1.0, seed=5, damped=False, waves=("P",))
    c = measure(vel, cols)["P"]
    assert not c.finite
    assert c.extinction_interval[1] == math.inf and c.extinction_interval[0] > 5e-3
    assert any("no finite l_ext" in n for n in c.notes)


def test_wave_below_the_noise_is_reported_not_measured():
    vel, cols = ensemble(4, 300.0, seed=2, waves=("P",))
    c = measure(vel, cols)["P"]
    assert math.isnan(c.extinction_length) and math.isnan(c.phase_velocity)
    assert any("below" in n for n in c.notes)
    assert not any(s[3] for s in c.stations)


def test_rings_projected_on_the_radiation_pattern_beat_the_noise():
    """Rings of 16 receivers in a random (isotropic) packing, noise independent at each: one station
    per ring, whose amplitude-to-noise ratio is sqrt(8) that of the receiver on the force axis (the
    least-squares amplitude of A cos theta has noise sigma^2 / sum cos^2); the phase velocity comes
    back within its interval and 5 %."""
    v_ph, v_gr = chain(F0, WAVES["P"][0])
    single = measure(*ensemble(12, 1.0, seed=0, waves=("P",)), isotropic=True)["P"]
    assert not single.projected                   # four receivers a ring: the cone's stations
    rings = ensemble(12, 1.0, seed=0, waves=("P",), azimuths=np.radians(np.arange(16) * 22.5))
    ring = measure(*rings, isotropic=True)["P"]
    assert ring.projected and len(ring.stations) == len(RINGS)
    on_axis = [s for s in single.stations if abs(s[1]) < 1]
    gain = np.median([p[2] / s[2] for p, s in zip(sorted(ring.stations), sorted(on_axis))])
    assert 2.0 < gain < 4.0, gain
    assert ring.phase_velocity_interval[0] <= v_ph <= ring.phase_velocity_interval[1]
    assert ring.phase_velocity == pytest.approx(v_ph, rel=0.05)
    # a lattice keeps its stations: its field is not one A(r) cos theta at 300-400 kHz
    assert not measure(*rings)["P"].projected
    # rigid walls 12 mm above and below: the receivers off the axis meet the first echo early; the
    # ring's window is its on-axis receivers', the ones that end sooner left out of the least squares
    # (before, the ring's window ended with its nodal receivers' and the outer ring was lost); with the
    # shorter windows the phase velocity scatters by about 5 % over seeds, so 10 % here
    walled = measure(*rings, isotropic=True, box=(-40e-3, -12e-3, 40e-3, 12e-3))["P"]
    assert walled.projected and len(walled.stations) == len(RINGS) and sum(s[3] for s in walled.stations) >= 3
    assert walled.phase_velocity == pytest.approx(v_ph, rel=0.10)


def test_one_realisation_of_a_disordered_packing_says_so():
    vel, cols = ensemble(1, 0.5, waves=("P",))
    c = measure(vel, cols)["P"]
    assert math.isnan(c.phase_velocity) and "ensemble" in c.notes[0]
    d = c.to_dict()
    assert d["phase_velocity"] is None and d["finite"] is False


def test_station_table_needs_equal_realisations():
    assert stations.station_table([0, 0, 1, 1]).tolist() == [[0, 1], [2, 3]]
    with pytest.raises(ValueError, match="same receivers"):
        stations.station_table([0, 0, 1])
