"""Loop closure of the 2D laser SLAM pipeline: windowed correlative search of a keyframe's scan
against the submap around an older keyframe near its current estimate (Cartographer's constraint
builder), candidates batched with vmap, each verified on its match score before it becomes an edge.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    correlative_match,
    likelihood_grid,
)

__all__ = ["LoopConfig", "loop_candidates", "match_candidates"]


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
        batch: candidates per vmapped call (static shape).
        min_score: verification threshold on the refined match score.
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
    batch: int = 16
    min_score: float = 0.55


def loop_candidates(
    estimates: np.ndarray, queries: np.ndarray, config: LoopConfig
) -> list[tuple[int, int]]:
    """Host side: (query, candidate) keyframe pairs, candidate older and within ``radius``."""
    out = []
    for q in queries:
        q = int(q)
        if q % config.every or q < config.min_separation:
            continue
        old = estimates[: q - config.min_separation, :2]
        d = np.hypot(*(old - estimates[q, :2]).T)
        near = np.flatnonzero(d < config.radius)
        if near.size == 0:
            continue
        chosen = []
        for j in near[np.argsort(d[near])]:  # nearest first, spread along the old path
            if all(abs(int(j) - c) > config.submap_half for c in chosen):
                chosen.append(int(j))
            if len(chosen) >= config.per_query:
                break
        out.extend((q, c) for c in chosen)
    return out


@partial(jax.jit, static_argnames=("config",))
def _match_batch(sub_pts, sub_mask, centers, pts, mask, priors, params, config: LoopConfig):
    def one(sp, sm, c, p, m, pr):
        grid = likelihood_grid(sp, sm, c, params, config.matcher)
        return correlative_match(grid, p, m, pr, params, config.matcher)

    return jax.vmap(one)(sub_pts, sub_mask, centers, pts, mask, priors)


def _place(pose, pts):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return pts @ np.array([[c, s], [-s, c]]) + pose[:2]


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
        whose refined score passes ``min_score``; and the number of pairs tried.
    """
    if not pairs:
        return [], 0
    zero = jnp.zeros(
        (), params.sigma.dtype
    )  # the loop search must not be pulled to the drifted estimate
    params = params._replace(prior_translation=zero, prior_rotation=zero)
    K, N = key_points.shape[:2]
    h = config.submap_half
    B = config.batch
    accepted = []
    for a in range(0, len(pairs), B):
        chunk = pairs[a : a + B]
        n = len(chunk)
        chunk = chunk + [chunk[-1]] * (B - n)
        sp = np.zeros((B, (2 * h + 1) * N, 2))
        sm = np.zeros((B, (2 * h + 1) * N), bool)
        for b, (_, c) in enumerate(chunk):
            for k, j in enumerate(range(c - h, c + h + 1)):
                if 0 <= j < K:
                    sp[b, k * N : (k + 1) * N] = _place(estimates[j], key_points[j])
                    sm[b, k * N : (k + 1) * N] = key_mask[j]
        q = np.array([p[0] for p in chunk])
        c = np.array([p[1] for p in chunk])
        res = _match_batch(
            jnp.asarray(sp),
            jnp.asarray(sm),
            jnp.asarray(estimates[c, :2]),
            jnp.asarray(key_points[q]),
            jnp.asarray(key_mask[q]),
            jnp.asarray(estimates[q]),
            params,
            config,
        )
        poses, scores = np.asarray(res.pose), np.asarray(res.score)
        for b in range(n):
            if scores[b] >= config.min_score:
                accepted.append(
                    (int(q[b]), int(c[b]), _rel(estimates[c[b]], poses[b]), float(scores[b]))
                )
    return accepted, len(pairs)


def _rel(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return np.array(
        [c * dx + s * dy, -s * dx + c * dy, np.arctan2(np.sin(b[2] - a[2]), np.cos(b[2] - a[2]))]
    )
