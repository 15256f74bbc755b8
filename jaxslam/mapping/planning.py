"""Path planning on occupancy grids: inflation, A*/Dijkstra (host) and a jittable wavefront (JAX).

The graph is the 8-connected grid of traversable cells: a move to one of the 4 side neighbours
costs ``resolution`` metres, a move to one of the 4 corner neighbours ``diagonal * resolution``
(``diagonal = sqrt(2)`` by default, the Euclidean step). A move needs both of its cells traversable;
a corner move between two blocked side cells is allowed (plain 8-connectivity, as pyastar2d and
``scipy.sparse.csgraph`` on the same adjacency).

Traversable cells are the free cells (and the unknown ones with ``allow_unknown=True``) farther than
the robot radius from every occupied cell centre, the distance taken by the exact Euclidean distance
transform (``scipy.ndimage.distance_transform_edt``). Unknown cells are blocked but not inflated (as
ROS costmaps do by default).

Cells are ``(row, col)`` with row 0 at the smallest y, the layout of
:class:`jaxslam.io.mapserver.OccupancyMap`; the centre of cell ``(r, c)`` is
``origin + ((c + 0.5) * resolution, (r + 0.5) * resolution)`` in the map frame (metres).

The wavefront computes one distance field per goal by min-plus relaxation in ``lax.while_loop``:
each iteration sweeps the rows downwards and upwards and the columns rightwards and leftwards (a
``lax.scan`` over lines, each line relaxed from the one before it by its straight and two corner
moves: Gauss-Seidel in the sweep direction, the fast-sweeping order), until a whole iteration
changes nothing (checked after each pair of sweeps: a row pass and a column pass in a row that
change nothing end it). A sweep settles every path whose moves all advance in its direction, so the
iterations needed grow with the turns of the shortest paths, not with their number of cells (a few
iterations on an office map, where a Jacobi wavefront needs one per cell of the longest path). The
fixed point satisfies every edge's triangle inequality, so it is the exact shortest-path distance,
equal to Dijkstra's up to rounding.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError, ConvergenceError, PlanningError

__all__ = [
    "PlanningGrid",
    "PathResult",
    "WavefrontConfig",
    "DistanceField",
    "planning_grid",
    "world_to_cell",
    "cell_to_world",
    "astar",
    "dijkstra",
    "shortest_path",
    "distance_field",
    "distance_fields",
    "descend",
    "plan_many",
    "line_of_sight",
    "shortcut",
    "RoutePlan",
    "plan_route",
]

SQRT2 = math.sqrt(2.0)


@dataclass(frozen=True)
class PlanningGrid:
    """A grid ready for planning (host NumPy arrays).

    Attributes:
        traversable: (H, W) bool, cells a path may use.
        occupied: (H, W) bool, occupied cells of the map.
        unknown: (H, W) bool, unknown cells of the map.
        inflated: (H, W) bool, cells within ``radius`` of an occupied cell (occupied ones included).
        resolution: metres per cell.
        origin: ``(x, y)`` of the lower-left corner of cell (0, 0), metres, map frame.
        radius: the inflation radius used, metres.
        allow_unknown: whether unknown cells are traversable.
    """

    traversable: np.ndarray
    occupied: np.ndarray
    unknown: np.ndarray
    inflated: np.ndarray
    resolution: float
    origin: tuple[float, float]
    radius: float
    allow_unknown: bool

    @property
    def shape(self) -> tuple[int, int]:
        return self.traversable.shape


class PathResult(NamedTuple):
    """One planned path.

    Attributes:
        cells: (N, 2) int ``(row, col)`` from start to goal.
        points: (N, 2) cell centres ``(x, y)`` in metres, map frame.
        length_m: path length in metres (sum of the step costs).
        cells_expanded: cells popped from the heap and expanded (A*/Dijkstra), or the cells with a
            finite distance (wavefront).
    """

    cells: np.ndarray
    points: np.ndarray
    length_m: float
    cells_expanded: int


def planning_grid(
    grid,
    radius: float = 0.0,
    *,
    resolution: float | None = None,
    origin: tuple[float, ...] | None = None,
    allow_unknown: bool = False,
) -> PlanningGrid:
    """Inflate an occupancy map by the robot radius.

    Args:
        grid: a :class:`jaxslam.io.mapserver.OccupancyMap`, or an (H, W) array with the
            ``nav_msgs/OccupancyGrid`` values (100 occupied, 0 free, -1 unknown; any other value
            > 0 counts as occupied, < 0 as unknown) with ``resolution`` and ``origin`` given.
        radius: robot radius, metres; cells whose centre is within it of an occupied cell centre
            are blocked (0: only the occupied cells).
        resolution: metres per cell (arrays only; taken from the map otherwise).
        origin: ``(x, y)`` or ``(x, y, yaw)`` of the lower-left corner (yaw must be 0).
        allow_unknown: let paths cross unknown cells.

    Raises:
        ConfigError: a negative radius, a missing or non-positive resolution, a rotated origin,
            or an array that is not 2-D.
    """
    from scipy.ndimage import distance_transform_edt

    if hasattr(grid, "data") and hasattr(grid, "resolution"):
        data = np.asarray(grid.data)
        resolution = float(grid.resolution) if resolution is None else resolution
        origin = tuple(grid.origin) if origin is None else origin
    else:
        data = np.asarray(grid)
    if data.ndim != 2 or data.size == 0:
        raise ConfigError(
            f"occupancy grid must be a non-empty (H, W) array, got shape {data.shape}"
        )
    if resolution is None or not float(resolution) > 0:
        raise ConfigError(f"resolution must be > 0 metres, got {resolution}")
    origin = (0.0, 0.0) if origin is None else tuple(float(v) for v in origin)
    if len(origin) not in (2, 3) or (len(origin) == 3 and abs(origin[2]) > 1e-9):
        raise ConfigError(
            f"origin must be (x, y) or (x, y, 0) (rotated maps unsupported), got {origin}"
        )
    if not radius >= 0:
        raise ConfigError(f"radius must be >= 0 metres, got {radius}")
    resolution = float(resolution)
    occupied = data > 0
    unknown = data < 0
    if occupied.any():
        clearance = distance_transform_edt(~occupied) * resolution
        inflated = clearance <= radius
    else:
        inflated = np.zeros(data.shape, bool)
    blocked = inflated | (unknown & (not allow_unknown))
    return PlanningGrid(
        traversable=~blocked,
        occupied=occupied,
        unknown=unknown,
        inflated=inflated,
        resolution=resolution,
        origin=(origin[0], origin[1]),
        radius=float(radius),
        allow_unknown=bool(allow_unknown),
    )


def world_to_cell(grid: PlanningGrid, xy) -> np.ndarray:
    """``(x, y)`` metres (or an (N, 2) array) -> ``(row, col)`` int cells (may lie outside)."""
    xy = np.asarray(xy, np.float64)
    col = np.floor((xy[..., 0] - grid.origin[0]) / grid.resolution).astype(np.int64)
    row = np.floor((xy[..., 1] - grid.origin[1]) / grid.resolution).astype(np.int64)
    return np.stack([row, col], axis=-1)


def cell_to_world(grid: PlanningGrid, cells) -> np.ndarray:
    """``(row, col)`` cells (or (N, 2)) -> cell centres ``(x, y)`` in metres."""
    cells = np.asarray(cells, np.float64)
    x = grid.origin[0] + (cells[..., 1] + 0.5) * grid.resolution
    y = grid.origin[1] + (cells[..., 0] + 0.5) * grid.resolution
    return np.stack([x, y], axis=-1)


def _check_cell(grid: PlanningGrid, cell, which: str) -> tuple[int, int]:
    r, c = (int(v) for v in cell)
    h, w = grid.shape
    if not (0 <= r < h and 0 <= c < w):
        raise PlanningError(
            f"{which}_outside", f"{which} cell (row {r}, col {c}) is outside the {h}x{w} map"
        )
    if not grid.traversable[r, c]:
        why = (
            "occupied"
            if grid.occupied[r, c]
            else f"within the {grid.radius:g} m inflation of an obstacle"
            if grid.inflated[r, c]
            else "unknown (allow_unknown=False)"
        )
        x, y = cell_to_world(grid, (r, c))
        raise PlanningError(
            f"{which}_blocked", f"{which} ({x:.3f}, {y:.3f}) m, cell ({r}, {c}), is {why}"
        )
    return r, c


def _endpoint(grid: PlanningGrid, point, which: str, in_cells: bool) -> tuple[int, int]:
    point = np.asarray(point)
    if point.shape != (2,) or not np.all(np.isfinite(point)):
        raise PlanningError(
            f"{which}_outside", f"{which} must be two finite numbers, got {point!r}"
        )
    cell = point if in_cells else world_to_cell(grid, point)
    return _check_cell(grid, cell, which)


def _moves(diagonal: float):
    """(d_row, d_col, cost in cells) of the 8 moves."""
    return [
        (dr, dc, diagonal if dr and dc else 1.0)
        for dr in (-1, 0, 1)
        for dc in (-1, 0, 1)
        if dr or dc
    ]


def _search(grid: PlanningGrid, start, goal, heuristic: bool, diagonal: float) -> PathResult:
    """A* (``heuristic``) or Dijkstra with a binary heap over the padded, flattened grid."""
    h, w = grid.shape
    wp = w + 2
    free = np.zeros((h + 2, wp), bool)
    free[1:-1, 1:-1] = grid.traversable
    free = free.ravel().tolist()
    res = grid.resolution
    moves = [(dr * wp + dc, cost * res) for dr, dc, cost in _moves(diagonal)]
    s = (start[0] + 1) * wp + start[1] + 1
    g = (goal[0] + 1) * wp + goal[1] + 1
    gr, gc = divmod(g, wp)
    d_side, d_corner = res, (diagonal - 1.0) * res  # octile: admissible for 1 <= diagonal <= 2

    def hfun(v):
        if not heuristic:
            return 0.0
        r, c = divmod(v, wp)
        a, b = abs(r - gr), abs(c - gc)
        return d_side * max(a, b) + d_corner * min(a, b)

    dist = {s: 0.0}
    parent = {s: -1}
    closed = set()
    heap = [(hfun(s), 0.0, s)]
    expanded = 0
    while heap:
        _, du, u = heapq.heappop(heap)
        if u in closed:
            continue
        closed.add(u)
        expanded += 1
        if u == g:
            break
        for off, cost in moves:
            v = u + off
            if not free[v] or v in closed:
                continue
            nd = du + cost
            if nd < dist.get(v, math.inf):
                dist[v] = nd
                parent[v] = u
                heapq.heappush(heap, (nd + hfun(v), nd, v))
    if g not in closed:
        raise PlanningError(
            "unreachable",
            f"goal cell {tuple(goal)} cannot be reached from start cell {tuple(start)} "
            f"({expanded} cells expanded)",
        )
    path = [g]
    while parent[path[-1]] >= 0:
        path.append(parent[path[-1]])
    flat = np.asarray(path[::-1])
    cells = np.stack([flat // wp - 1, flat % wp - 1], axis=1)
    return PathResult(cells, cell_to_world(grid, cells), float(dist[g]), expanded)


def shortest_path(
    grid: PlanningGrid,
    start,
    goal,
    *,
    method: str = "astar",
    in_cells: bool = False,
    diagonal: float = SQRT2,
) -> PathResult:
    """Shortest 8-connected path from ``start`` to ``goal`` (host side).

    Args:
        grid: from :func:`planning_grid`.
        start, goal: ``(x, y)`` metres in the map frame, or ``(row, col)`` with ``in_cells=True``.
        method: ``"astar"`` (octile heuristic, admissible: same length as Dijkstra) or
            ``"dijkstra"``.
        diagonal: cost of a corner move in cells (sqrt(2): Euclidean; 1: every move costs one cell,
            the cost model of pyastar2d with unit weights).

    Raises:
        PlanningError: start/goal outside the map or blocked, or no path.
        ConfigError: an unknown method or a diagonal outside [1, 2].
    """
    if method not in ("astar", "dijkstra"):
        raise ConfigError(f"method must be 'astar' or 'dijkstra', got {method!r}")
    if not 1.0 <= diagonal <= 2.0:
        raise ConfigError(f"diagonal must be in [1, 2] cells, got {diagonal}")
    s = _endpoint(grid, start, "start", in_cells)
    g = _endpoint(grid, goal, "goal", in_cells)
    return _search(grid, s, g, method == "astar", diagonal)


def astar(grid: PlanningGrid, start, goal, **kw) -> PathResult:
    """:func:`shortest_path` with ``method="astar"``."""
    return shortest_path(grid, start, goal, method="astar", **kw)


def dijkstra(grid: PlanningGrid, start, goal, **kw) -> PathResult:
    """:func:`shortest_path` with ``method="dijkstra"``."""
    return shortest_path(grid, start, goal, method="dijkstra", **kw)


# --------------------------------------------------------------------------- routes
def line_of_sight(grid: PlanningGrid, a, b) -> bool:
    """Whether the straight segment ``a -> b`` (metres) crosses traversable cells only (sampled
    every quarter cell, both ends included)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    n = int(np.ceil(np.linalg.norm(b - a) / (0.25 * grid.resolution))) + 1
    cells = world_to_cell(grid, a + np.linspace(0.0, 1.0, n)[:, None] * (b - a))
    h, w = grid.shape
    inside = (cells[:, 0] >= 0) & (cells[:, 0] < h) & (cells[:, 1] >= 0) & (cells[:, 1] < w)
    if not inside.all():
        return False
    return bool(grid.traversable[cells[:, 0], cells[:, 1]].all())


def shortcut(grid: PlanningGrid, points: np.ndarray) -> np.ndarray:
    """The corners of a cell path: from each kept point, jump to the farthest later point still in
    :func:`line_of_sight` (greedy string pulling). Keeps the first and last points; every kept
    segment is traversable, and by the triangle inequality the result is never longer than the
    polyline of ``points``."""
    pts = np.asarray(points, np.float64)
    if pts.shape[0] <= 2:
        return pts
    keep, i = [0], 0
    last = pts.shape[0] - 1
    while i < last:
        j = last
        while j > i + 1 and not line_of_sight(grid, pts[i], pts[j]):
            j -= 1
        keep.append(j)
        i = j
    return pts[keep]


class RoutePlan(NamedTuple):
    """A route through waypoints, planned leg by leg.

    Attributes:
        points: (M, 2) the corners to drive in straight lines, metres, start excluded; every given
            waypoint is one of them (exactly), in order.
        waypoint_index: (K,) index in ``points`` of each given waypoint.
        length_m: length of the polyline start -> points.
        planned_legs: legs whose straight segment was blocked (planned with A*).
    """

    points: np.ndarray
    waypoint_index: np.ndarray
    length_m: float
    planned_legs: int


def plan_route(grid: PlanningGrid, start, waypoints) -> RoutePlan:
    """Plan ``start -> waypoints[0] -> ... -> waypoints[-1]`` on ``grid``: a leg whose straight
    segment is traversable (:func:`line_of_sight`) is kept as it is; any other leg is the A* path
    between its ends, reduced to its corners by :func:`shortcut` (with the exact ends, not their
    cell centres).

    Raises:
        PlanningError: the start or a waypoint outside the map or blocked, or a waypoint
            unreachable from the one before (the message names the waypoint).
    """
    start = np.asarray(start, np.float64).reshape(-1)[:2]
    wps = np.asarray(waypoints, np.float64).reshape(-1, 2)
    _endpoint(grid, start, "start", False)
    legs, index, planned, count = [], [], 0, 0
    prev = start
    for k, wp in enumerate(wps):
        try:
            _endpoint(grid, wp, "goal", False)
            if line_of_sight(grid, prev, wp):
                leg = wp[None]
            else:
                pts = astar(grid, prev, wp).points.copy()
                pts[0], pts[-1] = prev, wp
                leg = shortcut(grid, pts)[1:]
                planned += 1
        except PlanningError as e:
            raise PlanningError(
                e.reason, f"route waypoint {k} ({wp[0]:.3f}, {wp[1]:.3f}) m: {e.detail}"
            ) from None
        legs.append(leg)
        count += leg.shape[0]
        index.append(count - 1)
        prev = wp
    pts = np.concatenate(legs, 0) if legs else np.zeros((0, 2))
    poly = np.concatenate([start[None], pts], 0)
    length = float(np.sum(np.linalg.norm(np.diff(poly, axis=0), axis=1)))
    return RoutePlan(pts, np.asarray(index, np.int64), length, planned)


# ---------------------------------------------------------------- wavefront (jittable)


@dataclass(frozen=True)
class WavefrontConfig:
    """Static configuration of the wavefront.

    Attributes:
        max_iterations: cap on the sweep iterations (each: 4 sweeps); ``converged`` says if hit.
    """

    max_iterations: int = 1024

    def __post_init__(self):
        if self.max_iterations < 1:
            raise ConfigError("max_iterations must be >= 1")


class DistanceField(NamedTuple):
    """Shortest-path distance of every cell to the goal.

    Attributes:
        distance: (..., H, W) metres, ``inf`` where unreachable or blocked.
        sweeps: (...,) directional sweeps run (the last 4 changed nothing when converged).
        converged: (...,) whether the last iteration changed nothing.
    """

    distance: Float[Array, "*batch h w"]
    sweeps: Int[Array, "*batch"]
    converged: Bool[Array, "*batch"]


def _shift(x, k: int, axis: int, fill):
    """``y[i] = x[i - k]`` along ``axis`` (k may be negative), ``fill`` where out of range."""
    n = x.shape[axis]
    if abs(k) >= n:
        return jnp.full_like(x, fill)
    pad = [(0, 0)] * x.ndim
    pad[axis] = (k, 0) if k > 0 else (0, -k)
    sl = [slice(None)] * x.ndim
    sl[axis] = slice(0, n) if k > 0 else slice(-k, n - k)
    return jnp.pad(x, pad, constant_values=fill)[tuple(sl)]


def _sweep(d, free, side, corner, inf, reverse: bool):
    """One pass over the rows of ``d`` (downwards, or upwards with ``reverse``): each row takes the
    moves from the row before it (an all-inf row before the first): straight and both corners."""

    def step(prev, row):
        d_r, free_r = row
        from_prev = jnp.minimum(
            prev + side,
            jnp.minimum(_shift(prev, 1, 0, inf), _shift(prev, -1, 0, inf)) + corner,
        )
        v = jnp.where(free_r, jnp.minimum(d_r, from_prev), inf)
        return v, v

    prev = jnp.full(d.shape[1:], inf)
    _, out = lax.scan(step, prev, (d, free), reverse=reverse)
    return out


def distance_field(
    traversable: Bool[Array, "h w"],
    goal: Int[Array, "2"],
    resolution: Float[Array, ""],
    diagonal: Float[Array, ""] = SQRT2,
    config: WavefrontConfig = WavefrontConfig(),
) -> DistanceField:
    """Distance (metres) from every cell to ``goal`` over the 8-connected traversable cells.

    Args:
        traversable: (H, W) bool (``PlanningGrid.traversable``).
        goal: ``(row, col)``; a blocked goal gives an all-``inf`` field (the host checks first).
        resolution: metres per cell; its dtype is the field's (float32 or float64).
        diagonal: cost of a corner move in cells, in [1, 2] (a traced value: no recompilation).
        config: static iteration cap.

    Returns:
        :class:`DistanceField`. ``vmap`` over ``goal`` for many goals (:func:`distance_fields`).
        Jitted; the arguments are normalised here so that every way of calling it shares one
        compilation per shape and dtype.
    """
    return _distance_field_jit(traversable, goal, resolution, diagonal, config)


def _distance_field(
    traversable: Bool[Array, "h w"],
    goal: Int[Array, "2"],
    resolution: Float[Array, ""],
    diagonal: Float[Array, ""] = SQRT2,
    config: WavefrontConfig = WavefrontConfig(),
) -> DistanceField:
    """The body of :func:`distance_field` (traced once per shape and dtype)."""
    res = jnp.asarray(resolution)
    dtype = res.dtype if jnp.issubdtype(res.dtype, jnp.floating) else jnp.result_type(float)
    res = res.astype(dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    side, corner = res, res * jnp.asarray(diagonal).astype(dtype)
    h, w = traversable.shape
    n = max(h, w)  # square (blocked padding), so that one loop body sweeps all four directions
    free = jnp.zeros((n, n), bool).at[:h, :w].set(jnp.asarray(traversable, bool))
    d0 = jnp.full((n, n), inf).at[goal[0], goal[1]].set(0.0)
    d0 = jnp.where(free, d0, inf)
    frees = jnp.stack([free, free.T])

    def cond(c):
        _, _, sweeps, quiet = c
        return (quiet < 2) & (sweeps < 4 * config.max_iterations)

    def body(c):  # down and up the rows, then transpose: the next pass does the columns
        d, j, sweeps, quiet = c
        new = _sweep(d, frees[j], side, corner, inf, False)
        new = _sweep(new, frees[j], side, corner, inf, True)
        quiet = jnp.where(jnp.any(new < d), 0, quiet + 1)
        return new.T, 1 - j, sweeps + 2, quiet

    # converged once a row pass and a column pass in a row change nothing (all 4 directions)
    d, j, sweeps, quiet = lax.while_loop(
        cond, body, (d0, jnp.asarray(0), jnp.asarray(0), jnp.asarray(0))
    )
    d = jnp.where(j == 1, d.T, d)  # an odd number of passes leaves the field transposed
    return DistanceField(d[:h, :w], sweeps, quiet >= 2)


_distance_field_jit = jax.jit(_distance_field, static_argnums=4)


@partial(jax.jit, static_argnums=4)
def _distance_fields_jit(traversable, goals, resolution, diagonal, config):
    return jax.vmap(_distance_field, in_axes=(None, 0, None, None, None))(
        traversable, goals, resolution, diagonal, config
    )


def distance_fields(
    traversable: Bool[Array, "h w"],
    goals: Int[Array, "g 2"],
    resolution: Float[Array, ""],
    diagonal: Float[Array, ""] = SQRT2,
    config: WavefrontConfig = WavefrontConfig(),
) -> DistanceField:
    """:func:`distance_field` vmapped over ``goals`` (G, 2): one (H, W) field per goal (jitted)."""
    return _distance_fields_jit(traversable, goals, resolution, diagonal, config)


def descend(grid: PlanningGrid, distance, start, *, diagonal: float = SQRT2) -> PathResult:
    """Path from ``start`` (``(row, col)``) down a distance field to its goal (host side).

    Each step moves to the neighbour that minimises step cost + its distance (equal to the current
    distance on a converged field, up to rounding), until distance 0.

    Raises:
        PlanningError: the start is outside, blocked or unreachable in this field.
    """
    d = np.asarray(distance, np.float64)
    s = _check_cell(grid, start, "start")
    if not np.isfinite(d[s]):
        raise PlanningError("unreachable", f"no path from start cell {s} to the field's goal")
    h, w = d.shape
    moves = _moves(diagonal)
    cells = [s]
    r, c = s
    for _ in range(h * w):
        if d[r, c] == 0.0:
            break
        best, arg = math.inf, None
        for dr, dc, cost in moves:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w:
                val = d[rr, cc] + cost * grid.resolution
                if val < best:
                    best, arg = val, (rr, cc)
        r, c = arg
        cells.append(arg)
    cells = np.asarray(cells)
    return PathResult(cells, cell_to_world(grid, cells), float(d[s]), int(np.isfinite(d).sum()))


def plan_many(
    grid: PlanningGrid,
    starts,
    goals,
    *,
    in_cells: bool = False,
    diagonal: float = SQRT2,
    config: WavefrontConfig = WavefrontConfig(),
    dtype=np.float64,
) -> np.ndarray:
    """Path lengths (metres) of many start-goal queries, one wavefront per distinct goal.

    The queries are grouped by goal: the distinct goals are vmapped in one call and each query
    reads its start's distance in its goal's field.

    Args:
        grid: from :func:`planning_grid`.
        starts, goals: (N, 2) points in metres (or cells with ``in_cells=True``).
        diagonal: cost of a corner move in cells.
        config: wavefront configuration.
        dtype: float dtype of the fields (float64 needs ``jax_enable_x64``).

    Raises:
        PlanningError: the first query whose start or goal is outside/blocked, or that is
            unreachable (``detail`` names the query index).
    """
    starts, goals = np.asarray(starts), np.asarray(goals)
    if starts.ndim != 2 or starts.shape[1] != 2 or goals.shape != starts.shape:
        raise ConfigError(
            f"starts and goals must both be (N, 2), got {starts.shape} and {goals.shape}"
        )
    s_cells = np.asarray([_endpoint(grid, p, "start", in_cells) for p in starts]).reshape(-1, 2)
    g_cells = np.asarray([_endpoint(grid, p, "goal", in_cells) for p in goals]).reshape(-1, 2)
    unique, which = np.unique(g_cells, axis=0, return_inverse=True)
    which = which.reshape(-1)
    # pad the goal batch to a power of two (repeating a goal) so few batch sizes get compiled
    batch = 1 << max(0, int(len(unique) - 1).bit_length())
    padded = np.concatenate([unique, np.repeat(unique[:1], batch - len(unique), axis=0)])
    fields = distance_fields(
        jnp.asarray(grid.traversable),
        jnp.asarray(padded),
        jnp.asarray(grid.resolution, dtype),
        diagonal,
        config,
    )
    if not bool(np.all(fields.converged)):
        raise ConvergenceError(f"wavefront did not converge in {config.max_iterations} iterations")
    lengths = np.asarray(fields.distance)[which, s_cells[:, 0], s_cells[:, 1]]
    bad = np.flatnonzero(~np.isfinite(lengths))
    if bad.size:
        i = int(bad[0])
        raise PlanningError(
            "unreachable",
            f"query {i}: goal cell {tuple(g_cells[i])} cannot be reached "
            f"from start cell {tuple(s_cells[i])}",
        )
    return lengths
