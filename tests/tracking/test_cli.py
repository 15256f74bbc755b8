"""``jaxslam track``: a small Monte Carlo run end to end; run 0's written estimates give, by an
independent scipy OSPA, the OSPA the command reports; bad input is a named error."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from jaxslam.cli.main import build_parser, main


def _ospa(X, Y, c=100.0):
    """OSPA of order 1 with cut-off c (Schuhmacher et al. 2008), by scipy's assignment."""
    m, n = len(X), len(Y)
    if m == n == 0:
        return 0.0
    if m == 0 or n == 0:
        return c
    D = np.minimum(np.linalg.norm(X[:, None] - Y[None], axis=-1), c)
    r, k = linear_sum_assignment(D)
    return (D[r, k].sum() + c * abs(m - n)) / max(m, n)


def test_track_vo_ma_runs_and_scores(tmp_path, capsys):
    from jaxslam.sim.tracking import vo_ma_truth

    out = tmp_path / "vo"
    assert main(["track", "--scenario", "vo-ma", "--runs", "2", "--out", str(out)]) == 0
    # the CLI contract (tests/cli/test_contract.py lists this test as the one that covers "track")
    from jaxslam.cli._common import closing_problems, contract_problems

    assert contract_problems(out, "track") == []
    assert closing_problems(capsys.readouterr().out, out, "track") == []
    s = json.loads((out / "summary.json").read_text())
    assert s["runs"] == 2 and s["filter"] == "GM-PHD" and s["ospa_cutoff_m"] == 100.0
    for png in s["pngs"]:
        assert (out / png).stat().st_size > 10_000
    f = s["filters"]["GM-PHD"]
    assert f["overflow"] == 0 and len(f["ospa_per_run"]) == 2
    assert s["mean_ospa"] == pytest.approx(np.mean(f["ospa_per_run"]), rel=1e-5)
    # run 0 from the CSV, scored by the scipy OSPA against the true positions
    rows = np.loadtxt(out / "estimates_run0.csv", delimiter=",", skiprows=1, ndmin=2)
    truth, alive = (np.asarray(a) for a in vo_ma_truth(100))
    per_step = [
        _ospa(rows[rows[:, 0] == k, 1:3], truth[k][alive[k]][:, :2]) for k in range(len(truth))
    ]
    assert f["ospa_per_run"][0] == pytest.approx(np.mean(per_step), rel=1e-4)
    # measured: mean OSPA 21.05 m, cardinality error 0.365 (2 runs, seed 0); a filter that
    # finds nothing scores the cut-off, 100 m
    assert s["mean_ospa"] < 28.0 and s["mean_cardinality_error"] < 0.6


def test_tracking_runs_in_groups():
    """3 runs in groups of 2 (the last group padded with a copy, dropped): the callback sees the
    compile step, then each group; three different runs; the means over exactly those three.
    (Groups of 2 share the compiled program of the 2-run command above: same module, same
    process under ``--dist loadscope``.)"""
    from jaxslam.pipelines.track import run_tracking

    calls = []
    res = run_tracking("vo-ma", 3, 0, group_size=2, callback=lambda *a: calls.append(a))
    assert calls == [("GM-PHD", 0, 3), ("GM-PHD", 0, 3), ("GM-PHD", 2, 3), ("GM-PHD", 3, 3)]
    f = res.filters["GM-PHD"]
    assert f.ospa_per_run.shape == (3,) and f.cardinality_error_per_run.shape == (3,)
    assert len(set(np.round(f.ospa_per_run, 6))) == 3  # three different runs, not copies
    s = res.summary()
    assert s["mean_ospa"] == pytest.approx(float(f.ospa_per_run.mean()))
    assert s["runs"] == 3 and s["filter"] == "GM-PHD" and s["ospa_cutoff_m"] == 100.0
    # the curve is the mean over the three runs, not over the padded four
    np.testing.assert_allclose(f.ospa_curve.mean(), f.ospa_per_run.mean(), rtol=1e-5)


def test_track_registered_and_validates(tmp_path, capsys):
    args = build_parser().parse_args(["track", "--scenario", "laser", "--out", str(tmp_path)])
    assert args.scenario == "laser" and args.runs == 10
    assert main(["track", "--runs", "0", "--out", str(tmp_path)]) == 2
    assert "ConfigError" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_parser().parse_args(["track", "--scenario", "nope", "--out", str(tmp_path)])
