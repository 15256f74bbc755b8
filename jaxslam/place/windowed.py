"""Windowed loop search (the loop stage of the 2D laser SLAM pipeline, and the registration of
:mod:`jaxslam.place.verify`): windowed correlative search of a keyframe's scan
against the submap around an older keyframe near its current estimate (Cartographer's constraint
builder), candidates batched with vmap, each verified on its match score before it becomes an edge.

:func:`match_pairs` is the general form (any pairs, a prior per pair, and the fitness / RMSE of the
aligned scan against the submap beside the score): ``jaxslam loops --method search`` and the loop
verification of :mod:`jaxslam.place.verify` use it with scans in place of keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.geometry import between_poses
from jaxslam.place import scancontext as sc
from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    correlative_match,
    likelihood_grid,
    match_score,
)

__all__ = [
    "LoopConfig", "PairMatches", "loop_candidates", "match_pairs", "match_candidates", "seen_by",
    "DescriptorLoopConfig", "descriptor_candidates", "match_descriptor_candidates",
    "keyframe_descriptors",
]  # fmt: skip


def _wrap(t):
    """Angles wrapped to (-pi, pi] (NumPy, host side)."""
    return np.arctan2(np.sin(t), np.cos(t))


@dataclass(frozen=True)
class LoopConfig:
    """Static loop-closure configuration.

    Attributes:
        matcher: correlative matcher of the loop search (wide window).
        radius: candidate keyframes lie within this distance of the query's estimate (m).
        min_separation: keyframes between query and candidate (excludes the local map).
        submap_half: the submap is the candidate keyframe +- this many keyframes.
        every: query every this many keyframes.
        per_query: candidates tried per query (nearest first).
        spread: two candidates of one query lie more than ``max(submap_half, spread)`` keyframes
            apart (0: ``submap_half``): with a one-scan submap the two nearest scans are
            usually neighbours on one pass, and a second pass by the place is never tried.
        max_turn: candidates whose estimated heading differs from the query's by more than
            this (rad) are not tried (pi: all): a scanner of less than 360 degrees sees a
            place's other half when it passes the other way.
        batch: candidates per vmapped call (static shape).
        min_score: verification threshold on the refined match score.
        max_slide: a match is refused when its ``slide`` (:class:`PairMatches`: the best score
            of the match shifted by 0.5 or 1 m over its own) reaches this (``inf``: no test).
            A scan that fits as well slid along a corridor does not fix its along-axis
            offset, and as a full loop edge it pulls the graph along the corridor.
        inlier_distance: a scan point within this distance (m) of the submap after alignment is
            an inlier (the fitness and RMSE of :func:`match_pairs`).
        visible_fitness: count the fitness of :func:`match_pairs` over the points the other
            side could see (:func:`seen_by`): a query point counts when some scan of the
            submap had a return near its bearing at or beyond its range, and a submap point
            when the aligned query had. A submap of several scans shows more of a place than
            one 180-degree scan sees, and a scan passing the other way sees a place's other
            half: over all points both fitnesses are low for a right match.
    """

    matcher: CorrelativeConfig = field(
        default_factory=lambda: CorrelativeConfig(
            grid_size=512,
            linear_window=1.0,
            angular_window=np.radians(20.0),
            angular_step=np.radians(0.75),
            coarse_factor=6,
            top_k=12,
            refine_iterations=20,
        )
    )
    radius: float = 3.0
    min_separation: int = 40
    submap_half: int = 6
    every: int = 2
    per_query: int = 2
    spread: int = 0
    max_turn: float = float(np.pi)
    batch: int = 16
    min_score: float = 0.55
    max_slide: float = float("inf")
    inlier_distance: float = 0.1
    visible_fitness: bool = False


# a point is seen by a scan that has a return within this bearing (rad) of it and not nearer than
# this (m) short of it: the beams are 0.25-1 degree apart, a wall's thickness in a submap of a few
# scans placed by odometry is a few centimetres
_SEEN_BEARING = float(np.radians(1.5))
_SEEN_DEPTH = 0.2


def seen_by(frame_pts, scan_pts, scan_mask):
    """(M,) bool: which of ``frame_pts`` (M, 2), in a scan's laser frame, the scan could see.

    A point is seen when the scan (``scan_pts`` (N, 2) returns in its laser frame, ``scan_mask``
    (N,)) has a return within 1.5 degrees of its bearing whose range is at least the point's
    less 0.2 m: the point lies in front of, or on, what that beam hit. Points behind a return
    (occluded), outside the scan's field of view, or in a gap of the scan are not seen.
    """
    b = jnp.arctan2(frame_pts[:, 1], frame_pts[:, 0])
    rho = jnp.hypot(frame_pts[:, 0], frame_pts[:, 1])
    th = jnp.arctan2(scan_pts[:, 1], scan_pts[:, 0])
    r = jnp.hypot(scan_pts[:, 0], scan_pts[:, 1])
    d = jnp.abs(jnp.remainder(b[:, None] - th[None, :] + jnp.pi, 2 * jnp.pi) - jnp.pi)
    d = jnp.where(scan_mask[None, :], d, jnp.inf)
    k = jnp.argmin(d, 1)
    return (jnp.min(d, 1) < _SEEN_BEARING) & (rho <= r[k] + _SEEN_DEPTH)


def _to_frame(pose, pts):
    """World points (..., 2) into the frame of ``pose`` (3,) (JAX)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = pts - pose[:2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def loop_candidates(
    estimates: np.ndarray, queries: np.ndarray, config: LoopConfig, exclude=None
) -> list[tuple[int, int]]:
    """Host side: (query, candidate) keyframe pairs, candidate older and within ``radius``
    (and within ``max_turn`` of the query's heading); pairs in the set ``exclude`` are passed
    over for the next nearest."""
    out = []
    gap = max(config.submap_half, config.spread)
    for q in queries:
        q = int(q)
        if q % config.every or q < config.min_separation:
            continue
        old = estimates[: q - config.min_separation]
        d = np.hypot(*(old[:, :2] - estimates[q, :2]).T)
        ok = d < config.radius
        if config.max_turn < np.pi:
            ok &= np.abs(_wrap(old[:, 2] - estimates[q, 2])) <= config.max_turn
        near = np.flatnonzero(ok)
        if near.size == 0:
            continue
        chosen, tried = [], []
        for j in near[np.argsort(d[near])]:  # nearest first, spread along the old path
            j = int(j)
            if all(abs(j - c) > gap for c in chosen + tried):
                if exclude is not None and (q, j) in exclude:
                    tried.append(j)  # matched before: keeps the new ones away from it
                    continue
                chosen.append(j)
            if len(chosen) >= config.per_query:
                break
        out.extend((q, c) for c in chosen)
    return out


def _fitness(pose, p, m, sp, sm, spose, config: LoopConfig):
    """Fitness, inlier RMSE, back fitness and overlap of scan ``p`` (mask ``m``, laser frame)
    placed at ``pose`` against the submap ``sp`` / ``sm`` (world frame) of scans at ``spose``."""
    # as Open3D's evaluate_registration: nearest submap point of every aligned scan point
    # (brute force: a submap is a few thousand points)
    cs, sn = jnp.cos(pose[2]), jnp.sin(pose[2])
    w = p @ jnp.stack([jnp.stack([cs, sn]), jnp.stack([-sn, cs])]) + pose[:2]
    D2 = jnp.sum((w[:, None, :] - sp[None, :, :]) ** 2, -1)
    d2 = jnp.min(jnp.where(sm[None, :], D2, jnp.inf), 1)
    tau2 = config.inlier_distance**2
    q_pts, s_pts = m, sm
    if config.visible_fitness:
        S = spose.shape[0]
        blocks = sp.reshape(S, -1, 2)
        bmask = sm.reshape(S, -1)

        def seen_q(pose_k, blk, bm):  # query points scan k of the submap could see
            return seen_by(_to_frame(pose_k, w), _to_frame(pose_k, blk), bm)

        q_pts = m & jnp.any(jax.vmap(seen_q)(spose, blocks, bmask), 0)
        s_pts = sm & seen_by(_to_frame(pose, sp), p, m)
    inl = q_pts & (d2 < tau2)
    n_in = jnp.sum(inl)
    fitness = n_in / jnp.maximum(jnp.sum(q_pts), 1)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inl, d2, 0.0)) / jnp.maximum(n_in, 1))
    # the other way: submap points explained by the aligned scan (a scan that sees only part
    # of a place fits inside a look-alike, the look-alike's other walls do not fit the scan)
    d2r = jnp.min(jnp.where(m[:, None], D2, jnp.inf), 0)
    back = jnp.sum(s_pts & (d2r < tau2)) / jnp.maximum(jnp.sum(s_pts), 1)
    overlap = jnp.sum(q_pts) / jnp.maximum(jnp.sum(m), 1)
    return fitness, rmse, back, overlap


@partial(jax.jit, static_argnames=("config", "fitness"))
def _match_batch(
    sub_pts, sub_mask, sub_poses, centers, pts, mask, priors, params, config: LoopConfig,
    fitness: bool = True,
):  # fmt: skip
    def one(sp, sm, spose, c, p, m, pr):
        grid = likelihood_grid(sp, sm, c, params, config.matcher)
        res = correlative_match(grid, p, m, pr, params, config.matcher)
        if fitness:
            fit = _fitness(res.pose, p, m, sp, sm, spose, config)
        else:  # the score and the slide only (the SLAM loop stage): the brute-force distances
            fit = (jnp.full((), jnp.nan, p.dtype),) * 4  # cost most of a 360-beam match
        # the best score of the match shifted by 0.5 m or 1 m in any of 32 directions, over the
        # match's: near 1 along a corridor, where the scan fits anywhere along the axis
        a = jnp.arange(32) * (2 * jnp.pi / 32)
        u = jnp.stack([jnp.cos(a), jnp.sin(a)], -1).astype(p.dtype)
        shifts = jnp.concatenate([0.5 * u, 1.0 * u])
        shifted = jax.vmap(
            lambda d: match_score(grid, p, m, res.pose.at[:2].add(d), config.matcher)
        )(shifts)
        slide = jnp.max(shifted) / jnp.maximum(res.score, 1e-9)
        # the direction of the best shift in the query's frame: a corridor's axis
        axis = jnp.take(jnp.concatenate([a, a]), jnp.argmax(shifted)).astype(p.dtype) - res.pose[2]
        axis = jnp.arctan2(jnp.sin(axis), jnp.cos(axis))
        return res.pose, res.score, *fit, slide, axis

    return jax.vmap(one)(sub_pts, sub_mask, sub_poses, centers, pts, mask, priors)


def _place(pose, pts):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return pts @ np.array([[c, s], [-s, c]]) + pose[:2]


class PairMatches(NamedTuple):
    """Matches of :func:`match_pairs`, one row per pair (NumPy).

    Attributes:
        relative: (P, 3) pose of the query in the candidate's frame after matching.
        score: (P,) refined match score (mean likelihood, 0..1).
        fitness: (P,) fraction of the query's valid points within ``inlier_distance`` of the
            submap after alignment.
        rmse: (P,) RMS distance of those inliers, metres.
        fitness_back: (P,) fraction of the submap's valid points within ``inlier_distance`` of the
            aligned scan. With ``visible_fitness`` both fractions are over the points the other
            side could see.
        overlap: (P,) fraction of the query's valid points over which ``fitness`` is counted (1
            unless ``visible_fitness``).
        slide: (P,) the best match score of the pose shifted by 0.5 or 1 m (32 directions)
            over the match's own: near 1 when the scan fits equally well slid along a
            corridor.
        slide_axis: (P,) the direction of that best shift in the query's frame (rad): the
            corridor's axis when ``slide`` is near 1.
    """

    relative: np.ndarray
    score: np.ndarray
    fitness: np.ndarray
    rmse: np.ndarray
    fitness_back: np.ndarray
    overlap: np.ndarray
    slide: np.ndarray
    slide_axis: np.ndarray


def match_pairs(
    pairs,
    estimates: np.ndarray,
    key_points: np.ndarray,
    key_mask: np.ndarray,
    params: CorrelativeParams,
    config: LoopConfig,
    priors: np.ndarray | None = None,
    fitness: bool = True,
) -> PairMatches:
    """Match the query scan of every ``(query, candidate)`` pair against the candidate's submap.

    The submap is keyframes ``candidate +- submap_half`` placed at ``estimates`` (world frame); the
    search window is centred on ``priors`` (P, 3), the query's pose in the candidate's frame
    (default: what ``estimates`` say). No motion prior pulls the match: a loop search must not be
    drawn to a drifted estimate. Without ``fitness`` the fitness, RMSE, back fitness and overlap
    are NaN (not computed).
    """
    P = len(pairs)
    dt = np.dtype(params.sigma.dtype)
    if P == 0:
        e = np.zeros((0,), dt)
        return PairMatches(np.zeros((0, 3), dt), e, e, e, e, e, e, e)
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    zero = jnp.zeros((), params.sigma.dtype)
    params = params._replace(prior_translation=zero, prior_rotation=zero)
    if priors is None:
        priors = between_poses(estimates[pairs[:, 1]], estimates[pairs[:, 0]])
    priors = np.asarray(priors, float).reshape(P, 3)
    K, N = key_points.shape[:2]
    h = config.submap_half
    B = config.batch
    # the kernel depends on the matcher, the inlier distance and visible_fitness only: one
    # compilation serves every LoopConfig that shares them (the candidate selection fields do
    # not reach it)
    kernel = LoopConfig(
        matcher=config.matcher,
        inlier_distance=config.inlier_distance,
        visible_fitness=config.visible_fitness,
    )
    out = [[] for _ in PairMatches._fields]
    for a in range(0, P, B):
        chunk = pairs[a : a + B]
        pri = priors[a : a + B]
        n = len(chunk)
        chunk = np.concatenate([chunk, np.repeat(chunk[-1:], B - n, 0)])
        pri = np.concatenate([pri, np.repeat(pri[-1:], B - n, 0)])
        sp = np.zeros((B, (2 * h + 1) * N, 2), dt)
        sm = np.zeros((B, (2 * h + 1) * N), bool)
        spose = np.zeros((B, 2 * h + 1, 3), dt)
        for b, (_, c) in enumerate(chunk):
            for k, j in enumerate(range(c - h, c + h + 1)):
                if 0 <= j < K:
                    sp[b, k * N : (k + 1) * N] = _place(estimates[j], key_points[j])
                    sm[b, k * N : (k + 1) * N] = key_mask[j]
                    spose[b, k] = estimates[j]
        q, c = chunk[:, 0], chunk[:, 1]
        world_prior = np.stack([_compose(estimates[ci], p) for ci, p in zip(c, pri, strict=True)])
        res = _match_batch(
            jnp.asarray(sp),
            jnp.asarray(sm),
            jnp.asarray(spose),
            jnp.asarray(estimates[c, :2], dt),
            jnp.asarray(key_points[q], dt),
            jnp.asarray(key_mask[q]),
            jnp.asarray(world_prior, dt),
            params,
            kernel,
            fitness,
        )
        pose = np.asarray(res[0], float)[:n]
        out[0].append(between_poses(estimates[c[:n]], pose))
        for k in range(1, len(out)):
            out[k].append(np.asarray(res[k], float)[:n])

    return PairMatches(*(np.concatenate(v) for v in out))


def match_candidates(
    pairs: list[tuple[int, int]],
    estimates: np.ndarray,
    key_points: np.ndarray,
    key_mask: np.ndarray,
    params: CorrelativeParams,
    config: LoopConfig,
):
    """Match each query scan against its candidate's submap (built from the current estimates).

    Returns:
        list of ``(query, candidate, relative pose candidate->query (3,), score)`` of the pairs
        whose refined score passes ``min_score`` and whose slide stays below ``max_slide``; and
        the number of pairs tried.
    """
    if not pairs:
        return [], 0
    res = match_pairs(pairs, estimates, key_points, key_mask, params, config, fitness=False)
    ok = (res.score >= config.min_score) & (res.slide < config.max_slide)
    accepted = [
        (int(q), int(c), res.relative[k], float(res.score[k]))
        for k, (q, c) in enumerate(pairs)
        if ok[k]
    ]
    return accepted, len(pairs)


def _compose(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    return np.array([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], a[2] + b[2]])


@dataclass(frozen=True)
class DescriptorLoopConfig:
    """Loop candidates from Scan Context descriptors of the keyframes (place recognition: found
    wherever the estimate has drifted to), verified by the windowed matcher from the descriptor's
    yaw.

    Attributes:
        scancontext: descriptor and retrieval settings (``exclude_recent`` in keyframes).
        threshold: a query's best match is a candidate below this Scan Context distance.
        every: query every this many keyframes.
        min_score, min_fitness, min_fitness_back: verification of the match (refined score,
            fraction of the query's points within the loop config's ``inlier_distance`` of the
            submap, fraction of the submap's points explained by the query): stricter than the
            windowed search, whose candidates the estimate already places nearby.
    """

    scancontext: sc.ScanContextConfig = field(
        default_factory=lambda: sc.ScanContextConfig.for_2d(20.0, exclude_recent=40)
    )
    threshold: float = 0.3
    every: int = 2
    min_score: float = 0.6
    min_fitness: float = 0.6
    min_fitness_back: float = 0.25


def keyframe_descriptors(have: np.ndarray, kp, km, config: DescriptorLoopConfig):
    """Scan Context of every keyframe: ``have`` (k, R, S) for the first k (may be empty), the rest
    computed from the keyframes' points ``kp`` (K, N, 2) and mask ``km`` (K, N) in padded blocks
    of 256 (one compilation for a whole run)."""
    k, K = (have.shape[0] if have.ndim == 3 else 0), kp.shape[0]
    blocks = [have] if k else []
    B = 256
    for a in range(k, K, B):
        n = min(B, K - a)
        pts = np.zeros((B, *kp.shape[1:]), kp.dtype)
        msk = np.zeros((B, km.shape[1]), bool)
        pts[:n], msk[:n] = kp[a : a + n], km[a : a + n]
        d = sc.descriptors(jnp.asarray(pts), jnp.asarray(msk), config.scancontext)
        blocks.append(np.asarray(d)[:n])
    return np.concatenate(blocks) if blocks else have


def descriptor_candidates(
    descs: np.ndarray, queries: np.ndarray, config: DescriptorLoopConfig, tried=(),
    submap_half: int = 0,
) -> tuple[list[tuple[int, int]], np.ndarray]:  # fmt: skip
    """``(query, candidate)`` keyframe pairs whose Scan Context distance is below the threshold,
    and the prior of each: the query's pose in the candidate's frame, ``(0, 0, yaw)``.

    ``descs`` (K, R, S) are the descriptors of keyframes ``0..K-1``; each query sees only the
    keyframes older than ``scancontext.exclude_recent``. The descriptors are padded to a power
    of two (at least 256) so that a growing map compiles the retrieval a few times only. A pair
    whose candidate lies within ``submap_half`` of a candidate the same query has in ``tried``
    (the windowed search's pairs) is left out: that submap is matched already.
    """
    K = descs.shape[0]
    T = max(256, 1 << (K - 1).bit_length())
    pad = np.zeros((T, *descs.shape[1:]), descs.dtype)
    pad[:K] = descs
    res = sc.retrieve(jnp.asarray(pad), config.scancontext)
    match, dist = np.asarray(res.match), np.asarray(res.distance)
    yaw = np.asarray(res.yaw, float)
    pairs, priors = [], []
    for q in queries:
        q = int(q)
        if q % config.every or match[q] < 0 or not dist[q] < config.threshold:
            continue
        if any(q == q2 and abs(int(match[q]) - c2) <= submap_half for q2, c2 in tried):
            continue
        pairs.append((q, int(match[q])))
        priors.append((0.0, 0.0, float(yaw[q])))
    return pairs, np.asarray(priors, float).reshape(-1, 3)


def match_descriptor_candidates(
    pairs, priors, estimates, key_points, key_mask, params, loop: LoopConfig,
    config: DescriptorLoopConfig,
):  # fmt: skip
    """Verify descriptor candidates by :func:`match_pairs` from their priors.

    Returns:
        the accepted ``(query, candidate, relative pose candidate->query (3,), score)`` and the
        number of pairs tried (as :func:`match_candidates`).
    """
    if not pairs:
        return [], 0
    res = match_pairs(pairs, estimates, key_points, key_mask, params, loop, priors=priors)
    ok = (
        (res.score >= config.min_score)
        & (res.fitness >= config.min_fitness)
        & (res.fitness_back >= config.min_fitness_back)
    )
    accepted = [
        (int(q), int(c), res.relative[k], float(res.score[k]))
        for k, (q, c) in enumerate(pairs)
        if ok[k]
    ]
    return accepted, len(pairs)
