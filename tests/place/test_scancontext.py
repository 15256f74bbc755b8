"""Scan Context: equality with the plain NumPy version, rotation invariance, reverse revisits,
partial field of view on real half-circle scans, PR on a real log, KITTI sanity check."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.baselines import scancontext_numpy as ref
from benchmarks.baselines import scancontext_vectorized as vec
from jaxslam.diagnostics import CompileCounter
from jaxslam.errors import ConfigError
from jaxslam.io.carmen import read_carmen, scans_to_points
from jaxslam.place import scancontext as sc
from jaxslam.place.evaluate import loop_pr_curve

CFG2 = sc.ScanContextConfig.for_2d(20.0, exclude_recent=50, num_candidates=10)

# jitted once per (function, config): op-by-op dispatch is slow on a loaded 2-core machine
_desc = jax.jit(sc.descriptor, static_argnums=2)
_dist = jax.jit(sc.distance, static_argnums=2)
_fast = jax.jit(sc.distance_fast, static_argnums=2)
_pair = jax.jit(jax.vmap(sc.distance, in_axes=(0, 0, None)), static_argnums=2)
_pair_fast = jax.jit(jax.vmap(sc.distance_fast, in_axes=(0, 0, None)), static_argnums=2)


@pytest.fixture(scope="module")
def intel(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"))
    pts, mask = scans_to_points(log, max_range=40.0)
    return log, pts, mask


@pytest.fixture(scope="module")
def intel_desc(intel):
    _, pts, mask = intel
    return np.asarray(sc.descriptors(jnp.asarray(pts), jnp.asarray(mask), CFG2))


@pytest.fixture(scope="module")
def intel_retrieval(intel_desc):
    return jax.tree.map(np.asarray, sc.retrieve(jnp.asarray(intel_desc), CFG2))


def _np_desc(p, m, cfg):
    return ref.descriptor_np(
        p, m, cfg.num_rings, cfg.num_sectors, cfg.max_radius, cfg.mode, cfg.height_offset
    )


def test_descriptor_equals_numpy_on_real_half_scans(intel, intel_desc):
    _, pts, mask = intel
    for i in (0, 300, 777):
        np.testing.assert_allclose(intel_desc[i], _np_desc(pts[i], mask[i], CFG2), atol=1e-12)
    # half-circle: about half the columns are empty
    nonempty = (intel_desc[300] ** 2).sum(0) > 0
    assert 25 <= nonempty.sum() <= 35


@pytest.mark.parametrize("mode", ["free", "height"])
def test_other_modes_equal_numpy(mode):
    rng = np.random.default_rng(3)
    pts = rng.normal(scale=8.0, size=(300, 3))
    pts[:, 2] = rng.uniform(-1.5, 3.0, 300)
    mask = rng.uniform(size=300) > 0.2
    cfg = sc.ScanContextConfig(mode=mode, max_radius=25.0)
    d = _desc(jnp.asarray(pts if mode == "height" else pts[:, :2]), jnp.asarray(mask), cfg)
    np.testing.assert_allclose(np.asarray(d), _np_desc(pts, mask, cfg), atol=1e-12)


def test_distance_full_fast_and_matrix_equal_numpy(intel_desc):
    ids = [100, 150, 400, 401, 650, 860]
    D = jnp.asarray(intel_desc[ids])
    dm, sh = sc.distance_matrix(D, D, CFG2)
    ia, ib = np.meshgrid(np.arange(len(ids)), np.arange(len(ids)), indexing="ij")
    ia, ib = ia.ravel(), ib.ravel()
    d, m = _pair(D[ia], D[ib], CFG2)
    f, fm = _pair_fast(D[ia], D[ib], CFG2)
    for k, (a, b) in enumerate(zip(ia, ib, strict=True)):
        qa, cb = intel_desc[ids[a]], intel_desc[ids[b]]
        d_np, m_np = ref.distance_np(qa, cb, "union", CFG2.min_overlap)
        assert float(d[k]) == pytest.approx(d_np, abs=1e-12)
        assert int(m[k]) == m_np
        assert float(dm[a, b]) == pytest.approx(d_np, abs=1e-9)
        assert int(sh[a, b]) == m_np
        f_np, fm_np = ref.distance_fast_np(qa, cb, CFG2.search_window, "union", CFG2.min_overlap)
        assert float(f[k]) == pytest.approx(f_np, abs=1e-12)
        assert int(fm[k]) == fm_np


def test_retrieval_equals_numpy(intel_desc):
    cfg = sc.ScanContextConfig.for_2d(20.0, exclude_recent=20, num_candidates=3)
    sub = intel_desc[380:470]
    res = sc.retrieve(jnp.asarray(sub), cfg)
    m_np, d_np, s_np = ref.retrieve_np(sub, 3, 20, "union", cfg.min_overlap)
    np.testing.assert_array_equal(np.asarray(res.match), m_np)
    np.testing.assert_allclose(np.asarray(res.distance), d_np, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(res.shift), s_np)
    assert not bool(res.has_candidate[20]) and bool(res.has_candidate[21])


def test_vectorised_numpy_equals_loop_reference(intel):
    """The benchmark's speed anchor (vectorised NumPy) computes what the loop reference does."""
    _, pts, mask = intel
    sl = slice(380, 470)
    c = CFG2
    dv = vec.descriptors_vec(pts[sl], mask[sl], c.num_rings, c.num_sectors, c.max_radius, c.mode)
    dl = np.stack([_np_desc(p, m, c) for p, m in zip(pts[sl], mask[sl], strict=True)])
    np.testing.assert_allclose(dv, dl, atol=1e-12)
    rng = np.random.default_rng(4)
    p3 = rng.normal(scale=8.0, size=(2, 300, 3))
    m3 = rng.uniform(size=(2, 300)) > 0.2
    for mode in ("free", "height"):
        cfg = sc.ScanContextConfig(mode=mode, max_radius=25.0)
        got = vec.descriptors_vec(p3, m3, cfg.num_rings, cfg.num_sectors, 25.0, mode, 2.0)
        for t in range(2):
            np.testing.assert_allclose(got[t], _np_desc(p3[t], m3[t], cfg), atol=1e-12)
    m_v, d_v, s_v = vec.retrieve_vec(dl, 3, 20, "union", c.min_overlap, chunk=32)
    m_np, d_np, s_np = ref.retrieve_np(list(dl), 3, 20, "union", c.min_overlap)
    np.testing.assert_array_equal(m_v, m_np)
    np.testing.assert_allclose(d_v, d_np, atol=1e-9)
    np.testing.assert_array_equal(s_v, s_np)
    assert (m_v[:21] == -1).all() and (m_v[21:] >= 0).all()


def _rotate(p, th):
    c, s = np.cos(th), np.sin(th)
    return p @ np.array([[c, -s], [s, c]]).T


def test_reverse_revisit_rotated_copy_with_noise(intel):
    """A real half-circle scan and its copy rotated by 180 deg plus 2 cm range noise."""
    log, pts, mask = intel
    rng = np.random.default_rng(0)
    i = 500
    p = pts[i]
    r = np.linalg.norm(p, axis=1)
    noisy = p * ((r + rng.normal(scale=0.02, size=r.shape)) / np.where(r > 0, r, 1.0))[:, None]
    q = _rotate(noisy, np.pi + 0.01)
    A = _desc(jnp.asarray(p), jnp.asarray(mask[i]), CFG2)
    B = _desc(jnp.asarray(q), jnp.asarray(mask[i]), CFG2)
    # ring key rotation invariant
    np.testing.assert_allclose(sc.ring_key(B), sc.ring_key(A), atol=0.02)
    for fn in (_dist, _fast):
        d, m = fn(B, A, CFG2)
        assert float(d) < 0.15
        assert int(m) == 30
        assert float(sc.yaw_from_shift(m, CFG2, jnp.float64)) == pytest.approx(
            -np.pi, abs=1e-9
        ) or float(sc.yaw_from_shift(m, CFG2, jnp.float64)) == pytest.approx(np.pi, abs=1e-9)
    # an unrelated scan (far away in the building) is much farther
    far = np.argmax(np.linalg.norm(log.poses[:, :2] - log.poses[i, :2], axis=1))
    C = _desc(jnp.asarray(pts[far]), jnp.asarray(mask[far]), CFG2)
    assert float(_dist(C, A, CFG2)[0]) > float(_dist(B, A, CFG2)[0]) + 0.2


def test_exact_sector_rotation_rolls_descriptor():
    rng = np.random.default_rng(1)
    ang = rng.uniform(0.01, 2 * np.pi, 400)
    ang = (
        ang - np.mod(ang, CFG2.sector_width) + 0.5 * CFG2.sector_width
    )  # bin centres: no edge cases
    r = rng.uniform(0.5, 19.0, 400)
    p = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    m = np.ones(400, bool)
    A = np.asarray(_desc(jnp.asarray(p), jnp.asarray(m), CFG2))
    B = np.asarray(_desc(jnp.asarray(_rotate(p, 7 * CFG2.sector_width)), jnp.asarray(m), CFG2))
    np.testing.assert_allclose(B, np.roll(A, 7, axis=1), atol=1e-9)
    d, s = _dist(jnp.asarray(B), jnp.asarray(A), CFG2)
    assert float(d) == pytest.approx(0.0, abs=1e-12) and int(s) == 7


def test_partial_fov_union_vs_overlap_normalisation(intel_desc):
    """The anchor's failure: with the overlap normalisation a 1-column overlap scores perfect."""
    bad = sc.ScanContextConfig.for_2d(20.0, normalize="overlap", min_overlap=1)
    a, b = jnp.asarray(intel_desc[100]), jnp.asarray(intel_desc[700])
    shifts = jax.jit(sc.shift_distances, static_argnums=2)
    d_bad = np.asarray(shifts(a, b, bad))
    d_good = np.asarray(shifts(a, b, CFG2))
    assert d_bad.min() < 0.05  # a spurious near-perfect match at a tiny overlap
    assert d_good.min() > 0.3
    # no NaN / division by zero at shifts with no common column
    assert np.all(np.isfinite(d_bad)) and np.all(np.isfinite(d_good))
    assert np.any(d_good == 1.0)


def test_pr_on_intel_bounded_below(intel, intel_desc, intel_retrieval):
    log, _, _ = intel
    res = intel_retrieval
    pr = loop_pr_curve(res.match, res.distance, log.poses, 2.0, CFG2.exclude_recent)
    assert pr.num_positive > 400
    assert pr.f1_max > 0.22  # measured 0.29 (20 x 60, 20 m, soft hits, union)
    # the "overlap" normalisation of the public Python version does much worse on the same log
    bad = sc.ScanContextConfig.for_2d(20.0, normalize="overlap", min_overlap=1)
    rb = sc.retrieve(jnp.asarray(intel_desc), bad)
    pr_bad = loop_pr_curve(np.asarray(rb.match), np.asarray(rb.distance), log.poses, 2.0, 50)
    assert pr_bad.f1_max < pr.f1_max - 0.08  # measured 0.13 vs 0.29
    ok = res.match >= 0
    q = np.nonzero(ok)[0]
    err = np.linalg.norm(log.poses[q, :2] - log.poses[res.match[q], :2], axis=1)
    good = q[err < 1.0]
    dyaw = np.angle(
        np.exp(1j * (res.yaw[good] - (log.poses[good, 2] - log.poses[res.match[good], 2])))
    )
    assert len(good) > 100
    assert np.degrees(np.median(np.abs(dyaw))) < 6.0  # one sector is 6 deg


def test_float32_follows_and_no_retrace(intel):
    _, pts, mask = intel
    p32 = jnp.asarray(pts[:64], jnp.float32)
    D = sc.descriptors(p32, jnp.asarray(mask[:64]), CFG2)
    assert D.dtype == jnp.float32
    cfg = sc.ScanContextConfig.for_2d(20.0, exclude_recent=10, num_candidates=4)
    r = sc.retrieve(D, cfg)
    assert r.distance.dtype == jnp.float32 and r.yaw.dtype == jnp.float32
    D_new = D * 1.01  # new values (the eager multiply compiles a program of its own: not counted)
    with CompileCounter() as c:
        sc.retrieve(D_new, cfg)
    assert c.count == 0
    D64 = sc.descriptors(jnp.asarray(pts[:64]), jnp.asarray(mask[:64]), CFG2)
    np.testing.assert_allclose(np.asarray(D), np.asarray(D64), atol=1e-5)


def test_gradient_of_distance_wrt_ranges_matches_fd(intel):
    _, pts, mask = intel
    p0 = jnp.asarray(pts[200])
    m0 = jnp.asarray(mask[200])
    B = _desc(jnp.asarray(pts[205]), jnp.asarray(mask[205]), CFG2)
    _, s = _dist(_desc(p0, m0, CFG2), B, CFG2)

    @jax.jit
    def f(scale):
        return sc.shift_distances(sc.descriptor(p0 * scale[:, None], m0, CFG2), B, CFG2)[s]

    x = jnp.ones(p0.shape[0])
    g = jax.jit(jax.grad(f))(x)
    assert np.all(np.isfinite(np.asarray(g)))
    assert float(jnp.abs(g).max()) > 0
    rng = np.random.default_rng(0)
    v = jnp.asarray(rng.normal(size=x.shape))
    eps = 1e-6
    fd = (f(x + eps * v) - f(x - eps * v)) / (2 * eps)
    assert float(jnp.dot(g, v)) == pytest.approx(float(fd), rel=1e-4, abs=1e-8)


def test_kitti_consecutive_scans_sanity(data_file):
    """KITTI 00 frames 94/95 (0.48 m apart): distance under the reference's 0.2 threshold, shift
    near 0; rotated by 180 deg: the same distance at shift 30. The reference Matlab log's accepted
    loops have distances in [0.013, 0.2]: ours lies in that range."""
    a = np.fromfile(data_file("lidar", "kitti00", "000094.bin"), np.float32).reshape(-1, 4)[:, :3]
    b = np.fromfile(data_file("lidar", "kitti00", "000095.bin"), np.float32).reshape(-1, 4)[:, :3]
    loglist = np.loadtxt(
        data_file("lidar", "kitti00", "scancontext_matlab_LogLoopFound_c50_t0.2.csv"), delimiter=","
    )
    cfg = sc.ScanContextConfig.for_3d()
    A = _desc(jnp.asarray(a, jnp.float64), jnp.ones(len(a), bool), cfg)
    B = _desc(jnp.asarray(b, jnp.float64), jnp.ones(len(b), bool), cfg)
    d, m = _dist(B, A, cfg)
    assert loglist[:, 2].min() < float(d) < 0.2
    assert int(m) in (0, 1, 59)
    c, s = np.cos(np.pi), np.sin(np.pi)
    b2 = b.astype(np.float64) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T
    B2 = _desc(jnp.asarray(b2), jnp.ones(len(b), bool), cfg)
    d2, m2 = _fast(B2, A, cfg)
    assert float(d2) == pytest.approx(float(d), abs=0.01) and abs(int(m2) - 30) <= 1


def test_config_validation():
    with pytest.raises(ConfigError):
        sc.ScanContextConfig(mode="bogus")
    with pytest.raises(ConfigError):
        sc.ScanContextConfig(num_sectors=1)
    with pytest.raises(ConfigError):
        sc.ScanContextConfig(max_radius=-1.0)
    with pytest.raises(ConfigError):
        sc.ScanContextConfig(min_overlap=0)
