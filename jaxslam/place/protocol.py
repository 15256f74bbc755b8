"""Cross-validation protocols of the AdaBoost loop classifier within one log (Granström et al.).

- **pair-level** (the source's protocol): the labelled pairs of one log (positives within
  ``gt_dist`` m by the reference poses, ``neg_per_pos`` random negatives farther apart) are split
  into ``k`` stratified folds (:class:`sklearn.model_selection.StratifiedKFold`); a scan may appear
  in a training pair and in a test pair.
- **scan-disjoint**: the scans are cut into ``k`` blocks of consecutive time; a fold tests on the
  pairs with both scans in two of the blocks and trains on the pairs with no scan in those two
  (pairs that straddle are dropped), so no test scan was seen in training.

Per fold: the detection rate at 0 % false alarm (positives scoring above every negative of the
fold, :func:`jaxslam.place.evaluate.detection_at_zero_fa`) and the ROC AUC; :func:`cross_validate`
returns them with the mean and standard deviation over folds.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.place import evaluate as E
from jaxslam.place.adaboost import train_loop_classifier

__all__ = ["pair_folds", "scan_disjoint_folds", "CVResult", "cross_validate"]


def pair_folds(labels: np.ndarray, k: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``k`` stratified folds over pairs: a list of (train indices, test indices)."""
    from sklearn.model_selection import StratifiedKFold

    labels = np.asarray(labels, bool)
    skf = StratifiedKFold(n_splits=k, shuffle=True, random_state=seed)
    return [(tr, te) for tr, te in skf.split(np.zeros(len(labels)), labels)]


def scan_disjoint_folds(pairs: np.ndarray, num_scans: int, k: int, span: int = 2):
    """Time-block folds (train, test) in which no scan is both in training and in test.

    The scans are cut into ``k`` blocks of consecutive time; a fold tests on the pairs with both
    scans in ``span`` of the blocks (every combination: a loop joins two visits, seldom within
    one block) and trains on the pairs with no scan in them.
    """
    from itertools import combinations

    if k < 2 or num_scans < k or not (1 <= span < k):
        raise ConfigError(
            f"need 2 <= k <= num_scans and 1 <= span < k, got k={k}, span={span}, "
            f"num_scans={num_scans}"
        )
    pairs = np.asarray(pairs, int)
    block = np.minimum(np.arange(num_scans) * k // num_scans, k - 1)
    bi, bj = block[pairs[:, 0]], block[pairs[:, 1]]
    out = []
    for test_blocks in combinations(range(k), span):
        tb = np.array(test_blocks)
        ini, inj = np.isin(bi, tb), np.isin(bj, tb)
        out.append((np.flatnonzero(~ini & ~inj), np.flatnonzero(ini & inj)))
    return out


class CVResult(NamedTuple):
    """Per-fold figures (folds whose test set lacks a class are skipped) and their statistics."""

    detection_at_zero_fa: np.ndarray
    auc: np.ndarray
    test_positives: np.ndarray

    @property
    def mean(self) -> float:
        return float(np.mean(self.detection_at_zero_fa)) if self.auc.size else float("nan")

    @property
    def std(self) -> float:
        return float(np.std(self.detection_at_zero_fa)) if self.auc.size else float("nan")


def cross_validate(X, y, folds, *, n_estimators: int = 100, seed: int = 0) -> CVResult:
    """Train AdaBoost on each fold's training pairs, score its test pairs (``X`` (P, G), ``y``)."""
    from sklearn.metrics import roc_auc_score

    X, y = np.asarray(X), np.asarray(y, bool)
    d0, auc, npos = [], [], []
    for tr, te in folds:
        if y[tr].all() or not y[tr].any() or y[te].all() or not y[te].any():
            continue
        clf = train_loop_classifier(X[tr], y[tr], n_estimators=n_estimators, seed=seed)
        s = clf.predict_proba(X[te])
        d0.append(E.detection_at_zero_fa(s, y[te]))
        auc.append(roc_auc_score(y[te], s))
        npos.append(int(y[te].sum()))
    return CVResult(np.array(d0), np.array(auc), np.array(npos, int))
