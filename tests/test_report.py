"""The Fig. 4 report: statistics against numpy/scipy, the table, atomic outputs, the CLI."""

from __future__ import annotations

import os

import numpy as np
import pytest
from scipy import stats

from softpeg_jax import cli, report
from softpeg_jax.checkpoint import RunFolder


def _results(n_trials=3, seeds=4, seed=0):
    rng = np.random.default_rng(seed)
    res = {}
    for v, scale in (("low", 1e-3), ("full", 3e-3)):
        err = np.abs(rng.normal(size=(seeds, n_trials))) * scale
        res[v] = {"error": err.tolist(), "success": (err < 1e-3).tolist(),
                  "nan": np.zeros((seeds, n_trials), bool).tolist()}
    cfg = {"n_seeds": seeds, "n_random_trials": 1, "n_learning_trials": n_trials, "protocol": "direct"}
    return {"config": cfg, "device": "cpu", "results": {"fit": res}}


def test_statistics_match_numpy_and_scipy():
    doc = _results(n_trials=12, seeds=6)
    summ = report.summarise(doc)["fit"]
    for v in ("low", "full"):
        err = np.asarray(doc["results"]["fit"][v]["error"])
        assert sorted(summ[v]["error_at"]) == [1, 5, 10, 12]  # the last trial is always shown
        for t, (m, s) in summ[v]["error_at"].items():
            np.testing.assert_allclose([m, s], [err[:, t - 1].mean(), err[:, t - 1].std(ddof=1)], rtol=1e-12)
    lo, fu = (np.asarray(doc["results"]["fit"][v]["error"]) for v in ("low", "full"))
    t = summ["_test"]
    np.testing.assert_allclose(t["final_error_p"], stats.mannwhitneyu(lo[:, -1], fu[:, -1]).pvalue, rtol=1e-12)
    np.testing.assert_allclose(t["mean_error_p"], stats.mannwhitneyu(lo.mean(1), fu.mean(1)).pvalue, rtol=1e-12)
    np.testing.assert_allclose(t["low_mean_error"], lo.mean(), rtol=1e-12)
    # one session: spread 0, not nan; all-equal samples: p = 1; an empty side: nan
    assert report.session_std(np.array([2.0])) == 0.0
    assert report.mann_whitney([1.0, 1.0], [1.0]) == 1.0 and np.isnan(report.mann_whitney([np.nan], [1.0]))
    assert report.table_trials(2) == [1, 2] and report.table_trials(20) == [1, 5, 10, 20]


def test_a_diverged_session_is_left_out_of_the_tests_and_the_table_says_so():
    doc = _results(n_trials=3, seeds=4)
    err = np.asarray(doc["results"]["fit"]["low"]["error"])
    err[1, 1] = np.nan
    doc["results"]["fit"]["low"]["error"] = err.tolist()
    t = report.summarise(doc)["fit"]["_test"]
    fu = np.asarray(doc["results"]["fit"]["full"]["error"])
    keep = np.array([True, False, True, True])
    np.testing.assert_allclose(t["mean_error_p"], stats.mannwhitneyu(err[keep].mean(1), fu.mean(1)).pvalue,
                               rtol=1e-12)
    np.testing.assert_allclose(t["low_mean_error"], err[keep].mean(), rtol=1e-12)
    assert t["n_sessions_tested"]["low"] == [4, 3]  # its final trial is finite, its mean is not
    table = report.markdown_table(doc)
    assert "sessions tested low 4/3 of 4" in table


def test_table_shows_the_last_trial_and_half_medians():
    doc = _results(n_trials=2, seeds=2)
    # trials to converge 1 and 2: median 1.5 (was printed "2")
    doc["results"]["fit"]["low"]["success"] = [[True, True], [False, True]]
    table = report.markdown_table(doc)
    assert "error @ trial 2" in table and "| 1.5 |" in table
    assert "sample standard deviation" in table
    one = _results()
    del one["results"]["fit"]["full"]
    assert "Significance" not in report.markdown_table(one)  # no pair to test: no empty header


def test_outputs_are_all_or_nothing(tmp_path):
    """A figure that cannot be written leaves results.json and table.md as they were
    (they used to be replaced first, and a temporary .png was left behind)."""
    run = RunFolder(str(tmp_path))
    doc = _results()
    run.write_outputs(doc)
    before = {f: open(tmp_path / f, "rb").read() for f in ("results.json", "table.md")}
    os.remove(tmp_path / "fig4.png")
    os.mkdir(tmp_path / "fig4.png")  # now unwritable as a file
    changed = _results(seed=1)
    with pytest.raises(OSError):
        run.write_outputs(changed)
    assert {f: open(tmp_path / f, "rb").read() for f in ("results.json", "table.md")} == before
    assert sorted(os.listdir(tmp_path)) == ["fig4.png", "results.json", "table.md"]


def test_report_refuses_configuration_flags(capsys):
    """--report used to ignore them silently (it reports the run as configured)."""
    assert cli.main(["sweep", "--out", "nowhere", "--report", "--seeds", "7", "--primitives", "insertion"]) == 2
    err = capsys.readouterr().err
    assert "--seeds" in err and "--primitives" in err and "run folder" in err
