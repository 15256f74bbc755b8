"""Loop detection over a whole 2D laser log, both methods, on arrays (host-side orchestration).

These functions take the padded arrays that :mod:`jaxslam.io` produces (no file access here) and
return NumPy results for the CLI, the notebook and the benchmark:

- :func:`scancontext_loops`: descriptors (vmap) + ring-key retrieval + exact distance (one jit).
- :func:`train_adaboost`: pair sampling on training logs, 2D features (JAX), AdaBoost (sklearn).
- :func:`adaboost_loops`: every allowed pair of a log scored by the classifier; best match per query.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.place import features as F
from jaxslam.place import scancontext as sc
from jaxslam.place.adaboost import LoopClassifier, all_pairs, sample_pairs, train_loop_classifier

__all__ = [
    "LoopResult",
    "scancontext_loops",
    "train_adaboost",
    "adaboost_loops",
    "pair_matrix_features",
]


class LoopResult(NamedTuple):
    """Best match of every query that had a candidate (NumPy arrays, 0-based scan indices).

    ``score`` is the Scan Context distance (lower is closer) or the AdaBoost probability (higher is
    closer); ``yaw`` the Scan Context yaw estimate of the pair, radians.
    """

    query: np.ndarray
    match: np.ndarray
    score: np.ndarray
    yaw: np.ndarray
    accepted: np.ndarray
    pairs_evaluated: int


def scancontext_loops(points, mask, cfg: sc.ScanContextConfig, threshold: float) -> LoopResult:
    """Scan Context retrieval over a log: ``points`` (T, N, 2|3) sensor frame, ``mask`` (T, N)."""
    D = sc.descriptors(jnp.asarray(points), jnp.asarray(mask), cfg)
    res = jax.tree.map(np.asarray, sc.retrieve(D, cfg))
    q = np.nonzero(res.has_candidate)[0]
    n_pairs = int(np.sum(res.candidates[q] >= 0))
    return LoopResult(
        q, res.match[q], res.distance[q], res.yaw[q], res.distance[q] < threshold, n_pairs
    )


def _features(ranges, angles, fcfg):
    return F.batch_features_2d(jnp.asarray(ranges), jnp.asarray(angles), fcfg)


def train_adaboost(
    logs,
    fcfg: F.FeatureConfig,
    *,
    gt_dist: float,
    exclude_recent: int,
    n_estimators: int = 100,
    neg_per_pos: float = 5.0,
    max_pos: int = 20000,
    seed: int = 0,
) -> LoopClassifier:
    """Train on ``logs``: a list of ``(ranges (T, N), angles (N,), poses (T, 3))``."""
    Xs, ys = [], []
    for k, (ranges, angles, poses) in enumerate(logs):
        f = _features(ranges, angles, fcfg)
        pairs, lab = sample_pairs(
            poses, gt_dist, exclude_recent, neg_per_pos=neg_per_pos, max_pos=max_pos, seed=seed + k
        )
        Xs.append(np.asarray(F.pair_features(f.type1, f.hist, jnp.asarray(pairs), fcfg.num_bins)))
        ys.append(lab)
    names = F.pair_feature_names(F.FEATURES_2D, fcfg.bin_sizes)
    return train_loop_classifier(
        np.concatenate(Xs),
        np.concatenate(ys),
        n_estimators=n_estimators,
        feature_names=names,
        seed=seed,
    )


def pair_matrix_features(
    ranges, angles, fcfg: F.FeatureConfig, exclude_recent: int, stride: int = 1
):
    """Pair features of every pair ``(i, j)``, ``j < i - exclude_recent`` (every ``stride``-th scan).

    Returns:
        pairs (P, 2) (indices into the full log) and features (P, G).
    """
    f = _features(ranges, angles, fcfg)
    pairs = all_pairs(len(ranges), exclude_recent, stride)
    X = np.asarray(F.pair_features(f.type1, f.hist, jnp.asarray(pairs), fcfg.num_bins))
    return pairs, X


def adaboost_loops(
    clf: LoopClassifier,
    ranges,
    angles,
    fcfg: F.FeatureConfig,
    *,
    exclude_recent: int,
    threshold: float = 0.5,
    stride: int = 1,
    sc_cfg: sc.ScanContextConfig | None = None,
) -> tuple[LoopResult, np.ndarray, np.ndarray]:
    """Score every allowed pair; the best match of a query is its highest-probability pair.

    The yaw of a best pair comes from Scan Context (``sc_cfg``, default 2D) since the AdaBoost
    features are rotation invariant and carry no heading.

    Returns:
        (LoopResult, pairs (P, 2), probabilities (P,)) (the pairs for an ROC curve).
    """
    pairs, X = pair_matrix_features(ranges, angles, fcfg, exclude_recent, stride)
    prob = clf.predict_proba(X)
    T = len(ranges)
    best = np.full(T, -1.0)
    match = np.full(T, -1)
    # best per query: sort by probability and keep the last write per query
    order = np.argsort(prob, kind="stable")
    best[pairs[order, 0]] = prob[order]
    match[pairs[order, 0]] = pairs[order, 1]
    q = np.nonzero(match >= 0)[0]
    sc_cfg = sc_cfg or sc.ScanContextConfig.for_2d(fcfg.max_range)
    c, s = np.cos(angles), np.sin(angles)
    r = np.asarray(ranges)
    m = (r > fcfg.min_range) & (r < fcfg.max_range)
    pts = np.stack([r * c, r * s], -1) * m[..., None]
    yaw = np.zeros(len(q))
    if len(q):
        dq = sc.descriptors(jnp.asarray(pts[q]), jnp.asarray(m[q]), sc_cfg)
        dm = sc.descriptors(jnp.asarray(pts[match[q]]), jnp.asarray(m[match[q]]), sc_cfg)
        _, shift = _pair_distance(dq, dm, sc_cfg)
        yaw = np.asarray(sc.yaw_from_shift(shift, sc_cfg, dq.dtype))
    res = LoopResult(q, match[q], best[q], yaw, best[q] >= threshold, len(pairs))
    return res, pairs, prob


@partial(jax.jit, static_argnums=2)
def _pair_distance(a, b, cfg):
    return jax.vmap(sc.distance, in_axes=(0, 0, None))(a, b, cfg)
