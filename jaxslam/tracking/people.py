"""Tracking walking people in 2D laser scans against a known map (background separation + PHD).

Pipeline, one scan at a time (all kernels jittable with fixed shapes, ``vmap`` over scans):

1. :func:`dynamic_beams`: a beam is *dynamic* when its end point falls in a cell the map knows as
   free and farther than ``tolerance_cells`` from every occupied cell (so wall hits seen from a
   slightly wrong pose stay static); unknown cells, cells off the map and invalid beams are static.
   The map is the given one: people never enter it (nothing here writes a map).
2. :func:`compact_points`: the dynamic end points (world frame), pushed ``centre_offset`` metres
   further along their beam (a disc seen from afar returns points whose mean lies ``pi r / 4``
   in front of its centre), packed into ``max_points`` slots with a mask.
3. :func:`step` / :func:`run`: the extended-target GM-PHD (:mod:`jaxslam.tracking.etphd`, distance
   partitioning) or, for comparison, the point GM-PHD (:mod:`jaxslam.tracking.gmphd`) on the same
   points. Both get the same adaptive birth (clusters of the previous scan's points that no
   current track explains) and the same variable detection probability: pD of a component is
   lowered by :func:`~jaxslam.tracking.etphd.occlusion_pd` where nearer estimated people cover it
   as seen from this scan's sensor position, and set to ``min_pd`` where the map hides it (a ray
   cast from the sensor through the map reaches a wall before the person) or it is out of range.

:func:`evaluate_people` runs the whole chain on a generated world (:mod:`jaxslam.sim.laser`) and
scores the filters against the simulator's people tracks (OSPA, cardinality error).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from scipy import ndimage

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError
from jaxslam.io.mapserver import FREE, OCCUPIED, OccupancyMap
from jaxslam.tracking import etphd, gmphd
from jaxslam.tracking.etphd import ETPHDConfig, occlusion_pd
from jaxslam.tracking.gmphd import PHDConfig, PHDInfo, PHDParams, cv_model
from jaxslam.tracking.mixture import GaussianMixture
from jaxslam.tracking.partition import PartitionConfig

__all__ = [
    "Background",
    "background",
    "dynamic_beams",
    "compact_points",
    "scan_points",
    "TrackerConfig",
    "TrackerState",
    "people_params",
    "map_visibility",
    "detection_probability",
    "birth_clusters",
    "init",
    "step",
    "run",
    "PeopleEvaluation",
    "people_world",
    "PeopleScenario",
    "simulate_people",
    "evaluate_people",
    "tracker_phd_config",
]


# --------------------------------------------------------------------------- background
class Background(NamedTuple):
    """What the kernels need of the map.

    Attributes:
        dynamic: (H, W) cells where a beam end point is called dynamic: free in the map and more
            than ``tolerance_cells`` from the nearest occupied cell (row 0 = smallest y).
        resolution: metres per cell; origin: ``[x, y, yaw]`` of the lower-left cell corner.
    """

    dynamic: Bool[Array, "H W"]
    resolution: Float[Array, ""]
    origin: Float[Array, " 3"]


def background(m: OccupancyMap, tolerance_cells: float = 2.0, dtype=np.float32) -> Background:
    """The background pytree of an occupancy map (host side).

    Args:
        m: the map (free 0, occupied 100, unknown -1).
        tolerance_cells: cells whose centre is within this many cells (Euclidean, centre to
            centre) of an occupied cell are static, so a wall hit seen with a small pose error is
            not called dynamic.

    Raises:
        ConfigError: a negative tolerance or a map without any free cell.
    """
    if not tolerance_cells >= 0:
        raise ConfigError(f"background: tolerance_cells must be >= 0, got {tolerance_cells}")
    d = np.asarray(m.data)
    free = d == FREE
    if not free.any():
        raise ConfigError("background: the map has no free cell")
    occ = d == OCCUPIED
    dist = ndimage.distance_transform_edt(~occ) if occ.any() else np.full(d.shape, np.inf)
    dyn = free & (dist > tolerance_cells)
    return Background(
        jnp.asarray(dyn), jnp.asarray(m.resolution, dtype), jnp.asarray(m.origin, dtype)
    )


def _end_points(ranges, angles, pose):
    a = pose[2] + angles
    return pose[:2] + ranges[:, None] * jnp.stack([jnp.cos(a), jnp.sin(a)], -1)


def dynamic_beams(
    bg: Background,
    ranges: Float[Array, " N"],
    angles: Float[Array, " N"],
    valid: Bool[Array, " N"],
    pose: Float[Array, " 3"],
) -> tuple[Bool[Array, " N"], Float[Array, "N 2"]]:
    """Which beams of one scan end on a dynamic cell, and their end points (world frame, m).

    Args:
        ranges: (N,) measured ranges (m); angles: (N,) bearings (rad, counter-clockwise from the
            sensor's heading); valid: (N,) beams with a return; pose: sensor pose in the map.
    """
    dtype = jnp.result_type(ranges, pose)
    xy = _end_points(ranges.astype(dtype), angles.astype(dtype), pose.astype(dtype))
    ox, oy, yaw = (bg.origin[i].astype(dtype) for i in range(3))
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx, dy = xy[:, 0] - ox, xy[:, 1] - oy
    res = bg.resolution.astype(dtype)
    col = jnp.floor((c * dx + s * dy) / res).astype(jnp.int32)
    row = jnp.floor((-s * dx + c * dy) / res).astype(jnp.int32)
    H, W = bg.dynamic.shape
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    cell = bg.dynamic[jnp.clip(row, 0, H - 1), jnp.clip(col, 0, W - 1)]
    return valid & inside & cell & jnp.isfinite(ranges), xy


def compact_points(
    points: Float[Array, "N 2"], mask: Bool[Array, " N"], capacity: int
) -> tuple[Float[Array, "M 2"], Bool[Array, " M"], Int[Array, ""]]:
    """The masked points first, in beam order, in ``capacity`` slots; also how many did not fit."""
    order = jnp.argsort(~mask, stable=True)[:capacity]
    kept = mask[order]
    Z = jnp.where(kept[:, None], points[order], 0.0)
    return Z, kept, (jnp.sum(mask) - jnp.sum(kept)).astype(jnp.int32)


def scan_points(
    bg: Background,
    ranges: Float[Array, " N"],
    angles: Float[Array, " N"],
    valid: Bool[Array, " N"],
    pose: Float[Array, " 3"],
    capacity: int,
    centre_offset: float = 0.25 * np.pi / 4,
) -> tuple[Float[Array, "M 2"], Bool[Array, " M"], Int[Array, ""]]:
    """Dynamic points of one scan for the trackers: (Z (M, 2) world frame, mask, dropped).

    Each dynamic end point is moved ``centre_offset`` m further along its beam (towards the
    centre of the person it hit). ``capacity`` is static.
    """
    dyn, _ = dynamic_beams(bg, ranges, angles, valid, pose)
    dtype = jnp.result_type(ranges, pose)
    xy = _end_points(ranges.astype(dtype) + centre_offset, angles.astype(dtype), pose.astype(dtype))
    return compact_points(xy, dyn, capacity)


# --------------------------------------------------------------------------- tracker
@dataclass(frozen=True)
class TrackerConfig:
    """Static settings of the people tracker.

    Attributes:
        phd: an :class:`ETPHDConfig` runs the extended-target filter, a plain :class:`PHDConfig`
            the point filter (every point one detection). Its ``variable_pd``/``sensor`` fields
            are not used: the detection probability is this tracker's (below).
        max_births: birth components per scan (clusters of the previous scan's points).
        birth_link: points closer than this (m) are one birth cluster.
        birth_min_points: smallest cluster that gives a birth.
        birth_gate: no birth within this distance (m) of current tracks (summed weight > 0.5).
        person_radius: m, radius of a person for the occlusion models.
        max_range: m, beyond it a person is not detected.
        map_occlusion: a person the map hides from the sensor gets ``min_pd``.
        target_occlusion: nearer estimated people lower pD (:func:`occlusion_pd`).
        occlusion_margin: an occluding person must be this much (m) nearer.
        min_pd: floor of the detection probability.
        max_steps: cells visited by the map-visibility ray cast (None: the whole image).
    """

    phd: PHDConfig = field(default_factory=lambda: tracker_phd_config(True))
    max_births: int = 6
    birth_link: float = 0.35
    birth_min_points: int = 2
    birth_gate: float = 0.8
    person_radius: float = 0.25
    max_range: float = 12.0
    map_occlusion: bool = True
    target_occlusion: bool = True
    occlusion_margin: float = 0.4
    min_pd: float = 0.02
    max_steps: int | None = None

    def __post_init__(self):
        if self.max_births < 1 or self.birth_min_points < 1:
            raise ConfigError("TrackerConfig: max_births and birth_min_points must be >= 1")
        if min(self.birth_link, self.person_radius, self.max_range) <= 0:
            raise ConfigError("TrackerConfig: birth_link, person_radius and max_range must be > 0")
        if not 0.0 <= self.min_pd <= 1.0:
            raise ConfigError(f"TrackerConfig: min_pd must be in [0, 1], got {self.min_pd}")

    @property
    def extended(self) -> bool:
        return isinstance(self.phd, ETPHDConfig)


def tracker_phd_config(
    extended: bool,
    max_components: int = 20,
    merge_capacity: int = 64,
    max_partitions: int = 6,
    max_split_cells: int = 2,
) -> PHDConfig:
    """Filter settings used for people: small capacities (a room holds a few people), merged
    weights clipped at 1, no spawning; ``extended`` picks the ET-GM-PHD's config."""
    common = dict(
        max_components=max_components,
        merge_capacity=merge_capacity,
        max_estimates=8,
        max_merged_weight=1.0,
        use_spawn=False,
    )
    if extended:
        part = PartitionConfig(max_partitions=max_partitions, max_split_cells=max_split_cells)
        return ETPHDConfig(**common, partition=part)
    return PHDConfig(**common)


def people_params(
    dt: float,
    n_births: int,
    area: float,
    *,
    sigma_accel: float = 1.0,
    sigma_point: float = 0.15,
    p_detect: float = 0.95,
    p_survival: float = 0.99,
    clutter_rate: float = 0.5,
    meas_rate: float = 8.0,
    birth_weight: float = 0.05,
    birth_sigma: tuple[float, float] = (0.3, 0.8),
    dtype=jnp.float32,
) -> PHDParams:
    """A constant-velocity model of walking people, state ``[x, y, vx, vy]`` (m, m/s).

    Args:
        dt: seconds between scans. n_births: birth slots (means set per scan by the tracker).
        area: m^2 of the region the clutter is uniform over (the map's free area).
        sigma_point: std (m) of a person's points about its centre (R = sigma^2 I).
        meas_rate: gamma, expected points per detected person (extended filter).
        birth_sigma: (position m, velocity m/s) std of a birth.
    """
    F, Q, H, _ = cv_model(dt, sigma_accel, sigma_point, dtype)
    f = partial(jnp.asarray, dtype=dtype)
    Pb = jnp.diag(f([birth_sigma[0], birth_sigma[0], birth_sigma[1], birth_sigma[1]]) ** 2)
    return PHDParams(
        F=F,
        Q=Q,
        H=H,
        R=jnp.eye(2, dtype=dtype) * sigma_point**2,
        p_survival=f(p_survival),
        p_detect=f(p_detect),
        clutter_rate=f(clutter_rate),
        clutter_area=f(area),
        birth_weights=jnp.full((n_births,), birth_weight, dtype),
        birth_means=jnp.zeros((n_births, 4), dtype),
        birth_covs=jnp.broadcast_to(Pb, (n_births, 4, 4)),
        spawn_weights=jnp.zeros((0,), dtype),
        spawn_F=jnp.zeros((0, 4, 4), dtype),
        spawn_offsets=jnp.zeros((0, 4), dtype),
        spawn_Q=jnp.zeros((0, 4, 4), dtype),
        meas_rate=f(meas_rate),
        occlusion=f(1.0),
    )


class TrackerState(NamedTuple):
    """Carried state: the posterior intensity and the previous scan's points (for births)."""

    mixture: GaussianMixture
    previous_points: Float[Array, "M 2"]
    previous_mask: Bool[Array, " M"]


def init(params: PHDParams, config: TrackerConfig, max_points: int) -> TrackerState:
    """No people, no previous points."""
    dtype = params.F.dtype
    return TrackerState(
        gmphd.init(params, config.phd),
        jnp.zeros((max_points, 2), dtype),
        jnp.zeros((max_points,), bool),
    )


def birth_clusters(
    Z: Float[Array, "M 2"], Zmask: Bool[Array, " M"], link: float, n_births: int, min_points: int
) -> tuple[Float[Array, "B 2"], Bool[Array, " B"]]:
    """Centroids of the ``n_births`` largest single-linkage clusters (link distance ``link`` m)
    with at least ``min_points`` points; connected components by min-label propagation."""
    M = Z.shape[0]
    d2 = jnp.sum((Z[:, None] - Z[None]) ** 2, -1)
    adj = (d2 <= link**2) & Zmask[:, None] & Zmask[None, :]
    lab0 = jnp.where(Zmask, jnp.arange(M), M)

    def cond(c):
        return c[1]

    def body(c):
        lab, _ = c
        new = jnp.min(jnp.where(adj, lab[None, :], M), axis=1)
        new = jnp.minimum(new, lab)
        return new, jnp.any(new != lab)

    lab, _ = jax.lax.while_loop(cond, body, (lab0, jnp.asarray(True)))
    member = (lab[None, :] == jnp.arange(M)[:, None]) & Zmask[None, :]  # (roots, points)
    n = jnp.sum(member, 1)
    cent = (member.astype(Z.dtype) @ Z) / jnp.maximum(n, 1)[:, None].astype(Z.dtype)
    size, idx = jax.lax.top_k(n, n_births)
    return cent[idx], size >= min_points


def map_visibility(
    world,
    sensor: Float[Array, " 2"],
    xy: Float[Array, "J 2"],
    radius: float,
    max_range: float,
    max_steps: int | None = None,
) -> Bool[Array, " J"]:
    """Whether a person at each ``xy`` is in range and seen past the map: the ray from the sensor
    towards it reaches no occupied cell before its near side (``distance - radius``).

    ``world``: :class:`jaxslam.sim.laser.GridWorld` of the map (its ``occupied`` grid).
    """
    from jaxslam.sim.laser import raycast

    dtype = xy.dtype
    rel = xy - sensor.astype(dtype)
    r2 = jnp.sum(rel**2, -1)
    ok = r2 > 1e-12
    rs = jnp.where(ok[:, None], rel, jnp.ones_like(rel))
    dist = jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    bearing = jnp.arctan2(rs[:, 1], rs[:, 0])
    origin = jnp.concatenate([sensor.astype(dtype), jnp.zeros((1,), dtype)])
    wall = raycast(world, origin, bearing, max_steps)
    return (wall >= dist - radius) & (dist - radius <= max_range)


def detection_probability(
    pred: GaussianMixture,
    params: PHDParams,
    sensor: Float[Array, " 2"],
    world,
    config: TrackerConfig,
) -> Float[Array, " J"]:
    """pD of each predicted component: lowered by nearer estimated people (angular cover) and
    set to ``min_pd`` where the map hides it; mixed with the constant pD by ``params.occlusion``."""
    pd0 = params.p_detect
    dtype = pred.means.dtype
    pd = jnp.broadcast_to(pd0, pred.weights.shape).astype(dtype)
    if config.target_occlusion:
        pd = occlusion_pd(
            pred,
            pd0,
            sensor,
            config.person_radius,
            config.occlusion_margin,
            config.min_pd,
            config.phd.extract_threshold,
        )
    if config.map_occlusion:
        vis = map_visibility(
            world, sensor, pred.means[:, :2], config.person_radius, config.max_range,
            config.max_steps,
        )  # fmt: skip
        pd = jnp.where(vis, pd, config.min_pd)
    return pd0 + params.occlusion * (pd - pd0)


def step(
    state: TrackerState,
    Z: Float[Array, "M 2"],
    Zmask: Bool[Array, " M"],
    sensor: Float[Array, " 2"],
    params: PHDParams,
    world,
    config: TrackerConfig,
) -> tuple[TrackerState, PHDInfo]:
    """One scan: births from the previous scan's unexplained clusters, predict, variable pD,
    extended (or point) update, prune/merge/cap, extract.

    Args:
        Z: (M, 2) dynamic points (world frame, m), Zmask: (M,) real ones.
        sensor: (2,) sensor position (world frame, m) of this scan.
        world: :class:`jaxslam.sim.laser.GridWorld` of the map (visibility ray casts).
    """
    mix = state.mixture
    B = params.birth_weights.shape[0]
    cent, ok = birth_clusters(
        state.previous_points, state.previous_mask, config.birth_link, B, config.birth_min_points
    )
    w = jnp.where(mix.mask, mix.weights, 0.0)
    near = jnp.sum((cent[:, None] - mix.means[None, :, :2]) ** 2, -1) <= config.birth_gate**2
    explained = jnp.sum(jnp.where(near, w[None, :], 0.0), 1) > 0.5
    bw = jnp.where(ok & ~explained, params.birth_weights, 0.0)
    bm = jnp.concatenate([cent, jnp.zeros_like(cent)], -1).astype(params.birth_means.dtype)
    p = params._replace(birth_weights=bw, birth_means=bm)
    pred = gmphd.predict(mix, p, config.phd.use_spawn)
    pred = pred._replace(mask=pred.mask & (pred.weights > 0))
    pd = detection_probability(pred, p, sensor, world, config)
    update = etphd.update if config.extended else gmphd.update
    up = update(pred, Z, Zmask, p, config.phd, pd)
    return TrackerState(up.posterior, Z, Zmask), gmphd.phd_info(up, config.phd)


@partial(jax.jit, static_argnames=("config",))
def run(
    params: PHDParams,
    Z: Float[Array, "T M 2"],
    Zmask: Bool[Array, "T M"],
    sensor: Float[Array, "T 2"],
    world,
    config: TrackerConfig = TrackerConfig(),
) -> tuple[TrackerState, PHDInfo]:
    """Track a whole sequence (``lax.scan`` of :func:`step`) from no people."""

    def body(s, x):
        return step(s, x[0], x[1], x[2], params, world, config)

    return jax.lax.scan(body, init(params, config, Z.shape[1]), (Z, Zmask, sensor))


# --------------------------------------------------------------------------- evaluation
class PeopleEvaluation(NamedTuple):
    """Scores of the people trackers on one simulated run (per-scan arrays have T entries).

    Attributes:
        ospa_order, ospa_cutoff: OSPA p and c (m) used.
        extended_ospa, point_ospa, constant_pd_ospa: (T,) OSPA (m) of the ET-GM-PHD with
            variable pD, of the point GM-PHD on the same points, and of the ET-GM-PHD with a
            constant pD.
        extended_count, point_count, constant_pd_count, true_count: (T,) estimated and true
            numbers of people.
        dynamic_beams, people_beams: (T,) beams called dynamic and beams the simulator says hit
            a person.
        hidden_person_scans: scans x people with no beam on that person (occluded by another
            person or the map).
        dropped_points: dynamic points that did not fit the capacity (whole run).
        n_people, n_scans: scenario size; seed: world and simulation seed.
        simulate_seconds, separate_seconds, extended_seconds, point_seconds: wall times of the
            first (compiling) calls.
    """

    ospa_order: float
    ospa_cutoff: float
    extended_ospa: np.ndarray
    point_ospa: np.ndarray
    constant_pd_ospa: np.ndarray
    extended_count: np.ndarray
    point_count: np.ndarray
    constant_pd_count: np.ndarray
    true_count: np.ndarray
    dynamic_beams: np.ndarray
    people_beams: np.ndarray
    hidden_person_scans: int
    dropped_points: int
    n_people: int
    n_scans: int
    seed: int
    simulate_seconds: float
    separate_seconds: float
    extended_seconds: float
    point_seconds: float

    def mean_ospa(self, which: str) -> float:
        return float(np.mean(getattr(self, f"{which}_ospa")))

    def mean_cardinality_error(self, which: str) -> float:
        return float(np.mean(np.abs(getattr(self, f"{which}_count") - self.true_count)))

    def summary(self) -> str:
        p, c = self.ospa_order, self.ospa_cutoff
        lines = [
            f"people tracking: {self.n_people} walkers, {self.n_scans} scans, seed {self.seed}; "
            f"{self.hidden_person_scans} person-scans fully hidden; OSPA p={p:g}, c={c:g} m",
            f"{'filter':<28}{'mean OSPA (m)':>14}{'mean |card err|':>17}{'mean count':>12}",
        ]
        names = [
            ("ET-GM-PHD, variable pD", "extended"),
            ("ET-GM-PHD, constant pD", "constant_pd"),
            ("point GM-PHD, variable pD", "point"),
        ]
        for label, key in names:
            lines.append(
                f"{label:<28}{self.mean_ospa(key):>14.3f}{self.mean_cardinality_error(key):>17.3f}"
                f"{float(np.mean(getattr(self, key + '_count'))):>12.2f}"
            )
        lines.append(f"{'truth':<28}{'':>14}{'':>17}{float(np.mean(self.true_count)):>12.2f}")
        agree = np.abs(self.dynamic_beams - self.people_beams).sum() / max(
            self.people_beams.sum(), 1
        )
        lines.append(
            f"dynamic beams {int(self.dynamic_beams.sum())} vs person hits "
            f"{int(self.people_beams.sum())} (per-scan |diff| / hits = {agree:.3f}); "
            f"times (s, first call): simulate {self.simulate_seconds:.1f}, "
            f"separate {self.separate_seconds:.1f}, ET {self.extended_seconds:.1f}, "
            f"point {self.point_seconds:.1f}"
        )
        return "\n".join(lines)


def people_world(seed: int, n_people: int = 3, n_waypoints: int = 3):
    """A one-room world (8 x 6 m, two pillars), a sensor pose and waypoint walkers, all from
    ``seed``: the walkers cross the room, pass in front of each other and behind the pillars."""
    from jaxslam.sim.gridworld import choose_free_pose, generate_people, generate_world

    m = generate_world(seed, width=8.0, height=6.0, min_room=5.0, pillars=2)
    start = choose_free_pose(m, seed, clearance=0.8)
    people = generate_people(
        m, n_people, seed, waypoint_walkers=n_people, n_waypoints=n_waypoints,
        avoid=start[None, :2],
    )  # fmt: skip
    return m, start, people


class PeopleScenario(NamedTuple):
    """A simulated run with walking people.

    Attributes:
        occupancy_map: the world (and the map the trackers are given).
        simulation: :class:`jaxslam.sim.laser.SimRun` (true poses, scans, people's tracks).
        seed: seed of the world, the people and the noise.
        simulate_seconds: wall time of the (compiling) simulation call.
    """

    occupancy_map: OccupancyMap
    simulation: object
    seed: int
    simulate_seconds: float


def simulate_people(
    seed: int = 0, n_people: int = 3, n_scans: int = 80, route=None
) -> PeopleScenario:
    """The scenario of :func:`evaluate_people`: :func:`people_world` run through
    :func:`jaxslam.sim.laser.simulate` (A1 model, float32). The robot stands at the seeded pose,
    or drives ``route`` ((K, 2) waypoints, m) from it.

    Raises:
        ConfigError: bad sizes, or a route that leaves the free space.
    """
    from jaxslam.sim.laser import LidarConfig, check_route, grid_world, people_arrays, simulate

    if not (1 <= n_people <= 8 and n_scans >= 2):
        raise ConfigError("simulate_people: need 1 <= n_people <= 8 and n_scans >= 2")
    m, start, people = people_world(seed, n_people)
    f32 = jnp.float32
    if route is None:
        rt, n_route = np.zeros((1, 2)), 0
    else:
        rt = np.asarray(route, np.float64).reshape(-1, 2)
        check_route(m, start, rt)
        n_route = rt.shape[0]
    t0 = time.perf_counter()
    sim = jax.jit(simulate, static_argnames=("n_scans", "lidar", "robot"))(
        jax.random.PRNGKey(seed), grid_world(m), jnp.asarray(start, f32), jnp.asarray(rt, f32),
        jnp.asarray(n_route, jnp.int32), people_arrays(people, f32), n_scans=n_scans,
        lidar=LidarConfig(),
    )  # fmt: skip
    jax.block_until_ready(sim)
    return PeopleScenario(m, sim, int(seed), time.perf_counter() - t0)


def evaluate_people(
    seed: int = 0,
    n_people: int = 3,
    n_scans: int = 80,
    route=None,
    *,
    scenario: PeopleScenario | None = None,
    max_points: int = 64,
    ospa_order: float = 1.0,
    ospa_cutoff: float = 1.0,
    tolerance_cells: float = 2.0,
    extended_config: TrackerConfig | None = None,
    point_config: TrackerConfig | None = None,
) -> PeopleEvaluation:
    """Simulate a run with walking people and score the trackers against the simulator's tracks.

    The sensor poses given to the trackers are the simulator's true poses; both filters see the
    same dynamic points and the same births and pD model. The truth is every walker at every
    scan, hidden or not (a hidden person still counts).

    Args:
        seed, n_people, n_scans, route: the scenario (:func:`simulate_people`).
        scenario: a :func:`simulate_people` result to reuse (then ``seed``, ``n_people``,
            ``n_scans`` and ``route`` are not used).
        max_points: dynamic points per scan (static capacity); what overflows is counted.
        ospa_order, ospa_cutoff: OSPA p and c (m).
        tolerance_cells: see :func:`background`.
        extended_config, point_config: the two trackers (defaults from :func:`tracker_phd_config`).

    Raises:
        ConfigError: bad sizes (from the world and people generators too).
    """
    from jaxslam.sim.laser import LidarConfig, grid_world
    from jaxslam.tracking.evaluate import ospa_sequence

    if max_points < 8:
        raise ConfigError(f"evaluate_people: max_points must be >= 8, got {max_points}")
    if scenario is None:
        scenario = simulate_people(seed, n_people, n_scans, route)
    m, sim, seed, sim_seconds = scenario
    n_scans, n_people = sim.people_position.shape[:2]
    lidar = LidarConfig()
    world = grid_world(m)
    f32 = jnp.float32
    t1 = time.perf_counter()
    bg = background(m, tolerance_cells)
    sc = sim.scans
    sep = jax.jit(
        jax.vmap(
            lambda r, a, v, q: (
                dynamic_beams(bg, r, a, v, q)[0],
                *scan_points(bg, r, a, v, q, max_points),
            )
        )
    )
    dyn, Z, Zmask, dropped = sep(sc.range, sc.angle, sc.valid, sim.pose)
    jax.block_until_ready(Z)
    t2 = time.perf_counter()
    area = float((np.asarray(m.data) == FREE).sum() * m.resolution**2)
    params = people_params(lidar.period, 6, area)
    sensor = sim.pose[:, :2]
    ext = extended_config or TrackerConfig(phd=tracker_phd_config(True))
    pt = point_config or TrackerConfig(phd=tracker_phd_config(False))
    # the constant-pD run is the same compiled function with params.occlusion = 0
    info_e = run(params, Z, Zmask, sensor, world, ext)[1]
    info_c = run(params._replace(occlusion=jnp.asarray(0.0, f32)), Z, Zmask, sensor, world, ext)[1]
    jax.block_until_ready((info_e, info_c))
    t3 = time.perf_counter()
    _, info_p = run(params, Z, Zmask, sensor, world, pt)
    jax.block_until_ready(info_p)
    t4 = time.perf_counter()
    truth = sim.people_position
    tmask = jnp.ones(truth.shape[:2], bool)
    seq = jax.jit(ospa_sequence, static_argnames=("p", "c"))

    def score(info):
        o = seq(info.estimates, info.estimate_mask, truth, tmask, p=ospa_order, c=ospa_cutoff)
        return np.asarray(o), np.asarray(info.n_estimates, np.float64)

    e_o, e_n = score(info_e)
    c_o, c_n = score(info_c)
    p_o, p_n = score(info_p)
    person = np.asarray(sc.person)
    valid = np.asarray(sc.valid)
    hits = (person >= 0) & valid
    per = np.stack([(hits & (person == i)).sum(1) for i in range(n_people)], 1)
    return PeopleEvaluation(
        ospa_order=float(ospa_order),
        ospa_cutoff=float(ospa_cutoff),
        extended_ospa=e_o,
        point_ospa=p_o,
        constant_pd_ospa=c_o,
        extended_count=e_n,
        point_count=p_n,
        constant_pd_count=c_n,
        true_count=np.full(n_scans, float(n_people)),
        dynamic_beams=np.asarray(dyn).sum(1),
        people_beams=hits.sum(1),
        hidden_person_scans=int((per == 0).sum()),
        dropped_points=int(np.asarray(dropped).sum()),
        n_people=int(n_people),
        n_scans=int(n_scans),
        seed=int(seed),
        simulate_seconds=float(sim_seconds),
        separate_seconds=t2 - t1,
        extended_seconds=t3 - t2,
        point_seconds=t4 - t3,
    )
