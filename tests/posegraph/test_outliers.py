"""10 % false loop closures on M3500 and Intel: the plain solver breaks, the robust one does not.

There is no ground truth for these graphs, so we make one: the optimum of the real graph is
taken as the true trajectory, every edge gets a fresh measurement of it with noise drawn from
the edge's own information (scaled to the real graph's residual level), and the *clean solution* is the optimum of that re-noised graph (its
ATE against the truth is the noise floor). Then 10 % false loop closures are added (random pose
pairs, random relative poses within +-10 m and +-pi, information = median loop-closure
information). Checked: plain LM's ATE is > 10x the clean one and > 1 m; DCS (Agarwal et al.,
the closed-form switchable constraint) stays within 2x the clean ATE.

On M3500 the false pairs are drawn at most 100 poses apart ("local" outliers in the Vertigo
benchmark's terms), on Intel anywhere: uniformly random pairs across all of M3500 turn the
sparse factor nearly dense and make each solve take ~1 s here.
"""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.io.g2o import read_g2o
from jaxslam.posegraph import SolverConfig, from_arrays, optimize, poses_from_array, poses_to_array

MEDIUM = (4096, 6144)


def _ate2(a, b):
    A, B = a[:, :2] - a[:, :2].mean(0), b[:, :2] - b[:, :2].mean(0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1.0, np.sign(np.linalg.det(U @ Vt))])
    R = (U @ D @ Vt).T
    return float(np.sqrt(np.mean(np.sum((A @ R.T - B) ** 2, 1))))


def _noisy_between(x, i, j, info, rng, scale):
    """Measurements of x_i^-1 x_j (2D, [x, y, theta]) with N(0, scale^2 info^-1) noise."""
    import jaxlie

    T = poses_from_array(x, 2)
    Ti = jaxlie.SE2(T.parameters()[i])
    Tj = jaxlie.SE2(T.parameters()[j])
    cov_chol = np.linalg.cholesky(np.linalg.inv(info))
    n = scale * np.einsum("eij,ej->ei", cov_chol, rng.normal(size=(len(i), 3)))
    Z = (Ti.inverse() @ Tj) @ jaxlie.SE2.exp(n)
    return poses_to_array(Z)


@pytest.mark.parametrize(
    ("rel", "window"), [("dpgo/input_M3500_g2o.g2o", 100), ("se-sync/intel.g2o", None)]
)
def test_false_loop_closures(data_file, rel, window):
    d = read_g2o(data_file("posegraph", *rel.split("/")))
    N, E = d.num_poses, d.num_edges
    base = dict(poses=d.poses, capacity=MEDIUM)
    g0 = from_arrays(
        **base, edge_i=d.edge_i, edge_j=d.edge_j, edge_meas=d.edge_meas, edge_info=d.edge_info
    )
    r0 = optimize(g0)
    truth = poses_to_array(r0.values.poses)[:N]
    # the files' information overstates their noise (chi2 per edge ~0.02, not 3): draw noise at
    # the level of the real graph's residuals
    scale = np.sqrt(2 * float(r0.final_error) / (3 * E))
    rng = np.random.default_rng(1)
    meas = _noisy_between(truth, d.edge_i, d.edge_j, d.edge_info, rng, scale)
    clean = from_arrays(
        **base, edge_i=d.edge_i, edge_j=d.edge_j, edge_meas=meas, edge_info=d.edge_info
    )
    ate_clean = _ate2(poses_to_array(optimize(clean).values.poses)[:N], truth)

    M = E // 10
    oi = rng.integers(0, N, M)
    if window is None:
        oj = rng.integers(0, N, M)
    else:
        oj = np.clip(oi + rng.integers(2, window, M) * rng.choice([-1, 1], M), 0, N - 1)
    om = np.stack(
        [rng.uniform(-10, 10, M), rng.uniform(-10, 10, M), rng.uniform(-np.pi, np.pi, M)], 1
    )
    loop = np.abs(d.edge_i - d.edge_j) != 1
    oinfo = np.repeat(np.median(d.edge_info[loop], axis=0)[None], M, 0)
    bad = from_arrays(
        **base,
        edge_i=np.r_[d.edge_i, oi],
        edge_j=np.r_[d.edge_j, oj],
        edge_meas=np.r_[meas, om],
        edge_info=np.r_[d.edge_info, oinfo],
    )
    plain = optimize(bad, SolverConfig(max_iterations=30, max_solves=40))
    ate_plain = _ate2(poses_to_array(plain.values.poses)[:N], truth)
    robust = optimize(bad, SolverConfig(kernel="dcs", kernel_k=1.0))
    ate_robust = _ate2(poses_to_array(robust.values.poses)[:N], truth)
    print(f"{rel}: ATE clean {ate_clean:.4f} m, plain {ate_plain:.3f} m, DCS {ate_robust:.4f} m")
    assert ate_plain > 10 * ate_clean and ate_plain > 1.0
    assert ate_robust <= 2 * ate_clean
