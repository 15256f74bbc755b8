"""Occupancy grid: a beam marks its end cell occupied and the cells before it free."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.mapping import OccupancyConfig, occupancy_grid, probabilities

CFG = OccupancyConfig(resolution=0.1, width=60, height=40, max_range=5.0, chunk=4)


def test_wall_hits_and_free_space():
    # robot at (1, 2) looking along +x at a wall at x = 4: beams within +-10 deg
    angles = jnp.radians(jnp.linspace(-10.0, 10.0, 21))
    ranges = 3.0 / jnp.cos(angles)
    S = 6  # repeated scans accumulate up to the clamp
    poses = jnp.tile(jnp.array([[1.0, 2.0, 0.0]]), (S, 1))
    g = jax.jit(occupancy_grid, static_argnames="config")(
        poses, jnp.tile(ranges, (S, 1)), angles, jnp.ones((S, 21), bool), jnp.zeros(2), CFG
    )
    p = np.asarray(probabilities(g))
    iy = int(2.0 / 0.1)
    assert p[iy, 40] > 0.7  # the wall cell (x = 4.0 .. 4.1)
    assert np.all(p[iy, 11:39] < 0.5)  # the cells the central beam crossed
    assert not np.asarray(g.observed)[iy, 50]  # behind the wall: unknown
    lo = np.asarray(g.log_odds)
    assert lo.max() <= np.log(0.97 / 0.03) + 1e-6 and lo.min() >= np.log(0.12 / 0.88) - 1e-6
    # one beam: its end cell holds one hit's log-odds (Cartographer's p_hit 0.55), the cells
    # before it one miss each (p_miss 0.49)
    one = (poses[:1], ranges[None, 10:11], angles[10:11], jnp.ones((1, 1), bool), jnp.zeros(2), CFG)
    g1 = occupancy_grid(*one)
    assert float(g1.log_odds[iy, 40]) == pytest.approx(np.log(0.55 / 0.45), rel=1e-5)
    np.testing.assert_allclose(np.asarray(g1.log_odds)[iy, 11:39], np.log(0.49 / 0.51), rtol=1e-5)


def test_config_validation():
    with pytest.raises(ConfigError):
        OccupancyConfig(p_hit=0.4)
