"""The AdaBoost CV protocols: the scan-disjoint split never shares a scan between training and test,
the pair-level folds partition the pairs, and the per-fold detection at 0 % false alarm."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.io.carmen import read_carmen
from jaxslam.place import evaluate as E
from jaxslam.place import protocol as PR
from jaxslam.place.adaboost import sample_pairs


def test_scan_disjoint_folds_share_no_scan(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "freiburg-campus-corrected.log.gz"))
    pairs, y = sample_pairs(log.poses, 2.0, 50, neg_per_pos=5.0, seed=0)
    folds = PR.scan_disjoint_folds(pairs, len(log), 5)
    assert len(folds) == 10  # every 2 of 5 time blocks
    # a loop joins two visits: most pairs of blocks hold one
    assert sum(bool(y[te].any()) for _, te in folds) >= 5
    block = np.arange(len(log)) * 5 // len(log)
    for tr, te in folds:
        assert len(te) > 0 and len(tr) > 0
        assert not set(pairs[tr].ravel()) & set(pairs[te].ravel())
        assert len(set(block[pairs[te].ravel()])) <= 2  # consecutive time: two blocks
    with pytest.raises(ConfigError):
        PR.scan_disjoint_folds(pairs, 3, 5)


def test_pair_folds_partition_and_cv_detection():
    rng = np.random.default_rng(0)
    y = rng.uniform(size=600) < 0.2
    folds = PR.pair_folds(y, 5)
    allte = np.concatenate([te for _, te in folds])
    np.testing.assert_array_equal(np.sort(allte), np.arange(600))
    for tr, te in folds:
        assert not set(tr) & set(te)
        assert abs(y[te].mean() - y.mean()) < 0.02  # stratified
    # feature 0 separates the classes for 60 % of the positives and nothing else does: at 0 %
    # false alarm the classifier detects those (the others look like negatives)
    X = rng.normal(size=(600, 3))
    sep = y & (rng.uniform(size=600) < 0.6)
    X[sep, 0] += 10.0
    r = PR.cross_validate(X, y, folds, n_estimators=10)
    assert r.auc.size == 5
    expected = np.array([E.detection_at_zero_fa(X[te, 0], y[te]) for _, te in folds])
    # the separable positives are what can be detected (measured: 0.54 +- 0.20 over the folds)
    assert 0.35 < r.mean <= expected.mean() + 0.05
    assert r.detection_at_zero_fa.max() <= expected.max() + 0.05
    # random features: nothing is detected above every negative
    r0 = PR.cross_validate(rng.normal(size=(600, 3)), y, folds, n_estimators=10)
    assert r0.mean < 0.1
