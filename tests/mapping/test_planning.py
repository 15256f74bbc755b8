"""Path planning: A*, Dijkstra and the wavefront against scipy.sparse.csgraph on the same graph."""

from __future__ import annotations

import csv
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import dijkstra as scipy_dijkstra

from jaxslam.errors import DataNotFoundError, PlanningError
from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, write_map
from jaxslam.mapping import (
    astar,
    descend,
    dijkstra,
    distance_field,
    distance_fields,
    plan_many,
    planning_grid,
)

H, W = 24, 32  # one shape for every wavefront call: the compiled kernels are shared
RES = 0.1


def _random_map(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    data = np.where(rng.random((H, W)) < 0.18, OCCUPIED, FREE).astype(np.int8)
    for _ in range(4):  # a few walls, so that paths turn and back up
        r, c = rng.integers(2, H - 2), rng.integers(2, W - 2)
        if rng.random() < 0.5:
            data[r, max(0, c - 10) : c + 10] = OCCUPIED
        else:
            data[max(0, r - 8) : r + 8, c] = OCCUPIED
    return data


def _scipy_graph(traversable: np.ndarray, res: float, diagonal: float = math.sqrt(2)):
    """8-connected graph of the traversable cells, built independently of the planner."""
    h, w = traversable.shape
    index = -np.ones((h, w), np.int64)
    index[traversable] = np.arange(traversable.sum())
    rows, cols, weights = [], [], []
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if not (dr or dc):
                continue
            a = traversable[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
            b = traversable[
                max(0, dr) : h - max(0, -dr) or None, max(0, dc) : w - max(0, -dc) or None
            ]
            ia = index[max(0, -dr) : h - max(0, dr), max(0, -dc) : w - max(0, dc)]
            ib = index[max(0, dr) : h - max(0, -dr) or None, max(0, dc) : w - max(0, -dc) or None]
            both = a & b
            rows.append(ia[both])
            cols.append(ib[both])
            weights.append(np.full(both.sum(), res * (diagonal if dr and dc else 1.0)))
    n = int(traversable.sum())
    graph = coo_matrix(
        (np.concatenate(weights), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)
    ).tocsr()
    return graph, index


def _goals(traversable, k, seed):
    cells = np.argwhere(traversable)
    return cells[np.random.default_rng(seed).choice(len(cells), k, replace=False)]


@pytest.fixture(scope="module")
def maps():
    out = []
    for seed in range(3):
        grid = planning_grid(_random_map(seed), 0.12, resolution=RES, origin=(-1.0, 2.0, 0.0))
        graph, index = _scipy_graph(grid.traversable, RES)
        goals = _goals(grid.traversable, 4, seed)
        ref = scipy_dijkstra(graph, indices=index[goals[:, 0], goals[:, 1]])
        out.append((grid, index, goals, ref))
    return out


def test_wavefront_equals_scipy_dijkstra_float64(maps):
    for grid, _index, goals, ref in maps:
        f = distance_fields(grid.traversable, goals, jnp.float64(RES))
        assert f.distance.dtype == jnp.float64
        assert bool(np.all(f.converged))
        d = np.asarray(f.distance)
        for k in range(len(goals)):
            field = np.full(grid.shape, np.inf)
            field[grid.traversable] = ref[k]
            assert np.array_equal(np.isfinite(d[k]), np.isfinite(field))
            fin = np.isfinite(field)
            np.testing.assert_allclose(d[k][fin], field[fin], rtol=0, atol=1e-9)
        # the walls make some fields need several sweep iterations: a broken sweep stops early
        assert int(np.max(f.sweeps)) >= 8


def test_wavefront_on_a_serpentine_needs_many_iterations_and_stays_exact():
    data = np.full((H, W), FREE, np.int8)
    for i, c in enumerate(range(3, W - 2, 4)):  # walls open alternately at the bottom and the top
        if i % 2:
            data[2:, c] = OCCUPIED
        else:
            data[:-2, c] = OCCUPIED
    grid = planning_grid(data, 0.0, resolution=RES, origin=(0.0, 0.0))
    graph, index = _scipy_graph(grid.traversable, RES)
    goals = np.asarray([[0, 0], [H - 1, W - 1], [H // 2, 1], [0, W - 1]])
    ref = scipy_dijkstra(graph, indices=index[goals[:, 0], goals[:, 1]])
    f = distance_fields(grid.traversable, goals, jnp.float64(RES))
    assert bool(np.all(f.converged)) and int(np.min(f.sweeps)) >= 16
    for k in range(len(goals)):
        np.testing.assert_allclose(
            np.asarray(f.distance[k])[grid.traversable], ref[k], rtol=0, atol=1e-9
        )


def test_astar_and_dijkstra_equal_scipy(maps):
    for grid, index, goals, ref in maps:
        starts = _goals(grid.traversable, 3, 100)
        for k, g in enumerate(goals):
            for s in starts:
                want = ref[k][index[s[0], s[1]]]
                if not np.isfinite(want):
                    with pytest.raises(PlanningError) as e:
                        astar(grid, s, g, in_cells=True)
                    assert e.value.reason == "unreachable"
                    continue
                a = astar(grid, s, g, in_cells=True)
                b = dijkstra(grid, s, g, in_cells=True)
                assert abs(a.length_m - want) < 1e-9 and abs(b.length_m - want) < 1e-9
                assert a.cells_expanded <= b.cells_expanded  # the heuristic prunes
                for p in (a, b):
                    assert tuple(p.cells[0]) == tuple(s) and tuple(p.cells[-1]) == tuple(g)
                    steps = np.diff(p.cells, axis=0)
                    assert np.all(np.abs(steps).max(axis=1) == 1)  # 8-adjacent, no repeats
                    assert np.all(grid.traversable[p.cells[:, 0], p.cells[:, 1]])
                    assert not np.any(grid.inflated[p.cells[:, 0], p.cells[:, 1]])
                    seg = np.linalg.norm(np.diff(p.points, axis=0), axis=1).sum()
                    assert abs(seg - p.length_m) < 1e-9


def test_inflation_matches_brute_force_distance():
    data = _random_map(7)
    data[3:6, 3:6] = UNKNOWN
    radius = 0.25
    grid = planning_grid(data, radius, resolution=RES, origin=(0.0, 0.0))
    occ = np.argwhere(data == OCCUPIED)
    cells = np.argwhere(np.ones(data.shape, bool))
    dmin = np.min(np.linalg.norm(cells[:, None, :] - occ[None, :, :], axis=2), axis=1) * RES
    inflated = (dmin <= radius).reshape(data.shape)
    assert np.array_equal(grid.inflated, inflated)
    assert inflated.sum() > 2 * (data == OCCUPIED).sum()  # the radius really grows the obstacles
    assert np.array_equal(grid.traversable, ~inflated & (data != UNKNOWN))
    open_grid = planning_grid(data, radius, resolution=RES, origin=(0.0, 0.0), allow_unknown=True)
    assert np.array_equal(open_grid.traversable, ~inflated)


def test_path_stays_out_of_the_inflated_obstacle():
    data = np.full((H, W), FREE, np.int8)
    data[4:20, 15:17] = OCCUPIED  # a wall between start and goal
    grid = planning_grid(data, 0.35, resolution=RES, origin=(0.0, 0.0))
    start, goal = (1.05, 1.25), (2.85, 1.25)
    p = astar(grid, start, goal)
    assert not np.any(grid.inflated[p.cells[:, 0], p.cells[:, 1]])
    clearance = np.min(
        np.linalg.norm(
            p.points[:, None] - (np.argwhere(data == OCCUPIED)[None, :, ::-1] + 0.5) * RES, axis=2
        )
    )
    assert clearance > 0.35
    straight = np.hypot(goal[0] - start[0], goal[1] - start[1])
    assert p.length_m > straight + 0.5  # it had to go round the wall


def test_planning_errors_name_the_failure():
    data = np.full((H, W), FREE, np.int8)
    data[10, 10] = OCCUPIED
    data[:, 20] = OCCUPIED  # cuts the map in two
    data[2, 2] = UNKNOWN
    grid = planning_grid(data, 0.1, resolution=RES, origin=(0.0, 0.0))
    free_xy = (0.55, 0.55)

    def reason(start, goal, **kw):
        with pytest.raises(PlanningError) as e:
            astar(grid, start, goal, **kw)
        return e.value.reason, str(e.value)

    assert reason((-0.5, 0.5), free_xy)[0] == "start_outside"
    assert reason(free_xy, (0.5, 99.0))[0] == "goal_outside"
    assert reason((1.05, 1.05), free_xy) == ("start_blocked", reason((1.05, 1.05), free_xy)[1])
    assert "occupied" in reason((1.05, 1.05), free_xy)[1]
    r, msg = reason(free_xy, (1.15, 1.05))  # next to the obstacle: inside its inflation
    assert r == "goal_blocked" and "inflation" in msg
    r, msg = reason(free_xy, (0.25, 0.25))
    assert r == "goal_blocked" and "unknown" in msg
    assert reason(free_xy, (2.5, 0.5))[0] == "unreachable"
    assert reason(free_xy, (float("nan"), 0.5))[0] == "goal_outside"
    with pytest.raises(PlanningError) as e:
        dijkstra(grid, free_xy, (2.5, 0.5))
    assert e.value.reason == "unreachable"
    open_grid = planning_grid(data, 0.0, resolution=RES, origin=(0.0, 0.0), allow_unknown=True)
    assert astar(open_grid, free_xy, (0.25, 0.25)).length_m > 0
    with pytest.raises(PlanningError) as e:  # the batched planner fails the same way
        plan_many(grid, [free_xy] * 3, [(0.35, 0.55), (2.5, 0.5), (0.75, 0.95)])
    assert e.value.reason == "unreachable" and "query 1" in str(e.value)
    with pytest.raises(PlanningError) as e:
        plan_many(grid, [free_xy], [(1.05, 1.05)])
    assert e.value.reason == "goal_blocked"


def test_float32_field_and_vmap_equals_per_goal(maps):
    grid, index, goals, ref = maps[0]
    f32 = distance_fields(grid.traversable, goals, jnp.float32(RES))
    assert f32.distance.dtype == jnp.float32
    f64 = distance_fields(grid.traversable, goals, jnp.float64(RES))
    for k, g in enumerate(goals):
        field = np.full(grid.shape, np.inf)
        field[grid.traversable] = ref[k]
        fin = np.isfinite(field)
        assert np.array_equal(np.isfinite(np.asarray(f32.distance[k])), fin)
        np.testing.assert_allclose(np.asarray(f32.distance[k])[fin], field[fin], rtol=1e-5)
        one = distance_field(grid.traversable, g, jnp.float64(RES))
        np.testing.assert_array_equal(np.asarray(one.distance), np.asarray(f64.distance[k]))
        assert int(one.sweeps) == int(f64.sweeps[k])


def test_descent_and_plan_many_give_dijkstra_lengths(maps):
    grid, index, goals, ref = maps[1]
    f = distance_fields(grid.traversable, goals, jnp.float64(RES))
    starts = _goals(grid.traversable, 6, 5)
    queries_s, queries_g, want = [], [], []
    for k, g in enumerate(goals[:3]):
        for s in starts:
            length = ref[k][index[s[0], s[1]]]
            if not np.isfinite(length):
                continue
            p = descend(grid, f.distance[k], s)
            assert tuple(p.cells[-1]) == tuple(g)
            assert np.all(np.abs(np.diff(p.cells, axis=0)).max(axis=1) == 1)
            assert np.all(grid.traversable[p.cells[:, 0], p.cells[:, 1]])
            steps = np.linalg.norm(np.diff(p.points, axis=0), axis=1).sum()
            assert abs(steps - length) < 1e-9
            queries_s.append(s)
            queries_g.append(g)
            want.append(length)
    assert len(want) >= 4
    got = plan_many(grid, np.asarray(queries_s), np.asarray(queries_g), in_cells=True)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def test_unit_diagonal_cost_equals_scipy_and_pyastar2d(maps):
    grid, _, goals, _ = maps[2]
    graph, index = _scipy_graph(grid.traversable, RES, diagonal=1.0)
    ref = scipy_dijkstra(graph, indices=index[goals[:, 0], goals[:, 1]])
    f = distance_fields(grid.traversable, goals, jnp.float64(RES), 1.0)
    field = np.full(grid.shape, np.inf)
    field[grid.traversable] = ref[0]
    fin = np.isfinite(field)
    np.testing.assert_allclose(np.asarray(f.distance[0])[fin], field[fin], rtol=0, atol=1e-9)
    pyastar2d = pytest.importorskip("pyastar2d")
    weights = np.where(grid.traversable, 1.0, np.inf).astype(np.float32)
    for s in _goals(grid.traversable, 4, 9):
        want = ref[0][index[s[0], s[1]]]
        path = pyastar2d.astar_path(weights, tuple(s), tuple(goals[0]), allow_diagonal=True)
        if not np.isfinite(want):
            assert path is None
            continue
        ours = astar(grid, s, goals[0], in_cells=True, diagonal=1.0)
        assert abs(ours.length_m - want) < 1e-9
        assert abs((len(path) - 1) * RES - want) < 1e-9


def test_cli_plan_writes_path_plot_and_summary(tmp_path):
    from jaxslam.cli.main import main

    data = np.full((H, W), FREE, np.int8)
    data[4:20, 15:17] = OCCUPIED
    data[0, :] = UNKNOWN
    write_map(tmp_path / "map", data, RES, (1.0, -2.0, 0.0))
    out = tmp_path / "out"
    rc = main(
        [
            "plan",
            str(tmp_path / "map.yaml"),
            "--start",
            "2.05",
            "-0.75",
            "--goal",
            "3.85",
            "-0.75",
            "--radius",
            "0.3",
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    for key in ("command", "version", "inputs", "outputs", "time_s", "length_m", "cells_expanded"):
        assert key in summary
    with open(out / "path.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["x", "y"]
    pts = np.asarray(rows[1:], float)
    assert np.allclose(pts[0], (2.05, -0.75), atol=RES) and np.allclose(
        pts[-1], (3.85, -0.75), atol=RES
    )
    assert abs(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum() - summary["length_m"]) < 1e-4
    assert summary["length_m"] > 1.8 + 0.5  # round the wall
    assert (out / "plan.png").stat().st_size > 10_000
    # a missing map fails with the project's named error, before any planning
    import argparse

    from jaxslam.cli import plan as cli_plan

    args = argparse.Namespace(
        map=str(tmp_path / "nope.yaml"),
        start=[0, 0],
        goal=[1, 1],
        radius=0.2,
        allow_unknown=False,
        method="astar",
        out=str(tmp_path / "o2"),
    )
    with pytest.raises(DataNotFoundError):
        cli_plan.run(args)
    rc = main(
        [
            "plan",
            str(tmp_path / "map.yaml"),
            "--start",
            "0",
            "0",
            "--goal",
            "3.85",
            "-0.75",
            "--out",
            str(tmp_path / "o3"),
        ]
    )
    assert rc == 2  # start outside the map: a PlanningError reported as an error line


def test_route_keeps_straight_legs_and_plans_around_walls():
    from scipy.ndimage import distance_transform_edt

    from jaxslam.mapping import plan_route

    data = np.full((H, W), FREE, np.int8)
    data[[0, -1], :] = OCCUPIED
    data[:, [0, -1]] = OCCUPIED
    data[: H - 6, 16] = OCCUPIED  # a wall from the bottom, a 5-cell gap at the top
    data[16:20, 24:28] = OCCUPIED  # a pillar in the right room
    grid = planning_grid(data, 0.15, resolution=RES)
    start, wps = np.array([0.5, 0.5]), np.array([[1.2, 0.6], [2.6, 0.5], [2.95, 2.05]])
    plan = plan_route(grid, start, wps)
    np.testing.assert_array_equal(plan.points[0], wps[0])  # the open leg is kept as it is
    np.testing.assert_array_equal(plan.points[plan.waypoint_index], wps)
    assert plan.planned_legs == 2 and plan.points.shape[0] > 3
    # every driven segment keeps the radius from every occupied cell centre (own check: a dense
    # sampling against scipy's distance transform, not the planner's line_of_sight)
    clear = distance_transform_edt(data != OCCUPIED) * RES
    corners = np.concatenate([start[None], plan.points])
    for a, b in zip(corners[:-1], corners[1:], strict=True):
        t = np.linspace(0.0, 1.0, 200)[:, None]
        p = a + t * (b - a)
        cell = np.floor(p / RES).astype(int)
        assert (clear[cell[:, 1], cell[:, 0]] > 0.15 - 1e-9).all()
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    assert plan.length_m == pytest.approx(seg.sum())
    # never longer than A*'s cell paths over the same legs, never shorter than the straight lines
    legs = np.concatenate([start[None], wps])
    a_len = sum(astar(grid, a, b).length_m for a, b in zip(legs[:-1], legs[1:], strict=True))
    assert np.linalg.norm(np.diff(legs, axis=0), axis=1).sum() < plan.length_m <= a_len + 2 * RES
    # the second leg has to pass the gap at the top of the wall
    assert corners[:, 1].max() > (H - 6) * RES
    with pytest.raises(PlanningError, match="route waypoint 1") as e:
        plan_route(grid, start, [[1.2, 0.6], [1.65, 0.6]])  # on the wall
    assert e.value.reason == "goal_blocked"
    closed = data.copy()
    closed[H - 6 :, 16] = OCCUPIED
    with pytest.raises(PlanningError, match="route waypoint 0") as e:
        plan_route(planning_grid(closed, 0.15, resolution=RES), start, [[2.6, 0.5]])
    assert e.value.reason == "unreachable"
