"""The SLAM pipeline's pose graph (private: :mod:`jaxslam.pipelines.slam` calls it): keyframes
joined by front-end edges, loop edges robust, solved by our solver or GTSAM."""

from __future__ import annotations

import numpy as np

from jaxslam.geometry import between_poses

__all__ = ["solve_keyframe_graph"]


def solve_keyframe_graph(init, kf_fe, loops, config):
    """Optimised keyframe poses (K, 3) from ``init``: front-end edges between consecutive
    keyframes (``kf_fe``: their front-end poses), ``loops`` ``(query, candidate, relative, score)``
    as robust edges (``config.kernel``), solved with ``config.backend``; ``init`` when no loop."""
    from jaxslam.posegraph import SolverConfig, from_arrays, optimize, poses_to_array

    if len(loops) == 0:
        return init
    K = kf_fe.shape[0]
    oi, oj = np.arange(K - 1), np.arange(1, K)
    om = between_poses(kf_fe[:-1], kf_fe[1:])
    info_o = np.diag(1.0 / np.square(config.odometry_sigma))
    info_l = np.diag(1.0 / np.square(config.loop_sigma))
    li = np.array([c for _, c, _, _ in loops], int).reshape(-1)
    lj = np.array([q for q, _, _, _ in loops], int).reshape(-1)
    lm = np.array([m for _, _, m, _ in loops]).reshape(-1, 3)
    ei, ej = np.concatenate([oi, li]), np.concatenate([oj, lj])
    meas = np.concatenate([om, lm])
    info = np.concatenate(
        [np.repeat(info_o[None], len(oi), 0), np.repeat(info_l[None], len(li), 0)]
    )
    robust = np.concatenate([np.zeros(len(oi), bool), np.ones(len(li), bool)])
    g = from_arrays(
        poses=init, edge_i=ei, edge_j=ej, edge_meas=meas, edge_info=info, robust_mask=robust
    )
    res = optimize(
        g,
        SolverConfig(kernel=config.kernel, kernel_k=config.kernel_k),
        backend=config.backend,
    )
    return poses_to_array(res.values.poses)[: init.shape[0]]
