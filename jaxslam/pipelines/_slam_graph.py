"""The SLAM pipeline's pose graph (private: :mod:`jaxslam.pipelines.slam` calls it): keyframes
joined by front-end edges, loop edges robust, solved by our solver or GTSAM."""

from __future__ import annotations

import numpy as np

from jaxslam.geometry import between_poses

__all__ = ["solve_keyframe_graph"]

_MIN_NODES = 4096


def solve_keyframe_graph(init, kf_fe, loops, config):
    """Optimised keyframe poses (K, 3) from ``init``: front-end edges between consecutive
    keyframes (``kf_fe``: their front-end poses), ``loops`` ``(query, candidate, relative, score)``
    as robust edges (``config.kernel``), solved with ``config.backend``; ``init`` when no loop."""
    from jaxslam.posegraph import SolverConfig, optimize_chain

    if len(loops) == 0:
        return init
    K, L = len(init), len(loops)
    # capacity of at least 4,096 nodes, then powers of two, the edges' twice the nodes' while
    # the loops fit: one compilation (~3 s here) serves a growing graph up to 4,096 keyframes
    # (raw Intel has 3,420) instead of one at every 1.5x or 2x step of either count; a solve
    # padded so costs 0.08 s at 600 nodes (0.04 s unpadded), 0.15 s at 2,000 (0.09 s)
    nodes = max(_MIN_NODES, 1 << max(K - 1, 1).bit_length())
    edges = max(2 * nodes, 1 << max(K - 1 + L - 1, 1).bit_length())
    return optimize_chain(
        init,
        between_poses(kf_fe[:-1], kf_fe[1:]),
        [c for _, c, _, _ in loops],
        [q for q, _, _, _ in loops],
        np.array([m for _, _, m, _ in loops]).reshape(-1, 3),
        np.diag(1.0 / np.square(config.odometry_sigma)),
        np.diag(1.0 / np.square(config.loop_sigma)),
        SolverConfig(kernel=config.kernel, kernel_k=config.kernel_k),
        backend=config.backend,
        capacity=(nodes, edges) if config.backend == "jax" else None,
    )
