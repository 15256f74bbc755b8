"""``jaxslam pgo``: both backends reach the error GTSAM reaches on its own reading of the file, the
written graph re-reads to the reported error, and the timings mean the same for both backends."""

from __future__ import annotations

import json

import pytest

from jaxslam.cli.main import main

gtsam = pytest.importorskip("gtsam")


@pytest.fixture(scope="module")
def gtsam_reference(data_file):
    """GTSAM alone: its TORO reader, Cauchy(1) on the loop closures (|i - j| != 1), LM run to a
    tight tolerance. -> (initial error, final error, robust graph)."""
    fg, vals = gtsam.load2D(str(data_file("posegraph", "gtsam", "w100.graph")))
    g = gtsam.NonlinearFactorGraph()
    for k in range(fg.size()):
        f = fg.at(k)
        i, j = f.keys()
        model = f.noiseModel()
        if abs(int(j) - int(i)) != 1:
            model = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy(1.0), model)
        g.add(gtsam.BetweenFactorPose2(i, j, f.measured(), model))
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(1e-12)
    p.setMaxIterations(100)
    out = gtsam.LevenbergMarquardtOptimizer(g, vals, p).optimize()
    return g.error(vals), g.error(out), g


@pytest.mark.parametrize("backend", ["jax", "gtsam"])
def test_pgo_cli(data_file, tmp_path, backend, gtsam_reference):
    path = data_file("posegraph", "gtsam", "w100.graph")
    out = tmp_path / backend
    args = [
        "pgo",
        str(path),
        "--backend",
        backend,
        "--robust",
        "cauchy",
        "--tolerance",
        "tight",
        "--out",
        str(out),
    ]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["backend"] == backend and s["nodes"] == 100 and s["edges"] == 300
    assert s["result"] == "converged"
    # measured: initial 30.2201868816 (both), final 0.56716852429 (GTSAM alone and our GTSAM
    # backend), 0.56716852447 (JAX). GTSAM stopped early (rel_tol 0.9) ends at 0.5671844 (2.8e-5
    # relative: fails); Huber in place of Cauchy starts at 38.5
    e0, e1, g = gtsam_reference
    assert s["initial_error"] == pytest.approx(e0, rel=1e-9)
    assert s["final_error"] == pytest.approx(e1, rel=1e-6)
    # the optimised file, read by GTSAM and scored on its own robust graph, has the reported error
    _, vals = gtsam.readG2o(str(out / "optimized.g2o"), False)
    assert vals.size() == 100
    assert g.error(vals) == pytest.approx(s["final_error"], rel=1e-6)
    assert (out / "before_after.png").stat().st_size > 10_000
    # one meaning of the timings for both backends (see `jaxslam pgo --help`)
    assert s["time_s"] == s["solve_s"] > 0 and s["prepare_s"] > 0 and s["load_s"] > 0
    assert s["total_s"] == pytest.approx(s["load_s"] + s["prepare_s"] + s["solve_s"])
    assert s["prepare"] == ("jit compilation" if backend == "jax" else "conversion to GTSAM")


@pytest.mark.parametrize("backend", ["jax", "gtsam"])
def test_pgo_cli_default_stops_as_gtsam_does(data_file, tmp_path, backend):
    """The default stopping rule is GTSAM's default one: on the same graph our solve and GTSAM
    run as its documentation shows (default LevenbergMarquardtParams) end at the same error, in
    about as many iterations, and both report convergence with exit status 0."""
    path = data_file("posegraph", "gtsam", "w100.graph")
    fg, vals = gtsam.load2D(str(path))
    params = gtsam.LevenbergMarquardtParams()  # relative and absolute error tolerance 1e-5
    opt = gtsam.LevenbergMarquardtOptimizer(fg, vals, params)
    ref = fg.error(opt.optimize())
    out = tmp_path / backend
    assert main(["pgo", str(path), "--backend", backend, "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["result"] == "converged" and s["tolerance"]["rule"] == "gtsam"
    assert s["tolerance"]["rel_tol"] == params.getRelativeErrorTol() == 1e-5
    assert s["tolerance"]["abs_tol"] == params.getAbsoluteErrorTol() == 1e-5
    assert s["final_error"] == pytest.approx(ref, rel=1e-4)
    assert abs(s["iterations"] - opt.iterations()) <= 2


def test_pgo_cli_errors(tmp_path):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    assert main(["pgo", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert main(["pgo", str(tmp_path / "missing.g2o"), "--out", str(tmp_path / "o")]) == 2
