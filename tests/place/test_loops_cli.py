"""``jaxslam loops``: files, columns and summary keys on real logs; bad input is a named error."""

from __future__ import annotations

import csv
import json

import numpy as np

from jaxslam.cli.main import main


def _read(out):
    with open(out / "loops.csv") as fh:
        rows = list(csv.DictReader(fh))
    return rows, json.loads((out / "summary.json").read_text())


def test_loops_scancontext(tmp_path, data_file):
    data_file("lidar", "carmen2d", "aces-corrected.log.gz")
    out = tmp_path / "sc"
    assert (
        main(["loops", "aces", "--out", str(out), "--max-scans", "300", "--exclude-recent", "30"])
        == 0
    )
    rows, summ = _read(out)
    assert list(rows[0]) == ["query", "match", "score", "yaw_rad", "accepted"]
    assert int(rows[0]["query"]) == 31 and len(rows) == 300 - 31
    q = np.array([int(r["query"]) for r in rows])
    m = np.array([int(r["match"]) for r in rows])
    s = np.array([float(r["score"]) for r in rows])
    assert np.all(m < q - 30) and np.all((s >= 0) & (s <= 1))
    acc = np.array([r["accepted"] == "1" for r in rows])
    np.testing.assert_array_equal(acc, s < summ["threshold"])
    for k in ("f1_max", "detection_at_zero_fa", "pairs_evaluated"):
        assert k in summ
    assert 0 < summ["f1_max"] <= 1 and summ["pairs_evaluated"] >= len(rows)
    assert (out / "pr.png").stat().st_size > 1000 and (out / "loops.png").exists()


def test_loops_adaboost(tmp_path, data_file):
    data_file("lidar", "carmen2d", "aces-corrected.log.gz")
    out = tmp_path / "ab"
    args = [
        "loops",
        "intel",
        "--method",
        "adaboost",
        "--out",
        str(out),
        "--max-scans",
        "440",  # the shape of ACES (the training log): one compilation of the scan features
        "--train",
        "aces",
        "--n-estimators",
        "20",
        "--stride",
        "3",
    ]
    assert main(args) == 0
    rows, summ = _read(out)
    s = np.array([float(r["score"]) for r in rows])
    assert np.all((s >= 0) & (s <= 1))
    assert summ["weak_classifiers"] == 20 and len(summ["top_features"]) == 5
    assert 0 <= summ["detection_at_zero_fa"] <= 1 and summ["pairs_evaluated"] > 0
    assert (out / "roc.png").exists() and (out / "pr.png").exists()


def test_loops_bad_input(tmp_path, capsys):
    bad = tmp_path / "x.log"
    bad.write_text("FLASER 3 1.0 2.0\n")
    assert main(["loops", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "DataFormatError" in capsys.readouterr().err
    assert main(["loops", "no-such-log", "--out", str(tmp_path / "o")]) == 2
    assert main(["loops", str(bad), "--out", str(tmp_path / "o"), "--gt-dist", "-1"]) == 2
