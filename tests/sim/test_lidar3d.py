"""The 3D LiDAR simulator: exact ray casting against analytic distances, noise, the street world
and the route (speed limits, lane, clearance), and the scans' consistency with the poses."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.sim.lidar3d import (
    BoxWorld,
    Lidar3DConfig,
    StreetConfig,
    lidar_scan,
    ray_directions,
    raycast_boxes,
    street_route,
    street_world,
)

SMALL = Lidar3DConfig(rings=8, azimuths=64, range_sigma=0.0)


def _world(lo, hi):
    lo, hi = np.atleast_2d(lo).astype(np.float64), np.atleast_2d(hi).astype(np.float64)
    return BoxWorld(jnp.asarray(lo), jnp.asarray(hi), jnp.ones(len(lo), bool))


def test_ray_directions_are_unit_and_on_the_rings():
    d = np.asarray(ray_directions(SMALL, jnp.float64))
    assert d.shape == (8 * 64, 3)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    el = np.degrees(np.arcsin(d[:, 2])).reshape(8, 64)
    np.testing.assert_allclose(el[:, 0], np.linspace(-25, 15, 8), atol=1e-9)
    np.testing.assert_allclose(el, el[:, :1].repeat(64, 1), atol=1e-9)  # ring-major
    az = np.degrees(np.arctan2(d[:64, 1], d[:64, 0])) % 360
    np.testing.assert_allclose(az, np.arange(64) * 360 / 64, atol=1e-9)


def test_raycast_matches_analytic_distances():
    w = _world([10.0, -1.0, 0.0], [12.0, 1.0, 5.0])
    o = jnp.array([0.0, 0.0, 1.8])
    a = np.radians(30.0)
    dirs = jnp.array(
        [
            [1.0, 0.0, 0.0],  # the box's near face at x = 10
            [np.cos(a), 0.0, -np.sin(a)],  # the ground at 1.8 / sin(30 deg) = 3.6
            [0.0, 0.0, 1.0],  # the sky
            [-1.0, 0.0, 0.0],  # nothing behind
            [np.cos(0.05), np.sin(0.05), 0.0],  # the face x = 10 at y = 10 tan(0.05)
            [0.8, 0.0, 0.6],  # over the box: x = 10 at z = 1.8 + 7.5, above its 5 m top
        ]
    )
    r = np.asarray(raycast_boxes(o, dirs, w))
    np.testing.assert_allclose(r[[0, 1, 4]], [10.0, 3.6, 10.0 / np.cos(0.05)], rtol=1e-12)
    assert np.isinf(r[[2, 3, 5]]).all()
    # the roof: from above, a ray straight down hits z = 5 of the box
    r2 = raycast_boxes(jnp.array([11.0, 0.0, 9.0]), jnp.array([[0.0, 0.0, -1.0]]), w)
    np.testing.assert_allclose(np.asarray(r2), [4.0], rtol=1e-12)
    # an origin inside a box does not hit that box (the ground below still counts)
    r3 = raycast_boxes(jnp.array([11.0, 0.0, 2.0]), jnp.array([[1.0, 0.0, 0.0]]), w)
    assert np.isinf(np.asarray(r3)).all()


def test_scan_points_lie_on_the_world_and_noise_has_its_sigma():
    w = _world([[6.0, -20.0, 0.0], [-20.0, 8.0, 0.0]], [[8.0, 20.0, 10.0], [20.0, 9.0, 3.0]])
    yaw = 0.3
    T = np.eye(4)
    T[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
    T[:3, 3] = [1.0, -2.0, 1.8]
    pts, ok = lidar_scan(jax.random.PRNGKey(0), jnp.asarray(T), w, SMALL)
    pts, ok = np.asarray(pts), np.asarray(ok)
    assert ok.mean() > 0.5
    W = pts[ok] @ T[:3, :3].T + T[:3, 3]
    lo, hi = np.asarray(w.lower), np.asarray(w.upper)
    on_ground = np.abs(W[:, 2]) < 1e-9
    # a point on a face of a box: inside the box's slabs on two axes, on its boundary on one
    inside = np.maximum(lo[None] - W[:, None], W[:, None] - hi[None])  # (P, B, 3)
    on_box = (np.abs(inside.max(-1)) < 1e-9).any(1)
    assert np.all(on_ground | on_box)
    assert on_box.sum() > 20 and on_ground.sum() > 20
    assert np.all(pts[~ok] == 0)
    # range noise: the same scan with sigma 0.05 differs along each ray by N(0, 0.05)
    noisy = Lidar3DConfig(rings=8, azimuths=64, range_sigma=0.05)
    p2, ok2 = lidar_scan(jax.random.PRNGKey(1), jnp.asarray(T), w, noisy)
    both = ok & np.asarray(ok2)
    dr = np.linalg.norm(np.asarray(p2)[both], axis=1) - np.linalg.norm(pts[both], axis=1)
    assert abs(dr.std() - 0.05) < 0.008 and abs(dr.mean()) < 0.01


def test_route_speed_lane_and_clearance():
    cfg = StreetConfig()
    T = street_route(config=cfg, speed=10.0, rate=10.0)
    xy = T[:, :2, 3]
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step.max() <= 1.0 + 1e-9  # 10 m/s at 10 Hz
    yaw = np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))
    rate = np.abs(np.diff(yaw))
    # in the corners the car slows so that v^2 / r stays under 2.5 m/s^2: v <= sqrt(2.5 * 6)
    turning = (rate[1:] > 1e-3) & (rate[:-1] > 1e-3)  # steps inside an arc
    assert turning.sum() > 50
    assert step[1:][turning].max() <= np.sqrt(2.5 * 6.0) / 10 + 1e-6
    # the heading follows the path
    heading = np.arctan2(np.diff(xy[:, 1]), np.diff(xy[:, 0]))
    err = np.angle(np.exp(1j * (heading - 0.5 * (yaw[1:] + yaw[:-1]))))
    assert np.abs(err).max() < np.radians(1.0)
    # on the straights the car keeps 1.75 m to the right of a street centre line (x or y = k * 44)
    P = cfg.pitch
    off_x = np.abs(xy[:, 0] / P - np.round(xy[:, 0] / P)) * P
    off_y = np.abs(xy[:, 1] / P - np.round(xy[:, 1] / P)) * P
    straight = np.concatenate([[False], rate < 1e-9])
    along_x = np.abs(np.cos(yaw)) > 0.5
    offset = np.where(along_x, off_y, off_x)
    np.testing.assert_allclose(offset[straight], 1.75, atol=1e-9)
    assert np.allclose(T[:, 2, 3], 1.8)
    # nothing of the world stands within 1 m of the sensor's path (the nearest: parked cars)
    w = street_world(0, cfg)
    near = np.maximum(w.lower[None, :, :2] - xy[:, None], xy[:, None] - w.upper[None, :, :2])
    clearance = np.linalg.norm(np.maximum(near, 0), axis=-1).min()
    assert clearance > 1.0


def test_route_and_config_errors():
    with pytest.raises(ConfigError, match="U-turn"):
        street_route([(1, 1), (2, 1), (1, 1)])
    with pytest.raises(ConfigError, match="outside the grid"):
        street_route([(1, 1), (9, 1)])
    with pytest.raises(ConfigError, match="one street"):
        street_route([(1, 1), (2, 2)])
    with pytest.raises(ConfigError):
        Lidar3DConfig(elevation_min_deg=20, elevation_max_deg=10)
    with pytest.raises(ConfigError):
        Lidar3DConfig(min_range=5, max_range=1)
    with pytest.raises(ConfigError):
        StreetConfig(street=9.0)


def test_world_is_seeded():
    a, b, c = street_world(3), street_world(3), street_world(4)
    np.testing.assert_array_equal(a.lower, b.lower)
    assert a.lower.shape != c.lower.shape or not np.array_equal(a.lower, c.lower)
