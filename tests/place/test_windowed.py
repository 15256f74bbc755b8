"""Scan Context loop candidates of the SLAM loop stage (``jaxslam.place.windowed``): the query's
best older keyframe below the threshold, and its prior, the query's pose in the candidate's frame
``(0, 0, yaw)``, with the sign the matcher needs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.place import scancontext as sc
from jaxslam.place.windowed import DescriptorLoopConfig, descriptor_candidates


def _scan(world, pose, max_range=15.0):
    """World points seen from ``pose`` (sensor frame), padded to a fixed size with a mask."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local = (world - pose[:2]) @ np.array([[c, -s], [s, c]])
    keep = np.hypot(*local.T) < max_range
    pts = np.zeros((len(world), 2))
    pts[: keep.sum()] = local[keep]
    return pts, np.arange(len(world)) < keep.sum()


def test_descriptor_candidates_find_the_revisit_and_its_yaw():
    rng = np.random.default_rng(0)
    world = np.concatenate([rng.uniform(-5, 75, (900, 2)), rng.normal([10.0, 3.0], 1.0, (60, 2))])
    path = np.stack([np.arange(60) * 1.0, np.full(60, 2.0), np.zeros(60)], -1)  # 1 m apart
    dyaw = 0.5  # the revisit of keyframe 8 comes back turned by 0.5 rad
    poses = np.concatenate([path, [[8.0, 2.0, dyaw]]])
    scans = [_scan(world, p) for p in poses]
    pts = np.stack([p for p, _ in scans])
    mask = np.stack([m for _, m in scans])
    cfg = DescriptorLoopConfig()  # Scan Context for 2D, 20 m; older than 40 keyframes only
    descs = np.asarray(
        jax.jit(sc.descriptors, static_argnums=2)(
            jnp.asarray(pts), jnp.asarray(mask), cfg.scancontext
        )
    )
    pairs, priors = descriptor_candidates(descs, np.arange(40, 61), cfg)
    assert (60, 8) in pairs
    k = pairs.index((60, 8))
    # the query's pose in the candidate's frame: heading +0.5 rad, within one 6-degree sector
    assert abs(priors[k, 2] - dyaw) < np.radians(6.0) and np.all(priors[k, :2] == 0)
    # no other query (all on the straight path, 1 m apart from its neighbours) has a match older
    # than 40 keyframes that is this close
    assert all(q == 60 for q, _ in pairs)
