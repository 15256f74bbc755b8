"""ICP kernels on synthetic clouds with a known transform (float64 unless stated).

References: the transform that generated the source; scipy's KD-tree for fitness/RMSE; jax.hessian
of the cost for the information matrix; central finite differences for gradients; the unbatched
call for the batched one; NumPy formulas for the robust weights.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxslam.diagnostics import CompileCounter
from jaxslam.errors import ConfigError
from jaxslam.registration import (
    BruteForce,
    Cloud,
    ICPConfig,
    ScanWindow,
    icp,
    icp_batch,
    robust_weight,
    scan_config,
)

N3 = 240
N2 = 180
ANG = -np.pi / 2 + np.pi / N2 * np.arange(N2)


def _planes(n=N3, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.uniform(-4, 4, (n, 3))
    k = n // 3
    p[:k, 2] = -1.5  # floor
    p[k : 2 * k, 0] = 3.0  # wall
    p[2 * k :, 1] = -2.5  # wall
    return p


def _scan(n=N2):
    r = 5 + np.sin(3 * ANG) + 0.5 * np.cos(5 * ANG)
    return np.stack([r * np.cos(ANG), r * np.sin(ANG)], -1)


T3 = jaxlie.SE3.exp(jnp.array([0.12, -0.05, 0.03, 0.02, -0.01, 0.04]))
T2 = jaxlie.SE2.from_xy_theta(0.15, -0.05, 0.04)


def _cfg(method, **kw):
    kw.setdefault("max_iterations", 60)
    kw.setdefault("translation_eps", 1e-10)
    kw.setdefault("rotation_eps", 1e-10)
    return ICPConfig(method=method, search=BruteForce(), normal_search=BruteForce(), **kw)


@pytest.fixture(scope="module")
def icp3():
    """One jitted ICP per method for N3-point clouds with masks as arguments."""
    fns = {}
    for m in ("p2p", "p2plane", "gicp"):
        cfg = _cfg(m, max_correspondence_distance=2.0)
        fns[m] = jax.jit(lambda s, sm, t, tm, cfg=cfg: icp(Cloud(s, sm), Cloud(t, tm), None, cfg))
    return fns


def _pose_err(T_est, T_true):
    d = (T_true.inverse() @ T_est).log()
    return float(jnp.max(jnp.abs(d)))


@pytest.mark.parametrize("method", ["p2p", "p2plane", "gicp"])
def test_3d_recovers_known_transform(icp3, method):
    tgt = _planes()
    src = np.asarray(T3.inverse().apply(jnp.asarray(tgt)))
    ones = np.ones(N3, bool)
    r = icp3[method](src, ones, tgt, ones)
    assert bool(r.converged) and not bool(r.degenerate)
    assert _pose_err(r.transform, T3) < 1e-8
    assert float(r.fitness) == 1.0 and float(r.rmse) < 1e-8
    # a second call with new values of the same shape does not recompile
    with CompileCounter() as c:
        icp3[method](src + 1e-3, ones, tgt, ones)
    assert c.count == 0


def test_fitness_rmse_and_information(icp3):
    rng = np.random.default_rng(1)
    tgt = _planes()
    src = np.asarray(T3.inverse().apply(jnp.asarray(tgt))) + rng.normal(0, 0.01, (N3, 3))
    ones = np.ones(N3, bool)
    r = icp3["p2p"](src, ones, tgt, ones)
    M = np.asarray(r.transform.as_matrix())
    moved = src @ M[:3, :3].T + M[:3, 3]
    d, _ = cKDTree(tgt).query(moved)
    inl = d <= 2.0
    assert float(r.fitness) == pytest.approx(inl.mean())
    assert float(r.rmse) == pytest.approx(np.sqrt(np.mean(d[inl] ** 2)), rel=1e-9)
    # information = Hessian of 0.5 sum |exp(delta) T p - q|^2 at delta = 0 when residuals vanish
    exact = np.asarray(T3.inverse().apply(jnp.asarray(tgt)))
    r0 = icp3["p2p"](exact, ones, tgt, ones)
    pts = r0.transform.apply(jnp.asarray(exact))

    def cost(delta):
        return 0.5 * jnp.sum((jaxlie.SE3.exp(delta).apply(pts) - jnp.asarray(tgt)) ** 2)

    H = jax.jit(jax.hessian(cost))(jnp.zeros(6))
    np.testing.assert_allclose(np.asarray(r0.information), np.asarray(H), rtol=1e-6, atol=1e-6)


def test_gicp_information_is_the_hessian_of_its_cost(icp3):
    """GICP at the exact alignment: information = Hessian of 0.5 sum r' (C_q + R C_p R')^-1 r
    (the covariances' own dependence on the rotation drops out where r = 0), with the plane
    covariances rebuilt here in NumPy from KD-tree PCA normals (10 nearest, eps 1e-3)."""
    tgt = _planes()
    src = np.asarray(T3.inverse().apply(jnp.asarray(tgt)))
    ones = np.ones(N3, bool)
    r = icp3["gicp"](src, ones, tgt, ones)
    assert bool(r.converged) and _pose_err(r.transform, T3) < 1e-8

    def cov(p):
        _, j = cKDTree(p).query(p, k=10)
        c = p[j] - p[j].mean(1, keepdims=True)
        n = np.linalg.eigh(np.einsum("mki,mkj->mij", c, c))[1][:, :, 0]
        return np.eye(3) - (1 - 1e-3) * n[:, :, None] * n[:, None, :]

    R = np.asarray(r.transform.rotation().as_matrix())
    M = jnp.asarray(np.linalg.inv(cov(tgt) + R @ cov(src) @ R.T))  # pairs i <-> i at the optimum
    pts = r.transform.apply(jnp.asarray(src))

    def cost(delta):
        e = jaxlie.SE3.exp(delta).apply(pts) - jnp.asarray(tgt)
        return 0.5 * jnp.einsum("na,nab,nb->", e, M, e)

    H = jax.hessian(cost)(jnp.zeros(6))
    np.testing.assert_allclose(np.asarray(r.information), np.asarray(H), rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("case", ["two_points", "collinear", "empty_target"], ids=lambda c: c)
@pytest.mark.parametrize("method", ["p2p", "p2plane", "gicp"])
def test_degenerate_input_is_flagged_and_finite(icp3, method, case):
    tgt = _planes()
    src = np.asarray(T3.inverse().apply(jnp.asarray(tgt)))
    sm = np.ones(N3, bool)
    tm = np.ones(N3, bool)
    if case == "two_points":
        sm[2:] = False
    elif case == "collinear":
        t = np.linspace(-3, 3, N3)
        line = np.stack([t, 0.5 * t + 1, -0.2 * t], -1)
        tgt, src = line, np.asarray(T3.inverse().apply(jnp.asarray(line)))
    else:
        tm[:] = False
    r = icp3[method](src, sm, tgt, tm)
    assert not bool(r.converged)
    assert bool(r.degenerate)
    assert np.all(np.isfinite(np.asarray(r.transform.parameters())))
    assert np.all(np.isfinite(np.asarray(r.information)))


def test_float32_follows_input():
    tgt = _planes().astype(np.float32)
    src = np.asarray(T3.inverse().apply(jnp.asarray(tgt, jnp.float32)), np.float32)
    ones = np.ones(N3, bool)
    cfg = _cfg("p2plane", translation_eps=1e-6, rotation_eps=1e-6, max_iterations=20)
    r = jax.jit(lambda s, t: icp(Cloud(s, ones), Cloud(t, ones), None, cfg))(src, tgt)
    assert r.transform.parameters().dtype == jnp.float32
    assert r.rmse.dtype == jnp.float32 and r.information.dtype == jnp.float32
    T64 = jaxlie.SE3(jnp.asarray(r.transform.parameters(), jnp.float64))
    assert _pose_err(T64, T3) < 1e-4


# ------------------------------------------------------------------------------------------- 2D
@pytest.fixture(scope="module")
def scan_pairs():
    tgt = _scan()
    motions = [(0.15, -0.05, 0.04), (-0.1, 0.08, -0.06), (0.05, 0.02, 0.0), (0.2, 0.1, 0.08)]
    Ts = [jaxlie.SE2.from_xy_theta(*m) for m in motions]
    srcs = np.stack([np.asarray(T.inverse().apply(jnp.asarray(tgt))) for T in Ts])
    return tgt, srcs, Ts


def test_2d_scan_window_batched_equals_per_pair(scan_pairs):
    band = False
    tgt, srcs, Ts = scan_pairs
    B = len(Ts)
    cfg = scan_config(
        ANG[0], ANG[1] - ANG[0], search=ScanWindow(ANG[0], ANG[1] - ANG[0], 8, band=band),
        translation_eps=1e-10, rotation_eps=1e-10, max_iterations=40,
    )  # fmt: skip
    mask = np.ones((B, N2), bool)
    tg = np.broadcast_to(tgt, srcs.shape)
    rb = jax.jit(lambda s, t: icp_batch(Cloud(s, mask), Cloud(t, mask), None, cfg))(srcs, tg)
    one = jax.jit(lambda s, t: icp(Cloud(s, mask[0]), Cloud(t, mask[0]), None, cfg))
    for k in range(B):
        r1 = one(srcs[k], tgt)
        np.testing.assert_allclose(
            np.asarray(rb.transform.parameters()[k]),
            np.asarray(r1.transform.parameters()),
            atol=1e-12,
        )
        assert int(rb.iterations[k]) == int(r1.iterations)
        assert _pose_err(r1.transform, Ts[k]) < 1e-6


def test_staged_batch_equals_per_pair_and_plain_vmap():
    """``icp_batch`` compacts the running pairs into smaller batches as it goes (``stages``);
    every pair's result must equal the single-pair ``icp`` and the plain vmap. Capacity 2 of 8
    forces several rounds of a stage. The fused band point-to-plane path is the one under test
    (scan_config's default search)."""
    tgt = _scan()
    rng = np.random.default_rng(7)
    motions = [(0, 0, 0), (0.01, 0, 0.002), (0.1, 0.05, 0.02), (0.3, -0.2, 0.1), (0.5, 0.3, 0.25),
               (-0.4, 0.2, -0.2), (0.2, 0.1, -0.15), (0.6, -0.3, 0.3)]  # fmt: skip
    Ts = [jaxlie.SE2.from_xy_theta(*m) for m in motions]
    srcs = np.stack([np.asarray(T.inverse().apply(jnp.asarray(tgt))) for T in Ts])
    srcs = srcs + rng.normal(0, 0.03, srcs.shape)
    B = len(Ts)
    cfg = scan_config(
        ANG[0], ANG[1] - ANG[0], max_iterations=12, translation_eps=1e-8, rotation_eps=1e-8
    )
    mask = np.ones((B, N2), bool)
    tg = np.broadcast_to(tgt, srcs.shape)

    def batch(stages):
        return jax.jit(
            lambda s, t: icp_batch(Cloud(s, mask), Cloud(t, mask), None, cfg, stages=stages)
        )(srcs, tg)

    staged = batch(((0.25, 1.0), (0.5, 0.25), (0.75, 0.5), (1.0, 0.25)))
    plain = batch(None)
    its = np.asarray(staged.iterations)
    assert len(set(its.tolist())) >= 4 and its.max() == 12, its  # measured [4 4 4 5 12 6 5 7]
    for a, b in zip(
        jax.tree_util.tree_leaves(staged), jax.tree_util.tree_leaves(plain), strict=True
    ):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    one = jax.jit(lambda s, t: icp(Cloud(s, mask[0]), Cloud(t, mask[0]), None, cfg))
    for k in range(B):
        r1 = one(srcs[k], tgt)
        np.testing.assert_allclose(
            np.asarray(staged.transform.parameters()[k]),
            np.asarray(r1.transform.parameters()),
            atol=1e-12,
        )
        assert int(staged.iterations[k]) == int(r1.iterations)
        assert bool(staged.converged[k]) == bool(r1.converged)
    with pytest.raises(ConfigError):
        icp_batch(Cloud(srcs, mask), Cloud(tg, mask), None, cfg, stages=((0.5, 1.5),))


def test_fused_band_normal_equations_equal_numpy():
    """The fused 2D band pass (transform, band match, residual, weights, sums in one loop) gives
    the point-to-plane normal equations that NumPy builds from the matches ``band_match``
    returns (its correspondences are checked against a KD-tree in test_neighbors)."""
    from jaxslam.registration._linalg import sym_matrix as _sym_matrix
    from jaxslam.registration._p2plane_band import band_p2plane_sums
    from jaxslam.registration.icp import ICPParams, PreparedTarget, prepare_target
    from jaxslam.registration.neighbors import band_match

    tgt = _scan()
    rng = np.random.default_rng(3)
    src = np.asarray(T2.inverse().apply(jnp.asarray(tgt))) + rng.normal(0, 0.01, tgt.shape)
    mask = np.ones(N2, bool)
    mask[20:26] = False
    cfg = scan_config(
        ANG[0],
        ANG[1] - ANG[0],
        max_correspondence_distance=0.3,
        kernel="cauchy",
        kernel_scale=0.05,
    )
    tg = prepare_target(Cloud(jnp.asarray(tgt), jnp.asarray(mask)), cfg)
    assert isinstance(tg, PreparedTarget)
    params = ICPParams.from_config(cfg, jnp.float64)
    sums_at = jax.jit(
        lambda s, T: band_p2plane_sums(Cloud(s, jnp.asarray(mask)), tg, T, params, cfg)[1]
    )
    match = jax.jit(lambda p: band_match(tg.index, p, jnp.asarray(mask), cfg.search))
    for T in (jaxlie.SE2.identity(), jaxlie.SE2.from_xy_theta(0.1, -0.03, 0.02)):
        sums = sums_at(jnp.asarray(src), T)  # one compilation for both poses
        H = np.asarray(_sym_matrix([(a, b) for a in range(3) for b in range(a, 3)], sums, 3))
        g = np.asarray(jnp.stack(sums[6:9]))
        p = np.asarray(T.apply(jnp.asarray(src)))
        j, d2, _, _ = match(jnp.asarray(p))
        j, d2 = np.asarray(j), np.asarray(d2)
        n = np.asarray(tg.normals)[j]
        q = tgt[j]
        inl = mask & (d2 <= 0.3**2) & np.asarray(tg.normal_ok)[j]
        r = np.sum(n * (p - q), -1)
        w = np.where(inl, 1.0 / (1.0 + r**2 / 0.05**2), 0.0)
        J = np.concatenate([n, (p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0])[:, None]], -1)
        np.testing.assert_allclose(H, (J * w[:, None]).T @ J, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(g, J.T @ (w * r), rtol=1e-10, atol=1e-12)
        assert float(sums[-2]) == inl.sum() > 100
        np.testing.assert_allclose(float(sums[-1]), np.sum(np.where(inl, d2, 0.0)), rtol=1e-12)


def test_robust_weights_match_formulas():
    e = np.linspace(0, 3, 31)
    k = 0.7
    got = {
        n: np.asarray(robust_weight(n, jnp.asarray(e**2), k))
        for n in ("huber", "cauchy", "geman_mcclure", "none")
    }
    np.testing.assert_allclose(got["huber"], np.where(e <= k, 1, k / np.maximum(e, 1e-300)))
    np.testing.assert_allclose(got["cauchy"], 1 / (1 + (e / k) ** 2))
    np.testing.assert_allclose(got["geman_mcclure"], (k**2 / (k**2 + e**2)) ** 2)
    np.testing.assert_allclose(got["none"], 1.0)
    g = jax.grad(lambda x: robust_weight("huber", x**2, k))(0.0)
    assert np.isfinite(float(g))


def test_robust_kernels_reject_outliers():
    """2D p2p with 30 % of the source replaced by far clutter: plain least squares is pulled away,
    the robust kernels are not."""
    rng = np.random.default_rng(3)
    tgt = _scan()
    src = np.array(T2.inverse().apply(jnp.asarray(tgt)))
    bad = rng.choice(N2, int(0.3 * N2), replace=False)
    src[bad] += rng.normal(0, 1.0, (len(bad), 2)) + 1.0
    ones = np.ones(N2, bool)
    errs = {}
    for kern in ("none", "huber", "geman_mcclure"):
        cfg = ICPConfig(method="p2p", kernel=kern, kernel_scale=0.05, max_correspondence_distance=5.0,
                        search=BruteForce(), max_iterations=80, translation_eps=1e-9, rotation_eps=1e-9)  # fmt: skip
        r = jax.jit(lambda s, t, cfg=cfg: icp(Cloud(s, ones), Cloud(t, ones), None, cfg))(
            jnp.asarray(src), jnp.asarray(tgt)
        )
        errs[kern] = _pose_err(r.transform, T2)
    assert errs["none"] > 0.02
    for kern in ("huber", "geman_mcclure"):
        assert errs[kern] < 0.3 * errs["none"], errs


# ------------------------------------------------------------------------------------ gradients
def _fd_check(f, x, idx, eps=1e-6, rtol=2e-4, atol=1e-7):
    J = np.asarray(jax.jit(jax.jacfwd(f))(x))  # forward mode: one program, no transpose to compile
    for i, j in idx:
        xp = x.at[i, j].add(eps)
        xm = x.at[i, j].add(-eps)
        fd = (np.asarray(f(xp)) - np.asarray(f(xm))) / (2 * eps)
        np.testing.assert_allclose(J[:, i, j], fd, rtol=rtol, atol=atol)
    assert np.all(np.isfinite(J))
    return J


def test_gradient_wrt_source_points_2d_p2plane_matches_fd():
    rng = np.random.default_rng(4)
    tgt = jnp.asarray(_scan())
    src = jnp.asarray(np.asarray(T2.inverse().apply(tgt)) + rng.normal(0, 0.005, (N2, 2)))
    ones = jnp.ones(N2, bool)
    cfg = scan_config(ANG[0], ANG[1] - ANG[0], fixed_iterations=True, max_iterations=8)

    @jax.jit
    def f(s):
        r = icp(Cloud(s, ones), Cloud(tgt, ones), None, cfg)
        T = r.transform
        return jnp.concatenate([T.translation(), T.rotation().as_radians()[None], r.rmse[None]])

    J = _fd_check(f, src, [(0, 0), (10, 1), (90, 0), (150, 1)])
    assert np.abs(J[:3]).max() > 0 and np.abs(J[3]).max() > 0  # transform and rmse depend on them


@pytest.mark.parametrize(
    "method,seed,plane_seed,iters", [("p2p", 5, 2, 8), ("gicp", 6, 3, 6)], ids=["p2p_svd", "gicp"]
)
def test_gradient_wrt_source_points_3d_matches_fd(method, seed, plane_seed, iters):
    """p2p through the SVD; gicp through the source covariances (they move with the points)."""
    rng = np.random.default_rng(seed)
    n = 60
    tgt = jnp.asarray(_planes(n, seed=plane_seed))
    src = jnp.asarray(np.asarray(T3.inverse().apply(tgt)) + rng.normal(0, 0.005, (n, 3)))
    ones = jnp.ones(n, bool)
    cfg = _cfg(method, fixed_iterations=True, max_iterations=iters, max_correspondence_distance=2.0)

    @jax.jit
    def f(s):
        return icp(Cloud(s, ones), Cloud(tgt, ones), None, cfg).transform.log()

    _fd_check(f, src, [(0, 0), (7, 2), (33, 1), (59, 0)])


def test_2d_gicp_recovers_known_transform():
    tgt = jnp.asarray(_scan())
    src = T2.inverse().apply(tgt)
    ones = jnp.ones(N2, bool)
    r = jax.jit(lambda s: icp(Cloud(s, ones), Cloud(tgt, ones), None, _cfg("gicp", normal_k=5)))(
        src
    )
    assert bool(r.converged) and _pose_err(r.transform, T2) < 1e-8


def test_config_validation():
    with pytest.raises(ConfigError):
        ICPConfig(method="plane")
    with pytest.raises(ConfigError):
        ICPConfig(kernel="tukey")
    with pytest.raises(ConfigError):
        ICPConfig(max_iterations=0)
    with pytest.raises(ConfigError):
        ICPConfig(max_correspondence_distance=-1.0)


def test_icp_batch_chunks_equal_full_vmap(scan_pairs):
    tgt, srcs, _ = scan_pairs
    B = len(srcs)
    cfg = scan_config(ANG[0], ANG[1] - ANG[0], max_iterations=15)
    mask = np.ones((B, N2), bool)
    tg = np.broadcast_to(tgt, srcs.shape)
    batch = jax.jit(icp_batch, static_argnames=("config", "chunk"))  # eagerly: ~140 programs
    full = batch(Cloud(srcs, mask), Cloud(tg, mask), None, cfg)
    chunked = batch(Cloud(srcs, mask), Cloud(tg, mask), None, cfg, chunk=2)
    np.testing.assert_allclose(
        np.asarray(chunked.transform.parameters()),
        np.asarray(full.transform.parameters()),
        atol=1e-12,
    )
    with pytest.raises(ConfigError):
        icp_batch(Cloud(srcs, mask), Cloud(tg, mask), None, cfg, chunk=3)
