"""The run-level ensemble helpers (analysis/ensemble.py): the coherent field of a run's traces, the
fit's measured velocity, realisation-aware intervals and their coverage check."""
import math

import numpy as np
import pytest
from test_coherent import DELAY, F0, chain, ensemble

from taichigran.analysis import ensemble as ens

LATTICE = {"packing": {"kind": "hexagonal", "vacancy_fraction": 0.0}}
VACANCIES = {"packing": {"kind": "hexagonal", "vacancy_fraction": 0.15}}


def test_perfect_lattice_is_recognised():
    assert ens.is_perfect_lattice(LATTICE) and ens.is_perfect_lattice({})
    assert not ens.is_perfect_lattice(VACANCIES)
    assert not ens.is_perfect_lattice({"packing": {"kind": "random"}})


def test_measure_run_reads_a_run_folders_arrays():
    vel, cols = ensemble(8, 0.3, seed=2, waves=("P",))
    traces = {"t": np.arange(vel.shape[1]) * 0.05e-6, "velocity": vel, "realisation": cols["realisation"],
              "receiver_xy": cols["receiver_xy"] + 20e-3, "receiver_distance": cols["receiver_distance"],
              "source_xy": np.array([20e-3, 20e-3])}
    scene = {**VACANCIES, "source": {"direction": [1.0, 0.0], "frequency": F0, "delay": DELAY},
             "boundary": {"kind": "absorbing"}}
    out = ens.measure_run(traces, scene, {"vp_eq10": 1800.0, "vs_eq10": 1300.0})
    assert out["realisations"] == 8 and not out["deterministic"]
    assert out["P"]["phase_velocity"] == pytest.approx(chain(F0, 800e3)[0], rel=0.03)
    summary = {"scene": scene, "coherent": out}
    v, interval, label = ens.fit_velocity(summary)
    assert label == "coherent" and interval[0] <= v <= interval[1]
    assert v == pytest.approx(chain(F0, 800e3)[1], rel=0.15)


def test_fit_velocity_says_why_there_is_none():
    assert ens.fit_velocity({"scene": LATTICE})[0] is None
    v, _, why = ens.fit_velocity({"scene": VACANCIES, "coherent": {"P": {"group_velocity": None,
                                                                           "notes": ["below the noise"]}}})
    assert v is None and "below the noise" in why
    assert "no coherent measurement" in ens.fit_velocity({"scene": VACANCIES})[2]


def test_fit_velocity_takes_the_phase_where_the_group_is_loose():
    """A group velocity picked at two distances (interval a factor 2.4 wide) gives way to the phase
    velocity measured to +-5 %; a group velocity known to +-10 % is kept."""
    def summary(group_interval):
        return {"scene": VACANCIES, "coherent": {"P": {"group_velocity": 1227.0, "group_velocity_interval":
                                                       group_interval, "phase_velocity": 1031.0,
                                                       "phase_velocity_interval": [980.0, 1080.0]}}}
    v, interval, label = ens.fit_velocity(summary([789.0, 1909.0]))
    assert v == 1031.0 and interval == [980.0, 1080.0] and label.startswith("coherent phase")
    assert "2.42" in label
    assert ens.fit_velocity(summary([1110.0, 1350.0]))[:2] == (1227.0, [1110.0, 1350.0])
    assert ens.fit_velocity(summary([None, None]))[0] == 1031.0     # an open interval: the phase
    # a group velocity from one distance (no interval) or one a factor 3 wide is no measurement
    for interval in ([None, None], [726.0, 2271.0]):
        v, _, why = ens.fit_velocity({"scene": VACANCIES, "coherent": {"P": {
            "group_velocity": 1284.0, "group_velocity_interval": interval, "phase_velocity": None}}})
        assert v is None and "too loose to use: group 1284 m/s" in why


def test_per_realisation_splits_a_group():
    parts = ens.per_realisation([0, 1, 4, 5], [0, 1, 1, 1, 0, 1])
    assert [p.tolist() for p in parts] == [[0, 4], [1, 5]]


def test_realisation_interval_widens_the_profile():
    x = np.array([1.0, 1.3, 0.8, 1.1])
    out = ens.realisation_interval(lambda keep: x[keep].mean(), 4, x.mean(), (1.02, 1.08))
    lo, hi = out["interval_realisations"]
    assert lo < 1.02 and hi > 1.08 and out["realisation_spread"]["n_units"] == 4
    one = ens.realisation_interval(lambda keep: 1.0, 1, 1.0, (0.9, 1.1))
    assert one["interval_realisations"] == [0.9, 1.1]
    assert "one realisation" in one["realisation_spread"]["note"]


def test_extinction_entry_for_fit_json():
    assert ens.extinction(None)["note"] == "not measured"
    p = {"extinction_length": 2e-3, "extinction_interval": [1e-3, 4e-3], "finite": True, "notes": []}
    assert ens.extinction({"P": p})["value"] == 2e-3
    lattice = {"extinction_length": None, "finite": False, "extinction_interval": [None, None],
               "notes": ["a perfect lattice does not scatter, so no finite l_ext"]}
    e = ens.extinction({"P": lattice})
    assert e["value"] is None and not e["finite"] and "perfect lattice" in e["note"]


def test_coverage_check_finds_the_profile_too_narrow():
    """l of a subset = the mean of its realisations' values (log-normal scatter 30 %), with a
    'profile' interval of +-2 %: the profile alone covers the 64-value rarely, combined nearly
    always."""
    x = np.random.default_rng(4).lognormal(0.0, 0.3, 64)

    def fit_group(keep):
        v = float(x[keep].mean())
        return v, (0.98 * v, 1.02 * v)

    out = ens.coverage_check(fit_group, 64, size=4, count=80, seed=2)
    assert out["subsets"] == 80 and out["reference"] == pytest.approx(x.mean())
    assert out["profile"]["coverage"] < 0.3
    assert out["combined"]["coverage"] >= 0.9
    assert out["jackknife"]["n"] == 80 and math.isfinite(out["subset_l"][1])


def ensemble_run(path, n_real):
    """A run folder of n_real realisations of one ring (test_fit.make_run's Eq. 2 envelopes), each
    realisation's energy wobbling by its own factor exp(0.3 sin(k 2e5 t)) (k = 1..n_real)."""
    from test_fit import make_run

    run = make_run(path, distances=(7e-3,), n_per=4, fit_table={"sensitivity": False})
    with np.load(run / "traces.npz") as z:
        arrays = {k: z[k] for k in z.files}
    scatter = np.exp(0.3 * np.sin(np.outer(np.arange(1, n_real + 1), arrays["t"]) * 2e5))
    arrays["velocity"] = np.concatenate([arrays["velocity"] * np.sqrt(s)[None, :, None] for s in scatter])
    for key in ("receiver_xy", "receiver_grain_xy", "receiver_ids", "receiver_group", "receiver_distance"):
        arrays[key] = np.concatenate([arrays[key]] * n_real)
    arrays["realisation"] = np.repeat(np.arange(n_real), 4)
    np.savez(run / "traces.npz", **arrays)
    return run


def test_fit_run_uses_the_coherent_velocity_and_the_realisations(tmp_path):
    """A 4-realisation run folder of a disordered packing: the fit takes the coherent P group
    velocity, each group's interval widens with the realisation scatter, l_ext sits beside l."""
    import json

    from taichigran.analysis import fit_run

    run = ensemble_run(tmp_path / "r", 4)
    summary = json.loads((run / "summary.json").read_text())
    summary["scene"]["packing"] = VACANCIES["packing"]
    summary["coherent"] = {"P": {"group_velocity": 1000.0, "group_velocity_interval": [900.0, 1100.0],
                                 "extinction_length": 2e-3, "extinction_interval": [1e-3, 4e-3],
                                 "finite": True, "notes": []}}
    (run / "summary.json").write_text(json.dumps(summary))
    out = fit_run.fit_run(run)
    g = out["groups"][0]
    assert g["velocity_source"] == "coherent group" and g["velocity"] == 1000.0
    lo, hi = g["interval_realisations"]
    assert lo < g["interval"][0] and hi > g["interval"][1]
    assert g["realisation_spread"]["n_units"] == 4
    assert g["extinction_length"] == 2e-3 and out["extinction_length"]["finite"]
    del summary["coherent"]
    (run / "summary.json").write_text(json.dumps(summary))
    out = fit_run.fit_run(run)
    assert out["groups"][0]["velocity_source"] == "group"
    assert any("no measured P group velocity" in w for w in out["warnings"])


def test_interval_coverage_of_a_run_folder(tmp_path):
    """The calibration check end to end on an 8-realisation folder, subsets of 2: every subset fitted
    through fit_run; the realisation-aware intervals are the wider ones."""
    from taichigran.analysis.calibration import interval_coverage, write_subset

    run = ensemble_run(tmp_path / "r", 8)
    sub = write_subset(run, [1, 5], tmp_path / "sub")
    with np.load(sub / "traces.npz") as z:
        assert sorted(set(z["realisation"].tolist())) == [1, 5] and z["velocity"].shape[0] == 8
    out = interval_coverage(run, size=2)
    assert out["n_realisations"] == 8 and out["subsets"] == 4
    g = out["groups"][0]
    assert g["profile"]["n"] == g["combined"]["n"] == 4
    assert g["combined"]["covered"] >= g["profile"]["covered"]
    assert out["pooled"]["combined"]["n"] == 4


def test_fit_run_says_which_coherent_velocity_and_writes_under_its_name(tmp_path, capsys):
    """Where the group velocity's interval is loose and the phase velocity's tight, fit.json's
    velocity_source says "coherent phase"; `name` puts the fit in <name>.json beside fit.json, and
    `progress` reports each receiver group."""
    import json

    from taichigran.analysis import fit_run

    run = ensemble_run(tmp_path / "r", 4)
    summary = json.loads((run / "summary.json").read_text())
    summary["scene"]["packing"] = VACANCIES["packing"]
    summary["coherent"] = {"P": {"group_velocity": 1227.0, "group_velocity_interval": [789.0, 1909.0],
                                 "phase_velocity": 1031.0, "phase_velocity_interval": [933.0, 1139.0],
                                 "finite": False, "notes": []}}
    (run / "summary.json").write_text(json.dumps(summary))
    out = fit_run.fit_run(run, name="fit_free", progress=True)
    assert (run / "fit_free.json").is_file() and not (run / "fit.json").exists()
    g = out["groups"][0]
    assert g["velocity_source"] == "coherent phase" and g["velocity"] == 1031.0
    assert out["transport"]["vp_source"] == "coherent phase"
    assert "receiver group 1/1" in capsys.readouterr().err
