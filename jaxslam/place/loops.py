"""Loop detection over a whole 2D laser log, both methods, on arrays (host-side orchestration).

These functions take the padded arrays that :mod:`jaxslam.io` produces (no file access here) and
return NumPy results for the CLI, the notebook and the benchmark:

- :func:`scancontext_loops`: descriptors (vmap) + ring-key retrieval + exact distance (one jit).
- :func:`train_adaboost`: pair sampling on training logs, 2D features (JAX), AdaBoost (sklearn).
- :func:`adaboost_loops`: every allowed pair of a log scored by the classifier; best match per query.
- :func:`detect_loops`: a whole log with any method (scancontext, adaboost, the correlative
  search), verified on request (:mod:`jaxslam.place.verify`, :mod:`jaxslam.place.loop_graph`),
  evaluated against the reference poses (what ``jaxslam loops`` runs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.place import evaluate as E
from jaxslam.place import features as F
from jaxslam.place import loop_graph as LG
from jaxslam.place import scancontext as sc
from jaxslam.place import verify as V
from jaxslam.place.adaboost import LoopClassifier, all_pairs, sample_pairs, train_loop_classifier

__all__ = [
    "LoopResult",
    "scancontext_loops",
    "train_adaboost",
    "adaboost_loops",
    "pair_matrix_features",
    "LoopOptions",
    "loop_stages",
    "LoopDetection",
    "detect_loops",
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


# -- whole-log detection + verification + evaluation (what ``jaxslam loops`` runs) -------------

METHODS = ("scancontext", "adaboost", "search")


@dataclass(frozen=True)
class LoopOptions:
    """Options of :func:`detect_loops` (the ``jaxslam loops`` flags).

    Attributes:
        method: ``"scancontext"``, ``"adaboost"`` or ``"search"``.
        verify: register and check every candidate (:mod:`jaxslam.place.verify`: fitness,
            RMSE, distance, pairwise consistency) and keep the loops that fit a pose graph with
            the laser odometry, solved as the queries come (:mod:`jaxslam.place.loop_graph`);
            None = on for ``search`` only (the search is a registration: without the checks it
            accepts on the match score ``search.loop.min_score``).
        gt_dist: a loop is right when its scans lie within this many metres (reference poses).
        exclude_recent: scans before a query it may not match.
        threshold: descriptor acceptance (scancontext: distance below, default 0.3; adaboost:
            probability at or above, default 0.5); with ``verify`` a pre-filter that is off
            unless given.
        max_range: descriptor / feature radius, m.
        num_candidates, fast: Scan Context retrieval.
        stride, n_estimators, train: AdaBoost (every k-th scan; stumps; training logs as
            ``(ranges, angles, poses)``).
        search, verify_config, odometry: configurations of the search, the verification and the
            laser odometry.
        graph: the graph check of the verified loops and the incremental search
            (:mod:`jaxslam.place.loop_graph`): ``block``, ``graph`` (sigmas, kernel, residual
            bounds), ``pairwise``; its ``search`` is replaced by ``search`` / ``verify_config``.
        seeds: ``search`` also registers each query's Scan Context candidate (from its yaw):
            after a long excursion the laser odometry has drifted past the search window, and
            a verified place-recognition loop brings the estimate back.
    """

    method: str = "scancontext"
    verify: bool | None = None
    gt_dist: float = 3.0
    exclude_recent: int = 50
    threshold: float | None = None
    max_range: float = 20.0
    num_candidates: int = 10
    fast: bool = False
    stride: int = 1
    n_estimators: int = 100
    train: tuple = ()
    search: V.SearchConfig = field(default_factory=V.SearchConfig)
    verify_config: V.VerifyConfig = field(default_factory=V.VerifyConfig)
    odometry: V.OdometryConfig = field(default_factory=V.OdometryConfig)
    graph: LG.IncrementalConfig = field(default_factory=LG.IncrementalConfig)
    seeds: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ConfigError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.gt_dist <= 0 or self.exclude_recent < 0 or self.stride < 1 or self.max_range <= 0:
            raise ConfigError("need gt_dist > 0, exclude_recent >= 0, stride >= 1, max_range > 0")

    @property
    def verifying(self) -> bool:
        return self.method == "search" if self.verify is None else bool(self.verify)


class LoopDetection(NamedTuple):
    """What :func:`detect_loops` found: one row per query that had a candidate (NumPy).

    Attributes:
        query, match, score, yaw, accepted: the rows (``score`` as :class:`LoopResult`; for the
            search the match score, higher is closer; ``yaw`` the prior's heading, for the
            search the matched heading).
        relative: (Q, 3) verified pose of the query in the match's frame; NaN where not accepted
            or not verified.
        fitness, rmse: (Q,) the registration's figures (NaN when not verified).
        metrics: precision / recall / F1 of the accepted rows against the reference poses.
        pr: per-query PR curve of the detection scores (scancontext, adaboost), else None.
        roc: ``(fpr, tpr, detection_at_zero_fa)`` of the AdaBoost pairs, else None.
        info: further summary entries (method, thresholds, timings, ...).
    """

    query: np.ndarray
    match: np.ndarray
    score: np.ndarray
    yaw: np.ndarray
    accepted: np.ndarray
    relative: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    metrics: E.LoopMetrics
    pr: E.PRCurve | None
    roc: tuple | None
    info: dict

    def summary(self) -> dict:
        out = dict(self.info)
        out.update(self.metrics.summary())
        out["recall_denominator"] = "queries with a scan j < i - exclude_recent within gt_dist m"
        out["queries"] = len(self.query)
        return out

    def csv_rows(self):
        """``query,match,score,yaw_rad,accepted,dx,dy,dtheta`` rows (strings); dx.. empty unless
        accepted and verified."""
        for k in range(len(self.query)):
            rel = self.relative[k]
            ok = bool(self.accepted[k]) and np.all(np.isfinite(rel))
            pose = [f"{v:.6f}" for v in rel] if ok else ["", "", ""]
            yield [
                str(int(self.query[k])), str(int(self.match[k])), f"{float(self.score[k]):.6f}",
                f"{float(self.yaw[k]):.6f}", str(int(bool(self.accepted[k]))), *pose,
            ]  # fmt: skip


def _scancontext(log, o: LoopOptions, threshold: float) -> LoopResult:
    """Scan Context retrieval over a CARMEN log with the options' settings."""
    from jaxslam.io.carmen import scans_to_points

    cfg = sc.ScanContextConfig.for_2d(
        o.max_range, exclude_recent=o.exclude_recent, num_candidates=o.num_candidates,
        fast=o.fast,
    )  # fmt: skip
    spts, smask = scans_to_points(log, max_range=max(o.max_range, 40.0))
    return scancontext_loops(spts, smask, cfg, threshold)


def _search_config(o: LoopOptions) -> V.SearchConfig:
    """The search's configuration with the options' ``exclude_recent`` and verification."""
    loop = replace(o.search.loop, min_separation=o.exclude_recent)
    return replace(o.search, loop=loop, verify=o.verify_config)


def loop_stages(options: LoopOptions) -> list[str]:
    """The named stages :func:`detect_loops` reports, in order, for these options."""
    o = options
    stages = ["odometry"] if (o.verifying or o.method == "search") else []
    stages.append("train + detect" if o.method == "adaboost" else "detect")
    if o.verifying and o.method != "search":
        stages.append("verify")
    return stages


def detect_loops(
    log,
    options: LoopOptions = LoopOptions(),
    stage: Callable[[str], None] | None = None,
    odometry: np.ndarray | None = None,
) -> LoopDetection:
    """Loop detection over a CARMEN log (:class:`jaxslam.io.carmen.CarmenLog`), verified on request.

    The log's own poses are the reference only (corrected logs): they are never an input. The
    search and the verification place scans by :func:`jaxslam.place.verify.laser_odometry`.
    ``stage(name)`` is called as each of :func:`loop_stages` begins (a progress bar).
    ``odometry``: (T, 3) laser-odometry poses computed before (by
    :func:`jaxslam.place.verify.laser_odometry` with ``options.odometry``), reused as they are.
    """
    stage = stage or (lambda name: None)
    import time

    from jaxslam.io.carmen import scans_to_points

    o = options
    t0 = time.perf_counter()
    poses = np.asarray(log.poses)
    T = len(log)
    info = {
        "method": o.method,
        "scans": T,
        "gt_dist_m": o.gt_dist,
        "exclude_recent": o.exclude_recent,
        "verified": o.verifying,
    }
    pts, mask = scans_to_points(log, max_range=o.max_range)
    odo = None
    if o.verifying or o.method == "search":
        stage("odometry")
        ts = time.perf_counter()
        if odometry is not None:
            odo = np.asarray(odometry, float)
            if odo.shape != (T, 3):
                raise ConfigError(f"odometry must be ({T}, 3), got {odo.shape}")
        else:
            opts, omask = scans_to_points(log, max_range=80.0)  # every return (sensor's range)
            odo, _ = V.laser_odometry(opts, omask, o.odometry)
        info["odometry"] = "scan-to-scan correlative laser odometry (no wheel odometry)"
        info["odometry_time_s"] = time.perf_counter() - ts
    pr = roc = None
    td = time.perf_counter()
    stage("train + detect" if o.method == "adaboost" else "detect")
    if o.method == "scancontext":
        thr = 0.3 if o.threshold is None else o.threshold
        res = _scancontext(log, o, thr)
        full_match, full_score = np.full(T, -1), np.ones(T)
        full_match[res.query], full_score[res.query] = res.match, res.score
        pr = E.loop_pr_curve(full_match, full_score, poses, o.gt_dist, o.exclude_recent)
        prefilter = res.accepted if (not o.verifying or o.threshold is not None) else None
        info.update(threshold=thr, f1_max=pr.f1_max, threshold_at_f1_max=pr.threshold_at_f1_max,
                    detection_at_zero_fa=pr.recall_at_precision_1,
                    detection_at_zero_fa_protocol="recall at 100 % precision of per-query best "
                    "matches")  # fmt: skip
    elif o.method == "adaboost":
        thr = 0.5 if o.threshold is None else o.threshold
        fcfg = F.FeatureConfig(max_range=max(o.max_range, 30.0), hist_max=max(o.max_range, 30.0))
        if not o.train:
            raise ConfigError("adaboost needs training logs (options.train)")
        clf = train_adaboost(list(o.train), fcfg, gt_dist=o.gt_dist,
                             exclude_recent=o.exclude_recent, n_estimators=o.n_estimators)  # fmt: skip
        res, pairs, prob = adaboost_loops(
            clf, log.ranges, log.angles, fcfg, exclude_recent=o.exclude_recent, threshold=thr,
            stride=o.stride,
        )  # fmt: skip
        labels = E.pair_labels(poses, pairs, o.gt_dist)
        fpr, tpr, _ = E.roc_curve(prob, labels)
        d0 = E.detection_at_zero_fa(prob, labels)
        roc = (fpr, tpr, d0)
        full_match, full_score = np.full(T, -1), np.zeros(T)
        full_match[res.query], full_score[res.query] = res.match, res.score
        valid = np.zeros(T, bool)
        valid[np.arange(0, T, o.stride)] = True
        pr = E.loop_pr_curve(full_match, full_score, poses, o.gt_dist, o.exclude_recent,
                             lower_is_better=False, valid=valid)  # fmt: skip
        f1_pairs, ap = E.precision_recall_pairs(prob, labels)
        prefilter = res.accepted if (not o.verifying or o.threshold is not None) else None
        info.update(threshold=thr, f1_max=pr.f1_max, detection_at_zero_fa=d0,
                    detection_at_zero_fa_protocol="pair ROC: positives scoring above every "
                    "negative pair", roc_auc=float(np.trapezoid(tpr, fpr)), pair_f1_max=f1_pairs,
                    pair_average_precision=ap, positive_pairs=int(labels.sum()),
                    weak_classifiers=clf.num_weak, top_features=clf.top_features(5))  # fmt: skip
    else:
        scfg = _search_config(o)
        if o.verifying:
            desc = None
            if o.seeds:
                seeds = _scancontext(log, o, 0.3)
                desc = (seeds.query, seeds.match, seeds.yaw)
            icfg = replace(o.graph, search=scfg)
            ires = LG.incremental_search(pts, mask, odo, icfg, descriptor=desc)
            q, m, v, n_pairs = ires.query, ires.match, ires.verification, ires.pairs_evaluated
            accepted = v.consistent
            info.update(registered=int(v.registered.sum()), seeds="scancontext" if o.seeds
                        else "none", block=icfg.block, repasses=icfg.repasses,
                        corridor_edges=int(ires.corridor.sum()))  # fmt: skip
        else:
            # unverified: the search with its own matcher settings (``search.verify``)
            sres = V.search_loops(pts, mask, odo, replace(scfg, verify=o.search.verify))
            q, m, v, n_pairs = sres.query, sres.match, sres.verification, sres.pairs_evaluated
            accepted = v.score >= scfg.loop.min_score
        info.update(search_radius_m=scfg.loop.radius, pairs_evaluated=n_pairs,
                    search_max_turn_deg=float(np.degrees(scfg.loop.max_turn)),
                    search_submap_scans=2 * scfg.loop.submap_half + 1,
                    search_visible_fitness=scfg.loop.visible_fitness,
                    detection_time_s=time.perf_counter() - td)  # fmt: skip
        rel = np.where(accepted[:, None], v.relative, np.nan)
        metrics = E.accepted_loop_metrics(q, m, accepted, poses, o.gt_dist, o.exclude_recent)
        info["time_s"] = time.perf_counter() - t0
        nan = np.full(len(q), np.nan)
        return LoopDetection(q, m, v.score, v.relative[:, 2], accepted, rel,
                             v.fitness if o.verifying else nan, v.rmse if o.verifying else nan,
                             metrics, None, None, info)  # fmt: skip
    info.update(pairs_evaluated=res.pairs_evaluated, detection_time_s=time.perf_counter() - td)
    Q = len(res.query)
    rel = np.full((Q, 3), np.nan)
    fit, rmse = np.full(Q, np.nan), np.full(Q, np.nan)
    accepted = np.asarray(res.accepted, bool)
    if o.verifying:
        stage("verify")
        tv = time.perf_counter()
        cand = np.ones(Q, bool) if prefilter is None else np.asarray(prefilter, bool)
        idx = np.flatnonzero(cand)
        icfg = replace(o.graph, search=_search_config(o), windowed=False)
        desc = (res.query[idx], res.match[idx], res.yaw[idx])
        ires = LG.incremental_search(pts, mask, odo, icfg, descriptor=desc)
        row = {int(qq): k for k, qq in enumerate(ires.query)}  # one row per candidate's query
        at = np.array([row[int(qq)] for qq in res.query[idx]], int)
        ver = ires.verification
        accepted = np.zeros(Q, bool)
        accepted[idx] = ver.consistent[at]
        rel[idx] = np.where(ver.consistent[at, None], ver.relative[at], np.nan)
        fit[idx], rmse[idx] = ver.fitness[at], ver.rmse[at]
        info.update(verified_candidates=int(idx.size), registered=int(ver.registered.sum()),
                    verify_time_s=time.perf_counter() - tv)  # fmt: skip
    metrics = E.accepted_loop_metrics(res.query, res.match, accepted, poses, o.gt_dist,
                                      o.exclude_recent)  # fmt: skip
    info["time_s"] = time.perf_counter() - t0
    return LoopDetection(res.query, res.match, res.score, res.yaw, accepted, rel, fit, rmse,
                         metrics, pr, roc, info)  # fmt: skip
