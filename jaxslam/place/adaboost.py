"""AdaBoost loop classifier on pair features (host side, scikit-learn).

``AdaBoostClassifier`` (SAMME) over decision stumps, trained on pairs of scans whose ground-truth
distance says loop / not loop. Features come from :mod:`jaxslam.place.features` (JAX); this module
only samples pairs, trains, scores, and reports the weak classifiers. scikit-learn is imported lazily.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from jaxslam.errors import ConfigError, DataFormatError

__all__ = [
    "LoopClassifier",
    "sample_pairs",
    "all_pairs",
    "train_loop_classifier",
    "read_lidarloop_features",
    "LidarLoopTable",
]


@dataclass
class LoopClassifier:
    """A trained AdaBoost loop classifier.

    Attributes:
        model: the fitted ``sklearn.ensemble.AdaBoostClassifier``.
        feature_names: names of the pair-feature columns.
    """

    model: Any
    feature_names: list[str] = field(default_factory=list)

    @property
    def num_weak(self) -> int:
        """Number of weak classifiers (stumps) in the ensemble."""
        return len(self.model.estimators_)

    def predict_proba(self, X: np.ndarray) -> np.ndarray:
        """(P,) probability of "loop" for each pair-feature row."""
        X = np.asarray(X, dtype=np.float64)
        return self.model.predict_proba(X)[:, 1]

    def top_features(self, k: int = 5) -> list[tuple[str, float]]:
        """The ``k`` most informative features (sum of the stumps' weights that split on them)."""
        imp = self.model.feature_importances_
        order = np.argsort(-imp)[:k]
        names = self.feature_names or [f"f{i}" for i in range(len(imp))]
        return [(names[i], float(imp[i])) for i in order]


def all_pairs(num: int, exclude_recent: int, stride: int = 1) -> np.ndarray:
    """(P, 2) pairs ``(i, j)`` with ``j < i - exclude_recent`` over every ``stride``-th scan."""
    idx = np.arange(0, num, stride)
    ii, jj = np.meshgrid(idx, idx, indexing="ij")
    keep = jj < ii - exclude_recent
    return np.stack([ii[keep], jj[keep]], axis=1)


def sample_pairs(
    poses: np.ndarray,
    gt_dist: float,
    exclude_recent: int,
    *,
    neg_per_pos: float = 5.0,
    max_pos: int | None = None,
    neg_min_dist: float | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """Training pairs of one log: every (or ``max_pos``) positive and random negatives.

    Positives: ``||p_i - p_j|| < gt_dist`` and ``|i - j| > exclude_recent``. Negatives: pairs at least
    ``neg_min_dist`` (default ``gt_dist``) apart, ``neg_per_pos`` per positive.

    Returns:
        pairs (P, 2) and labels (P,) bool.
    """
    if gt_dist <= 0 or exclude_recent < 0:
        raise ConfigError("gt_dist must be > 0 and exclude_recent >= 0")
    rng = np.random.default_rng(seed)
    xy = np.asarray(poses)[:, :2]
    pairs = all_pairs(len(xy), exclude_recent)
    d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    pos = pairs[d < gt_dist]
    neg = pairs[d >= (gt_dist if neg_min_dist is None else neg_min_dist)]
    if max_pos is not None and len(pos) > max_pos:
        pos = pos[rng.choice(len(pos), max_pos, replace=False)]
    n_neg = min(len(neg), max(int(neg_per_pos * max(len(pos), 1)), 1))
    neg = neg[rng.choice(len(neg), n_neg, replace=False)]
    out = np.concatenate([pos, neg])
    lab = np.r_[np.ones(len(pos), bool), np.zeros(len(neg), bool)]
    return out, lab


def train_loop_classifier(
    X: np.ndarray,
    y: np.ndarray,
    *,
    n_estimators: int = 100,
    learning_rate: float = 1.0,
    feature_names: list[str] | None = None,
    seed: int = 0,
) -> LoopClassifier:
    """Fit AdaBoost (SAMME) with decision stumps on pair features ``X`` (P, G) and labels ``y``."""
    from sklearn.ensemble import AdaBoostClassifier
    from sklearn.tree import DecisionTreeClassifier

    X = np.asarray(X, dtype=np.float64)
    y = np.asarray(y).astype(int)
    if X.ndim != 2 or X.shape[0] != y.shape[0]:
        raise ConfigError(f"X must be (P, G) with P = len(y), got {X.shape} and {y.shape}")
    if len(np.unique(y)) != 2:
        raise ConfigError("training needs both loop and non-loop pairs")
    if not np.all(np.isfinite(X)):
        raise ConfigError("pair features contain NaN or inf")
    model = AdaBoostClassifier(
        estimator=DecisionTreeClassifier(max_depth=1),
        n_estimators=n_estimators,
        learning_rate=learning_rate,
        random_state=seed,
    )
    model.fit(X, y)
    return LoopClassifier(model, list(feature_names or []))


@dataclass(frozen=True)
class LidarLoopTable:
    """Precomputed 3D features (``cmr_lidarloop``): positions and per-node features.

    Attributes:
        positions: (T, 3) node positions, metres.
        type1: (T, F) type-1 features (F = first block length).
        hist: (T, H) the histograms, flat.
        num_bins: bins of each histogram block.
    """

    positions: np.ndarray
    type1: np.ndarray
    hist: np.ndarray
    num_bins: tuple[int, ...]


def read_lidarloop_features(path: str | Path) -> LidarLoopTable:
    """Read a ``cmr_lidarloop`` raw feature table (row 1: block lengths; row 2: header).

    Raises:
        DataFormatError: missing file, malformed block row, or rows of the wrong length.
    """
    path = Path(path)
    if not path.exists():
        raise DataFormatError(path, None, "file not found")
    with path.open() as fh:
        first = fh.readline().strip()
        toks = [v.strip() for v in first.split(",") if v.strip()]
        if toks and not toks[0].lstrip("-").isdigit():
            toks = toks[1:]  # a label such as "Lengths of feature vector:"
        try:
            blocks = [int(v) for v in toks]
        except ValueError:
            raise DataFormatError(
                path, 1, f"first row must hold integer block lengths: {first[:60]!r}"
            ) from None
        if len(blocks) < 2:
            raise DataFormatError(path, 1, "need a type-1 block and at least one histogram block")
        fh.readline()
        rows = []
        width = 3 + sum(blocks)
        for ln, line in enumerate(fh, start=3):
            s = line.strip()
            if not s:
                continue
            vals = s.split(",")
            if len(vals) < width:
                raise DataFormatError(path, ln, f"expected {width} values, found {len(vals)}")
            try:
                rows.append([float(v) for v in vals[:width]])
            except ValueError:
                raise DataFormatError(path, ln, "non-numeric value") from None
    if not rows:
        raise DataFormatError(path, None, "no data rows")
    a = np.asarray(rows)
    if not np.all(np.isfinite(a)):
        raise DataFormatError(path, None, "non-finite value in the table")
    f1 = blocks[0]
    return LidarLoopTable(a[:, :3], a[:, 3 : 3 + f1], a[:, 3 + f1 :], tuple(blocks[1:]))
