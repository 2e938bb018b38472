"""2D radiative transfer (paper Eqs. 2-4): energy conservation, closed-form values, exact window
integrals, the method of images, Fig. 1 and the `rte` verb. Pure NumPy/SciPy, no Taichi."""
import math
import warnings

import numpy as np
import pytest
from scipy import integrate

from taichigran import cli
from taichigran.analysis import rte

L, V = 0.7e-3, 1000.0          # m, m/s


def plane_integral(t, l, v, b=0.0):
    """int_0^{vt} E_diffuse(r, t) 2 pi r dr, with r = vt sin(theta) (removes the front singularity)."""
    vt = v * t

    def f(th):
        r = vt * math.sin(th)
        return 2 * math.pi * r * rte.energy_density(r, t, l, v, b) * vt * math.cos(th)

    val, _ = integrate.quad(f, 0.0, math.pi / 2, epsabs=0.0, epsrel=1e-11, limit=400)
    return val


@pytest.mark.parametrize("t", [0.1e-6, 1e-6, 7e-6, 30e-6, 300e-6])
def test_energy_conserved_over_the_plane(t):
    total = plane_integral(t, L, V) + rte.coherent_fraction(t, L, V)
    assert abs(total - 1.0) < 1e-4
    # the diffuse part alone carries 1 - exp(-vt/l) (docs/model.md, 'Eq. 2 conserves energy')
    assert plane_integral(t, L, V) == pytest.approx(1 - math.exp(-V * t / L), rel=1e-8, abs=1e-12)


def test_absorption_multiplies_everything_by_exp_minus_bt():
    t, b = 20e-6, 3.0e4
    total = plane_integral(t, L, V, b) + rte.coherent_fraction(t, L, V, b)
    assert total == pytest.approx(math.exp(-b * t), rel=1e-6)


def test_coherent_term_spread_over_the_circle():
    # coherent_weight(r) delta(t - r/v) integrated over the plane: weight(vt) * 2 pi (vt) * v
    t = 5e-6
    r = V * t
    assert rte.coherent_weight(r, L, V) * 2 * math.pi * r * V == pytest.approx(rte.coherent_fraction(t, L, V))


def test_closed_form_values():
    # Eq. 2 written out by hand at r = 7 mm, t = 10 us: v t = 10 mm, s = sqrt(100 - 49) mm
    r, t = 7e-3, 10e-6
    s = math.sqrt((V * t) ** 2 - r ** 2)
    expected = math.exp((s - V * t) / L) / (2 * math.pi * L * s)
    assert rte.energy_density(r, t, L, V) == pytest.approx(expected, rel=1e-12)
    # Eq. 3, dimensionless: epsilon(gamma = 1, tau = 2) = exp(sqrt(3) - 2) / (2 pi sqrt(3))
    assert rte.energy_density(1.0, 2.0, 1.0, 1.0) == pytest.approx(
        math.exp(math.sqrt(3) - 2) / (2 * math.pi * math.sqrt(3)), rel=1e-13)
    # Eq. 4 scaling: E l^2 / W is a function of (r/l, vt/l) only
    assert rte.energy_density(r, t, L, V) * L ** 2 == pytest.approx(
        rte.energy_density(r / L, V * t / L, 1.0, 1.0), rel=1e-12)
    # absorption
    assert rte.energy_density(r, t, L, V, 2e4) == pytest.approx(expected * math.exp(-2e4 * t), rel=1e-12)


def test_zero_before_front_and_finite_everywhere():
    r = 7e-3
    t = np.array([-1.0, 0.0, 6.9e-6, r / V, r / V * (1 + 1e-15), r / V * (1 + 1e-9), 1e-3, 1.0, 1e6])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        e = rte.energy_density(r, t, L, V)
        big = rte.energy_density(np.array([1e-9, 1.0, 1e3]), 1e9, 1e-6, 1e4)   # tau = 1e19
        tiny_l = rte.energy_density(r, 1e-4, 1e-9, V)
        cum = rte.window_energy(r, 0.0, np.array([1e-6, 1e-5, 1.0, 1e6]), L, V)
    assert np.all(np.isfinite(e)) and np.all(e >= 0)
    assert np.all(e[:4] == 0.0)               # before and at the front
    assert e[5] > e[6] > 0                    # the integrable singularity just behind the front
    assert np.all(np.isfinite(big)) and np.all(big > 0)
    assert np.isfinite(tiny_l) and np.all(np.isfinite(cum))
    assert np.all(np.diff(cum) >= 0)


def test_vectorised_broadcasting():
    r = np.array([7e-3, 14e-3])[:, None]
    t = np.linspace(0, 50e-6, 11)[None, :]
    e = rte.energy_density(r, t, L, V)
    assert e.shape == (2, 11)
    assert e[1, 5] == rte.energy_density(14e-3, t[0, 5], L, V)
    assert isinstance(rte.energy_density(7e-3, 1e-5, L, V), float)


@pytest.mark.parametrize("b", [0.0, 5e4])
def test_window_integral_matches_quadrature(b):
    # integrate the point values by quad with t = (r/v) cosh u (smooth integrand), independently
    r = 7e-3

    def quad(t0, t1):
        u0 = math.acosh(max(V * t0 / r, 1.0))
        u1 = math.acosh(V * t1 / r)
        g = lambda u: rte.energy_density(r, r / V * math.cosh(u), L, V, b) * r / V * math.sinh(u)
        return integrate.quad(g, u0, u1, epsrel=1e-12, limit=200)[0]

    for t0, t1 in [(r / V, r / V + 0.25e-6), (6e-6, 7.5e-6), (20e-6, 21e-6), (10e-6, 90e-6)]:
        got = rte.window_energy(r, t0, t1, L, V, b, coherent=False)
        assert got == pytest.approx(quad(t0, t1), rel=1e-9)
    # the coherent delta counts when the front falls inside the window
    with_c = rte.window_energy(r, 6e-6, 7.5e-6, L, V, b)
    without = rte.window_energy(r, 6e-6, 7.5e-6, L, V, b, coherent=False)
    assert with_c - without == pytest.approx(rte.coherent_weight(r, L, V, b), rel=1e-12)


def test_smoothed_tends_to_point_values_away_from_front():
    r, t = 7e-3, np.array([15e-6, 40e-6])
    sm = rte.smoothed_energy_density(r, t, L, V, 1e-9)
    assert np.allclose(sm, rte.energy_density(r, t, L, V), rtol=1e-6)


def test_box_before_reflections_is_free_space():
    box, src, rec = (30e-3, 10.8e-3), (15e-3, 5.4e-3), (6e-3, 5.4e-3)
    # nearest image (wall at y = 0 or 10.8 mm): distance sqrt(9^2 + 10.8^2) mm = 14.06 mm
    t = np.linspace(9.5e-6, 14e-6, 50)
    assert np.allclose(rte.box_energy_density(rec, t, L, V, src, box), rte.energy_density(9e-3, t, L, V),
                       rtol=1e-14, atol=0)
    # no reflections at all
    t = np.linspace(0, 80e-6, 81)
    assert np.allclose(rte.box_energy_density(rec, t, L, V, src, box, reflectivity=0.0),
                       rte.energy_density(9e-3, t, L, V), rtol=1e-14)
    # later, the walls add energy
    late = rte.box_energy_density(rec, 60e-6, L, V, src, box)
    assert late > 1.5 * rte.energy_density(9e-3, 60e-6, L, V)


def test_box_tends_to_uniform_at_late_times():
    box, src = (10e-3, 8e-3), (3e-3, 2e-3)
    t = np.array([0.4e-3, 0.5e-3])       # v t = 40-50 box widths, ~ 6000 images
    for rec in [(7e-3, 6e-3), (1e-3, 7e-3), (3e-3, 2.5e-3)]:
        e = rte.box_energy_density(rec, t, 2e-3, V, src, box)
        assert np.allclose(e * box[0] * box[1], 1.0, rtol=1e-4)
    # absorbing walls (reflectivity < 1) lose energy
    assert rte.box_energy_density((7e-3, 6e-3), 0.4e-3, 2e-3, V, src, box, reflectivity=0.9) < 0.9 / (box[0] * box[1])


def test_box_window_average_matches_point_average():
    box, src, rec = (30e-3, 10.8e-3), (15e-3, 5.4e-3), (6e-3, 5.4e-3)
    t = np.array([40e-6, 70e-6])
    sm = rte.box_energy_density(rec, t, L, V, src, box, window=1e-9)
    assert np.allclose(sm, rte.box_energy_density(rec, t, L, V, src, box), rtol=1e-6)


def test_box_rejects_points_outside():
    with pytest.raises(ValueError, match="outside the box"):
        rte.box_energy_density((31e-3, 1e-3), [1e-5], L, V, (15e-3, 5e-3), (30e-3, 10e-3))


def test_bad_parameters():
    with pytest.raises(ValueError, match="mean_free_path"):
        rte.energy_density(1e-3, 1e-5, 0.0, V)
    with pytest.raises(ValueError, match="velocity"):
        rte.energy_density(1e-3, 1e-5, L, -1.0)


def test_figure1_and_cli(tmp_path, monkeypatch, capsys):

    monkeypatch.chdir(tmp_path)
    assert cli.main(["rte"]) == 0
    assert (tmp_path / "rte.png").stat().st_size > 10_000
    assert "rte.png" in capsys.readouterr().out
