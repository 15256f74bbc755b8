"""Correlative scan matcher: recovers a known offset of a real scan (one cell, one angular step)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.io.carmen import read_carmen, scans_to_points
from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    correlative_match,
    likelihood_grid,
)

CFG = CorrelativeConfig(grid_size=320, linear_window=0.3, angular_window=np.radians(8.0))


@jax.jit
def _match(world, wmask, center, pts, mask, prior):
    zero = jnp.zeros((), world.dtype)  # pure matching: no motion prior
    prm = CorrelativeParams.default(world.dtype)._replace(
        prior_translation=zero, prior_rotation=zero
    )
    grid = likelihood_grid(world, wmask, center, prm, CFG)
    return correlative_match(grid, pts, mask, prior, prm, CFG)


def _place(pose, pts):
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return pts @ np.array([[c, s], [-s, c]]) + pose[:2]


def test_recovers_known_offset_of_real_scan(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"), max_scans=12)
    pts, mask = scans_to_points(log, max_range=8.0)
    true = np.array([1.0, 2.0, 0.3])
    world = _place(true, pts[10])
    offsets = [(0.17, -0.12, np.radians(4.2)), (-0.23, 0.08, np.radians(-6.1))]
    for off in offsets:
        r = _match(world, mask[10], true[:2], pts[10], mask[10], true + np.asarray(off))
        # the discrete search lands next to the truth (the lattice is centred on the prior, so the
        # truth lies between candidates and x, y, theta errors trade off by up to a step)
        err = np.asarray(r.search_pose) - true
        assert np.all(np.abs(err[:2]) <= CFG.resolution + 1e-9), err
        assert abs(err[2]) <= 2 * CFG.angular_step + 1e-9, err
        # the matcher's answer (after refinement) is within one cell and one angular step
        ref = np.asarray(r.pose) - true
        print(err, ref)
        assert np.all(np.abs(ref[:2]) <= 0.5 * CFG.resolution), ref
        assert abs(ref[2]) <= 0.5 * CFG.angular_step, ref
        assert float(r.score) > 0.5
    # a scan of another place scores far lower than the true match: the score discriminates
    other = _place(true, pts[0] * 0.0 + np.array([5.0, 5.0]))
    r_bad = _match(other, mask[0], true[:2], pts[10], mask[10], true)
    assert float(r_bad.score) < 0.1


def test_float32_follows_input(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "intel-corrected.log.gz"), max_scans=3)
    pts, mask = scans_to_points(log, max_range=8.0)
    w = jnp.asarray(pts[1], jnp.float32)
    prm = CorrelativeParams.default(jnp.float32)
    grid = likelihood_grid(w, jnp.asarray(mask[1]), jnp.zeros(2, jnp.float32), prm, CFG)
    assert grid.values.dtype == jnp.float32


def test_config_validation():
    with pytest.raises(ConfigError):
        CorrelativeConfig(resolution=0.0)
    with pytest.raises(ConfigError):
        CorrelativeConfig(coarse_factor=0)


def test_coarse_grid_is_the_sliding_maximum():
    """The coarse level is the maximum of the field over the ``c x c`` cells towards +x, +y
    (zero past the border), as a NumPy sliding window computes it."""
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.6, 0.6, (40, 2))
    for c in (1, 4, 6):
        cfg = CorrelativeConfig(resolution=0.05, grid_size=32, coarse_factor=c, blur_radius=2)
        g = likelihood_grid(
            jnp.asarray(pts), jnp.ones(40, bool), jnp.zeros(2), CorrelativeParams.default(), cfg
        )
        v = np.pad(np.asarray(g.values), ((0, c - 1), (0, c - 1)))
        ref = np.lib.stride_tricks.sliding_window_view(v, (c, c)).max((-1, -2))
        np.testing.assert_array_equal(np.asarray(g.coarse), ref)
        assert np.asarray(g.values).max() > 0.1  # the points fall on the grid
