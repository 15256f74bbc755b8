"""JAX pose-graph solver against GTSAM (same graph converted by the GTSAM backend), Jacobians
against finite differences, robust kernels against GTSAM's mEstimators.

Compile budget: every small file is padded to one capacity (128 poses, 384 edges) per dimension,
every medium 2D file to (4096, 6144), the two large KITTI graphs to (6144, 6144) and the two large
3D graphs GTSAM solves in a few LM iterations to (3072, 8192), so the default run compiles the
solver six times. Only w20000 and sphere_bignoise (neither GTSAM nor ours converges in 100
iterations; GTSAM alone takes 10-50 s there) stay in the slow suite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxslam.diagnostics import CompileCounter
from jaxslam.errors import ConfigError, ConvergenceError
from jaxslam.io.g2o import load_posegraph, read_g2o
from jaxslam.posegraph import (
    ResultCode,
    SolverConfig,
    check_result,
    from_arrays,
    optimize,
    poses_to_array,
)
from jaxslam.posegraph import factors as F
from jaxslam.posegraph.gtsam_backend import gtsam_error, to_gtsam
from jaxslam.posegraph.robust import robust_loss, robust_weight

gtsam = pytest.importorskip("gtsam")

SMALL = (128, 384)
MEDIUM = (4096, 6144)

SMALL_2D = ["gtsam/noisyToyGraph.txt", "gtsam/pose2example.txt", "gtsam/w100.graph"]
SMALL_3D = [
    "gtsam/Klaus3.g2o",
    "gtsam/pose3example.txt",
    "gtsam/toyExample.g2o",
    "gtsam/pose3example-grid.txt",
    "gtsam/pose3Localizationexample.txt",
    "gtsam/pose3example-offdiagonal.txt",
    "se-sync/tinyGrid3D.g2o",
    "se-sync/smallGrid3D.g2o",
]
# only files present in the shared data folder (others named in SOURCES.md are withheld)
MEDIUM_2D = [
    "se-sync/MIT.g2o",
    "se-sync/CSAIL.g2o",
    "se-sync/intel.g2o",
    "se-sync/manhattan.g2o",
    "dpgo/input_M3500_g2o.g2o",
    "dpgo/kitti_06.g2o",
]
LARGE_2D_CAP = (6144, 6144)
LARGE_3D_CAP = (3072, 8192)
# large files in the default suite: (file, capacity shared by the files of its dimension)
LARGE_DEFAULT = [
    ("se-sync/kitti_00.g2o", LARGE_2D_CAP),
    ("se-sync/kitti_02.g2o", LARGE_2D_CAP),
    ("se-sync/sphere2500.g2o", LARGE_3D_CAP),
    ("se-sync/parking-garage.g2o", LARGE_3D_CAP),
]
LARGE = [  # (file, strict): strict=False where GTSAM's LM does not converge in 100 iterations
    ("gtsam/w20000.txt", False),
    ("se-sync/sphere_bignoise_vertex3.g2o", False),
]


def _ate(a: np.ndarray, b: np.ndarray) -> float:
    """RMS position error after the best rigid alignment (Kabsch), metres."""
    A, B = a - a.mean(0), b - b.mean(0)
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.eye(A.shape[1])
    D[-1, -1] = np.sign(np.linalg.det(U @ Vt))
    R = (U @ D @ Vt).T
    return float(np.sqrt(np.mean(np.sum((A @ R.T - B) ** 2, 1))))


def _compare_with_gtsam(path, capacity, rel_slack=1e-6, strict=True):
    graph, data = load_posegraph(path, capacity=capacity)
    N = data.num_poses
    res = optimize(graph)
    ref = optimize(graph, SolverConfig(rel_tol=1e-5, abs_tol=1e-5), backend="gtsam")
    # same graph, same initial error (our cost == GTSAM's graph.error)
    np.testing.assert_allclose(
        float(res.initial_error), float(ref.initial_error), rtol=1e-9, atol=1e-12
    )
    # ours is equal (within rel_slack) or lower
    e_ours, e_gt = float(res.final_error), float(ref.final_error)
    assert e_ours <= e_gt * (1 + rel_slack) + 1e-12, (e_ours, e_gt)
    if not strict:  # neither solver converges in 100 iterations (w20000, sphere_bignoise)
        return res, ref
    assert int(res.code) == ResultCode.CONVERGED
    # GTSAM evaluates our optimum to the same error (independent evaluation of the cost)
    # (float64 round-off of a 1000-term cost with 500 m coordinates is ~3e-9 relative)
    np.testing.assert_allclose(gtsam_error(graph, res.values), e_ours, rtol=1e-7, atol=1e-12)
    # poses agree after alignment with GTSAM run to the same (tight) tolerance
    tight = optimize(graph, SolverConfig(), backend="gtsam")
    assert float(tight.final_error) <= e_gt * (1 + 1e-12)
    np.testing.assert_allclose(e_ours, float(tight.final_error), rtol=1e-6, atol=1e-12)
    pa = poses_to_array(res.values.poses)[:N]
    pb = poses_to_array(tight.values.poses)[:N]
    d = 2 if data.dim == 2 else 3
    extent = np.ptp(pb[:, :d], axis=0).max() + 1.0
    assert _ate(pa[:, :d], pb[:, :d]) < 1e-4 * extent
    return res, ref


@pytest.mark.parametrize("rel", SMALL_2D + SMALL_3D)
def test_small_files_match_gtsam(data_file, rel):
    _compare_with_gtsam(data_file("posegraph", *rel.split("/")), SMALL)


@pytest.mark.parametrize("rel", MEDIUM_2D)
def test_medium_2d_files_match_gtsam(data_file, rel):
    _compare_with_gtsam(data_file("posegraph", *rel.split("/")), MEDIUM)


@pytest.mark.parametrize(("rel", "capacity"), LARGE_DEFAULT)
def test_large_files_match_gtsam_default_suite(data_file, rel, capacity):
    _compare_with_gtsam(data_file("posegraph", *rel.split("/")), capacity)


@pytest.mark.slow
@pytest.mark.parametrize(("rel", "strict"), LARGE)
def test_large_files_match_gtsam(data_file, rel, strict):
    _compare_with_gtsam(data_file("posegraph", *rel.split("/")), None, strict=strict)


def test_one_compile_per_capacity(data_file):
    """Two different graphs padded to the same capacity reuse one compiled solver."""
    g1, _ = load_posegraph(data_file("posegraph", "gtsam", "pose2example.txt"), capacity=SMALL)
    g2, _ = load_posegraph(data_file("posegraph", "gtsam", "noisyToyGraph.txt"), capacity=SMALL)
    optimize(g1)
    with CompileCounter() as c:
        optimize(g2)
        optimize(g1)
    assert c.count == 0


def test_gauss_newton_and_dpgo_intel_failure(data_file):
    """dpgo's Intel (information up to 2.7e12): GTSAM's LM cannot take one step; ours decreases
    the error by orders of magnitude and reports exactly why it stops."""
    path = data_file("posegraph", "dpgo", "input_INTEL_g2o.g2o")
    graph, _ = load_posegraph(path, capacity=MEDIUM)
    ref = optimize(graph, SolverConfig(rel_tol=1e-5, abs_tol=1e-5), backend="gtsam")
    assert int(ref.iterations) == 0 and float(ref.final_error) >= float(ref.initial_error)
    res = optimize(graph)  # default config: shares the compiled solver of the medium files
    assert float(res.final_error) < 0.05 * float(res.initial_error)
    assert np.isfinite(float(res.final_error))
    if int(res.code) != ResultCode.CONVERGED:
        with pytest.raises(ConvergenceError, match="information eigenvalues span"):
            check_result(res, graph)
    # GN on a well-posed file reaches the same optimum as LM
    g2, _ = load_posegraph(data_file("posegraph", "se-sync", "intel.g2o"), capacity=MEDIUM)
    gn = optimize(g2, SolverConfig(method="gn"))
    lm = optimize(g2)
    np.testing.assert_allclose(float(gn.final_error), float(lm.final_error), rtol=1e-7)


def test_throw_and_config_validation(data_file):
    g, _ = load_posegraph(data_file("posegraph", "gtsam", "w100.graph"), capacity=SMALL)
    res = optimize(g)
    check_result(res)  # converged: no exception
    stopped = res._replace(code=jnp.asarray(ResultCode.MAX_ITERATIONS))
    with pytest.raises(ConvergenceError, match="max_iterations"):
        check_result(stopped)
    for bad in (
        dict(method="x"),
        dict(kernel="tukey"),
        dict(max_iterations=0),
        dict(kernel_k=0),
        dict(damping="x"),
        dict(linear_solver="cholmod"),
    ):
        with pytest.raises(ConfigError):
            SolverConfig(**bad)
    with pytest.raises(ConfigError):
        optimize(g, backend="ceres")


def test_float32_follows_input(data_file):
    d = read_g2o(data_file("posegraph", "gtsam", "w100.graph"))
    kw = dict(
        poses=d.poses,
        edge_i=d.edge_i,
        edge_j=d.edge_j,
        edge_meas=d.edge_meas,
        edge_info=d.edge_info,
    )
    g32 = from_arrays(**kw, capacity=SMALL, dtype=np.float32)
    g64 = from_arrays(**kw, capacity=SMALL)
    r32, r64 = optimize(g32), optimize(g64)
    assert r32.values.poses.parameters().dtype == jnp.float32
    assert r32.final_error.dtype == jnp.float32
    np.testing.assert_allclose(float(r32.final_error), float(r64.final_error), rtol=1e-3)


# ------------------------------------------------------------------ Jacobians, kernels (eager)


def _random_graph(dim, rng, n=5):
    G = jaxlie.SE2 if dim == 2 else jaxlie.SE3
    d = 3 if dim == 2 else 6
    X = G.exp(jnp.asarray(rng.normal(size=(n, d))))
    Z = G.exp(jnp.asarray(rng.normal(size=(n, d))))
    A = rng.normal(size=(n, d, d))
    U = jnp.asarray(np.triu(A) + 3 * np.eye(d))
    return G, d, X, Z, U


@pytest.mark.parametrize("dim", [2, 3])
def test_analytic_jacobians_match_finite_differences(dim):
    rng = np.random.default_rng(dim)
    G, d, X, Z, U = _random_graph(dim, rng)

    # compiled once for the four edges (eager dispatch of the group operations is slow)
    @jax.jit
    def f(z, Xi, Xj, Zk, Uk):
        return F.between_residual(Xi @ G.exp(z[:d]), Xj @ G.exp(z[d:]), Zk, Uk)

    @jax.jit
    def fp(z, Xi, Zk, Uk):
        return F.prior_residual(Xi @ G.exp(z), Zk, Uk)

    analytic = jax.jit(F._between_analytic)
    prior_analytic = jax.jit(F._prior_analytic)
    jac = jax.jit(jax.jacfwd(f))
    h = 1e-6
    for k in range(4):
        Xi = jax.tree_util.tree_map(lambda a, k=k: a[k], X)
        Xj = jax.tree_util.tree_map(lambda a, k=k: a[k + 1], X)
        Zk = jax.tree_util.tree_map(lambda a, k=k: a[k], Z)
        r, J = analytic(Xi, Xj, Zk, U[k])
        fd = np.stack(
            [
                (f(h * e, Xi, Xj, Zk, U[k]) - f(-h * e, Xi, Xj, Zk, U[k])) / (2 * h)
                for e in np.eye(2 * d)
            ],
            axis=-1,
        )
        np.testing.assert_allclose(np.asarray(J), fd, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(
            np.asarray(J), np.asarray(jac(jnp.zeros(2 * d), Xi, Xj, Zk, U[k])), atol=1e-9
        )
        rp, Jp = prior_analytic(Xi, Zk, U[k])
        fdp = np.stack(
            [(fp(h * e, Xi, Zk, U[k]) - fp(-h * e, Xi, Zk, U[k])) / (2 * h) for e in np.eye(d)],
            axis=-1,
        )
        np.testing.assert_allclose(np.asarray(Jp), fdp, rtol=1e-6, atol=1e-6)


def test_between_error_equals_gtsam_factor_error():
    rng = np.random.default_rng(7)
    for dim in (2, 3):
        G, d, X, Z, U = _random_graph(dim, rng)
        poses = poses_to_array(X)
        meas = poses_to_array(Z)[:4]
        info = np.asarray(jnp.swapaxes(U, -1, -2) @ U)[:4]
        g = from_arrays(
            poses=poses,
            edge_i=np.arange(4),
            edge_j=np.arange(1, 5),
            edge_meas=meas,
            edge_info=info,
            anchor_sigma=None,
            pad=False,
        )
        fg, vals = to_gtsam(g)
        ours = float(F.total_cost(g, g.values))
        np.testing.assert_allclose(ours, fg.error(vals), rtol=1e-10)


@pytest.mark.parametrize(
    ("kernel", "gname", "k"),
    [
        ("huber", "Huber", 1.345),
        ("cauchy", "Cauchy", 0.7),
        ("gm", "GemanMcClure", 1.5),
        ("dcs", "DCS", 2.0),
    ],
)
def test_robust_kernels_match_gtsam(kernel, gname, k):
    est = getattr(gtsam.noiseModel.mEstimator, gname)(k)
    xs = np.array([0.0, 0.1, 0.5, 1.0, 1.3, 1.5, 2.0, 3.0, 7.0, 30.0])
    s = jnp.asarray(xs**2)
    np.testing.assert_allclose(
        np.asarray(robust_loss(kernel, s, k)), [est.loss(x) for x in xs], rtol=1e-12, atol=1e-15
    )
    np.testing.assert_allclose(
        np.asarray(robust_weight(kernel, s, k)), [est.weight(x) for x in xs], rtol=1e-12
    )
    # finite gradient at zero error
    g0 = jax.grad(lambda t: robust_loss(kernel, t, k))(jnp.asarray(0.0))
    assert np.isfinite(float(g0))


def test_robust_graph_error_matches_gtsam(data_file):
    """A robust graph has the same error here and in GTSAM (robust noise model)."""
    g, _ = load_posegraph(data_file("posegraph", "gtsam", "w100.graph"), capacity=SMALL)
    for kernel, k in (("cauchy", 0.5), ("dcs", 1.0), ("huber", 0.3)):
        ours = float(F.total_cost(g, g.values, kernel, k))
        np.testing.assert_allclose(ours, gtsam_error(g, None, kernel, k), rtol=1e-10)


@pytest.mark.parametrize("backend", ["cvxopt", "qdldl", "splu", "dense", "auto"])
def test_sparse_solve_matches_dense(backend):
    from jaxslam.posegraph.linsolve import assemble_csc, available_backends, sparse_solve

    if backend not in (*available_backends(), "dense", "auto"):
        pytest.skip(f"{backend} not installed")
    rng = np.random.default_rng(0)
    n, F_, m = 30, 40, 6
    idx = np.stack([rng.choice(n, m, replace=False) for _ in range(F_)]).astype(np.int32)
    A = rng.normal(size=(F_, m, m))
    blocks = A @ np.swapaxes(A, 1, 2)
    diag = np.full(n, 0.5)
    b = rng.normal(size=n)
    dense = np.diag(diag)
    for f in range(F_):
        dense[np.ix_(idx[f], idx[f])] += blocks[f]
    np.testing.assert_allclose(assemble_csc([idx], [blocks], diag, n).toarray(), dense, atol=1e-12)
    x = sparse_solve(
        [jnp.asarray(idx)],
        [jnp.asarray(blocks)],
        jnp.asarray(diag),
        jnp.asarray(b),
        backend=backend,
    )
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(dense, b), rtol=1e-9, atol=1e-10)
    # batched (vmap) right-hand sides and blocks
    xb = jax.vmap(
        lambda bl, rhs: sparse_solve(
            [jnp.asarray(idx)], [bl], jnp.asarray(diag), rhs, backend=backend
        )
    )(jnp.stack([jnp.asarray(blocks)] * 2), jnp.stack([jnp.asarray(b), 2 * jnp.asarray(b)]))
    np.testing.assert_allclose(
        np.asarray(xb[1]), 2 * np.linalg.solve(dense, b), rtol=1e-9, atol=1e-10
    )


def test_sparse_pattern_cache_tells_same_shaped_patterns_apart():
    """Two systems with the same shapes and different factor indices (and a batch mixing them)
    each get their own cached pattern: every solve equals the dense one."""
    from jaxslam.posegraph.linsolve import available_backends, sparse_solve

    backend = available_backends()[0]
    rng = np.random.default_rng(5)
    n, F_, m = 24, 30, 6
    systems = []
    for _ in range(2):
        idx = np.stack([rng.choice(n, m, replace=False) for _ in range(F_)]).astype(np.int32)
        A = rng.normal(size=(F_, m, m))
        blocks = A @ np.swapaxes(A, 1, 2)
        dense = np.eye(n)
        for f in range(F_):
            dense[np.ix_(idx[f], idx[f])] += blocks[f]
        systems.append((idx, blocks, dense))
    b = rng.normal(size=n)
    solve = jax.jit(lambda i, bl, rhs: sparse_solve([i], [bl], jnp.ones(n), rhs, backend=backend))
    for _ in range(2):  # second round: from the cache
        for idx, blocks, dense in systems:
            x = solve(jnp.asarray(idx), jnp.asarray(blocks), jnp.asarray(b))
            np.testing.assert_allclose(np.asarray(x), np.linalg.solve(dense, b), rtol=1e-9)
    xb = jax.vmap(solve)(
        jnp.stack([jnp.asarray(s[0]) for s in systems]),
        jnp.stack([jnp.asarray(s[1]) for s in systems]),
        jnp.stack([jnp.asarray(b)] * 2),
    )
    for k, (_, _, dense) in enumerate(systems):
        np.testing.assert_allclose(np.asarray(xb[k]), np.linalg.solve(dense, b), rtol=1e-9)


@pytest.mark.parametrize("b", [2, 3, 6])
def test_blocked_pattern_matches_scalar_pattern_and_dense(b):
    """Factors on aligned b x b pose blocks (every pose graph) take the blocked pattern builder:
    the same matrix as the scalar builder and as a dense assembly, solved alike by every backend
    (repeated and self-loop edges, unused poses and an empty factor type included)."""
    from jaxslam.posegraph.linsolve import SparsityPattern, available_backends, sparse_solve

    rng = np.random.default_rng(b)
    nb, F_ = 30, 70
    n = b * nb
    ar = np.arange(b)
    pi, pj = rng.integers(0, nb - 3, F_), rng.integers(0, nb - 3, F_)
    pj[:3] = pi[:3]  # self loops
    idx = [
        np.concatenate([b * pi[:, None] + ar, b * pj[:, None] + ar], axis=1).astype(np.int32),
        (b * rng.integers(0, nb, (4, 1)) + ar).astype(np.int32),
        np.zeros((0, b), np.int32),
    ]
    blocks = []
    for ix in idx:
        A = rng.normal(size=(ix.shape[0], ix.shape[1], ix.shape[1]))
        blocks.append(A @ np.swapaxes(A, 1, 2))
    diag = np.full(n, 0.7)
    dense = np.diag(diag)
    for ix, bl in zip(idx, blocks, strict=True):
        for f in range(ix.shape[0]):
            np.add.at(dense, np.ix_(ix[f], ix[f]), bl[f])
    pat = SparsityPattern([i.astype(np.int64) for i in idx], n)
    assert pat.block == b
    scalar = SparsityPattern([i.astype(np.int64) for i in idx], n, blocked=False)
    assert scalar.block == 1
    flat = np.concatenate([x.reshape(-1) for x in blocks] + [diag])
    U = pat.matrix(flat).toarray()
    np.testing.assert_allclose(U, scalar.matrix(flat).toarray(), atol=1e-12)
    np.testing.assert_allclose(U + np.triu(U, 1).T, dense, atol=1e-12)
    rhs = rng.normal(size=n)
    for backend in available_backends():
        x = sparse_solve(
            [jnp.asarray(i) for i in idx],
            [jnp.asarray(x) for x in blocks],
            jnp.asarray(diag),
            jnp.asarray(rhs),
            backend=backend,
        )
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(dense, rhs), rtol=1e-8)
