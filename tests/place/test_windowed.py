"""Scan Context loop candidates of the SLAM loop stage (``jaxslam.place.windowed``): the query's
best older keyframe below the threshold, and its prior, the query's pose in the candidate's frame
``(0, 0, yaw)``, with the sign the matcher needs."""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.place import scancontext as sc
from jaxslam.place.windowed import (
    DescriptorLoopConfig,
    LoopConfig,
    descriptor_candidates,
    loop_candidates,
)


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


def test_loop_candidates_nearest_turn_spread_and_exclusion():
    """Windowed candidates by hand: a query at the origin heading +x, older scans on two passes
    by it (one heading +x, one heading -x); nearest first, ``max_turn`` drops the other way,
    ``spread`` keeps the picks apart, ``exclude`` passes over pairs tried before."""
    # scans 0..9: a pass heading -x at y = 0.5 (x from 4.5 down to 0); 10..19: heading +x at
    # y = 1.0 (x from -2.0 up to 2.5); then 40 scans far away; the query is scan 60
    xs = np.linspace(4.5, 0.0, 10)
    p1 = np.stack([xs, np.full(10, 0.5), np.full(10, np.pi)], 1)
    p2 = np.stack([np.linspace(-2.0, 2.5, 10), np.full(10, 1.0), np.zeros(10)], 1)
    far = np.stack([np.full(40, 100.0), np.arange(40.0), np.zeros(40)], 1)
    est = np.concatenate([p1, p2, far, [[0.0, 0.0, 0.0]]])
    q = len(est) - 1
    base = LoopConfig(radius=3.0, min_separation=10, submap_half=0, every=1, per_query=2)
    d = np.hypot(est[:20, 0], est[:20, 1])
    order = np.argsort(d)
    assert loop_candidates(est, [q], base) == [(q, int(order[0])), (q, int(order[1]))]
    # facing the query's way only: the second pass (10..19)
    turned = loop_candidates(est, [q], replace(base, max_turn=np.radians(90)))
    same = order[order >= 10]
    assert turned == [(q, int(same[0])), (q, int(same[1]))]
    # picks more than 5 scans apart: the nearest, then the nearest beyond +-5 of it
    spread = loop_candidates(est, [q], replace(base, spread=5))
    first = int(order[0])
    second = int(next(j for j in order[1:] if abs(int(j) - first) > 5))
    assert spread == [(q, first), (q, second)]
    # the two nearest tried before: the next two nearest instead
    again = loop_candidates(est, [q], base, exclude={(q, int(order[0])), (q, int(order[1]))})
    assert again == [(q, int(order[2])), (q, int(order[3]))]
    # nothing within the radius: no pair
    assert loop_candidates(est, [q], replace(base, radius=0.1)) == []
