"""``jaxslam pgo``: outputs exist, the written graph re-reads to the reported error (GTSAM)."""

from __future__ import annotations

import json

import pytest

from jaxslam.cli.main import main

gtsam = pytest.importorskip("gtsam")


@pytest.mark.parametrize("backend", ["jax", "gtsam"])
def test_pgo_cli(data_file, tmp_path, backend):
    path = data_file("posegraph", "gtsam", "w100.graph")
    out = tmp_path / backend
    args = ["pgo", str(path), "--backend", backend, "--out", str(out)]
    if backend == "gtsam":
        args += ["--robust", "cauchy"]
    assert main(args) == 0
    s = json.loads((out / "summary.json").read_text())
    for k in ("initial_error", "final_error", "iterations", "time_s", "nodes", "edges", "backend"):
        assert k in s
    assert s["backend"] == backend and s["nodes"] == 100 and s["edges"] == 300
    assert (out / "before_after.png").stat().st_size > 10_000
    # the optimised file, read by GTSAM, has the reported error (the prior term is ~0)
    fg, vals = gtsam.readG2o(str(out / "optimized.g2o"), False)
    assert fg.size() == 300 and vals.size() == 100
    if backend == "jax":
        assert abs(fg.error(vals) - s["final_error"]) <= 1e-6 * s["final_error"]
        assert s["final_error"] < 0.02 * s["initial_error"]


def test_pgo_cli_errors(tmp_path):
    bad = tmp_path / "bad.g2o"
    bad.write_text("VERTEX_SE2 0 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n")
    assert main(["pgo", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert main(["pgo", str(tmp_path / "missing.g2o"), "--out", str(tmp_path / "o")]) == 2
