"""The robot loop on a simulated world: drive, map, plan, track (what ``jaxslam demo`` runs).

One call, in process (no pty, no thread timing): a generated rooms-and-corridors world with walking
people -> a tour of waypoints planned on the world (:func:`jaxslam.mapping.planning.plan_route`)
-> the robot drives it while the RPLIDAR-A1 model turns (:func:`jaxslam.sim.laser.simulate`) ->
the revolutions, in the driver's convention (clockwise angles, 0 = no return), go through the live
SLAM path (:class:`jaxslam.pipelines.slam_live.LiveSlam`: laser only, the first pose known) -> the
SLAM map and trajectory -> a path planned on the SLAM map (unknown cells blocked) from the last
estimated pose to the goal -> the people tracked by the ET-GM-PHD among the SLAM map's background
with the SLAM poses (:mod:`jaxslam.tracking.people`). Nothing downstream of the simulator sees
the truth.

Scores against the simulator: ``map_iou`` (:func:`jaxslam.pipelines.map_metrics.map_iou`), ATE of
the SLAM trajectory, whether the planned path keeps the robot radius from the true walls, and the
OSPA of the people estimates against the walkers in the sensor's line of sight in the true world
(within range and not behind a wall; a walker hidden by another walker still counts).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import FREE, OccupancyMap

__all__ = ["RobotDemoConfig", "RobotDemoResult", "tour_waypoints", "run_robot_demo"]


@dataclass(frozen=True)
class RobotDemoConfig:
    """The demo's scenario and settings.

    Attributes:
        seed: world, people, tour and noise seed.
        width, height, min_room, pillars: the world (:func:`jaxslam.sim.gridworld.generate_world`).
        people: waypoint walkers (0-8).
        scans: revolutions simulated (static: one compilation per value); the tour is cut to what
            the robot drives in about 85 % of them.
        waypoints: tour waypoints before the cut.
        clearance: robot radius (m) for every plan (the tour and the final path).
        beams: bins per revolution for the SLAM front end.
        goal: ``(x, y)`` of the final plan; ``None``: back to the start.
        max_points: dynamic points per scan for the tracker.
        background_log_odds: SLAM-map cells above this log-odds are the tracker's background
            (:func:`_tracking_background`; 0.1: one net hit, logit(0.55) = 0.2, makes a wall
            cell background; measured mean OSPA on seeds 0 / 1: 0.20 / 0.23 m, with 0.4 (the
            map's own threshold) 0.28 / 0.22, with -0.1 0.42 / 0.25).
        ospa_cutoff, ospa_order: OSPA c (m) and p.
    """

    seed: int = 0
    width: float = 12.0
    height: float = 8.0
    min_room: float = 3.5
    pillars: int = 2
    people: int = 3
    scans: int = 240
    waypoints: int = 5
    clearance: float = 0.25
    beams: int = 360
    goal: tuple[float, float] | None = None
    max_points: int = 64
    background_log_odds: float = 0.1
    ospa_cutoff: float = 1.0
    ospa_order: float = 1.0

    def __post_init__(self):
        if not 0 <= self.people <= 8:
            raise ConfigError(f"people must be 0-8, got {self.people}")
        if self.scans < 20 or self.waypoints < 1 or self.beams < 8 or self.max_points < 8:
            raise ConfigError("need scans >= 20, waypoints >= 1, beams >= 8, max_points >= 8")
        if not (self.clearance > 0 and self.ospa_cutoff > 0 and self.ospa_order >= 1):
            raise ConfigError("need clearance > 0, ospa_cutoff > 0, ospa_order >= 1")
        if self.goal is not None and (len(self.goal) != 2 or not np.all(np.isfinite(self.goal))):
            raise ConfigError(f"goal must be two finite numbers, got {self.goal!r}")


class RobotDemoResult(NamedTuple):
    """Everything the demo produced (host arrays).

    Attributes:
        config: the :class:`RobotDemoConfig`.
        world: the true world; slam_map: the map the SLAM built (world frame).
        start: (3,) true start pose; tour: the planned :class:`~jaxslam.mapping.planning.RoutePlan`;
        waypoints: (K, 2) the tour's waypoints.
        true_poses: (T, 3) the simulator's pose of every revolution; slam: the
            :class:`~jaxslam.pipelines.slam.SlamResult` (``scan_index`` maps its scans to them).
        goal: (2,); path: the :class:`~jaxslam.mapping.planning.PathResult` on the SLAM map from
            the last SLAM pose; path_clearance_m: smallest distance from the path to a true wall.
        people_tracks: (T, P, 2) true walker positions; visible: (T, P) in line of sight.
        estimates: (S, E, 2), estimate_mask: (S, E): the tracker's people at the SLAM scans.
        ospa: (S,) OSPA against the visible walkers.
        metrics: the summary numbers (see :meth:`summary`).
    """

    config: RobotDemoConfig
    world: OccupancyMap
    slam_map: OccupancyMap
    start: np.ndarray
    tour: Any
    waypoints: np.ndarray
    true_poses: np.ndarray
    slam: Any
    goal: np.ndarray
    path: Any
    path_clearance_m: float
    people_tracks: np.ndarray
    visible: np.ndarray
    estimates: np.ndarray
    estimate_mask: np.ndarray
    ospa: np.ndarray
    metrics: dict

    def summary(self) -> dict:
        return dict(self.metrics)


def tour_waypoints(
    world: OccupancyMap, start, k: int, clearance: float, budget_m: float, seed: int
):
    """Up to ``k`` waypoints spread over the free space (farthest-point sampling from ``start`` over
    cells at least ``clearance + 0.35`` m from walls, ordered nearest-first from the start), the
    tour planned with :func:`~jaxslam.mapping.planning.plan_route` and cut from the end until it
    is at most ``budget_m`` long. Returns ``(waypoints (K, 2), RoutePlan)``.

    Raises:
        ConfigError: no waypoint fits the budget.
    """
    from jaxslam.mapping.planning import plan_route, planning_grid
    from jaxslam.sim.gridworld import clearance_map, free_components

    grid = planning_grid(world, clearance)
    labels, _ = free_components(world)
    d = np.asarray(world.data)
    rows, cols = np.nonzero((d == FREE) & (clearance_map(world) >= clearance + 0.35))
    s_cell = np.floor((np.asarray(start[:2]) - world.origin[:2]) / world.resolution).astype(int)
    same = labels[rows, cols] == labels[s_cell[1], s_cell[0]]  # reachable in the world
    rows, cols = rows[same], cols[same]
    xy = world.origin[:2] + (np.stack([cols, rows], -1) + 0.5) * world.resolution
    rng = np.random.default_rng([int(seed), 41])
    xy = xy[rng.permutation(xy.shape[0])[: min(4000, xy.shape[0])]]
    if xy.shape[0] == 0:
        raise ConfigError("no free cell far enough from the walls for a tour")
    chosen, dist = [], np.linalg.norm(xy - start[:2], axis=1)
    for _ in range(k):
        i = int(np.argmax(dist))
        chosen.append(xy[i])
        dist = np.minimum(dist, np.linalg.norm(xy - xy[i], axis=1))
    order, left, at = [], list(range(len(chosen))), np.asarray(start[:2])
    while left:
        j = min(left, key=lambda i: np.linalg.norm(chosen[i] - at))
        order.append(j)
        left.remove(j)
        at = chosen[j]
    wps = np.asarray([chosen[i] for i in order])
    while wps.shape[0]:
        plan = plan_route(grid, start, wps)
        if plan.length_m <= budget_m:
            return wps, plan
        wps = wps[:-1]
    raise ConfigError(f"no tour waypoint within {budget_m:.1f} m of driving")


def _driver_scans(angle, rng):
    """Simulated revolutions as the driver hands them over (clockwise angles, ranges, 0 = none)."""
    from jaxslam.io.rplidar import Scan

    a = np.mod(-np.asarray(angle, np.float64), 2 * np.pi)
    r = np.asarray(rng, np.float64)
    q = np.where(r > 0, 47, 0)
    return [Scan(a[i], r[i], q[i]) for i in range(a.shape[0])]


def _tracking_background(res, threshold: float = 0.1) -> OccupancyMap:
    """The SLAM map as the people tracker's background: the occupied cells of the map, every
    other observed cell free. Where walkers crossed, hits and misses leave the log-odds near zero
    (unknown in ``map.pgm``); those cells are not background, so a point there is dynamic."""
    return res.occupancy_map(threshold, observed_free=True)


def _visible(
    world: OccupancyMap, poses: np.ndarray, people: np.ndarray, radius: np.ndarray, max_range: float
) -> np.ndarray:
    """(T, P) walker within ``max_range`` and not behind a wall of the true world, seen from the
    true sensor positions (one noise-free ray per walker towards its centre)."""
    from jaxslam.sim.laser import grid_world, raycast

    w = grid_world(world)
    d = people - poses[:, None, :2]
    dist = np.linalg.norm(d, axis=-1)
    bearing = np.arctan2(d[..., 1], d[..., 0]) - poses[:, 2:3]
    cast = jax.jit(jax.vmap(lambda p, b: raycast(w, p, b)))
    wall = np.asarray(cast(jnp.asarray(poses, jnp.float32), jnp.asarray(bearing, jnp.float32)))
    return (dist - radius[None] <= np.minimum(wall, max_range)) & (dist <= max_range)


def run_robot_demo(
    config: RobotDemoConfig = RobotDemoConfig(), progress=None, scan_progress=None
) -> RobotDemoResult:
    """The whole chain on one generated world; see the module docstring.

    Args:
        config: :class:`RobotDemoConfig`.
        progress: ``(stage: str) -> None`` called as each stage starts (world, simulate, slam,
            plan, people).
        scan_progress: ``(n: int) -> None`` called as the SLAM stage processes ``n`` more scans.

    Raises:
        ConfigError: a world or tour that does not fit the settings.
        PlanningError: no path on the SLAM map from the last pose to the goal.
    """
    from jaxslam.mapping.planning import astar, planning_grid
    from jaxslam.pipelines.map_metrics import map_iou
    from jaxslam.pipelines.slam_live import LiveSlam, live_config, truth_metrics
    from jaxslam.sim.gridworld import choose_free_pose, generate_people, generate_world
    from jaxslam.sim.laser import (
        RobotConfig,
        grid_world,
        people_arrays,
        rplidar_a1_config,
        simulate,
    )
    from jaxslam.tracking import people as ppl
    from jaxslam.tracking.evaluate import ospa_sequence

    def stage(name):
        if progress is not None:
            progress(name)

    cfg = config
    t0 = time.perf_counter()
    times = {}
    stage("world")
    world = generate_world(
        cfg.seed, width=cfg.width, height=cfg.height, min_room=cfg.min_room, pillars=cfg.pillars
    )
    start = choose_free_pose(world, cfg.seed, clearance=0.6)
    lidar, robot = rplidar_a1_config(), RobotConfig()
    # the robot turns in place at corners: keep the tour to ~85 % of the straight-line driving time
    budget = 0.85 * cfg.scans * lidar.period * robot.max_speed * 0.8
    wps, tour = tour_waypoints(world, start, cfg.waypoints, cfg.clearance, budget, cfg.seed)
    walkers = generate_people(
        world,
        cfg.people,
        cfg.seed,
        waypoint_walkers=cfg.people,
        n_waypoints=4,
        avoid=np.concatenate([start[None, :2], wps]),
    )
    times["world_s"] = time.perf_counter() - t0

    stage("simulate")
    t = time.perf_counter()
    f32 = jnp.float32
    cap = max(16, 1 << int(np.ceil(np.log2(tour.points.shape[0]))))
    route = np.zeros((cap, 2))
    route[: tour.points.shape[0]] = tour.points
    from jaxslam.sim.gridworld import no_people

    crowd = walkers if cfg.people else no_people(4)
    sim = jax.jit(simulate, static_argnames=("n_scans", "lidar", "robot"))(
        jax.random.PRNGKey(cfg.seed), grid_world(world), jnp.asarray(start, f32),
        jnp.asarray(route, f32), jnp.asarray(tour.points.shape[0], jnp.int32),
        people_arrays(crowd, f32), n_scans=cfg.scans, lidar=lidar, robot=robot,
    )  # fmt: skip
    true_poses = np.asarray(sim.pose, np.float64)
    angle, rng = np.asarray(sim.scans.angle), np.asarray(sim.scans.range)
    tracks = np.asarray(sim.people_position, np.float64)
    times["simulate_s"] = time.perf_counter() - t

    stage("slam")
    t = time.perf_counter()
    slam_cfg = live_config()
    live = LiveSlam(
        _driver_scans(angle, rng),
        slam_cfg,
        beams=cfg.beams,
        initial_pose=start,
        progress=scan_progress,
    )
    res = live.run()
    slam_map = res.occupancy_map()
    idx = res.scan_index
    truth_rows = np.column_stack([np.arange(cfg.scans), np.asarray(sim.time), true_poses])
    traj = truth_metrics(res, truth_rows)
    iou = map_iou(slam_map, world, true_poses[idx[res.keyframes]])
    times["slam_s"] = time.perf_counter() - t

    stage("plan")
    t = time.perf_counter()
    goal = np.asarray(start[:2] if cfg.goal is None else cfg.goal, np.float64)
    pgrid = planning_grid(slam_map, cfg.clearance)
    end = res.poses[-1, :2]
    path = astar(pgrid, end, goal)
    from jaxslam.sim.gridworld import clearance_map

    cl = clearance_map(world)
    pc = np.floor((path.points - world.origin[:2]) / world.resolution).astype(int)
    h, w = cl.shape
    inside = (pc[:, 0] >= 0) & (pc[:, 0] < w) & (pc[:, 1] >= 0) & (pc[:, 1] < h)
    path_clear = float(cl[pc[inside, 1], pc[inside, 0]].min()) if inside.all() else 0.0
    times["plan_s"] = time.perf_counter() - t

    stage("people")
    t = time.perf_counter()
    P = tracks.shape[1]
    radius = np.asarray(crowd.radius, np.float64)
    visible = (
        _visible(world, true_poses, tracks, radius, lidar.max_range)
        if P
        else np.zeros((cfg.scans, 0), bool)
    )
    S = len(idx)
    poses = jnp.asarray(res.poses, f32)
    bg_map = _tracking_background(res, cfg.background_log_odds)
    bg = ppl.background(bg_map)
    sep = jax.jit(jax.vmap(lambda r, a, v, q: ppl.scan_points(bg, r, a, v, q, cfg.max_points)))
    valid = rng > 0
    Z, Zmask, dropped = sep(
        jnp.asarray(rng[idx], f32), jnp.asarray(angle[idx], f32), jnp.asarray(valid[idx]), poses
    )
    area = float((np.asarray(slam_map.data) == FREE).sum() * slam_map.resolution**2)
    params = ppl.people_params(lidar.period, 6, max(area, 1.0))
    tcfg = ppl.TrackerConfig(phd=ppl.tracker_phd_config(True))
    _, info = ppl.run(params, Z, Zmask, poses[:, :2], grid_world(bg_map), tcfg)
    est, emask = np.asarray(info.estimates, np.float64), np.asarray(info.estimate_mask)
    if P:
        seq = jax.jit(ospa_sequence, static_argnames=("p", "c"))
        o = seq(
            jnp.asarray(est, f32),
            jnp.asarray(emask),
            jnp.asarray(tracks[idx], f32),
            jnp.asarray(visible[idx]),
            p=cfg.ospa_order,
            c=cfg.ospa_cutoff,
        )
        ospa = np.asarray(o, np.float64)
    else:
        ospa = np.where(emask.any(1), cfg.ospa_cutoff, 0.0)
    card = np.abs(emask.sum(1) - visible[idx].sum(1))
    times["people_s"] = time.perf_counter() - t

    metrics = {
        "seed": cfg.seed,
        "world_size_m": [
            float(world.data.shape[1] * world.resolution),
            float(world.data.shape[0] * world.resolution),
        ],
        "scans": cfg.scans,
        "scan_period_s": lidar.period,
        "scans_processed": int(S),
        "keyframes": int(len(res.keyframes)),
        "keyframe_scans": idx[res.keyframes].tolist(),
        "loops_accepted": int(res.loop_edges.shape[0]),
        "tour_waypoints": int(wps.shape[0]),
        "tour_length_m": tour.length_m,
        "route_done": bool(np.asarray(sim.done)[-1]),
        "map_iou": iou,
        "ate_m": traj["ate_world_m"],
        "ate_aligned_m": traj["ate_m"],
        "heading_rmse_deg": traj["heading_rmse_deg"],
        "truth_path_m": traj["truth_path_m"],
        "goal": goal.tolist(),
        "path_length_m": path.length_m,
        "path_cells_expanded": int(path.cells_expanded),
        "path_clearance_world_m": path_clear,
        "people": int(P),
        "ospa_m": float(ospa.mean()),
        # the score of a tracker that reports no one: c at every scan with a walker in sight
        "ospa_no_estimates_m": float(cfg.ospa_cutoff * visible[idx].any(1).mean()) if P else 0.0,
        "ospa_order": cfg.ospa_order,
        "ospa_cutoff_m": cfg.ospa_cutoff,
        "cardinality_error": float(card.mean()),
        "visible_people_mean": float(visible[idx].sum(1).mean()) if P else 0.0,
        "dynamic_points_dropped": int(np.asarray(dropped).sum()),
        **times,
        "time_s": time.perf_counter() - t0,
    }
    return RobotDemoResult(
        config=cfg, world=world, slam_map=slam_map, start=start, tour=tour, waypoints=wps,
        true_poses=true_poses, slam=res, goal=goal, path=path, path_clearance_m=path_clear,
        people_tracks=tracks, visible=visible, estimates=est, estimate_mask=emask, ospa=ospa,
        metrics=metrics,
    )  # fmt: skip
