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


def _cast(walls, pose, beams=181, max_range=20.0):
    """A 180-degree scan of wall segments ``walls`` (W, 2, 2) from ``pose``: (beams, 2) returns in
    the laser frame and their mask (no return within ``max_range``: masked)."""
    a = pose[2] + np.linspace(-np.pi / 2, np.pi / 2, beams)
    d = np.stack([np.cos(a), np.sin(a)], -1)  # (B, 2)
    p, q = walls[:, 0], walls[:, 1]
    e = q - p
    o = p - pose[:2]  # ray o + t d meets p + s e
    den = d[:, None, 0] * e[None, :, 1] - d[:, None, 1] * e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):  # parallel: no hit
        t = (o[None, :, 0] * e[None, :, 1] - o[None, :, 1] * e[None, :, 0]) / den
        s = (o[None, :, 0] * d[:, None, 1] - o[None, :, 1] * d[:, None, 0]) / den
    t = np.where((np.abs(den) > 1e-12) & (t > 0) & (s >= 0) & (s <= 1), t, np.inf).min(1)
    hit = t < max_range
    local = np.where(
        hit[:, None], t[:, None] * np.stack([np.cos(a - pose[2]), np.sin(a - pose[2])], -1), 0.0
    )
    return local, hit


def _corridor(features: bool):
    """A corridor 2 m wide from x = 0 to 60, closed at both ends; with ``features``, recesses
    and pillars at irregular places along both walls."""
    walls = [[[0, -1], [60, -1]], [[0, 1], [60, 1]], [[0, -1], [0, 1]], [[60, -1], [60, 1]]]
    if features:
        for x0, w, side, depth in [(3.0, 0.8, 1, 0.4), (4.2, 0.3, 1, 0.5), (4.6, 0.5, -1, 0.4), (5.5, 0.7, 1, 0.4),
                                   (5.9, 0.4, -1, 0.5),
                                   (7.5, 0.5, -1, 0.3), (10.2, 1.2, 1, -0.3),
                                   (13.0, 0.4, -1, -0.4), (16.5, 0.9, 1, 0.5), (21.0, 0.6, -1, 0.3)]:  # fmt: skip
            y, y2 = side * 1.0, side * (1.0 - depth)
            walls += [[[x0, y], [x0, y2]], [[x0, y2], [x0 + w, y2]], [[x0 + w, y2], [x0 + w, y]]]
    return np.asarray(walls, float)


def test_seen_by_by_hand():
    """A wall at x = 5 (y from -3 to 3) seen from the origin heading +x: points in front of it
    and on it are seen; behind it, behind the sensor, and at bearings with no return are not."""
    from jaxslam.place.windowed import seen_by

    pts, m = _cast(np.array([[[5.0, -3.0], [5.0, 3.0]]]), np.zeros(3))
    probe = np.array([[3.0, 0.0], [5.1, 1.0], [7.0, 0.0], [-2.0, 0.0], [2.0, 6.0], [4.0, -2.0]])
    seen = np.asarray(seen_by(jnp.asarray(probe), jnp.asarray(pts), jnp.asarray(m)))
    assert seen.tolist() == [True, True, False, False, False, True]


def test_visible_fitness_and_slide_of_a_reverse_pass():
    """A query passing the other way (heading -x at x = 6.5) against the submap of an old pass
    heading +x (scans at x = 4..8): over all points neither side explains the other, over what
    the other side could see both do (``visible_fitness``); the match is right, and it does not
    slide. The same query 1 m along a bare corridor fits as well slid (``slide`` near 1)."""
    from jaxslam.place.verify import VerifyConfig, _registered
    from jaxslam.place.windowed import match_pairs
    from jaxslam.registration.correlative import CorrelativeConfig, CorrelativeParams

    def scans(walls, poses):
        out = [_cast(walls, p, beams=361) for p in poses]
        return np.stack([p for p, _ in out]), np.stack([m for _, m in out])

    old = np.stack([np.arange(4.0, 9.0), np.zeros(5), np.zeros(5)], -1)
    query = np.array([6.5, 0.1, np.pi - 0.05])
    poses = np.concatenate([old, [query]])
    cfg = LoopConfig(
        matcher=CorrelativeConfig(grid_size=256, linear_window=0.3,
                                  angular_window=np.radians(4.0), angular_step=np.radians(1.0),
                                  coarse_factor=3, top_k=4, refine_iterations=10),  # fmt: skip
        submap_half=2, batch=1, inlier_distance=0.1,
    )  # fmt: skip
    params = CorrelativeParams.default(jnp.float32)._replace(
        sigma=jnp.float32(0.05), gain=jnp.float32(3.0)
    )  # the verification's field (jaxslam.place.verify.VerifyConfig)
    truth = np.array([0.5, 0.1, np.pi - 0.05])  # the query in the frame of scan 2 (x = 6)
    prior = (truth + [0.15, -0.1, np.radians(2.0)])[None]
    feat_pts, feat_mask = scans(_corridor(True), poses)
    plain = match_pairs([(5, 2)], poses, feat_pts, feat_mask, params, cfg, priors=prior)
    vis = match_pairs([(5, 2)], poses, feat_pts, feat_mask, params,
                      replace(cfg, visible_fitness=True), priors=prior)  # fmt: skip
    # near the truth, not slid along the corridor (the field of bare returns is bumpy along the
    # walls seen at grazing angles, see jaxslam.place.verify._densify: the best score here lies
    # 6 cm and 3 degrees off the truth, measured on a grid of poses)
    np.testing.assert_allclose(vis.relative[0, :2], truth[:2], atol=0.1)
    assert abs(np.angle(np.exp(1j * (vis.relative[0, 2] - truth[2])))) < np.radians(4.0)
    # over all points the right match fails the verification's fitness test, over what each
    # side could see it passes (measured: 0.15 and 0.67)
    assert min(plain.fitness[0], plain.fitness_back[0]) < 0.3 and plain.overlap[0] == 1.0
    assert min(vis.fitness[0], vis.fitness_back[0]) > 0.6 and vis.overlap[0] < 0.8
    assert vis.slide[0] < 0.8
    # a bare corridor: the query fits as well 0.5 or 1 m along it
    pts, mask = scans(_corridor(False), poses + [20.0, 0.0, 0.0])
    bare = match_pairs([(5, 2)], poses + [20.0, 0.0, 0.0], pts, mask, params,
                       replace(cfg, visible_fitness=True), priors=prior)  # fmt: skip
    assert bare.slide[0] > 0.95
    # ... along the corridor's axis: world x, in the frame of the query (heading ~pi) ~0 mod pi
    assert abs(np.sin(bare.slide_axis[0])) < np.sin(np.radians(12.0))
    # the verification's test 2 with its defaults: the reverse pass is a loop, the bare
    # corridor's match is not (its refinement also slid it 1.5 m along the axis)
    vcfg = VerifyConfig()
    assert vcfg.max_slide < bare.slide[0] and vis.slide[0] < vcfg.max_slide
    assert _registered(vis, vcfg)[0] and not _registered(bare, vcfg)[0]
    # the SLAM loop stage (match_candidates, windows on the estimates): with the slide test the
    # bare corridor's match is refused on its slide alone, the featured one is kept; without it
    # both pass (the score bound is off here)
    from jaxslam.place.windowed import match_candidates

    slam = replace(cfg, visible_fitness=True, min_score=0.0, max_slide=0.9)
    bare_poses = poses + [20.0, 0.0, 0.0]
    kept = match_candidates([(5, 2)], poses, feat_pts, feat_mask, params, slam)
    refused = match_candidates([(5, 2)], bare_poses, pts, mask, params, slam)
    assert len(kept[0]) == 1 and kept[1] == 1 and refused == ([], 1)
    no_test = replace(slam, max_slide=float("inf"))
    assert len(match_candidates([(5, 2)], bare_poses, pts, mask, params, no_test)[0]) == 1
    np.testing.assert_allclose(kept[0][0][2][:2], truth[:2], atol=0.1)
    # without the fitness (what match_candidates asks for) the match itself is the same
    lean = match_pairs([(5, 2)], poses, feat_pts, feat_mask, params, slam, priors=prior,
                       fitness=False)  # fmt: skip
    full = match_pairs([(5, 2)], poses, feat_pts, feat_mask, params, slam, priors=prior)
    for name in ("relative", "score", "slide", "slide_axis"):
        np.testing.assert_array_equal(getattr(lean, name), getattr(full, name))
    assert np.isnan(lean.fitness).all() and np.isfinite(full.fitness).all()
