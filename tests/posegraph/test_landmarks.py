"""2D landmark (EDGE_SE2_XY) factors: our LM against SciPy least_squares on NumPy residuals."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from jaxslam.errors import ConfigError
from jaxslam.io.g2o import load_posegraph, read_g2o
from jaxslam.posegraph import optimize, poses_to_array
from jaxslam.posegraph.gtsam_backend import to_gtsam


def _log_se2(dx, dy, th):
    """NumPy SE(2) log (x, y, theta), independent of jaxlie."""
    th = np.arctan2(np.sin(th), np.cos(th))
    if abs(th) < 1e-9:
        return np.array([dx, dy, th])
    A, B = np.sin(th) / th, (1 - np.cos(th)) / th
    V = np.array([[A, -B], [B, A]])
    return np.r_[np.linalg.solve(V, [dx, dy]), th]


def _between(a, b):
    c, s = np.cos(a[2]), np.sin(a[2])
    R = np.array([[c, -s], [s, c]])
    return np.r_[R.T @ (b[:2] - a[:2]), b[2] - a[2]]


def _residuals(x, d, prior):
    N, L = d.num_poses, d.landmarks.shape[0]
    P = x[: 3 * N].reshape(N, 3)
    Lm = x[3 * N :].reshape(L, 2)
    out = []
    for i, j, z, info in zip(d.edge_i, d.edge_j, d.edge_meas, d.edge_info, strict=True):
        rel = _between(P[i], P[j])
        e = _between(z, rel)  # z^-1 * (Xi^-1 Xj)
        U = np.linalg.cholesky(info).T
        out.append(U @ _log_se2(*e))
    for p, lm, z, info in zip(d.lm_pose, d.lm_landmark, d.lm_meas, d.lm_info, strict=True):
        c, s = np.cos(P[p, 2]), np.sin(P[p, 2])
        R = np.array([[c, -s], [s, c]])
        U = np.linalg.cholesky(info).T
        out.append(U @ (R.T @ (Lm[lm] - P[p, :2]) - z))
    out.append(1e4 * _log_se2(*_between(prior, P[0])))
    return np.concatenate(out)


def test_landmark_graph_matches_scipy(tmp_path):
    rng = np.random.default_rng(3)
    truth = np.array([[0, 0, 0], [2, 0, 0.5], [3, 1.5, 1.4], [2, 3, 2.6], [0, 3, -2.9]], float)
    lms = np.array([[1.0, 1.5], [3.5, 3.0], [-1.0, 2.0]])
    lines = [
        f"VERTEX_SE2 {k} {' '.join(map(str, p + rng.normal(0, 0.2, 3)))}"
        for k, p in enumerate(truth)
    ]
    lines += [
        f"VERTEX_XY {10 + k} {' '.join(map(str, lm + rng.normal(0, 0.3, 2)))}"
        for k, lm in enumerate(lms)
    ]
    for k in range(4):
        z = _between(truth[k], truth[k + 1]) + rng.normal(0, 0.05, 3)
        lines.append(f"EDGE_SE2 {k} {k + 1} {z[0]} {z[1]} {z[2]} 100 0 0 100 0 400")
    for k, p in enumerate(truth):
        for m, lm in enumerate(lms):
            c, s = np.cos(p[2]), np.sin(p[2])
            z = np.array([[c, s], [-s, c]]) @ (lm - p[:2]) + rng.normal(0, 0.05, 2)
            lines.append(f"EDGE_SE2_XY {k} {10 + m} {z[0]} {z[1]} 50 5 80")
    path = tmp_path / "lm.g2o"
    path.write_text("\n".join(lines) + "\n")
    d = read_g2o(path)
    graph, _ = load_posegraph(path)
    res = optimize(graph)
    assert int(res.code) == 0
    x0 = np.r_[d.poses.reshape(-1), d.landmarks.reshape(-1)]
    ref = least_squares(_residuals, x0, args=(d, d.poses[0]), xtol=1e-15, ftol=1e-15, gtol=1e-15)
    e_ref = 0.5 * np.sum(ref.fun**2)
    e0 = 0.5 * np.sum(_residuals(x0, d, d.poses[0]) ** 2)
    np.testing.assert_allclose(float(res.initial_error), e0, rtol=1e-9)
    np.testing.assert_allclose(float(res.final_error), e_ref, rtol=1e-7)
    N = d.num_poses
    P = poses_to_array(res.values.poses)[:N]
    np.testing.assert_allclose(P[:, :2], ref.x[: 3 * N].reshape(N, 3)[:, :2], atol=1e-6)
    np.testing.assert_allclose(
        np.asarray(res.values.landmarks)[:3], ref.x[3 * N :].reshape(3, 2), atol=1e-6
    )
    with pytest.raises(ConfigError, match="landmark"):
        to_gtsam(graph)
