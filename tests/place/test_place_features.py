"""Scan features: NumPy/SciPy references on real scans, rotation invariance, batching, pairs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from jaxslam.errors import ConfigError
from jaxslam.io.carmen import read_carmen
from jaxslam.place import features as F

CFG = F.FeatureConfig()
_f2 = jax.jit(F.scan_features_2d, static_argnums=2)
_f3 = jax.jit(F.scan_features_3d, static_argnums=2)
IDX2 = {n: i for i, n in enumerate(F.FEATURES_2D)}
IDX3 = {n: i for i, n in enumerate(F.FEATURES_3D)}


@pytest.fixture(scope="module")
def intel(data_file):
    return read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"), max_scans=300)


@pytest.fixture(scope="module")
def feats(intel):
    return F.batch_features_2d(jnp.asarray(intel.ranges), jnp.asarray(intel.angles), CFG)


def test_names_and_sizes(feats):
    assert len(F.FEATURES_2D) == feats.type1.shape[1] == 24
    assert len(F.FEATURES_3D) == 32
    assert feats.hist.shape[1] == sum(CFG.num_bins) == 300 + 120 + 60 + 40 + 30 + 20 + 15 + 12 + 10
    assert np.all(np.isfinite(np.asarray(feats.type1)))


def test_2d_features_equal_numpy_reference(intel, feats):
    for i in (10, 150, 299):
        r, a = intel.ranges[i], intel.angles
        ret = (r > CFG.min_range) & (r < CFG.max_range)
        v = r[ret]
        f = np.asarray(feats.type1[i])
        assert f[IDX2["range_mean"]] == pytest.approx(v.mean(), rel=1e-9)
        assert f[IDX2["range_std"]] == pytest.approx(v.std(), rel=1e-9)
        assert f[IDX2["range_skew"]] == pytest.approx(stats.skew(v), rel=1e-7)
        assert f[IDX2["range_kurtosis"]] == pytest.approx(stats.kurtosis(v, fisher=False), rel=1e-7)
        assert f[IDX2["range_median"]] == pytest.approx(np.sort(v)[(len(v) - 1) // 2])
        assert f[IDX2["no_return_frac"]] == pytest.approx(np.mean(r >= CFG.max_range))
        # area: shoelace of the polygon (sensor, end points in beam order), no return at max_range
        rc = np.where(r >= CFG.max_range, CFG.max_range, np.where(ret, r, 0.0))
        x, y = rc * np.cos(a), rc * np.sin(a)
        X, Y = np.r_[0.0, x, 0.0], np.r_[0.0, y, 0.0]
        shoelace = 0.5 * np.sum(X[:-1] * Y[1:] - X[1:] * Y[:-1])
        assert f[IDX2["area"]] == pytest.approx(shoelace, rel=1e-9)
        p = np.stack([v * np.cos(a[ret]), v * np.sin(a[ret])], 1)
        both = ret[1:] & ret[:-1]
        steps = np.linalg.norm(
            np.diff(np.stack([r * np.cos(a), r * np.sin(a)], 1), axis=0), axis=1
        )[both]
        assert f[IDX2["perimeter"]] == pytest.approx(steps.sum(), rel=1e-9)
        assert f[IDX2["step_mean"]] == pytest.approx(steps.mean(), rel=1e-9)
        assert f[IDX2["gaps"]] == np.sum(steps > CFG.gap_threshold)
        c = p.mean(0)
        assert f[IDX2["centroid_norm"]] == pytest.approx(np.linalg.norm(c), rel=1e-9)
        ev = np.linalg.eigvalsh(np.cov(p.T, bias=True))
        assert f[IDX2["cov_eig_ratio"]] == pytest.approx(ev[0] / ev[1], rel=1e-7)
        assert f[IDX2["cov_sqrt_det"]] == pytest.approx(np.sqrt(ev[0] * ev[1]), rel=1e-7)
        # histograms
        h = np.asarray(feats.hist[i])
        for sl, b, n in zip(F.hist_slices(CFG), CFG.bin_sizes, CFG.num_bins, strict=True):
            edges = (np.arange(n + 1) - 1e-6) * b  # the kernel's half-open, nudged edges
            ref, _ = np.histogram(v[v < CFG.hist_max], bins=edges)
            np.testing.assert_allclose(h[sl], ref / ref.sum(), atol=1e-12)


def test_2d_rotation_invariance_and_vmap(intel, feats):
    i = 123
    r = jnp.asarray(intel.ranges[i])
    f0 = _f2(r, jnp.asarray(intel.angles), CFG)
    f1 = _f2(r, jnp.asarray(intel.angles + 0.913), CFG)
    np.testing.assert_allclose(np.asarray(f1.type1), np.asarray(f0.type1), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(np.asarray(f0.type1), np.asarray(feats.type1[i]), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(f0.hist), np.asarray(feats.hist[i]))


def test_2d_float32_follows(intel):
    f = _f2(jnp.asarray(intel.ranges[5], jnp.float32), jnp.asarray(intel.angles, jnp.float32), CFG)
    assert f.type1.dtype == jnp.float32 and f.hist.dtype == jnp.float32
    f64 = _f2(jnp.asarray(intel.ranges[5]), jnp.asarray(intel.angles), CFG)
    np.testing.assert_allclose(np.asarray(f.type1), np.asarray(f64.type1), rtol=2e-4, atol=1e-4)


def test_pair_features_equal_numpy(feats):
    pairs = np.array([[5, 0], [200, 17], [299, 298], [77, 77]])
    X = np.asarray(F.pair_features(feats.type1, feats.hist, jnp.asarray(pairs), CFG.num_bins))
    t1, h = np.asarray(feats.type1), np.asarray(feats.hist)
    for k, (i, j) in enumerate(pairs):
        np.testing.assert_allclose(X[k, :24], np.abs(t1[i] - t1[j]), rtol=1e-12)
        for b, sl in enumerate(F.hist_slices(CFG)):
            ref = np.corrcoef(h[i, sl], h[j, sl])[0, 1]
            assert X[k, 24 + b] == pytest.approx(ref, abs=1e-9)
    assert np.allclose(X[3, 24:], 1.0)  # a scan with itself
    assert len(F.pair_feature_names(F.FEATURES_2D)) == X.shape[1]


@pytest.fixture(scope="module")
def kitti(data_file):
    a = np.fromfile(data_file("lidar", "kitti00", "000094.bin"), np.float32).reshape(-1, 4)[:, :3]
    return a[::8].astype(np.float64)  # 15k points keep the test quick


def test_3d_features_reference_and_rotation(kitti):
    cfg = F.FeatureConfig(max_range=40.0, hist_max=40.0)
    p = kitti
    m = np.ones(len(p), bool)
    f = np.asarray(_f3(jnp.asarray(p), jnp.asarray(m), cfg).type1)
    r = np.linalg.norm(p, axis=1)
    ok = (r > cfg.min_range) & (r < cfg.max_range)
    v, z = r[ok], p[ok, 2]
    assert f[IDX3["range_mean"]] == pytest.approx(v.mean(), rel=1e-9)
    assert f[IDX3["range_kurtosis"]] == pytest.approx(stats.kurtosis(v, fisher=False), rel=1e-7)
    assert f[IDX3["z_skew"]] == pytest.approx(stats.skew(z), rel=1e-7)
    assert f[IDX3["volume"]] == pytest.approx(4 / 3 * np.pi * np.mean(v**3), rel=1e-9)
    ev = np.sort(np.linalg.eigvalsh(np.cov(p[ok].T, bias=True)))[::-1]
    np.testing.assert_allclose(
        f[[IDX3["pca_std_1"], IDX3["pca_std_2"], IDX3["pca_std_3"]]], np.sqrt(ev), rtol=1e-7
    )
    th = 1.234
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    g = _f3(jnp.asarray(p @ R.T), jnp.asarray(m), cfg)
    np.testing.assert_allclose(np.asarray(g.type1), f, rtol=1e-7, atol=1e-9)


def test_feature_gradients_are_finite_at_degenerate_scans():
    # all beams invalid, and all beams at one range: no NaN in values or gradients
    ang = jnp.linspace(-np.pi / 2, np.pi / 2, 8)
    grad = jax.jit(jax.grad(lambda x: jnp.sum(F.scan_features_2d(x, ang, CFG).type1)))
    for r in (jnp.zeros(8), jnp.full(8, 5.0)):
        assert np.all(np.isfinite(np.asarray(grad(r))))
        assert np.all(np.isfinite(np.asarray(_f2(r, ang, CFG).type1)))


def test_config_validation():
    with pytest.raises(ConfigError):
        F.FeatureConfig(min_range=5.0, max_range=1.0)
    with pytest.raises(ConfigError):
        F.FeatureConfig(bin_sizes=(0.0,))
