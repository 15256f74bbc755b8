"""Neighbour search, voxel downsampling and normals against SciPy / NumPy references."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial import cKDTree

from jaxslam.registration import (
    BruteForce,
    KDTree,
    ScanWindow,
    VoxelHash,
    build_index,
    estimate_normals,
    k_nearest,
    nearest,
    voxel_downsample,
)
from jaxslam.registration.normals import smallest_eigvec

RNG = np.random.default_rng(0)
TGT = RNG.uniform(0, 10, (1500, 3))
QRY = RNG.uniform(0, 10, (400, 3))
TMASK = np.ones(len(TGT), bool)
TMASK[::7] = False  # padded / invalid targets must never be returned


@pytest.fixture(scope="module")
def reference():
    valid = np.flatnonzero(TMASK)
    d, j = cKDTree(TGT[valid]).query(QRY)
    return d, valid[j]


def test_brute_force_equals_kdtree(reference):
    d_ref, j_ref = reference
    idx = build_index(jnp.asarray(TGT), jnp.asarray(TMASK), BruteForce(chunk=128))
    j, d2 = jax.jit(lambda q: nearest(idx, q, BruteForce(chunk=128)))(QRY)
    np.testing.assert_array_equal(np.asarray(j), j_ref)
    np.testing.assert_allclose(np.sqrt(np.asarray(d2)), d_ref, rtol=1e-12)


@pytest.mark.parametrize("block,cell", [(3, 1.0), (2, 2.0)])
def test_voxel_hash_exact_within_its_radius(reference, block, cell):
    d_ref, j_ref = reference
    s = VoxelHash(cell_size=cell, capacity=64, block=block, chunk=128)
    idx = _build(TGT, TMASK, s)
    j, d2 = jax.jit(lambda q: nearest(idx, q, s))(QRY)
    j, d = np.asarray(j), np.sqrt(np.asarray(d2))
    radius = cell if block == 3 else cell / 2
    inside = d_ref < radius
    assert inside.mean() > 0.9
    np.testing.assert_array_equal(j[inside], j_ref[inside])
    # beyond the guaranteed radius: either nothing found or a valid, no-closer point
    out = ~inside & np.isfinite(d)
    assert np.all(d[out] >= d_ref[out] - 1e-12)
    assert np.all(TMASK[j[np.isfinite(d)]])


def _build(tgt, tmask, s):
    """``build_index`` under jit (run eagerly, its ops compile one by one: some fifty programs)."""
    return jax.jit(lambda t, m: build_index(t, m, s))(jnp.asarray(tgt), jnp.asarray(tmask))


def _clumpy(d, seed):
    """Dense clusters (buckets overflow), a uniform part and far outliers (nothing near them)."""
    rng = np.random.default_rng(seed)
    return np.concatenate(
        [
            rng.uniform(-5, 5, (1200, d)),
            rng.normal(0, 0.25, (800, d)),
            rng.uniform(-16, 16, (40, d)),
        ]
    )


# each dimension once, and each (block, capacity) setting once (the four combinations cost
# twice the suite time for no other code path)
@pytest.mark.parametrize("d,block,cap", [(2, 3, 4), (3, 2, 3)])
def test_exact_voxel_hash_equals_kdtree_at_any_distance(d, block, cap):
    """VoxelHash(exact=True): nearest and the 12 nearest equal a KD-tree for every query, with
    full buckets, far outliers, queries far outside the cloud and a query mask; under vmap too."""
    tgt = _clumpy(d, 1)
    tmask = np.ones(len(tgt), bool)
    tmask[::7] = False
    rng = np.random.default_rng(2)
    q = np.concatenate([rng.uniform(-6, 6, (500, d)), rng.uniform(-20, 20, (60, d)), tgt[:100]])
    qmask = np.ones(len(q), bool)
    qmask[::5] = False
    s = VoxelHash(cell_size=0.4, capacity=cap, block=block, exact=True)
    idx = _build(tgt, tmask, s)
    valid = np.flatnonzero(tmask)
    dd, jj = cKDTree(tgt[valid]).query(q, k=12)
    j, d2 = jax.jit(lambda i, x, m: nearest(i, x, s, m))(idx, jnp.asarray(q), jnp.asarray(qmask))
    np.testing.assert_array_equal(np.asarray(j)[qmask], valid[jj[qmask, 0]])
    np.testing.assert_allclose(np.sqrt(np.asarray(d2))[qmask], dd[qmask, 0], rtol=1e-12)
    nb, ok = jax.jit(lambda i, x, m: k_nearest(i, x, 12, s, m))(
        idx, jnp.asarray(q), jnp.asarray(qmask)
    )
    nb, ok = np.asarray(nb), np.asarray(ok)
    assert ok[qmask].all()
    got = np.sqrt(np.sum((tgt[nb] - q[:, None]) ** 2, -1))
    np.testing.assert_allclose(got[qmask], dd[qmask], rtol=1e-12)  # nearest first, no duplicates
    assert all(len(set(r)) == 12 for r in nb[qmask])
    assert tmask[nb[qmask]].all()
    # vmap over two targets equals the per-target calls (each side one compiled program: run
    # eagerly, the vmapped build and search compile some 170 small ones)
    tgt2 = np.stack([tgt, tgt[::-1] * 0.9])
    jb = jax.jit(
        jax.vmap(lambda t: nearest(build_index(t, jnp.asarray(tmask), s), jnp.asarray(q), s)[0])
    )(jnp.asarray(tgt2))
    one = jax.jit(lambda i: nearest(i, jnp.asarray(q), s)[0])
    np.testing.assert_array_equal(np.asarray(jb[1]), np.asarray(one(_build(tgt2[1], tmask, s))))
    np.testing.assert_array_equal(np.asarray(jb[0]), np.asarray(one(idx)))


@pytest.mark.parametrize("d,block,cap,radius", [(3, 3, 4, 1.1), (3, 3, 1, 0.7), (2, 2, 3, 1.3)])
def test_voxel_hash_exact_within_radius_equals_kdtree(d, block, cap, radius):
    """VoxelHash(exact=True, radius=r): every query with a target point within r gets the
    KD-tree's nearest point (and its neighbours within r among the 12 nearest, in order); every
    other query a distance beyond r. Full buckets, far outliers and a query mask included."""
    tgt = _clumpy(d, 3)
    tmask = np.ones(len(tgt), bool)
    tmask[::7] = False
    rng = np.random.default_rng(4)
    q = np.concatenate(
        [rng.uniform(-7, 7, (500, d)), rng.uniform(-80, 80, (60, d)), tgt[:100] + 0.3]
    )
    qmask = np.ones(len(q), bool)
    qmask[::5] = False
    s = VoxelHash(cell_size=0.4, capacity=cap, block=block, exact=True, radius=radius)
    idx = _build(tgt, tmask, s)
    valid = np.flatnonzero(tmask)
    dd, jj = cKDTree(tgt[valid]).query(q, k=12)
    j, d2 = jax.jit(lambda i, x, m: nearest(i, x, s, m))(idx, jnp.asarray(q), jnp.asarray(qmask))
    j, dist = np.asarray(j), np.sqrt(np.asarray(d2))
    near = qmask & (dd[:, 0] <= radius)
    assert near.sum() > 200 and (qmask & ~near).sum() > 30  # both kinds of query are exercised
    np.testing.assert_array_equal(j[near], valid[jj[near, 0]])
    np.testing.assert_allclose(dist[near], dd[near, 0], rtol=1e-12)
    assert np.all(dist[qmask & ~near] > radius)
    nb, ok = jax.jit(lambda i, x, m: k_nearest(i, x, 12, s, m))(
        idx, jnp.asarray(q), jnp.asarray(qmask)
    )
    nb, ok = np.asarray(nb), np.asarray(ok)
    got = np.where(ok, np.sqrt(np.sum((tgt[nb] - q[:, None]) ** 2, -1)), np.inf)
    inside = qmask[:, None] & (dd <= radius)
    assert inside.sum() > 200
    np.testing.assert_allclose(got[inside], dd[inside], rtol=1e-12)
    assert tmask[nb[ok & qmask[:, None]]].all()


def test_kdtree_search_equals_sklearn_under_jit_and_vmap():
    """KDTree (SciPy on the host through pure_callback): nearest, radius-bounded nearest and the
    12 nearest equal scikit-learn's brute-force neighbours, padded targets never returned."""
    from sklearn.neighbors import NearestNeighbors

    tgt = _clumpy(3, 5)
    tmask = np.ones(len(tgt), bool)
    tmask[::7] = False
    q = np.random.default_rng(6).uniform(-8, 8, (300, 3))
    valid = np.flatnonzero(tmask)
    dd, jj = NearestNeighbors(n_neighbors=12, algorithm="brute").fit(tgt[valid]).kneighbors(q)
    s = KDTree()
    idx = _build(tgt, tmask, s)
    j, d2 = jax.jit(lambda i, x: nearest(i, x, s))(idx, jnp.asarray(q))
    np.testing.assert_array_equal(np.asarray(j), valid[jj[:, 0]])
    np.testing.assert_allclose(np.sqrt(np.asarray(d2)), dd[:, 0], rtol=1e-12)
    sr = KDTree(radius=1.0)
    j, d2 = jax.jit(lambda i, x: nearest(i, x, sr))(idx, jnp.asarray(q))
    near = dd[:, 0] <= 1.0
    assert 20 < near.sum() < len(q) - 20
    np.testing.assert_array_equal(np.asarray(j)[near], valid[jj[near, 0]])
    assert np.all(np.isinf(np.asarray(d2)[~near]))
    nb, ok = jax.jit(lambda i, x: k_nearest(i, x, 12, s))(idx, jnp.asarray(q))
    assert np.asarray(ok).all()
    np.testing.assert_array_equal(np.asarray(nb), valid[jj])
    idx2 = jax.vmap(lambda t: build_index(t, jnp.asarray(tmask), s))(
        jnp.asarray(np.stack([tgt, tgt * 0.9]))
    )
    jb, _ = jax.vmap(lambda i: nearest(i, jnp.asarray(q), s))(idx2)
    np.testing.assert_array_equal(np.asarray(jb[0]), valid[jj[:, 0]])
    j1 = (
        NearestNeighbors(n_neighbors=1, algorithm="brute")
        .fit(tgt[valid] * 0.9)
        .kneighbors(q)[1][:, 0]
    )
    np.testing.assert_array_equal(np.asarray(jb[1]), valid[j1])


def test_knn_normals_equal_numpy_pca():
    """estimate_normals(knn=True) with an exact VoxelHash: the PCA normal of each point's 10
    nearest points (KD-tree + numpy eigh), up to sign."""
    pts = _clumpy(3, 3)
    mask = np.ones(len(pts), bool)
    mask[::9] = False
    s = VoxelHash(cell_size=0.3, capacity=8, block=3, exact=True)
    # jitted: eagerly its ops dispatch one by one (4x slower here)
    n, ok = jax.jit(lambda p, m: estimate_normals(p, m, s, k=10, knn=True))(
        jnp.asarray(pts), jnp.asarray(mask)
    )
    valid = np.flatnonzero(mask)
    _, jj = cKDTree(pts[valid]).query(pts[valid], k=10)
    nb = pts[valid][jj]
    c = nb - nb.mean(1, keepdims=True)
    w, V = np.linalg.eigh(np.einsum("mki,mkj->mij", c, c) / 10)
    ref = V[:, :, 0]
    good = w[:, 1] - w[:, 0] > 0.5 * w[:, 1]  # a well-separated smallest eigenvalue
    assert good.mean() > 0.2 and np.asarray(ok)[valid].all() and not np.asarray(ok)[~mask].any()
    cos = np.abs(np.sum(np.asarray(n)[valid] * ref, -1))
    np.testing.assert_allclose(cos[good], 1.0, atol=1e-6)


@pytest.mark.parametrize("band", [True, False])
def test_scan_window_matches_brute_force_on_a_scan(band):
    n = 360
    ang = -np.pi / 2 + np.pi / n * np.arange(n)
    r = 6 + np.sin(2 * ang)
    tgt = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    th = 0.05
    R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    q = (tgt + RNG.normal(0, 0.01, tgt.shape)) @ R.T + [0.1, 0.05]
    mask = np.ones(n, bool)
    mask[100:110] = False
    s = ScanWindow(ang[0], ang[1] - ang[0], half_width=10, band=band)
    j, d2 = jax.jit(lambda t, m, x: nearest(build_index(t, m, s), x, s, jnp.ones(n, bool)))(
        jnp.asarray(tgt), jnp.asarray(mask), jnp.asarray(q)
    )
    valid = np.flatnonzero(mask)
    d_ref, j_ref = cKDTree(tgt[valid]).query(q)
    agree = np.asarray(j) == valid[j_ref]
    assert agree.mean() > 0.95
    assert np.all(np.sqrt(np.asarray(d2)) >= d_ref - 1e-12)
    assert np.all(mask[np.asarray(j)])


def _np_voxel(points, voxel):
    cells = np.floor(points / voxel).astype(np.int64)
    _, inv = np.unique(cells, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    cent = np.stack([np.bincount(inv, points[:, k]) / cnt for k in range(points.shape[1])], -1)
    return cent


@pytest.mark.parametrize("dim", [2, 3])
def test_voxel_downsample_equals_numpy(dim):
    pts = RNG.uniform(-3, 3, (2000, dim))
    mask = RNG.random(2000) > 0.2
    ref = _np_voxel(pts[mask], 0.5)
    down = jax.jit(voxel_downsample, static_argnums=3)
    out = down(jnp.asarray(pts), jnp.asarray(mask), 0.5, 4096)
    got = np.asarray(out.points)[np.asarray(out.mask)]
    assert int(out.num_voxels) == len(ref) == len(got)
    key = lambda a: np.lexsort(a.T[::-1])  # noqa: E731
    np.testing.assert_allclose(got[key(got)], ref[key(ref)], atol=1e-12)
    # capacity overflow: only the first C voxels are kept and the count says how many exist
    small = down(jnp.asarray(pts), jnp.asarray(mask), 0.5, 10)
    assert int(small.mask.sum()) == 10 and int(small.num_voxels) == len(ref)


@pytest.mark.parametrize("d", [2, 3])
def test_smallest_eigvec_matches_eigh(d):
    A = RNG.normal(size=(200, d, d))
    C = A @ np.swapaxes(A, 1, 2) + 1e-3 * np.eye(d)
    v = np.asarray(jax.jit(smallest_eigvec)(jnp.asarray(C)))
    w, V = np.linalg.eigh(C)
    cos = np.abs(np.sum(v * V[:, :, 0], -1))
    np.testing.assert_allclose(cos, 1.0, atol=1e-6)


@pytest.mark.parametrize("search", [VoxelHash(cell_size=0.5), BruteForce()], ids=["voxel", "brute"])
def test_normals_of_a_plane(search):
    n = np.array([0.2, -0.3, 0.93])
    n /= np.linalg.norm(n)
    u = np.cross(n, [1, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ab = RNG.uniform(-2, 2, (800, 2))
    pts = ab[:, :1] * u + ab[:, 1:] * v + 1.0 * n + RNG.normal(0, 1e-3, (800, 1)) * n
    normals, ok = jax.jit(lambda p, m: estimate_normals(p, m, search, k=10))(
        jnp.asarray(pts), jnp.ones(800, bool)
    )
    cos = np.abs(np.asarray(normals)[np.asarray(ok)] @ n)
    assert np.asarray(ok).mean() > 0.95
    assert np.median(cos) > 0.999 and cos.min() > 0.99


def test_segmented_band_follows_parallax_and_carries_fields():
    """Near and far structure shift by different beam counts under a translation: one band per
    scan cannot follow both, 15-beam segments can. The matched points and fields that
    ``band_match`` carries through its running minimum equal gathers at the returned indices."""
    from jaxslam.registration.neighbors import band_match

    n = 360
    inc = np.pi / n
    ang = -np.pi / 2 + inc * np.arange(n)
    r = np.where(np.arange(n) < n // 2, 1.5, 15.0) + 0.05 * np.sin(7 * ang)
    tgt = np.stack([r * np.cos(ang), r * np.sin(ang)], -1)
    q = tgt + RNG.normal(0, 0.003, tgt.shape) + [0.0, 0.25]  # sideways: ~9 deg of parallax near
    mask = np.ones(n, bool)
    mask[200:205] = False
    normals = RNG.normal(size=(n, 2))
    flags = RNG.random(n) > 0.3
    valid = np.flatnonzero(mask)
    _, j_ref = cKDTree(tgt[valid]).query(q)
    j_ref = valid[j_ref]
    agree = {}
    for seg in (0, 15):
        s = ScanWindow(ang[0], inc, half_width=4, band=True, segment_beams=seg)
        idx = build_index(jnp.asarray(tgt), jnp.asarray(mask), s)
        j, d2, pts, (nrm, flg) = jax.jit(
            lambda qq, s=s, idx=idx: band_match(
                idx, qq, jnp.ones(n, bool), s, (jnp.asarray(normals), jnp.asarray(flags))
            )
        )(jnp.asarray(q))
        j, d2 = np.asarray(j), np.asarray(d2)
        found = np.isfinite(d2)
        np.testing.assert_array_equal(np.asarray(pts)[found], tgt[j[found]])
        np.testing.assert_array_equal(np.asarray(nrm)[found], normals[j[found]])
        np.testing.assert_array_equal(np.asarray(flg)[found], flags[j[found]])
        np.testing.assert_allclose(
            d2[found], np.sum((tgt[j[found]] - q[found]) ** 2, -1), rtol=1e-12
        )
        assert np.all(mask[j[found]])
        agree[seg] = np.mean(found & (j == j_ref))
    assert agree[15] > 0.85, agree  # measured 0.91 (misses: the segments that straddle the step)
    assert agree[0] < 0.5, agree  # measured 0.24: the single band loses one side of the scan


@pytest.mark.parametrize("segment_beams", [0, 15])
def test_band_beyond_the_scan_edge_finds_nothing_there(segment_beams):
    """A large rotation puts part of the queries' bands beyond the target scan (the pads are
    one band wide, a band entirely outside lands on a pad). With the queries exactly on rotated
    target points, every query whose bearing stays inside the target's field of view is matched
    to its own point (distance 0); one whose whole band is beyond the scan is not found; one
    whose band straddles the edge gets the nearest point of the part inside."""
    from jaxslam.registration.neighbors import band_match

    n = 180
    inc = np.pi / n
    ang = -np.pi / 2 + inc * np.arange(n)
    tgt = 4.0 * np.stack([np.cos(ang), np.sin(ang)], -1)  # a circle: rotations map beams onto beams
    s = ScanWindow(ang[0], inc, half_width=4, band=True, segment_beams=segment_beams)
    idx = _build(tgt, np.ones(n, bool), s)
    match = jax.jit(lambda i, x: band_match(i, x, jnp.ones(n, bool), s))  # one program, 5 rotations
    for beams in (40, -40, 100, -100, 170):
        th = beams * inc
        R = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        q = tgt @ R.T  # query i sits on target beam i + beams
        j, d2, _, _ = match(idx, jnp.asarray(q))
        j, d2 = np.asarray(j), np.asarray(d2)
        own = np.arange(n) + beams  # the target beam each query sits on
        inside = (own >= 0) & (own < n)
        outside = (own + 4 < 0) | (own - 4 >= n)  # the whole band beyond the scan
        found = np.isfinite(d2)
        np.testing.assert_array_equal(j[inside], own[inside])
        np.testing.assert_allclose(d2[inside], 0.0, atol=1e-24)
        assert not found[outside].any()
        edge = ~inside & ~outside  # part of the band inside: the nearest of that part
        assert found[edge].all() and np.all(np.abs(j[edge] - own[edge]) <= 4)
        np.testing.assert_allclose(d2[edge], np.sum((tgt[j[edge]] - q[edge]) ** 2, -1), rtol=1e-12)
        assert outside.sum() > 0 or abs(beams) < 100


def test_band_atan2_polynomial_matches_numpy():
    from jaxslam.registration._band import atan2 as _atan2

    y = np.concatenate([RNG.normal(size=2000), [0.0, 0.0, 1.0, -1.0, 0.0, 1e-300, -3.0]])
    x = np.concatenate([RNG.normal(size=2000), [1.0, -1.0, 0.0, 0.0, 0.0, -1.0, -3.0]])
    got = np.asarray(_atan2(jnp.asarray(y), jnp.asarray(x)))
    ref = np.arctan2(y, x)
    ref[(y == 0) & (x == 0)] = 0.0
    err = np.abs((got - ref + np.pi) % (2 * np.pi) - np.pi)
    assert err.max() < 2e-5, err.max()
