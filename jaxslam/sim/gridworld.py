"""Occupancy-image worlds for the 2D LiDAR simulator (host side, NumPy + SciPy only).

A world is a ROS ``map_server`` occupancy map (:class:`~jaxslam.io.mapserver.OccupancyMap`, the
format the SLAM writes) plus optional walking people (:class:`People`). :func:`generate_world`
builds rooms-and-corridors worlds by binary space partition: every split is a wall with a door,
some splits are corridors (two walls with doors), a few pillars stand in the rooms; the free space
is 4-connected (checked, and doors are opened until it is) inside a closed outer wall. Everything
random comes from ``numpy.random.default_rng(seed)``: the same seed gives the same world.

This module imports no JAX, so ``jaxslam sim world`` validates and writes without compiling.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from jaxslam.errors import ConfigError, DataFileNotFoundError, DataFormatError
from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, OccupancyMap

__all__ = [
    "People",
    "generate_world",
    "generate_people",
    "free_components",
    "clearance_map",
    "world_to_cell",
    "choose_free_pose",
    "segment_is_free",
    "write_people",
    "read_people",
    "read_route",
    "no_people",
]


class People(NamedTuple):
    """Walking people: discs in the world frame (metres, m/s).

    A walker with ``n_waypoints == 0`` walks at constant velocity and turns (reflects the blocked
    velocity component) where its disc would touch an occupied cell; one with waypoints walks to
    them in order at ``speed`` and starts again from the first.

    Attributes:
        position: (P, 2) disc centres.
        velocity: (P, 2) current velocity.
        radius: (P,) disc radii (~0.25 m).
        speed: (P,) walking speed of waypoint walkers.
        waypoints: (P, K, 2) waypoints (padding beyond ``n_waypoints`` is ignored).
        n_waypoints: (P,) number of waypoints, 0 = constant-velocity walker.
        target: (P,) index of the waypoint walked to.
    """

    position: np.ndarray
    velocity: np.ndarray
    radius: np.ndarray
    speed: np.ndarray
    waypoints: np.ndarray
    n_waypoints: np.ndarray
    target: np.ndarray


def no_people(k: int = 1) -> People:
    """An empty crowd (P = 0), with waypoint capacity ``k``."""
    return People(
        np.zeros((0, 2)),
        np.zeros((0, 2)),
        np.zeros(0),
        np.zeros(0),
        np.zeros((0, k, 2)),
        np.zeros(0, np.int32),
        np.zeros(0, np.int32),
    )


# --------------------------------------------------------------------------- geometry helpers
def world_to_cell(m: OccupancyMap, xy: np.ndarray) -> np.ndarray:
    """Integer cell ``(col, row)`` of world points ``(..., 2)`` (row 0 = smallest y)."""
    ox, oy, yaw = m.origin
    d = np.asarray(xy, np.float64) - np.array([ox, oy])
    c, s = np.cos(yaw), np.sin(yaw)
    lx, ly = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
    return np.floor(np.stack([lx, ly], -1) / m.resolution).astype(np.int64)


def _cell_centre(m: OccupancyMap, col, row) -> np.ndarray:
    ox, oy, yaw = m.origin
    lx, ly = (np.asarray(col) + 0.5) * m.resolution, (np.asarray(row) + 0.5) * m.resolution
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([ox + c * lx - s * ly, oy + s * lx + c * ly], -1)


def blocked_cells(m: OccupancyMap, unknown_occupied: bool = True) -> np.ndarray:
    """(H, W) cells that stop a beam or a robot: occupied (and unknown unless told otherwise)."""
    d = np.asarray(m.data)
    return (d == OCCUPIED) | ((d == UNKNOWN) if unknown_occupied else False)


def clearance_map(m: OccupancyMap, unknown_occupied: bool = True) -> np.ndarray:
    """(H, W) distance in metres from each cell centre to the nearest blocked cell (0 on them)."""
    return ndimage.distance_transform_edt(~blocked_cells(m, unknown_occupied)) * m.resolution


def free_components(m: OccupancyMap) -> tuple[np.ndarray, int]:
    """4-connected labels of the free cells (``scipy.ndimage.label``) and their count."""
    return ndimage.label(np.asarray(m.data) == FREE)


def _inside(m: OccupancyMap, cell: np.ndarray) -> np.ndarray:
    h, w = m.data.shape
    return (cell[..., 0] >= 0) & (cell[..., 0] < w) & (cell[..., 1] >= 0) & (cell[..., 1] < h)


def segment_is_free(
    m: OccupancyMap, a, b, clearance: float = 0.0, clearance_grid: np.ndarray | None = None
) -> tuple[bool, np.ndarray]:
    """Whether the straight segment ``a -> b`` (metres) stays on free cells with at least
    ``clearance`` metres to the nearest blocked cell; also the first bad point (or ``[nan, nan]``).
    ``clearance_grid``: :func:`clearance_map` of ``m`` when already computed.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = int(np.ceil(np.linalg.norm(b - a) / (0.25 * m.resolution))) + 1
    pts = a + np.linspace(0.0, 1.0, n)[:, None] * (b - a)
    cell = world_to_cell(m, pts)
    ok = _inside(m, cell)
    cl = clearance_map(m) if clearance_grid is None else clearance_grid
    cc = np.clip(cell, 0, [m.data.shape[1] - 1, m.data.shape[0] - 1])
    ok &= (np.asarray(m.data)[cc[:, 1], cc[:, 0]] == FREE) & (cl[cc[:, 1], cc[:, 0]] >= clearance)
    if ok.all():
        return True, np.array([np.nan, np.nan])
    return False, pts[int(np.argmin(ok))]


def choose_free_pose(
    m: OccupancyMap, seed: int, clearance: float = 0.5, avoid=None, avoid_radius: float = 1.0
) -> np.ndarray:
    """A pose ``[x, y, theta]`` on a free cell at least ``clearance`` m from walls (and
    ``avoid_radius`` from the points ``avoid``), chosen by ``seed``.

    Raises:
        ConfigError: no cell of the map satisfies that.
    """
    rng = np.random.default_rng([int(seed), 17])
    cl = clearance_map(m)
    ok = (np.asarray(m.data) == FREE) & (cl >= clearance)
    rows, cols = np.nonzero(ok)
    xy = _cell_centre(m, cols, rows)
    if avoid is not None and len(avoid):
        far = np.linalg.norm(xy[:, None] - np.asarray(avoid)[None], axis=-1).min(1) >= avoid_radius
        xy = xy[far]
    if xy.shape[0] == 0:
        raise ConfigError(f"no free cell with {clearance} m clearance in the map")
    p = xy[rng.integers(xy.shape[0])]
    return np.array([p[0], p[1], rng.uniform(-np.pi, np.pi)])


# --------------------------------------------------------------------------- world generation
def generate_world(
    seed: int,
    *,
    width: float = 16.0,
    height: float = 12.0,
    resolution: float = 0.05,
    min_room: float = 2.6,
    wall: float = 0.1,
    door: float = 0.9,
    corridor: float = 1.4,
    corridor_prob: float = 0.35,
    pillars: int = 4,
) -> OccupancyMap:
    """A rooms-and-corridors world, deterministic per ``seed``.

    Args:
        seed: seed of every random choice.
        width, height: outer size in metres (the outer wall is inside it).
        resolution: metres per cell.
        min_room: smallest room side in metres (a region is split while both halves keep it).
        wall, door, corridor: wall thickness, door width and corridor width (metres).
        corridor_prob: probability that a split is a corridor rather than a single wall.
        pillars: square pillars (0.2-0.4 m) placed in rooms where they keep the space connected.

    Returns:
        An :class:`OccupancyMap` (0 free, 100 occupied; no unknown cells) with origin ``(0, 0, 0)``.

    Raises:
        ConfigError: sizes that leave no room (non-positive, or smaller than one room).
    """
    if resolution <= 0 or wall <= 0 or door <= 0 or corridor <= 0 or min_room <= 0:
        raise ConfigError("resolution, wall, door, corridor and min_room must be > 0")
    if min(width, height) < min_room + 2 * wall:
        raise ConfigError(
            f"world {width} x {height} m is smaller than one room ({min_room} m plus walls)"
        )
    if door >= min_room or pillars < 0 or not 0.0 <= corridor_prob <= 1.0:
        raise ConfigError("need door < min_room, pillars >= 0 and corridor_prob in [0, 1]")
    rng = np.random.default_rng(int(seed))
    W, H = int(round(width / resolution)), int(round(height / resolution))
    t = max(1, int(round(wall / resolution)))
    dw = max(2, int(round(door / resolution)))
    cw = max(2, int(round(corridor / resolution)))
    mr = max(dw + 2, int(round(min_room / resolution)))
    occ = np.zeros((H, W), bool)  # row 0 = smallest y
    occ[:t], occ[-t:], occ[:, :t], occ[:, -t:] = True, True, True, True
    doors: list[tuple[int, int, int, int]] = []  # (r0, r1, c0, c1) carved at the end

    def near_door(axis: int, lo: int, hi: int) -> bool:
        # a wall at [lo, hi) along `axis` (0: a column range, 1: a row range) must not end in a
        # door of a perpendicular wall, or the door would be half blocked
        for r0, r1, c0, c1 in doors:
            a, b = (c0, c1) if axis == 0 else (r0, r1)
            if lo - 2 < b and a < hi + 2:
                return True
        return False

    def split(x0: int, x1: int, y0: int, y1: int) -> None:
        w, h = x1 - x0, y1 - y0
        can_x, can_y = w >= 2 * mr + t, h >= 2 * mr + t
        if not (can_x or can_y):
            return
        vertical = can_x if not (can_x and can_y) else (w > h if w != h else rng.random() < 0.5)
        span = w if vertical else h
        lo0 = x0 if vertical else y0
        is_corr = rng.random() < corridor_prob and span >= 2 * mr + 2 * t + cw
        thick = 2 * t + cw if is_corr else t
        for _ in range(24):
            s = int(rng.integers(lo0 + mr, lo0 + span - mr - thick + 1))
            if not near_door(0 if vertical else 1, s, s + thick):
                break
        else:
            return  # every position would block a door: leave this region one room
        walls = [s, s + t + cw] if is_corr else [s]
        for ws in walls:
            if vertical:
                occ[y0:y1, ws : ws + t] = True
                d0 = int(rng.integers(y0 + 1, y1 - dw))
                doors.append((d0, d0 + dw, ws, ws + t))
            else:
                occ[ws : ws + t, x0:x1] = True
                d0 = int(rng.integers(x0 + 1, x1 - dw))
                doors.append((ws, ws + t, d0, d0 + dw))
        end = s + thick
        if vertical:
            split(x0, s, y0, y1)
            split(end, x1, y0, y1)
        else:
            split(x0, x1, y0, s)
            split(x0, x1, end, y1)

    split(t, W - t, t, H - t)
    for r0, r1, c0, c1 in doors:
        occ[r0:r1, c0:c1] = False
    occ[:t], occ[-t:], occ[:, :t], occ[:, -t:] = True, True, True, True
    _connect(occ, rng, t, dw)
    _add_pillars(occ, rng, pillars, resolution)
    data = np.where(occ, OCCUPIED, FREE).astype(np.int8)
    return OccupancyMap(data, float(resolution), (0.0, 0.0, 0.0))


def _connect(occ: np.ndarray, rng, t: int, dw: int) -> None:
    """Open doors through single walls until the free space is one 4-connected component."""
    H, W = occ.shape
    for _ in range(64):
        lab, n = ndimage.label(~occ)
        if n <= 1:
            return
        cands = []
        for vertical in (True, False):
            L = lab if vertical else lab.T
            occ_v = occ if vertical else occ.T
            h, w = L.shape
            # a wall of thickness t between columns c-1 and c+t, for dw consecutive rows
            for c in range(t + 1, w - 2 * t - 1):
                a, b = L[:, c - 1], L[:, c + t]
                wall_ok = occ_v[:, c : c + t].all(1)
                ok = (a > 0) & (b > 0) & (a != b) & wall_ok
                run = np.convolve(ok.astype(int), np.ones(dw, int), "valid") == dw
                same = np.array(
                    [
                        (a[r : r + dw] == a[r]).all() and (b[r : r + dw] == b[r]).all()
                        for r in np.flatnonzero(run)
                    ],
                    bool,
                )
                for r in np.flatnonzero(run)[same] if run.any() else []:
                    cands.append((vertical, int(r), c))
        if not cands:
            raise ConfigError("generate_world: could not connect the free space")
        vertical, r, c = cands[int(rng.integers(len(cands)))]
        if vertical:
            occ[r : r + dw, c : c + t] = False
        else:
            occ[c : c + t, r : r + dw] = False
    raise ConfigError("generate_world: could not connect the free space")


def _add_pillars(occ: np.ndarray, rng, n: int, res: float) -> None:
    placed, tries = 0, 0
    while placed < n and tries < 40 * max(n, 1):
        tries += 1
        cl = ndimage.distance_transform_edt(~occ) * res
        side = int(round(rng.uniform(0.2, 0.4) / res))
        rows, cols = np.nonzero(cl >= 1.0 + side * res)
        if rows.size == 0:
            return
        k = int(rng.integers(rows.size))
        r0, c0 = rows[k] - side // 2, cols[k] - side // 2
        trial = occ.copy()
        trial[r0 : r0 + side, c0 : c0 + side] = True
        if ndimage.label(~trial)[1] == 1:
            occ[:] = trial
            placed += 1


# --------------------------------------------------------------------------- people
def generate_people(
    m: OccupancyMap,
    n: int,
    seed: int,
    *,
    radius: float = 0.25,
    speed: tuple[float, float] = (0.4, 1.2),
    waypoint_walkers: int = 0,
    n_waypoints: int = 4,
    avoid=None,
) -> People:
    """``n`` walkers on free cells of ``m`` (at least ``radius + 0.2`` m from walls and 1 m from
    ``avoid`` points), deterministic per ``seed``. The first ``waypoint_walkers`` walk between
    ``n_waypoints`` random free points (in a loop of straight legs that keep the disc off the
    walls), the others at constant velocity.

    Raises:
        ConfigError: bad counts or radius, or not enough free space.
    """
    if n < 0 or radius <= 0 or not 0 <= waypoint_walkers <= n or n_waypoints < 1:
        raise ConfigError("need n >= 0, radius > 0, 0 <= waypoint_walkers <= n, n_waypoints >= 1")
    if n == 0:
        return no_people(n_waypoints)
    rng = np.random.default_rng([int(seed), 29])
    cl = clearance_map(m)
    rows, cols = np.nonzero((np.asarray(m.data) == FREE) & (cl >= radius + 0.2))
    xy = _cell_centre(m, cols, rows)
    if avoid is not None and len(avoid):
        xy = xy[np.linalg.norm(xy[:, None] - np.asarray(avoid)[None], axis=-1).min(1) >= 1.0]
    if xy.shape[0] < n * (1 + n_waypoints):
        raise ConfigError(f"not enough free space for {n} people of radius {radius} m")
    pos = xy[rng.choice(xy.shape[0], n, replace=False)]
    spd = rng.uniform(speed[0], speed[1], n)
    head = rng.uniform(-np.pi, np.pi, n)
    vel = spd[:, None] * np.stack([np.cos(head), np.sin(head)], -1)
    wps = np.zeros((n, n_waypoints, 2))
    nw = np.zeros(n, np.int32)
    for i in range(waypoint_walkers):
        # the walker walks straight between waypoints: each leg (and the one back to the first)
        # must keep the disc off the walls
        pts = [pos[i]]
        for _ in range(200 * n_waypoints):
            if len(pts) == n_waypoints + 1:
                break
            q = xy[rng.integers(xy.shape[0])]
            last = len(pts) == n_waypoints
            if segment_is_free(m, pts[-1], q, radius, cl)[0] and (
                not last or segment_is_free(m, q, pts[1], radius, cl)[0]
            ):
                pts.append(q)
        if len(pts) < n_waypoints + 1:
            raise ConfigError(
                f"walker {i}: found no free straight legs for {n_waypoints} waypoints"
            )
        wps[i] = np.asarray(pts[1:])
        nw[i] = n_waypoints
    return People(pos, vel, np.full(n, float(radius)), spd, wps, nw, np.zeros(n, np.int32))


def write_people(path: str | Path, people: People) -> Path:
    """``people.json``: one object per walker (position, velocity, radius, speed, waypoints)."""
    path = Path(path)
    rows = []
    for i in range(people.position.shape[0]):
        k = int(people.n_waypoints[i])
        rows.append(
            {
                "position": [float(v) for v in people.position[i]],
                "velocity": [float(v) for v in people.velocity[i]],
                "radius": float(people.radius[i]),
                "speed": float(people.speed[i]),
                "waypoints": [[float(a), float(b)] for a, b in people.waypoints[i, :k]],
            }
        )
    path.write_text(json.dumps({"people": rows}, indent=2) + "\n")
    return path


def read_people(path: str | Path) -> People:
    """Read :func:`write_people`'s file.

    Raises:
        DataFormatError: missing file, not JSON, or a walker without a 2-vector position.
    """
    path = Path(path)
    if not path.is_file():
        raise DataFileNotFoundError(path)
    try:
        rows = json.loads(path.read_text())["people"]
    except (ValueError, KeyError, TypeError) as e:
        raise DataFormatError(path, None, f"not a people file ({e})") from None
    n = len(rows)
    k = max([1] + [len(r.get("waypoints", [])) for r in rows])
    out = no_people(k)._asdict()
    out = {f: np.zeros((n,) + v.shape[1:], v.dtype) for f, v in out.items()}
    for i, r in enumerate(rows):
        try:
            out["position"][i] = np.asarray(r["position"], float).reshape(2)
            out["velocity"][i] = np.asarray(r.get("velocity", [0.0, 0.0]), float).reshape(2)
            out["radius"][i] = float(r.get("radius", 0.25))
            out["speed"][i] = float(r.get("speed", np.linalg.norm(out["velocity"][i])))
            w = np.asarray(r.get("waypoints", []), float).reshape(-1, 2)
        except (KeyError, ValueError, TypeError) as e:
            raise DataFormatError(path, None, f"walker {i}: {e}") from None
        if out["radius"][i] <= 0:
            raise DataFormatError(path, None, f"walker {i}: radius must be > 0")
        out["waypoints"][i, : w.shape[0]] = w
        out["n_waypoints"][i] = w.shape[0]
    return People(**out)


def read_route(path: str | Path) -> np.ndarray:
    """Waypoints ``(K, 2)`` from a CSV with a header naming columns ``x`` and ``y`` (metres).

    Raises:
        DataFormatError: missing file, no ``x``/``y`` columns, a bad number, or no rows.
    """
    import csv

    path = Path(path)
    if not path.is_file():
        raise DataFileNotFoundError(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        names = [h.strip() for h in (reader.fieldnames or [])]
        if "x" not in names or "y" not in names:
            raise DataFormatError(path, 1, f"header must name columns x and y, got {names}")
        reader.fieldnames = names
        pts = []
        for i, row in enumerate(reader, start=2):
            try:
                pts.append((float(row["x"]), float(row["y"])))
            except (TypeError, ValueError):
                raise DataFormatError(path, i, f"x, y must be numbers, got {row}") from None
    if not pts:
        raise DataFormatError(path, None, "no waypoints")
    out = np.asarray(pts, np.float64)
    if not np.isfinite(out).all():
        raise DataFormatError(path, None, "waypoints must be finite")
    return out
