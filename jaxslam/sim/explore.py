"""Frontier exploration for the simulated robot (host side; what ``lidar emulate --explore`` drives).

The robot knows what its sensor has seen: every observed revolution casts ``beams`` noise-free
rays from the true pose through the world (:func:`jaxslam.sim.laser.raycast`) and marks the cells
along them seen (free, or occupied at the hit). The known map is the world's value on seen cells
and unknown elsewhere; a frontier is a traversable known cell (robot radius ``clearance``, unknown
blocked) with an unknown 8-neighbour, and frontier cells are grouped into 8-connected clusters
(clusters under ``min_frontier_cells`` are ignored). The next goal is the nearest frontier cell by
path length (one wavefront distance field from the robot, :func:`jaxslam.mapping.distance_field`)
at least ``min_goal_distance`` away; the robot drives the A* path to it but stops ``stand_off``
metres (of path) short of it, since a frontier borders cells not yet seen, walls included, and the
360-degree sensor sees past it from there; the route is that path's corners
(:func:`jaxslam.mapping.planning.shortcut`). Unknown cells are blocked but not inflated, so a leg may
pass close to cells not yet seen; the leg is checked against the known map as it grows
(:meth:`Explorer.leg_is_clear`) and planned again when a wall seen later blocks it. Exploration
ends when no frontier is reachable (Yamauchi's nearest-frontier strategy, 1997).

This explorer plans on perfect knowledge of what was seen (its own poses are true): it stands for
a robot whose SLAM is right, so that the emulator can serve an exploring robot to a client.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, OccupancyMap

__all__ = ["Explorer"]


class Explorer:
    """What the robot has seen and where to go next.

    Args:
        world_map: the true world.
        clearance: robot radius for planning (m).
        beams: rays per observation; max_range: metres.
        min_frontier_cells: smallest frontier cluster that counts.
        min_goal_distance: a goal nearer than this (path metres) is skipped.
        stand_off: path metres short of the frontier where the leg ends.

    Raises:
        ConfigError: non-positive sizes.
    """

    def __init__(self, world_map: OccupancyMap, *, clearance: float = 0.2, beams: int = 180,
                 max_range: float = 12.0, min_frontier_cells: int = 5,
                 min_goal_distance: float = 1.0, stand_off: float = 0.5) -> None:  # fmt: skip
        if clearance <= 0 or beams < 8 or max_range <= 0 or min_frontier_cells < 1:
            raise ConfigError(
                "Explorer: need clearance > 0, beams >= 8, max_range > 0, min_frontier_cells >= 1"
            )
        if abs(world_map.origin[2]) > 1e-9:
            raise ConfigError("Explorer: rotated maps are not supported")
        from jaxslam.sim.laser import grid_world, raycast

        self.map = world_map
        self.clearance, self.max_range = float(clearance), float(max_range)
        self.min_frontier_cells, self.min_goal_distance = (
            int(min_frontier_cells),
            float(min_goal_distance),
        )
        if not 0 <= stand_off < self.min_goal_distance:
            raise ConfigError("Explorer: need 0 <= stand_off < min_goal_distance")
        self.stand_off = float(stand_off)
        self.seen = np.zeros(world_map.data.shape, bool)
        self.finished = False
        self.goals: list[np.ndarray] = []
        w = grid_world(world_map)
        self._bearings = jnp.asarray(np.arange(beams) * (2 * np.pi / beams), jnp.float32)
        self._cast = jax.jit(lambda p: raycast(w, p, self._bearings))
        res = world_map.resolution
        self._steps = np.arange(0.0, max_range + res, 0.5 * res)

    # ------------------------------------------------------------------ sensing
    def observe(self, pose) -> None:
        """Mark the cells along the rays of one revolution from ``pose`` (x, y, theta) as seen."""
        pose = np.asarray(pose, np.float64)
        r = np.asarray(self._cast(jnp.asarray(pose, jnp.float32)), np.float64)
        r = np.where(np.isfinite(r), np.minimum(r, self.max_range), self.max_range)
        a = pose[2] + np.asarray(self._bearings, np.float64)
        # samples every half cell up to a hair past the hit (so that the hit cell is marked)
        t = self._steps[None, :]
        keep = t <= (r[:, None] + 0.25 * self.map.resolution)
        x = pose[0] + t * np.cos(a)[:, None]
        y = pose[1] + t * np.sin(a)[:, None]
        m = self.map
        ix = np.floor((x[keep] - m.origin[0]) / m.resolution).astype(np.int64)
        iy = np.floor((y[keep] - m.origin[1]) / m.resolution).astype(np.int64)
        h, w = self.seen.shape
        ok = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        self.seen[iy[ok], ix[ok]] = True

    def known_map(self) -> OccupancyMap:
        """The world's cells where seen, unknown elsewhere."""
        d = np.asarray(self.map.data)
        data = np.full(d.shape, UNKNOWN, np.int8)
        data[self.seen & (d == FREE)] = FREE
        data[self.seen & (d != FREE)] = OCCUPIED
        return OccupancyMap(data, self.map.resolution, self.map.origin)

    def coverage(self, reachable_from) -> float:
        """Fraction of the world's free cells connected to ``reachable_from`` (x, y) that are seen."""
        free = np.asarray(self.map.data) == FREE
        lab, _ = ndimage.label(free)
        c = np.floor(
            (np.asarray(reachable_from[:2]) - self.map.origin[:2]) / self.map.resolution
        ).astype(int)
        comp = lab == lab[c[1], c[0]]
        return float((self.seen & comp).sum() / max(comp.sum(), 1))

    # ------------------------------------------------------------------ planning
    def frontiers(self, grid) -> np.ndarray:
        """(H, W) bool: frontier cells in clusters of at least ``min_frontier_cells``."""
        unknown = grid.unknown
        near_unknown = ndimage.binary_dilation(unknown, np.ones((3, 3), bool))
        f = grid.traversable & near_unknown
        lab, n = ndimage.label(f, np.ones((3, 3), bool))
        if n == 0:
            return f
        sizes = ndimage.sum(f, lab, np.arange(1, n + 1))
        big = np.concatenate([[False], sizes >= self.min_frontier_cells])
        return big[lab]

    def leg_is_clear(self, pose, corners) -> bool:
        """Whether ``pose -> corners[0] -> ...`` still keeps the radius on what is now known (a leg
        planned beside unknown cells can run into a wall seen later: then plan again)."""
        from jaxslam.mapping.planning import line_of_sight, planning_grid

        # two cells of slack: the robot drives along the inflation's edge, and a leg is given up
        # for a wall that blocks it, not for a cell it grazes
        slack = max(self.clearance - 2.0 * self.map.resolution, 0.0)
        grid = planning_grid(self.known_map(), slack)
        pts = np.concatenate([np.asarray(pose, np.float64)[None, :2], np.asarray(corners)])
        return all(line_of_sight(grid, a, b) for a, b in zip(pts[:-1], pts[1:], strict=True))

    def next_route(self, pose) -> np.ndarray | None:
        """Corners (M, 2) from ``pose`` to the nearest frontier, or ``None`` (and ``finished``)
        when no frontier is reachable."""
        from jaxslam.mapping.planning import astar, distance_field, planning_grid, shortcut

        grid = planning_grid(self.known_map(), self.clearance)
        front = self.frontiers(grid)
        start = np.asarray(pose[:2], np.float64)
        cell = np.floor((start - np.asarray(grid.origin)) / grid.resolution).astype(int)[::-1]
        if not grid.traversable[cell[0], cell[1]]:
            # the robot stands in the inflation (a wall seen late): start from the nearest
            # traversable cell, which the first leg drives to
            idx = np.argwhere(grid.traversable)
            if idx.shape[0] == 0:
                self.finished = True
                return None
            cell = idx[np.argmin(np.sum((idx - cell) ** 2, axis=1))]
        field = distance_field(jnp.asarray(grid.traversable), jnp.asarray(cell, jnp.int32),
                               jnp.asarray(grid.resolution, jnp.float32))  # fmt: skip
        dist = np.asarray(field.distance, np.float64)
        cand = front & np.isfinite(dist) & (dist >= self.min_goal_distance)
        if not cand.any():
            self.finished = True
            return None
        r, c = np.unravel_index(np.argmin(np.where(cand, dist, np.inf)), dist.shape)
        goal = np.asarray(grid.origin) + (np.array([c, r]) + 0.5) * grid.resolution
        entry = np.asarray(grid.origin) + (cell[::-1] + 0.5) * grid.resolution
        # reachable (the field is finite there): A* gives the same length
        path = astar(grid, entry, goal).points
        run = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        path = path[: int(np.searchsorted(run, run[-1] - self.stand_off, side="right"))]
        path[0] = entry
        self.goals.append(path[-1])
        pts = shortcut(grid, path)[1:] if path.shape[0] > 1 else path
        if np.linalg.norm(entry - start) > 1e-9:
            pts = np.concatenate([entry[None], pts])
        return pts
