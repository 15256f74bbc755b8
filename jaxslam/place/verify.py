"""Geometric verification of loop candidates, and the correlative loop search over a 2D laser log.

A candidate ``(query, match)`` (from Scan Context, AdaBoost or the windowed search) becomes a loop
when four tests pass:

1. **registration**: the query scan is matched by the correlative matcher
   (:func:`jaxslam.place.windowed.match_pairs`, the SLAM loop stage's code) against the
   candidate's submap (the candidate scan and ``submap_half`` neighbours on each side, placed by
   laser odometry), from the candidate's prior (Scan Context's yaw and zero translation, or the
   odometry estimate for the search); the window is wide because the prior carries no
   translation for the descriptors;
2. **fitness, RMSE and slide**: the inlier fraction (the smaller of: query points within
   ``inlier_distance`` of the submap after alignment, submap points within it of the query;
   with ``loop.visible_fitness`` each counted over the points the other side could see) is at
   least ``min_fitness``, the query inliers' RMS distance at most ``max_rmse``, the match score
   at least ``min_score`` (fitness and RMSE as Open3D's ``evaluate_registration``, made
   two-sided: a scan that sees part of a place fits inside a look-alike), and the match does
   not slide: shifted by 0.5 or 1 m in any direction it scores at most ``max_slide`` times
   its own score (a scan fits a corridor anywhere along its axis);
3. **pairwise consistency**: a registered loop ``L_k`` (pose of query ``q_k`` in the frame of
   ``m_k``) is kept only when another registered loop ``L_l`` of a nearby query
   (``0 < |q_k - q_l| <= consistency_window``, ``|m_k - m_l| <= consistency_window``) predicts it:
   ``O(m_k, m_l) L_l O(q_l, q_k)`` agrees with ``L_k`` within ``consistency_translation`` m and
   ``consistency_rotation`` rad, ``O(a, b)`` the laser-odometry motion from scan ``a`` to ``b``;
4. **short loops against the odometry chain**: a loop of at most ``short_loop`` scans must agree in
   heading with the odometry chain from match to query within ``short_loop_rotation``.

Why pairwise consistency and not the odometry-chain prediction of every loop: a loop spans
hundreds of scans, over which laser odometry drifts by metres and tens of degrees (that is why
loops are needed), so the chain cannot bound a long loop's relative pose; for short loops its
heading still tells a look-alike room turned by 90 or 180 degrees (measured on Intel and ACES with
our scan-to-scan odometry: heading error of the chain p90 31 degrees below 100 scans, the wrong
accepted loops off by 90 to 180 degrees). The two chains of the pairwise
test span ``consistency_window`` scans each, where odometry is good to a few decimetres, and a
false match that is a chance fit (clutter) is not repeated by the next query's. This is the
pairwise consistency of Olson's single-cluster graph partitioning and of Mangelson et al.'s PCM
(2018), with the clique reduced to a pair. It costs recall on isolated revisits, and it does not
reject look-alike places (identical corridors, rooms): their false matches come in consistent runs
along the look-alike, which only test 4 (short loops) or a global solve can catch: the graph
check of :mod:`jaxslam.place.loop_graph`, which ``jaxslam loops --verify`` runs after these tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.geometry import between_poses, compose_poses
from jaxslam.place.windowed import LoopConfig, _wrap, loop_candidates, match_pairs
from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    correlative_match,
    likelihood_grid,
)

__all__ = [
    "VerifyConfig",
    "Verification",
    "OdometryConfig",
    "laser_odometry",
    "verify_loops",
    "consistent_loops",
    "scan_constraint",
    "SearchConfig",
    "search_loops",
    "compose",
    "between",
]


# ``compose`` / ``between``: the host SE(2) operations of jaxslam.geometry, under short names
compose = compose_poses
between = between_poses


@dataclass(frozen=True)
class VerifyConfig:
    """Static configuration of the verification (module doc).

    Attributes:
        loop: matcher window, submap and inlier distance of the registration.
        sigma, gain: the likelihood field's blur (m) and squashing (a high gain: see
            :class:`OdometryConfig`).
        min_score, min_fitness, max_rmse: acceptance thresholds of test 2.
        max_slide: test 2's bound on :class:`jaxslam.place.windowed.PairMatches`' ``slide``
            (the best score 0.5 or 1 m away over the match's own).
        max_distance: test 2 also bounds the registered pose's distance between the two scans
            (m): a loop is a revisit within a few metres, and a match whose registered pose
            puts the scans farther apart is not one, however well it fits.
        consistency_window: scans between two queries (and between their matches) that may
            support each other.
        consistency_translation, consistency_rotation: agreement bound of test 3 (m, rad).
        short_loop, short_loop_rotation: test 4: a loop spanning at most ``short_loop`` scans
            must turn the query by what the odometry chain says within ``short_loop_rotation``.
    """

    loop: LoopConfig = field(
        default_factory=lambda: LoopConfig(
            matcher=CorrelativeConfig(
                grid_size=512,
                linear_window=3.0,
                angular_window=math.radians(12.0),
                angular_step=math.radians(0.75),
                coarse_factor=8,
                top_k=16,
                refine_iterations=20,
            ),
            submap_half=0,
            batch=16,
            inlier_distance=0.1,
        )
    )
    sigma: float = 0.05
    gain: float = 3.0
    min_score: float = 0.4
    min_fitness: float = 0.55
    max_rmse: float = 0.06
    consistency_window: int = 10
    consistency_translation: float = 0.5
    consistency_rotation: float = math.radians(5.0)
    short_loop: int = 120
    short_loop_rotation: float = math.radians(60.0)
    max_distance: float = 2.5
    max_slide: float = 0.95

    def __post_init__(self):
        if not (0 <= self.min_fitness <= 1) or self.max_rmse <= 0:
            raise ConfigError("need 0 <= min_fitness <= 1 and max_rmse > 0")
        if self.consistency_window < 0:
            raise ConfigError("consistency_window must be >= 0 (0 disables the consistency test)")
        if self.consistency_translation <= 0 or self.consistency_rotation <= 0:
            raise ConfigError("consistency bounds must be > 0")
        if self.max_distance <= 0 or self.max_slide <= 0:
            raise ConfigError("max_distance and max_slide must be > 0")


class Verification(NamedTuple):
    """Per candidate (NumPy, one row per input pair).

    Attributes:
        relative: (P, 3) registered pose of the query in the match's frame ``[dx, dy, dtheta]``.
        score, rmse: the registration's figures (test 2); fitness: the smaller of the two
            inlier fractions (query points near the submap, submap points near the query).
        registered: (P,) passed test 2.
        consistent: (P,) passed tests 2, 3 and 4 (the accepted loops).
    """

    relative: np.ndarray
    score: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    registered: np.ndarray
    consistent: np.ndarray


@dataclass(frozen=True)
class OdometryConfig:
    """Laser odometry for the loop search: each scan matched to the previous one (no wheel odometry).

    One ``lax.scan`` over the log. The search window is centred on the previous step's
    translation (constant velocity) and on zero rotation (the shared corrected logs turn by up to
    80 degrees between scans, at random), and a weak motion prior on translation
    (``prior_translation``, 1/m) decides along a corridor, where the scan alone cannot. The
    previous scan's likelihood field is built from its outline (:func:`_densify`) and squashed
    hard (``gain``): with the matcher's default gain the field is higher where the target's
    returns are dense (near its sensor), and the match is drawn to zero motion. A match scoring
    below ``retry_score`` is searched again in two more windows, centred on a turn of
    ``+-retry_turn``, and the best of the three is taken (``retry_score`` 0: never). Measured on the shared corrected logs
    (float64): ACES has one 78.5-degree step, past the window, matched at 0.3 degrees with score
    0.44 (99 % of its steps score above 0.66), which left the odometry 100 degrees off for the
    rest of the log; Intel one 31.5-degree step matched 56 degrees off at 0.44. The retry finds
    both (error 0 and 1 degree). It is not free: on CSAIL a step scoring 0.48 and 6 degrees off
    goes to 35 degrees off, and at ``retry_score`` 0.6 an Intel step scoring 0.59 went from 3.6
    to 23 degrees off. Whole-log verified loops (``jaxslam loops --method search``) with it
    (and ``repass_innovation`` 1.0 m) and without it (1.5 m): ACES 42 / 42 right against
    24 / 24, Intel 233 / 234 against 241 / 242, CSAIL 14 / 14 against 16 / 16. A score below
    ``min_score`` (a failed match) keeps the previous step's motion.
    """

    matcher: CorrelativeConfig = field(
        default_factory=lambda: CorrelativeConfig(
            resolution=0.1,
            grid_size=512,
            linear_window=0.6,
            angular_window=math.radians(50.0),
            angular_step=math.radians(1.0),
            coarse_factor=3,
            top_k=16,
            refine_iterations=15,
        )
    )
    sigma: float = 0.1
    gain: float = 3.0
    prior_translation: float = 0.2
    min_score: float = 0.2
    retry_score: float = 0.5
    retry_turn: float = math.radians(75.0)
    query_range: float = 20.0
    densify: int = 4
    max_gap: float = 1.5

    def __post_init__(self):
        if not 0 <= self.retry_score <= 1 or self.retry_turn <= 0:
            raise ConfigError(
                f"need 0 <= retry_score <= 1 and retry_turn > 0, got {self.retry_score}, "
                f"{self.retry_turn}"
            )


def _densify(p, m, k: int, max_gap: float):
    """The outline of a scan: ``k`` points between consecutive returns closer than ``max_gap``.

    A likelihood field of the bare returns is bumpy along a wall seen at a grazing angle (points
    farther apart than the blur), and a scan registered against another then prefers the shift
    that puts its returns on the other's (zero motion along a corridor); along the outline the
    field is flat and the far end of the corridor decides, or the motion prior.
    """
    if k == 0:
        return p, m
    d = p[1:] - p[:-1]
    ok = m[1:] & m[:-1] & (jnp.sum(d * d, -1) < max_gap**2)
    s = jnp.arange(1, k + 1, dtype=p.dtype) / (k + 1)
    mid = p[:-1, None, :] + s[None, :, None] * d[:, None, :]
    mid_m = jnp.broadcast_to(ok[:, None], mid.shape[:2])
    return jnp.concatenate([p, mid.reshape(-1, 2)]), jnp.concatenate([m, mid_m.reshape(-1)])


def _higher_score(a, b):
    """The match (a pytree with ``score``) of the higher score; ``b`` on a tie."""
    return jax.tree.map(lambda u, v: jnp.where(a.score > b.score, u, v), a, b)


@partial(jax.jit, static_argnames=("config",))
def _odometry_scan(points, mask, params, config: OdometryConfig):
    m = config.matcher
    z = jnp.zeros(3, points.dtype)

    def body(last, x):
        a, am, b, bm = x
        # the previous scan keeps every return, the new one only those within query_range: a
        # scan cut at the same range as its target prefers too short a step along a corridor
        # (the far points of the right alignment fall past the target's cut)
        bm = bm & (jnp.sum(b * b, -1) < config.query_range**2)
        a, am = _densify(a, am, config.densify, config.max_gap)
        grid = likelihood_grid(a, am, z[:2], params, m)
        prior = jnp.stack([last[0], last[1], z[2]])
        r = correlative_match(grid, b, bm, prior, params, m)

        def retry(r):  # two windows centred on a turn of +-retry_turn, the best of three
            for s in (-1.0, 1.0):
                turned = prior.at[2].set(s * config.retry_turn)
                r = _higher_score(correlative_match(grid, b, bm, turned, params, m), r)
            return r

        r = jax.lax.cond(r.score < config.retry_score, retry, lambda r: r, r)
        step = jnp.where(r.score >= config.min_score, r.pose, last)
        return step, (step, r.score)

    xs = (points[:-1], mask[:-1], points[1:], mask[1:])
    _, (steps, scores) = jax.lax.scan(body, z, xs)
    return steps, scores


def laser_odometry(points, mask, config: OdometryConfig = OdometryConfig()):
    """Scan-to-scan correlative odometry: ``(poses (T, 3) from the identity, scores (T - 1,))``.

    ``points``, ``mask``: (T, N, 2) laser-frame points of every valid return (no range cut beyond
    the sensor's) and (T, N); the matched scan is cut at ``config.query_range``.
    """
    points = np.asarray(points)
    mask = np.asarray(mask, bool)
    T = points.shape[0]
    dt = np.dtype(jnp.asarray(np.zeros(1, points.dtype)).dtype)  # float64 only when x64 is on
    if T < 2:
        return np.zeros((T, 3)), np.zeros(0)
    params = CorrelativeParams.default(dt)._replace(
        sigma=jnp.asarray(config.sigma, dt),
        gain=jnp.asarray(config.gain, dt),
        prior_translation=jnp.asarray(config.prior_translation, dt),
        prior_rotation=jnp.zeros((), dt),
    )
    steps, sc = _odometry_scan(jnp.asarray(points, dt), jnp.asarray(mask), params, config)
    steps, sc = np.asarray(steps, float), np.asarray(sc, float)
    poses = np.zeros((T, 3))
    for t in range(T - 1):
        poses[t + 1] = compose(poses[t], steps[t])
    return poses, sc


def scan_constraint(points, mask, max_gap: float = 0.5) -> np.ndarray:
    """(T,) how well a scan pins a 2D translation: ``lambda_min / lambda_max`` of ``sum n n^T``.

    ``n`` are the unit normals of the scan's outline (perpendicular to ``p[i+1] - p[i-1]`` where
    both neighbours are valid and within ``max_gap`` m). A corridor's walls give normals along one
    axis only (ratio near 0): such a scan registers anywhere along the corridor, and the fitness
    of a wrong match there is as high as that of a right one (the degeneracy measure of Zhang,
    Kaess & Singh 2016, on the normals rather than the solver's Hessian).
    """
    p = np.asarray(points, float)
    m = np.asarray(mask, bool)
    t = p[:, 2:] - p[:, :-2]
    ok = m[:, 2:] & m[:, :-2] & m[:, 1:-1] & (np.hypot(t[..., 0], t[..., 1]) < max_gap)
    nrm = np.hypot(t[..., 0], t[..., 1])
    n = np.stack([-t[..., 1], t[..., 0]], -1) / np.maximum(nrm, 1e-12)[..., None]
    n = np.where(ok[..., None], n, 0.0)
    S = np.einsum("tni,tnj->tij", n, n)
    ev = np.linalg.eigvalsh(S)
    return ev[:, 0] / np.maximum(ev[:, 1], 1e-12)


def _across(err, axis):
    """The size of the component of translations ``err`` (..., >= 2) across the direction
    ``axis`` (rad, in their frame): what a corridor edge measures of a loop's error."""
    return np.abs(-np.sin(axis) * err[..., 0] + np.cos(axis) * err[..., 1])


def consistent_loops(
    query, match, relative, ok, odometry, config: VerifyConfig, axis=None
) -> np.ndarray:
    """Test 3 of the module doc over the loops with ``ok`` (P,); returns (P,) bool. Where
    ``axis`` (P,) is finite (a corridor edge, :mod:`jaxslam.place.loop_graph`), only the
    translation's component across that direction of the query's frame is compared."""
    query, match = np.asarray(query, int), np.asarray(match, int)
    relative = np.asarray(relative, float)
    ok = np.asarray(ok, bool)
    axis = np.full(len(query), np.nan) if axis is None else np.asarray(axis, float)
    W = config.consistency_window
    out = np.zeros(len(query), bool)
    if W == 0:
        return ok.copy()
    idx = np.flatnonzero(ok)
    for k in idx:
        near = idx[
            (idx != k) & (np.abs(query[idx] - query[k]) <= W) & (np.abs(match[idx] - match[k]) <= W)
        ]
        if near.size == 0:
            continue
        o_m = between(odometry[match[k]], odometry[match[near]])  # m_k -> m_l
        o_q = between(odometry[query[near]], odometry[query[k]])  # q_l -> q_k
        pred = compose(compose(o_m, relative[near]), o_q)
        err = between(pred, relative[k])
        t = np.hypot(err[:, 0], err[:, 1])
        if np.isfinite(axis[k]):
            t = _across(err, axis[k])
        good = (t < config.consistency_translation) & (
            np.abs(err[:, 2]) < config.consistency_rotation
        )
        out[k] = bool(good.any())
    return out


def _params(dtype, config: VerifyConfig):
    return CorrelativeParams.default(dtype)._replace(
        sigma=jnp.asarray(config.sigma, dtype), gain=jnp.asarray(config.gain, dtype)
    )


def verify_loops(
    query, match, priors, points, mask, odometry, config: VerifyConfig = VerifyConfig()
) -> Verification:
    """Register, threshold and consistency-check the candidates ``(query[k], match[k])``.

    Args:
        query, match: (P,) scan indices.
        priors: (P, 3) prior pose of the query in the match's frame (``[0, 0, yaw]`` for Scan
            Context, the odometry's estimate for the search).
        points, mask: (T, N, 2) laser-frame scan points and (T, N) validity.
        odometry: (T, 3) laser-odometry poses (places the submap's scans; the consistency chains).
    """
    query, match = np.asarray(query, int), np.asarray(match, int)
    pairs = np.stack([query, match], -1).reshape(-1, 2)
    points = np.asarray(points)
    dt = np.dtype(jnp.asarray(np.zeros(1, points.dtype)).dtype)
    res = match_pairs(
        pairs, np.asarray(odometry, float), points, np.asarray(mask, bool), _params(dt, config),
        config.loop, priors=priors,
    )  # fmt: skip
    return _decide(query, match, res, odometry, config)


def _registered(res, config: VerifyConfig, slide: bool = True) -> np.ndarray:
    """Test 2 of the module doc on :class:`jaxslam.place.windowed.PairMatches` rows (without
    its slide bound when ``slide`` is false)."""
    fitness = np.minimum(res.fitness, res.fitness_back)
    ok = (
        (res.score >= config.min_score)
        & (fitness >= config.min_fitness)
        & (res.rmse <= config.max_rmse)
        & (np.hypot(res.relative[:, 0], res.relative[:, 1]) <= config.max_distance)
    )
    return ok & (res.slide <= config.max_slide) if slide else ok


def _decide(query, match, res, odometry, config: VerifyConfig) -> Verification:
    fitness = np.minimum(res.fitness, res.fitness_back)
    registered = _registered(res, config)
    consistent = consistent_loops(query, match, res.relative, registered, odometry, config)
    chain = between(odometry[match], odometry[query])
    turn = np.abs(_wrap(chain[:, 2] - res.relative[:, 2]))
    short = np.abs(query - match) <= config.short_loop
    consistent &= ~short | (turn <= config.short_loop_rotation)
    return Verification(res.relative, res.score, fitness, res.rmse, registered, consistent)


@dataclass(frozen=True)
class SearchConfig:
    """The correlative loop search over a log (``jaxslam loops --method search``).

    Attributes:
        loop: the SLAM loop stage's configuration with scans as keyframes: ``radius`` around the
            query's odometry estimate, ``min_separation`` = the recent scans a query may not
            match, ``every``, ``per_query``, the matcher window around the odometry estimate;
            the submap of a candidate is 5 scans (``submap_half`` 2) and the fitness counts
            what each side could see (``visible_fitness``): on these 180-degree scanners a
            scan passing the other way sees the place's other half, which the older pass's
            scans before the candidate saw. Measured on the whole corrected logs (float64, the
            CLI's options, the verification's ``min_fitness`` 0.55 and ``max_slide`` 0.95, the
            incremental search without its rematching,
            :class:`jaxslam.place.loop_graph.IncrementalConfig`), right / accepted (F1): Intel
            322 / 322 (0.62), ACES 52 / 52 (0.77), CSAIL 21 / 21 (0.40); with it (the
            default) 329 / 329 (0.63), 55 / 55 (0.80), 22 / 22 (0.42); with one-scan submaps and the plain fitness (``min_fitness`` 0.45, no
            slide test), candidates facing within 120 degrees of the query: 251 / 253 (0.52),
            43 / 43 (0.68), 16 / 16 (0.32); five-scan submaps with ``min_fitness`` 0.45 and no
            slide test: Intel 311 / 322 (precision 0.966; benchmarks/NOTES.md).
        verify: thresholds and consistency of the verification (its ``loop`` is not used: the
            search's match is the registration).
    """

    loop: LoopConfig = field(
        default_factory=lambda: LoopConfig(
            matcher=CorrelativeConfig(
                grid_size=512,
                linear_window=2.0,
                angular_window=math.radians(20.0),
                angular_step=math.radians(0.75),
                coarse_factor=8,
                top_k=16,
                refine_iterations=20,
            ),
            radius=5.0,
            min_separation=50,
            submap_half=2,
            every=1,
            per_query=2,
            batch=16,
            inlier_distance=0.1,
            visible_fitness=True,
        )
    )
    verify: VerifyConfig = field(default_factory=VerifyConfig)


class SearchResult(NamedTuple):
    """Best candidate of every query that had one (NumPy): indices, figures, verification."""

    query: np.ndarray
    match: np.ndarray
    verification: Verification
    pairs_evaluated: int


def search_loops(points, mask, odometry, config: SearchConfig = SearchConfig()) -> SearchResult:
    """Windowed correlative search of every query against older scans near its odometry estimate.

    Candidates as the SLAM loop stage (:func:`loop_candidates`: older than ``min_separation``
    scans, within ``radius`` of the query's estimate, nearest first and spread along the old path),
    every pair matched from the odometry's relative pose; a query's row is its best-scoring pair
    (ties: the first), then verified (fitness, RMSE, consistency).
    """
    odometry = np.asarray(odometry, float)
    T = odometry.shape[0]
    pairs = loop_candidates(odometry, np.arange(T), config.loop)
    points = np.asarray(points)
    dt = np.dtype(jnp.asarray(np.zeros(1, points.dtype)).dtype)
    res = match_pairs(
        pairs, odometry, points, np.asarray(mask, bool), _params(dt, config.verify), config.loop
    )
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    best = {}
    for k, (q, _) in enumerate(pairs):
        if q not in best or res.score[k] > res.score[best[q]]:
            best[q] = k
    rows = np.array(sorted(best.values()), int)
    sub = type(res)(*(v[rows] for v in res))
    q, m = pairs[rows, 0], pairs[rows, 1]
    ver = _decide(q, m, sub, odometry, config.verify)
    return SearchResult(q, m, ver, len(pairs))
