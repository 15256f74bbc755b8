"""Loop verification: registration against the reference poses, a wrong candidate rejected, the
pairwise consistency and the accepted-set metrics by hand, and precision of accepted loops on two
shared logs."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import precision_score, recall_score

from jaxslam.io.carmen import read_carmen, scans_to_points
from jaxslam.place import evaluate as E
from jaxslam.place import verify as V


def test_compose_between_inverse():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 3))
    b = rng.normal(size=(20, 3))
    np.testing.assert_allclose(V.compose(a, V.between(a, b))[:, :2], b[:, :2], atol=1e-12)
    d = V.compose(a, V.between(a, b))[:, 2] - b[:, 2]
    np.testing.assert_allclose(np.sin(d), 0, atol=1e-12)


def test_consistency_by_hand():
    """Loops of nearby queries that agree through the odometry chains support each other; a
    loop whose pose is off by 1 m, or that has no neighbour, is rejected."""
    rng = np.random.default_rng(1)
    odo = np.cumsum(np.c_[np.full(60, 0.5), rng.normal(0, 0.05, (60, 2))], 0)
    world = V.compose(odo, np.zeros(3))  # the true poses: here the odometry itself
    q = np.array([50, 52, 54, 40])
    m = np.array([5, 6, 8, 30])
    rel = V.between(world[m], world[q])
    rel[2] = V.compose(rel[2], [1.0, 0.0, 0.0])  # the third loop is wrong by 1 m
    ok = np.ones(4, bool)
    cfg = V.VerifyConfig(consistency_window=4)
    got = V.consistent_loops(q, m, rel, ok, odo, cfg)
    # 50 and 52 agree; 54 is wrong; 40 has no query within 4 scans
    np.testing.assert_array_equal(got, [True, True, False, False])
    assert not V.consistent_loops(q, m, rel, np.array([1, 0, 1, 1], bool), odo, cfg).any()


def test_accepted_metrics_by_hand():
    poses = np.zeros((10, 3))
    poses[:, 0] = [0, 1, 2, 3, 4, 5, 0.5, 1.5, 9, 2.2]
    q = np.array([6, 7, 8, 9])
    m = np.array([0, 4, 3, 2])
    acc = np.array([True, True, False, True])
    r = E.accepted_loop_metrics(q, m, acc, poses, 1.0, 2)
    right = np.abs(poses[q, 0] - poses[m, 0]) < 1.0  # [T, F, F, T]
    assert r.precision == pytest.approx(precision_score(right, acc))
    # recall over queries with a revisit: 6 (0, 1), 7 (1, 2), 9 (2, 3...; j < 7), 8: none
    assert r.queries_with_revisit == 3
    assert r.recall == pytest.approx(2 / 3)
    # over the rows, sklearn's recall would count query 8's (absent) revisit as none as well
    assert recall_score(right, acc) == pytest.approx(1.0)
    assert r.f1 == pytest.approx(2 * r.precision * r.recall / (r.precision + r.recall))
    assert (r.accepted, r.correct) == (3, 2)


@pytest.fixture(scope="module")
def aces(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=120)
    pts, mask = scans_to_points(log, max_range=20.0)
    return log, pts, mask


def test_registration_against_reference_and_wrong_candidate(aces):
    """A true candidate registers to the reference relative pose (cm); a candidate 15 m away by
    the reference poses fails the fitness test."""
    log, pts, mask = aces
    g = log.poses
    d = np.linalg.norm(g[:, None, :2] - g[None, :, :2], axis=-1)
    # the prefix has no revisit: consecutive scans (1 m apart, off a corridor: along one the
    # translation is not observable) are the true pairs, the reference heading of the query
    # relative to the match, off by a few degrees, the prior (as Scan Context gives one)
    q = np.array([71, 91, 100, 100])
    m = np.array([70, 90, 99, 10])
    assert (V.scan_constraint(pts[q[:3]], mask[q[:3]]) > 0.4).all()
    assert d[100, 10] > 15.0
    gt = V.between(g[m], g[q])
    priors = np.c_[np.zeros((4, 2)), gt[:, 2] + np.radians([4.0, -4.0, 3.0, 0.0])]
    ver = V.verify_loops(q, m, priors, pts, mask, g)  # odometry = reference: test 3 off below
    # within 10 cm and 1 degree of the reference (itself a SLAM solution, good to a few cm)
    np.testing.assert_allclose(ver.relative[:3, :2], gt[:3, :2], atol=0.1)
    np.testing.assert_allclose(ver.relative[:3, 2], gt[:3, 2], atol=np.radians(1.0))
    assert ver.registered[:3].all() and (ver.fitness[:3] > ver.fitness[3] + 0.3).all()
    assert not ver.registered[3] and ver.fitness[3] < 0.5


def _read(out):
    import csv
    import json

    with open(out / "loops.csv") as fh:
        rows = list(csv.DictReader(fh))
    return rows, json.loads((out / "summary.json").read_text())


def _check_rows(rows, summ, poses, gt_dist):
    """Columns, dx/dy/dtheta only on accepted rows, and the summary's figures by hand."""
    assert list(rows[0]) == ["query", "match", "score", "yaw_rad", "accepted", "dx", "dy", "dtheta"]
    acc = np.array([r["accepted"] == "1" for r in rows])
    assert all((r["dx"] != "") == a for r, a in zip(rows, acc, strict=True))
    q = np.array([int(r["query"]) for r in rows])
    m = np.array([int(r["match"]) for r in rows])
    d = np.linalg.norm(poses[q, :2] - poses[m, :2], axis=1)
    right = acc & (d < gt_dist)
    assert summ["accepted"] == acc.sum() and summ["accepted_correct"] == right.sum()
    if acc.any():
        assert summ["precision"] == pytest.approx(right.sum() / acc.sum())
        # the verified pose of every accepted row is in the csv (a row "right" by the 3 m rule
        # may still carry a wrong pose: measured, corridor loops 2.4 m off along the corridor on
        # Intel, and turned by 180 degrees on FR079)
        rel = np.array([[float(r[k] or "nan") for k in ("dx", "dy", "dtheta")] for r in rows])
        assert np.isfinite(rel[acc]).all() and np.isnan(rel[~acc]).all()
    return acc, right


@pytest.mark.slow
def test_loops_search_cli(tmp_path, data_file):
    """``--method search`` (verification on by default) on an Intel prefix with revisits."""
    from jaxslam.cli.main import main

    path = data_file("lidar", "carmen2d", "intel-corrected.log.gz")
    out = tmp_path / "search"
    args = ["loops", "intel", "--method", "search", "--out", str(out), "--max-scans", "150"]
    assert main(args) == 0
    rows, summ = _read(out)
    poses = read_carmen(path, max_scans=150).poses
    assert summ["verified"] is True and summ["method"] == "search"
    assert summ["queries_with_revisit"] == E.revisit_mask(poses, 3.0, 50).sum()
    acc, right = _check_rows(rows, summ, poses, 3.0)
    assert np.all(
        np.array([int(r["match"]) for r in rows]) < np.array([int(r["query"]) for r in rows]) - 50
    )
    # measured: 20 queries had a candidate near the odometry estimate, 2 accepted, both right (56
    # queries have a revisit: the odometry's drift keeps the rest out of the search radius)
    assert summ["precision"] == 1.0 and right.sum() >= 1


@pytest.mark.slow
@pytest.mark.parametrize("name,scans,bound", [("intel", 150, 0.9), ("aces", 300, 0.35)])
def test_verified_scancontext_precision(tmp_path, data_file, name, scans, bound):
    """Precision of the accepted (verified) Scan Context loops on prefixes of two shared logs."""
    from jaxslam.cli.main import main

    path = data_file("lidar", "carmen2d", f"{name}-corrected.log.gz")
    out = tmp_path / name
    args = ["loops", name, "--verify", "--out", str(out), "--max-scans", str(scans)]
    assert main(args) == 0
    rows, summ = _read(out)
    acc, right = _check_rows(rows, summ, read_carmen(path, max_scans=scans).poses, 3.0)
    # measured: ACES 300 scans 12 of 28 right (0.43; the same rows unverified at the default
    # threshold: 7 of 76, 0.09); Intel 150 scans passes 0.9 with >= 10 accepted. Not the 0.99 goal:
    # look-alike rooms and corridors pass every geometric test (module doc of place.verify)
    assert summ["precision"] >= bound and acc.sum() >= 10
