"""How well a built map agrees with the world it was built in (simulated worlds, host side).

:func:`map_iou` = :func:`occupied_iou` of the map's occupied cells resampled onto the world's grid
(:func:`map_on_world_grid`) against the world cells the sensor saw from the true poses
(:func:`seen_world_cells`): a wall the robot never saw is not held against the map.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.ndimage import binary_dilation

from jaxslam.io.mapserver import OCCUPIED, OccupancyMap
from jaxslam.sim.laser import grid_world, raycast

__all__ = ["seen_world_cells", "map_on_world_grid", "occupied_iou", "map_iou"]


def seen_world_cells(world, poses, beams: int = 360, max_range: float = 12.0, min_hits: int = 3):
    """World cells the sensor saw: occupied cells where at least ``min_hits`` noise-free beams
    (``beams`` per pose, line of sight, within ``max_range``) from the true ``poses`` first hit a
    wall. The test passes the true poses of the keyframe scans (the scans the map integrates) and
    ``min_hits=3``: the map calls a cell occupied above log-odds 0.4, which takes three net hits
    (3 x logit(0.55) = 0.60; two give 0.40). Returns an (H, W) bool mask on the world's grid."""
    w = grid_world(world)
    b = jnp.asarray(np.arange(beams) * (2 * np.pi / beams), jnp.float32)
    ranges = np.asarray(
        jax.vmap(lambda p: raycast(w, p, b))(jnp.asarray(poses, jnp.float32)), np.float64
    )
    a = poses[:, 2:3] + np.asarray(b, np.float64)[None]
    ok = np.isfinite(ranges) & (ranges <= max_range)
    # a hair past the hit point, so that it lands inside the occupied cell it stopped at
    r = ranges + 0.25 * world.resolution
    x = poses[:, :1] + r * np.cos(a)
    y = poses[:, 1:2] + r * np.sin(a)
    res, (ox, oy, _) = world.resolution, world.origin
    ix = np.floor((x[ok] - ox) / res).astype(int)
    iy = np.floor((y[ok] - oy) / res).astype(int)
    H, W = world.data.shape
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    hits = np.zeros((H, W), np.int64)
    np.add.at(hits, (iy[inside], ix[inside]), 1)
    return (hits >= min_hits) & (np.asarray(world.data) == OCCUPIED)


def map_on_world_grid(m, world):
    """The map's occupied cells resampled onto the world's grid (cell centre -> world cell), and
    the count of occupied map cells off the world image (errors)."""
    H, W = world.data.shape
    iy, ix = np.nonzero(np.asarray(m.data) == OCCUPIED)
    cx = m.origin[0] + (ix + 0.5) * m.resolution
    cy = m.origin[1] + (iy + 0.5) * m.resolution
    jx = np.floor((cx - world.origin[0]) / world.resolution).astype(int)
    jy = np.floor((cy - world.origin[1]) / world.resolution).astype(int)
    inside = (jx >= 0) & (jx < W) & (jy >= 0) & (jy < H)
    out = np.zeros((H, W), bool)
    out[jy[inside], jx[inside]] = True
    return out, int((~inside).sum())


def occupied_iou(map_occ: np.ndarray, world_seen: np.ndarray, outside: int = 0) -> float:
    """Intersection over union of occupied cells with one cell of tolerance.

    With ``D`` = dilation by one cell (3x3, diagonals included): the intersection is the seen
    world cells that have an occupied map cell within one cell, ``|W & D(M)|``; the union is the
    seen world cells plus the map cells that no seen world cell explains, ``|W| + |M - D(W)|``
    (plus ``outside``, occupied map cells off the world image). A perfect map scores 1, a map one
    cell off scores 1, missing walls lower it through the intersection, spurious walls through the
    union.
    """
    k = np.ones((3, 3), bool)
    inter = (world_seen & binary_dilation(map_occ, k)).sum()
    union = world_seen.sum() + (map_occ & ~binary_dilation(world_seen, k)).sum() + outside
    return float(inter / union) if union else 0.0


def map_iou(m: OccupancyMap, world: OccupancyMap, poses, **seen) -> float:
    """IoU of ``m``'s occupied cells (in the world's frame) against the world cells seen from the
    true ``poses`` ((K, 3), the poses of the scans the map integrates); ``seen`` goes to
    :func:`seen_world_cells`."""
    occ, outside = map_on_world_grid(m, world)
    return occupied_iou(
        occ, seen_world_cells(world, np.asarray(poses, np.float64), **seen), outside
    )
