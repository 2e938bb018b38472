"""Mean-free-path inversion (inversion.fit) on synthetic Eq. 2 envelopes, and the run-folder
post-processor (fit_run.fit_run, the [fit] table, the `fit` verb, fit.png) on synthetic run folders."""
import dataclasses
import json
import math

import numpy as np
import pytest

from taichigran import cli
from taichigran.analysis import fit_run as fitting
from taichigran.analysis import inversion, rte
from taichigran.config.fit import FitConfig, parse_fit_table
from taichigran.errors import UserError
from taichigran.viz import fit_plot

L, V, R = 0.7e-3, 1000.0, 7e-3          # m, m/s, m
DT = 0.25e-6
T = np.arange(0, 100e-6, DT)
SMOOTH = 7.5e-6                          # 3 periods at 400 kHz
BOX, SRC, REC = (30e-3, 10.8e-3), (15e-3, 5.4e-3), (6e-3, 5.4e-3)   # paper Fig. 6, L = 9 mm


def samples(r, l=L, v=V, b=0.0, t=T):
    """Synthetic data: Eq. 2 averaged over each sample (what a sampled envelope of it would hold)."""
    return rte.smoothed_energy_density(r, t, l, v, DT, absorption=b)


# ---------------------------------------------------------------------------------------------- fit


@pytest.mark.parametrize("smoothing", [None, SMOOTH])
def test_noise_free_recovery(smoothing):
    f = inversion.fit(T, 5.0 * samples(R), velocity=V, distance=R, smoothing=smoothing)
    assert f.ok and not f.at_bound
    assert abs(f.mean_free_path / L - 1) < 1e-3
    assert f.interval[0] <= f.mean_free_path <= f.interval[1]
    assert f.log_source[0] == pytest.approx(math.log(5.0), abs=1e-3)
    assert f.misfit < 1e-4


def test_joint_fit_of_two_distances():
    e = np.stack([samples(7e-3), 0.5 * samples(14e-3)])
    f = inversion.fit(T, e, velocity=V, distance=[7e-3, 14e-3], smoothing=SMOOTH, common_source=False)
    assert abs(f.mean_free_path / L - 1) < 1e-3
    assert len(f.log_source) == 2
    assert f.log_source[1] - f.log_source[0] == pytest.approx(math.log(0.5), abs=1e-3)


def test_absorption_recovered():
    b = 3e4
    f = inversion.fit(T, samples(R, b=b), velocity=V, distance=R, smoothing=SMOOTH, fit_absorption=True)
    assert abs(f.mean_free_path / L - 1) < 1e-3
    assert abs(f.absorption / b - 1) < 1e-3


def test_noisy_interval_covers_truth():
    rng = np.random.default_rng(12345)
    covered, errors = 0, []
    for _ in range(10):
        f = inversion.fit(T, samples(R) * rng.lognormal(0.0, 0.5, T.size), velocity=V, distance=R,
                    smoothing=SMOOTH)
        assert f.ok
        covered += f.interval[0] <= L <= f.interval[1]
        errors.append(f.mean_free_path / L - 1)
        assert f.interval[0] < f.mean_free_path < f.interval[1]
    assert covered >= 8                   # 95 % intervals (measured coverage 91-96 % over 100 seeds)
    assert abs(np.mean(errors)) < 0.03


def test_box_data_free_space_biased_low_box_model_right():
    e = rte.box_energy_density(REC, T, L, V, SRC, BOX, window=DT)
    free = inversion.fit(T, e, velocity=V, distance=9e-3, smoothing=SMOOTH)
    box = inversion.fit(T, e, velocity=V, source=SRC, receiver=REC, box=BOX, smoothing=SMOOTH)
    assert free.mean_free_path < 0.9 * L                   # walls add late energy: looks like more scattering
    assert abs(box.mean_free_path / L - 1) < 1e-3
    assert box.model == "box" and free.model == "free"
    # the bias grows with the window length (docs/model.md, 'Free-space fit of box data')
    short = inversion.fit(T, e, velocity=V, distance=9e-3, smoothing=SMOOTH, window=(17e-6, 45e-6))
    assert free.mean_free_path < short.mean_free_path < L


def test_wrong_velocity_moves_l():
    # far from the source the envelope constrains v l: Eq. 10's speed (27 % high) puts l low
    f = inversion.fit(T, samples(R), velocity=1.273 * V, distance=R, smoothing=SMOOTH)
    assert f.mean_free_path < 0.85 * L


def test_velocity_fitted_jointly():
    f = inversion.fit(T, samples(R), velocity=(700.0, 1400.0), distance=R, smoothing=SMOOTH)
    assert abs(f.velocity / V - 1) < 1e-3
    assert abs(f.mean_free_path / L - 1) < 2e-3
    assert "velocity_fitted" in f.flags


def test_short_window_flagged():
    f = inversion.fit(T, samples(R), velocity=V, distance=R, smoothing=SMOOTH, window=(20e-6, 30e-6))
    assert "short_window" in f.flags
    assert any("short fit window" in w for w in f.warnings)


def test_single_scattering_regime_flagged():
    long = 15e-3                                             # l > distance
    f = inversion.fit(T, samples(R, l=long), velocity=V, distance=R, smoothing=SMOOTH)
    assert "single_scattering" in f.flags or f.at_bound
    rng = np.random.default_rng(3)
    noisy = inversion.fit(T, samples(R, l=long) * rng.lognormal(0, 0.5, T.size), velocity=V, distance=R,
                    smoothing=SMOOTH)
    assert not noisy.ok or {"single_scattering", "poorly_constrained"} & set(noisy.flags)
    assert "single_scattering" not in inversion.fit(T, samples(R), velocity=V, distance=R).flags


def test_no_scattering_runs_to_bound_and_says_so():
    # the l -> infinity limit of Eq. 2: a 1 / sqrt(v^2 t^2 - r^2) tail behind the front, no coda
    vt = V * T
    e = np.where(vt > R + V * DT, 1.0 / np.sqrt(np.maximum(vt ** 2 - R ** 2, 1e-30)), 0.0)
    f = inversion.fit(T, e, velocity=V, distance=R, smoothing=SMOOTH)
    assert not f.ok and (f.at_bound or f.best > 10 * R)      # runs to (or towards) its upper bound
    assert math.isnan(f.mean_free_path) and all(math.isnan(x) for x in f.interval)
    assert "no_scattering" in f.flags
    assert any("no scattering detected" in w for w in f.warnings)
    d = f.to_dict()
    assert d["mean_free_path"] is None and "no_scattering" in d["flags"]
    json.dumps(d, allow_nan=False)


def test_fit_rejects_bad_input():
    with pytest.raises(ValueError, match="uniformly"):
        inversion.fit(np.r_[T[:10], T[11:]], samples(R)[1:], velocity=V, distance=R)
    with pytest.raises(ValueError, match="distance"):
        inversion.fit(T, samples(R), velocity=V)
    with pytest.raises(ValueError, match="usable samples"):
        inversion.fit(T, samples(R), velocity=V, distance=R, window=(1.0, 2.0))


# ------------------------------------------------------------------------------------- run folders


def make_run(path, *, kind="absorbing", distances=(7e-3, 14e-3), n_per=4, box=None, src=(20e-3, 20e-3),
             l=L, v_group=V, no_scatter=False, fit_table=None, duration=100e-6, mass=1.02e-3, f=400e3):
    """A run folder in the simulator's formats, its receiver envelopes Eq. 2 at the group velocity.

    Each receiver moves in a circle, v = a (cos, sin)(2 pi f t), so 1/2 m |v|^2 is exactly the
    envelope E(t) asked for (sample averages of Eq. 2, in free space or by images in `box`).
    """
    path.mkdir(parents=True, exist_ok=True)
    t = np.arange(0, duration, DT)
    vel, rxy, grp, dist = [], [], [], []
    for g, d in enumerate(distances):
        for k in range(n_per):
            ang = 2 * np.pi * k / n_per
            xy = np.array(src) + d * np.array([np.cos(ang), np.sin(ang)])
            if box is not None:
                o = np.array(box[:2])
                e = rte.box_energy_density(xy - o, t, l, v_group, np.array(src) - o,
                                           (box[2] - box[0], box[3] - box[1]), window=DT)
            elif no_scatter:
                vt = v_group * t
                e = np.where(vt > d + v_group * DT, 1 / np.sqrt(np.maximum(vt ** 2 - d ** 2, 1e-30)), 0.0)
            else:
                e = rte.smoothed_energy_density(d, t, l, v_group, DT)
            a = np.sqrt(2 * 1e-9 * e / mass)
            ph = 2 * np.pi * f * t
            vel.append(np.stack([a * np.cos(ph), a * np.sin(ph)], axis=-1))
            rxy.append(xy)
            grp.append(g)
            dist.append(d)
    np.savez(path / "traces.npz", t=t, velocity=np.array(vel), receiver_xy=np.array(rxy),
             receiver_grain_xy=np.array(rxy), receiver_ids=np.arange(len(vel)) + 100,
             receiver_group=np.array(grp), receiver_distance=np.array(dist), source_xy=np.array(src),
             source_id=7, frequency=f)
    scene = {"name": "synthetic", "material": {"diameter": 0.7e-3, "density": 2650.0,
                                                "normal_stiffness": 3e9, "thickness": 1.0},
             "source": {"frequency": f}, "boundary": {"kind": kind},
             "receivers": [{"name": f"L = {d * 1e3:g} mm"} for d in distances]}
    if fit_table is not None:
        scene["fit"] = fit_table
    summary = {"scene": scene, "grain_mass": mass,
               "box": list(box) if box is not None else [0.0, 0.0, 40e-3, 40e-3],
               "theory": {"vp_eq10": 1273.4, "vs_eq10": 735.2, "vp_group_source_frequency": v_group,
                          "vs_group_source_frequency": 560.0},
               "measured": {"vp": None}}
    (path / "summary.json").write_text(json.dumps(summary))
    return path


def strict_json(path):
    def bad(x):
        raise AssertionError(f"non-standard JSON constant {x}")
    return json.loads(path.read_text(), parse_constant=bad)


def test_fit_run_absorbing(tmp_path):
    run = make_run(tmp_path / "abs")
    out = fitting.fit_run(run, plot=fit_plot.plot_fit)
    data = strict_json(run / "fit.json")
    assert data == out
    assert (run / "fit.png").stat().st_size > 20_000 and out["figure"] == "fit.png"
    assert out["models"] == ["free"] and out["velocity_choice"] == "group"
    assert out["scattering_detected"] is True
    for g in out["groups"]:
        assert g["velocity"] == V and g["velocity_source"] == "group"
        assert abs(g["mean_free_path"] / L - 1) < 1e-3
        assert g["interval"][0] <= g["mean_free_path"] <= g["interval"][1]
        assert g["n_receivers"] == 4 and g["smoothing_periods"] == 3.0
        sens = g["sensitivity"]
        assert {r["velocity_source"] for r in sens["velocity"]} == {"eq10", "group"}
        eq10 = next(r for r in sens["velocity"] if r["velocity_source"] == "eq10")
        assert eq10["mean_free_path"] < 0.85 * L            # Eq. 10 would be 20+ % off
        assert len(sens["window_end"]) == 4 and len(sens["smoothing"]) == 3
    assert out["joint"]["mean_free_path"] == pytest.approx(L, rel=1e-3)
    assert [g["distance"] for g in out["groups"]] == pytest.approx([7e-3, 14e-3])


def test_fit_run_rigid_box(tmp_path):
    box = (1e-3, 2e-3, 31e-3, 12.8e-3)                       # corner not at the origin
    run = make_run(tmp_path / "rigid", kind="rigid", box=box, src=(16e-3, 7.4e-3), distances=(9e-3,),
                   n_per=2, fit_table={"smoothing": 3.0, "sensitivity": False})
    out = fitting.fit_run(run, velocity="group")
    g = out["groups"][0]
    assert out["models"] == ["free", "box"] and g["model"] == "box"
    assert abs(g["mean_free_path"] / L - 1) < 1e-3
    assert g["fits"]["box"]["mean_free_path"] == pytest.approx(L, rel=1e-3)
    assert g["fits"]["free"]["mean_free_path"] < 0.9 * L       # the paper's protocol: biased low
    free_only = fitting.fit_run(run, model="free", config=FitConfig(sensitivity=False))
    assert free_only["models"] == ["free"] and "sensitivity" not in free_only["groups"][0]


def test_fit_run_perfect_lattice_says_no_scattering(tmp_path, capsys):
    run = make_run(tmp_path / "lattice", no_scatter=True, distances=(7e-3,))
    out = fitting.fit_run(run, config=FitConfig(sensitivity=False))
    g = out["groups"][0]
    assert out["scattering_detected"] is False and g["scattering_detected"] is False
    assert g["mean_free_path"] is None
    assert any("no scattering" in w for w in out["warnings"])
    table = fit_plot.format_table(out)
    assert "NO SCATTERING DETECTED" in table


def test_fit_run_config_and_overrides(tmp_path):
    run = make_run(tmp_path / "cfg", distances=(7e-3,), n_per=1,
                   fit_table={"velocity": "eq10", "smoothing": 2.0, "sensitivity": False})
    out = fitting.fit_run(run)                                  # the scene's own [fit] table
    assert out["groups"][0]["velocity_source"] == "eq10" and out["smoothing_periods"] == 2.0
    out = fitting.fit_run(run, velocity="group", window=(20e-6, 90e-6))
    g = out["groups"][0]
    assert g["velocity_source"] == "group" and g["window"] == [20e-6, 90e-6]
    assert abs(g["mean_free_path"] / L - 1) < 1e-3
    out = fitting.fit_run(run, velocity=1000.0)
    assert out["groups"][0]["velocity_source"] == "user"
    # Hilbert envelope of the band-passed velocity: the same l (the band-pass costs 0.2 %)
    out = fitting.fit_run(run, velocity="group", config=FitConfig(
        envelope="quadrature", bandpass=True, sensitivity=False))
    assert out["bandpass"] == [200e3, 600e3] and out["envelope"] == "quadrature"
    assert abs(out["groups"][0]["mean_free_path"] / L - 1) < 5e-3
    with pytest.raises(UserError, match="measured"):
        fitting.fit_run(run, velocity="measured")               # null in summary.json
    summary = json.loads((run / "summary.json").read_text())
    summary["measured"]["vp"] = 4.55e297                        # a failed pick
    (run / "summary.json").write_text(json.dumps(summary))
    out = fitting.fit_run(run, config=FitConfig())
    assert "measured" not in out["velocities_available"]
    assert any("implausible" in w for w in out["warnings"])


def test_fit_run_draws_only_when_asked_and_survives_a_failing_figure(tmp_path):
    run = make_run(tmp_path / "plot", distances=(7e-3,), n_per=1, fit_table={"sensitivity": False})
    out = fitting.fit_run(run)
    assert "figure" not in out and not (run / "fit.png").exists()

    def broken(path, figure):
        assert figure.groups[0][0]["name"] == "L = 7 mm" and figure.models == ["free"]
        raise RuntimeError("no display")

    out = fitting.fit_run(run, plot=broken)
    assert "figure" not in out and any("fit.png not drawn: RuntimeError" in w for w in out["warnings"])
    assert out["groups"][0]["mean_free_path"] == pytest.approx(L, rel=1e-3)
    assert strict_json(run / "fit.json") == out


def test_parse_fit_table():
    cfg = parse_fit_table({"model": "both", "velocity": 950, "window": [1e-5, 9e-5],
                                   "smoothing": 4, "fit_absorption": True, "envelope": "quadrature",
                                   "bandpass": [2e5, 6e5]}, "scene.toml")
    assert cfg == FitConfig(model="both", velocity=950.0, window=(1e-5, 9e-5), smoothing=4.0,
                                    fit_absorption=True, envelope="quadrature", bandpass=(2e5, 6e5))
    assert parse_fit_table({}, "x") == FitConfig()
    # what the scene stores in summary.json (dataclasses.asdict) parses back to the same config
    assert parse_fit_table(dataclasses.asdict(cfg), "summary.json") == cfg
    assert parse_fit_table(dataclasses.asdict(FitConfig()), "s") == FitConfig()
    with pytest.raises(AttributeError):
        cfg.model = "free"                                      # frozen
    cases = [({"modle": "box"}, "modle: unknown key"), ({"model": "rigid"}, "model"),
             ({"velocity": "fast"}, "velocity"), ({"window": [3e-5, 1e-5]}, "window"),
             ({"window": 1e-5}, "window"), ({"smoothing": "3"}, "smoothing"),
             ({"fit_absorption": 1}, "fit_absorption"), ({"bandpass": [6e5]}, "bandpass")]
    for table, key in cases:
        with pytest.raises(UserError) as err:
            parse_fit_table(table, "scenes/rigid.toml")
        msg = str(err.value)
        assert msg.startswith("scenes/rigid.toml: [fit]") and key in msg and "\n" not in msg


def test_fit_run_user_errors(tmp_path):
    with pytest.raises(UserError, match="no such run folder"):
        fitting.fit_run(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(UserError, match="traces.npz: not found"):
        fitting.fit_run(tmp_path / "empty")
    run = make_run(tmp_path / "r", distances=(7e-3,), n_per=1)
    with pytest.raises(UserError, match="model"):
        fitting.fit_run(run, model="square")
    (run / "summary.json").write_text("{not json")
    with pytest.raises(UserError, match="not valid JSON"):
        fitting.fit_run(run)


def test_cli_fit(tmp_path, monkeypatch, capsys):

    run = make_run(tmp_path / "run", distances=(7e-3,), n_per=2, fit_table={"sensitivity": False})
    assert cli.main(["fit", str(run), "--window", "2e-5", "9e-5", "--smoothing", "3"]) == 0
    out = capsys.readouterr().out
    assert "L = 7 mm" in out and "0.700" in out and "fit.json" in out
    assert (run / "fit.png").stat().st_size > 20_000
    assert cli.main(["fit", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("taichigran: error:") and "no such run folder" in err and err.count("\n") == 1
    assert cli.main(["fit", str(run), "--velocity", "warp"]) == 2
    assert "velocity" in capsys.readouterr().err
