"""``jaxslam loops``: files, columns and summary keys on real logs; bad input is a named error."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from jaxslam.cli.main import main
from jaxslam.io.carmen import read_carmen


def _read(out):
    with open(out / "loops.csv") as fh:
        rows = list(csv.DictReader(fh))
    return rows, json.loads((out / "summary.json").read_text())


def test_loops_scancontext(tmp_path, data_file):
    data_file("lidar", "carmen2d", "aces-corrected.log.gz")
    out = tmp_path / "sc"
    assert (
        main(
            [
                "loops",
                "aces",
                "--out",
                str(out),
                "--max-scans",
                "300",
                "--exclude-recent",
                "30",
                "--gt-dist",
                "2",
            ]
        )
        == 0
    )
    rows, summ = _read(out)
    cols = ["query", "match", "score", "yaw_rad", "accepted", "dx", "dy", "dtheta"]
    assert list(rows[0]) == cols
    assert all(r["dx"] == r["dy"] == r["dtheta"] == "" for r in rows)  # not verified
    assert int(rows[0]["query"]) == 31 and len(rows) == 300 - 31
    q = np.array([int(r["query"]) for r in rows])
    m = np.array([int(r["match"]) for r in rows])
    s = np.array([float(r["score"]) for r in rows])
    assert np.all(m < q - 30) and np.all((s >= 0) & (s <= 1))
    acc = np.array([r["accepted"] == "1" for r in rows])
    np.testing.assert_array_equal(acc, s < summ["threshold"])
    assert summ["pairs_evaluated"] >= len(rows)
    assert (out / "pr.png").stat().st_size > 1000 and (out / "loops.png").exists()
    # the PR figures, recomputed by hand from loops.csv and the log's corrected poses
    xy = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=300).poses[
        :, :2
    ]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    revisit = np.array([np.any(d[i, : max(i - 30, 0)] < 2.0) for i in range(300)])
    correct = d[q, m] < 2.0
    order = np.argsort(s, kind="stable")  # most similar first
    hits = np.cumsum(correct[order])
    precision, recall = hits / np.arange(1, len(q) + 1), hits / revisit.sum()
    f1 = np.max(
        np.where(hits > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-300), 0)
    )
    assert summ["queries_with_revisit"] == revisit.sum()
    assert summ["f1_max"] == pytest.approx(f1, abs=1e-4)
    d0 = recall[precision == 1].max() if np.any(precision == 1) else 0.0
    assert summ["detection_at_zero_fa"] == pytest.approx(d0, abs=1e-12)
    assert summ["accepted_correct"] == np.sum(acc & correct)
    # measured: F1 0.152, 7 of 87 accepted correct (21 queries with a revisit); a matcher that
    # picks a random earlier scan is right 0.6 % of the time (0.6 of 87 expected)
    assert summ["f1_max"] > 0.1 and summ["accepted_correct"] >= 5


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
        "--gt-dist",
        "2",
    ]
    assert main(args) == 0
    rows, summ = _read(out)
    s = np.array([float(r["score"]) for r in rows])
    assert np.all((s >= 0) & (s <= 1))
    assert summ["weak_classifiers"] == 20 and len(summ["top_features"]) == 5
    assert (out / "roc.png").exists() and (out / "pr.png").exists()
    # the pair set, by hand: every 3rd scan, pairs (i, j) with j < i - 50, a loop within 2 m
    xy = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"), max_scans=440).poses
    idx = np.arange(0, 440, 3)
    i, j = np.meshgrid(idx, idx, indexing="ij")
    keep = j < i - 50
    near = np.linalg.norm(xy[i[keep], :2] - xy[j[keep], :2], axis=1) < 2.0
    assert summ["pairs_evaluated"] == keep.sum() == 8515
    assert summ["positive_pairs"] == near.sum() == 190
    # measured: ROC AUC 0.657, pair average precision 0.0376; uninformative scores give 0.5 and
    # the positive rate 190 / 8515 = 0.022
    assert summ["roc_auc"] > 0.6
    assert summ["pair_average_precision"] > 1.3 * near.sum() / keep.sum()


def test_loops_bad_input(tmp_path, capsys):
    bad = tmp_path / "x.log"
    bad.write_text("FLASER 3 1.0 2.0\n")
    assert main(["loops", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "DataFormatError" in capsys.readouterr().err
    assert main(["loops", "no-such-log", "--out", str(tmp_path / "o")]) == 2
    assert main(["loops", str(bad), "--out", str(tmp_path / "o"), "--gt-dist", "-1"]) == 2
    capsys.readouterr()
    assert main(["loops", str(bad), "--out", str(tmp_path / "o"), "--repasses", "-1"]) == 2
    assert "--repasses >= 0" in capsys.readouterr().err
