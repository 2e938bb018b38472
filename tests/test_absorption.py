"""`taichigran.pipeline.absorption`: the plane-wave measurement of each boundary (measured, not assumed),
its plane waves and Bloch strip (`physics.lattice`, `geometry.strip`), its NumPy time stepping against the
Taichi solver, the Receiver 1 comparison, and the command line."""
import json
import math

import numpy as np
import pytest
from conftest import make_scene

from taichigran.cli import main
from taichigran.geometry.strip import FACES, TABLE1, plane_wave, strip
from taichigran.physics.lattice import WAVES
from taichigran.physics.wavelet import ricker
from taichigran.pipeline import absorption as A
from taichigran.pipeline.receiver1 import receiver1
from taichigran.pipeline.run_scene import simulate
from taichigran.simulation.reference import integrate


@pytest.fixture(scope="module")
def normal_400():
    """P and S at normal incidence, 400 kHz, both faces where they propagate."""
    kinds = ("dashpot", "eq11", "layer", {"kind": "layer", "label": "layer20", "layer_grains": 20})
    return {(face, wave): A.measure(400e3, 0.0, wave, face, kinds)
            for face in FACES for wave in WAVES}


def test_rigid_face_reflects_everything(normal_400):
    """The control: a rigid face returns all of the packet's energy within the measured window."""
    for (face, wave), r in normal_400.items():
        if r["propagates"]:
            assert r["reliable"] and abs(r["closure"] - 1) < 0.01, (face, wave, r["closure"])


def test_absorbed_at_normal_incidence_per_kind(normal_400):
    """Bounds from the measured values (P x: dashpot 86.4 %, Eq. 11 11.6 %, default layer (60 grains)
    99.999x %, 20 grains with the same damping 99.5 %)."""
    r = normal_400[("x", "P")]["kinds"]
    assert 0.80 < r["dashpot"]["absorbed"] < 0.92            # the 1D theory: tan(qa/4)^2 reflected
    assert r["eq11"]["absorbed"] < 0.2                         # Eq. 11 as printed
    assert r["layer"]["absorbed"] > 0.9999
    assert 0.99 < r["layer20"]["absorbed"] < r["layer"]["absorbed"]
    assert r["rigid"]["absorbed"] == pytest.approx(0, abs=1e-9)
    assert r["layer"]["R"] == pytest.approx(math.sqrt(1 - r["layer"]["absorbed"]))
    s = normal_400[("x", "S")]["kinds"]
    assert s["layer"]["absorbed"] > 0.9999 and s["dashpot"]["absorbed"] > 0.7
    assert not normal_400[("y", "S")]["propagates"]           # S perpendicular to bonds: cut off at 386 kHz
    y = normal_400[("y", "P")]["kinds"]
    assert y["layer"]["absorbed"] > 0.9995 and y["dashpot"]["absorbed"] > 0.8


def test_thicker_layer_absorbs_more_at_low_frequency():
    kinds = [{"kind": "layer", "label": str(n), "layer_grains": n, "layer_damping": 0.2} for n in (10, 40)]
    r = A.measure(150e3, 0.0, "P", "x", kinds)["kinds"]
    assert 1 - r["40"]["absorbed"] < 0.2 * (1 - r["10"]["absorbed"])


def test_oblique_packet_is_bloch_periodic_and_at_the_angle_asked():
    w = plane_wave(300e3, 40.0, "P", "x")
    assert math.degrees(math.atan2(w.q[1], -w.q[0])) == pytest.approx(40.0, abs=1e-6)
    assert w.vg[0] < 0                                        # energy travels into the left face
    assert plane_wave(600e3, 0.0, "S", "y") is None


@pytest.mark.parametrize("face, wave, theta", [("x", "P", 40.0), ("x", "S", 20.0), ("y", "P", 55.0)])
def test_plane_wave_is_an_eigenmode_of_the_bloch_strip(face, wave, theta):
    """The Bloch stiffness of the strip against the dynamical matrix: on grains away from the strip's
    ends, K u = m omega^2 u for the lattice's plane wave u = p exp(i q.x)."""
    w = plane_wave(300e3, theta, wave, face)
    tangent = np.array([0.0, 1.0]) if face == "x" else np.array([1.0, 0.0])
    s = strip(face, 10e-3, "reference", q_t=float(w.q @ tangent))
    u = np.exp(1j * (s.ext.packing.xy @ w.q))[:, None] * w.p
    ku = (s.K @ u.reshape(-1)).reshape(-1, 2)
    inner = (s.xi > 2 * TABLE1.diameter) & (s.xi < s.xi.max() - 2 * TABLE1.diameter)
    assert inner.sum() > 10
    np.testing.assert_allclose(ku[inner], s.mass[0] * w.omega ** 2 * u[inner], atol=1e-9 * np.abs(ku).max())
    assert abs(s.K - s.K.conj().T).max() < 1e-12 * abs(s.K).max()          # Hermitian


def test_bloch_sides_give_what_a_wide_real_strip_gives():
    """One lattice period with Bloch sides against 6 periods with plain periodic sides and a real
    wave whose tangential wavenumber fits them (2 pi / 6 periods, about 33 degrees at 300 kHz)."""
    M = 6
    q_t = 2 * math.pi / (M * math.sqrt(3) * TABLE1.diameter)
    lo, hi = 1.0, 80.0
    for _ in range(50):                                   # the angle whose q_t fits
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if plane_wave(300e3, mid, "P", "x").q[1] < q_t else (lo, mid)
    kinds = ("dashpot", {"kind": "layer", "label": "layer", "layer_grains": 10, "layer_damping": 0.45})
    one = A.measure(300e3, lo, "P", "x", kinds)
    wide = A.measure(300e3, lo, "P", "x", kinds, periods=M, real=True)
    assert 25 < one["theta"] < 40 and wide["reliable"]
    for k in ("dashpot", "layer"):
        r1, r6 = 1 - one["kinds"][k]["absorbed"], 1 - wide["kinds"][k]["absorbed"]
        assert r6 == pytest.approx(r1, rel=1e-9), k          # measured: equal to 1e-15


def test_numpy_stepping_is_the_solvers():
    """The NumPy reference stepper (used by the plane-wave measurement) against the Taichi solver,
    with a layer."""
    sim = simulate(make_scene(boundary={"kind": "layer", "layer_grains": 3},
                              run={"duration": 10e-6, "time_dispersion": "none"}))
    m, res, src = sim.model, sim.result, sim.scene.source
    amp = np.asarray(src.direction) * src.amplitude

    def force(n):
        f = np.zeros(2 * m.n)
        f[2 * m.source_id: 2 * m.source_id + 2] = amp * ricker(n * res.dt, src.frequency, src.delay)
        return f

    rec, _ = integrate(m.stiffness_matrix(), m.mass, m.damping, m.wall_k, res.dt, res.steps,
                       record=range(res.steps), force=force)
    trace = np.array([rec[n][1][m.receiver_ids[0]] for n in range(res.steps)])
    ref = res.traces[0]
    assert np.max(np.abs(trace - ref)) < 1e-9 * np.max(np.abs(ref))


def test_receiver1_small_box():
    """The paper's measurement (Fig. 3, Receiver 1) in a small box: layer > dashpot > Eq. 11."""
    r = receiver1(("rigid", "absorbing", "eq11", "layer"), size=12e-3, distance=3e-3, duration=16e-6,
                    layer_grains=8)
    k = r["kinds"]
    assert k["layer"]["absorbed_energy"] > 0.97
    assert 0.5 < k["absorbing"]["absorbed_energy"] < k["layer"]["absorbed_energy"]
    assert k["eq11"]["absorbed_energy"] < 0.3
    assert k["layer"]["layer_grains_added"] > 0


def test_cli_writes_table_and_figure(tmp_path, capsys):
    out = tmp_path / "media"
    rc = main(["absorption", "--frequencies", "400e3", "--angles", "0,45", "--waves", "P", "--faces", "x",
               "--boundary", "dashpot", "--boundary", "layer", "--layer-grains", "10", "--no-receiver1",
               "--quiet", "--out", str(out)])
    assert rc == 0
    data = json.loads((out / "absorption.json").read_text())
    kinds = {r["kind"] for r in data["rows"]}
    assert kinds == {"rigid", "dashpot", "layer"}
    assert data["worst"]["layer"]["normal"]["absorbed"] > 0.95          # 10 grains: measured 97.4 %
    assert (out / "absorption.csv").read_text().startswith("face,wave,frequency")
    assert (out / "absorption.png").stat().st_size > 10_000
    assert "energy absorbed" in capsys.readouterr().out
    (out / "absorption.png").unlink()
    assert main(["absorption", "--replot", str(out / "absorption.json"), "--out", str(out)]) == 0
    assert (out / "absorption.png").stat().st_size > 10_000
    assert main(["absorption", "--replot", str(out / "absorption.csv"), "--out", str(out)]) == 2


@pytest.mark.parametrize("args, match", [
    (["--frequencies", "abc"], "--frequencies 'abc': expected numbers"),
    (["--frequencies", "900e3"], "--frequencies 900000: must lie in"),
    (["--frequencies", "1e3"], "packets get too long"),
    (["--angles", "95"], "--angles 95: must lie in \\[0, 85\\] degrees"),
    (["--layer-grains", "0"], "--layer-grains 0: must lie in"),
    (["--layer-damping", "-1"], "--layer-damping -1: must be >= 0"),
    (["--dt-safety", "1.5"], "--dt-safety 1.5: must lie in \\(0, 1\\)"),
    (["--packing", "rigid.toml", "--duration", "nan"], "--duration nan: must be a time > 0"),
    (["--packing", "rigid.toml", "--duration", "-1"], "--duration -1: must be a time > 0"),
    (["--packing", "rigid.toml", "--layer-grains", "0"], "--layer-grains 0: must lie in"),
    (["--packing", "rigid.toml", "--frequencies", "5e6"], "--frequencies 5e\\+06: must lie in"),
])
def test_cli_errors(args, match, capsys):
    assert main(["absorption", "--no-receiver1", *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and __import__("re").search(match, err), err


def test_cli_rejects_unknown_boundary(capsys):
    with pytest.raises(SystemExit):
        main(["absorption", "--boundary", "pml"])
    assert "invalid choice: 'pml'" in capsys.readouterr().err
