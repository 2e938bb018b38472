"""Scale (issue 15): set-up linear in grains (lattice contacts in O(N), omega_max by Lanczos on a Taichi
pass above spectrum.EXACT_UP_TO grains), frames streamed to disk, the run's size known before it starts."""
import math

import numpy as np
import pytest
import scipy.sparse as sp
from conftest import make_scene

from taichigran.geometry import packing as packing_mod
from taichigran.geometry.build import build_packing
from taichigran.simulation import model as model_mod
from taichigran.simulation import spectrum

D = 0.70e-3


@pytest.mark.parametrize("width, height, vacancies", [(30e-3, 10.8e-3, 0.0), (12.3e-3, 7.7e-3, 0.15),
                                                      (3.1e-3, 1.5e-3, 0.5), (1.4e-3, 1.4e-3, 0.0)])
def test_lattice_contacts_are_the_touching_pairs(width, height, vacancies):
    p = packing_mod.hexagonal(width, height, D, vacancies, seed=7)
    contacts, overlap = packing_mod.touching_pairs(p.xy, p.radius)
    assert np.array_equal(p.contacts, contacts) and np.array_equal(p.overlap, overlap)


def _model(n, **tables):
    side = math.sqrt(n * D * D * math.sqrt(3) / 2)
    scene = make_scene(packing={"width": side, "height": side, **tables.pop("packing", {})},
                       source={"position": [side / 2, side / 2]}, receivers=[], **tables)
    return model_mod.build_model(scene, build_packing(scene.packing, D, progress=False))


def test_the_lanczos_pass_applies_the_models_stiffness():
    m = _model(600, packing={"vacancy_fraction": 0.15}, material={"shear_stiffness": 1e9})
    x = np.random.default_rng(1).standard_normal(3 * m.n)
    s = sp.diags(1 / np.sqrt(m.mass_vector()))
    want = s @ m.stiffness_matrix() @ s @ x
    assert np.abs(spectrum.Operator(m).matvec(x) - want).max() < 1e-6 * np.abs(want).max()   # f32


@pytest.mark.parametrize("tables", [{"boundary": {"kind": "free"}},
                                    {"packing": {"vacancy_fraction": 0.15}},
                                    {"material": {"shear_stiffness": 1e9}}])
def test_lanczos_omega_max_matches_arpack(tables):
    """Within 2e-5 of ARPACK (tol 1e-3), which is itself a few 1e-5 below the converged value."""
    m = _model(5_000 if "material" in tables else 10_000, **tables)
    exact = m.omega_max()
    fast = math.sqrt(spectrum.lanczos(spectrum.Operator(m)))
    assert fast == pytest.approx(exact, rel=2e-5)
    assert math.sqrt(spectrum.lanczos(spectrum.Operator(m))) == fast         # the same bits again


def test_small_models_keep_the_exact_method():
    m = _model(800)
    assert m.n <= spectrum.EXACT_UP_TO and spectrum.omega_max(m) == m.omega_max()
