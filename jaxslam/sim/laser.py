"""A 2D LiDAR (RPLIDAR A1) in an occupancy-image world with walking people, and a robot driving it.

Kernels (pure, jittable, dtype follows the pose):

- :func:`raycast`: range along each beam to the first occupied cell, by a grid traversal (DDA,
  Amanatides & Woo 1987) in ``lax.fori_loop`` with a static step count (``H + W + 2``, enough to
  cross the image); exact for the cell geometry (the hit is the entry into the first occupied
  cell). ``jax.vmap(raycast, (None, 0, None))`` casts from many poses.
- :func:`ray_discs`: analytic ray-disc intersection with the people, who occlude the background
  (:func:`laser_scan` takes the nearer of the two).
- :func:`laser_scan`: one revolution with the A1's noise (range noise and bias, angle jitter,
  quality, dropouts; out of range -> range 0, quality 0, as the device sends).
- :func:`people_step`, :func:`robot_step`: walkers that turn at walls; a unicycle that drives a
  waypoint route in straight segments (turns in place, speed and turn-rate limits) with noisy
  wheel odometry (random-walk noise per metre and per radian, independent of the time step).
- :func:`simulate`: ``lax.scan`` over revolutions: true poses, odometry, scans, people's tracks.

Host side: :func:`rplidar_a1_config` fits the noise from the laboratory calibration tables in
``shared/data/rplidar`` (through :func:`jaxslam.data.data_path`) and falls back to the documented
defaults of :class:`LidarConfig` when they are absent; :func:`grid_world` turns an
:class:`~jaxslam.io.mapserver.OccupancyMap` into the kernels' pytree; :class:`LiveWorld` advances
one revolution at a time for the emulator.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float, Int, Key
from jaxslam.errors import ConfigError, DataNotFoundError
from jaxslam.io.mapserver import OccupancyMap
from jaxslam.sim.gridworld import (
    People,
    blocked_cells,
    choose_free_pose,
    clearance_map,
    generate_people,
    no_people,
    segment_is_free,
)

__all__ = [
    "LidarConfig",
    "RobotConfig",
    "rplidar_a1_config",
    "GridWorld",
    "grid_world",
    "people_arrays",
    "LaserScan",
    "RobotState",
    "SimRun",
    "raycast",
    "ray_discs",
    "laser_scan",
    "people_step",
    "robot_init",
    "robot_step",
    "simulate",
    "check_route",
    "LiveWorld",
]


# --------------------------------------------------------------------------- configuration
@dataclass(frozen=True)
class LidarConfig:
    """RPLIDAR A1 sensor model (static).

    The noise defaults are what :func:`rplidar_a1_config` fits from the laboratory table
    ``rplidar/calibration_test1.csv`` (15 points at 0.66-0.75 m, sensor minus tape/protractor):
    ``range_bias`` = mean distance error (2.21 mm), ``range_sigma`` = its sample standard
    deviation (1.13 mm), ``angle_sigma`` = the sample standard deviation of the angle error
    (0.055 deg); ``quality_mean``/``quality_std`` = the sensor's quality column. The mean angle
    error (0.20 deg) is taken as the protractor's zero offset and not simulated. ``dropout`` (no
    return) is not in the tables: an assumption.

    Attributes:
        beams: samples per revolution (standard scan: ~360 at 5.5 Hz).
        rate_hz: revolutions per second.
        min_range, max_range: valid distances (m); outside them the device sends 0.
        range_sigma, range_bias: range noise standard deviation and bias (m).
        angle_sigma: standard deviation of the beam angle about the reported one (rad).
        quality_mean, quality_std: quality field model (6-bit, 1..63 on a return).
        dropout: probability of no return on a beam that would hit something.
    """

    beams: int = 360
    rate_hz: float = 5.5
    min_range: float = 0.15
    max_range: float = 12.0
    range_sigma: float = 0.00113002
    range_bias: float = 0.00221333
    angle_sigma: float = 0.000955264
    quality_mean: float = 24.4
    quality_std: float = 6.48955
    dropout: float = 0.01

    def __post_init__(self) -> None:
        if self.beams < 1 or self.rate_hz <= 0:
            raise ConfigError("LidarConfig: beams must be >= 1 and rate_hz > 0")
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError("LidarConfig: need 0 <= min_range < max_range")
        if min(self.range_sigma, self.angle_sigma, self.quality_std) < 0:
            raise ConfigError("LidarConfig: noise standard deviations must be >= 0")
        if not 0.0 <= self.dropout <= 1.0:
            raise ConfigError("LidarConfig: dropout must be in [0, 1]")

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


def rplidar_a1_config(path=None, **overrides) -> LidarConfig:
    """The A1 model with the noise fitted from the calibration table (points layout).

    Args:
        path: the table (default ``data_path("rplidar", "calibration_test1.csv")``); when the
            default is absent the documented defaults of :class:`LidarConfig` are used.
        **overrides: any :class:`LidarConfig` field.

    Raises:
        DataFormatError: ``path`` given but unreadable or not a points table.
    """
    from jaxslam.data import data_path
    from jaxslam.io.rplidar import calibration_report, read_calibration_csv

    if path is None:
        try:
            path = data_path("rplidar", "calibration_test1.csv")
        except DataNotFoundError:
            return LidarConfig(**overrides)
    cols = read_calibration_csv(path)
    rep = calibration_report(cols)
    if rep["layout"] != "points":
        from jaxslam.errors import DataFormatError

        raise DataFormatError(path, None, "need the points layout (sensor vs reference)")
    o = rep["overall"]
    fitted = {
        "range_sigma": o["distance_std_mm"] / 1000.0,
        "range_bias": o["distance_bias_mm"] / 1000.0,
        "angle_sigma": float(np.deg2rad(o["angle_std_deg"])),
    }
    if "sensor_quality" in cols:
        q = cols["sensor_quality"]
        fitted["quality_mean"] = float(q.mean())
        fitted["quality_std"] = float(q.std(ddof=1)) if q.size > 1 else 0.0
    fitted.update(overrides)
    return LidarConfig(**fitted)


@dataclass(frozen=True)
class RobotConfig:
    """Unicycle robot driving straight segments between waypoints (static).

    Attributes:
        max_speed: m/s; max_turn_rate: rad/s.
        heading_gain: turn rate per radian of heading error (then clipped).
        turn_in_place: drive forward only when the heading error is below this (rad).
        waypoint_tolerance: a waypoint is reached within this distance (m).
        substeps: control steps per revolution of the LiDAR.
        slip_sigma: odometry distance noise, m per sqrt(m) driven.
        turn_sigma: odometry heading noise, rad per sqrt(rad) turned.
        drift_sigma: odometry heading noise, rad per sqrt(m) driven.
    """

    max_speed: float = 0.4
    max_turn_rate: float = 1.2
    heading_gain: float = 3.0
    turn_in_place: float = 0.05
    waypoint_tolerance: float = 0.01
    substeps: int = 10
    slip_sigma: float = 0.01
    turn_sigma: float = 0.02
    drift_sigma: float = 0.005

    def __post_init__(self) -> None:
        if min(self.max_speed, self.max_turn_rate, self.heading_gain, self.waypoint_tolerance) <= 0:
            raise ConfigError("RobotConfig: speeds, gain and tolerance must be > 0")
        if self.substeps < 1 or min(self.slip_sigma, self.turn_sigma, self.drift_sigma) < 0:
            raise ConfigError("RobotConfig: substeps >= 1 and noise >= 0")


# --------------------------------------------------------------------------- pytrees
class GridWorld(NamedTuple):
    """The kernels' world.

    Attributes:
        occupied: (H, W) cells that stop a beam (row 0 = smallest y).
        clearance: (H, W) metres from each cell centre to the nearest occupied cell.
        resolution: metres per cell; origin: ``[x, y, yaw]`` of the lower-left cell corner.
    """

    occupied: Bool[Array, "H W"]
    clearance: Float[Array, "H W"]
    resolution: Float[Array, ""]
    origin: Float[Array, " 3"]


def grid_world(m: OccupancyMap, unknown_occupied: bool = True, dtype=np.float32) -> GridWorld:
    """The kernels' pytree of a map (unknown cells stop beams unless ``unknown_occupied=False``)."""
    blocked = blocked_cells(m, unknown_occupied)
    return GridWorld(
        jnp.asarray(blocked),
        jnp.asarray(clearance_map(m, unknown_occupied), dtype),
        jnp.asarray(m.resolution, dtype),
        jnp.asarray(m.origin, dtype),
    )


def people_arrays(p: People, dtype=np.float32) -> People:
    """``People`` of NumPy arrays -> JAX arrays of ``dtype`` (indices int32)."""
    f = partial(jnp.asarray, dtype=dtype)
    i = partial(jnp.asarray, dtype=jnp.int32)
    return People(
        f(p.position), f(p.velocity), f(p.radius), f(p.speed), f(p.waypoints),
        i(p.n_waypoints), i(p.target),
    )  # fmt: skip


class LaserScan(NamedTuple):
    """One revolution (bearings counter-clockwise from the sensor's x axis).

    Attributes:
        angle: (N,) reported bearing (rad).
        beam_angle: (N,) bearing the beam was actually cast at (reported + jitter).
        range: (N,) measured range (m), 0 where invalid (out of range, no return).
        quality: (N,) int32 quality, 0 where invalid.
        valid: (N,) a return inside ``[min_range, max_range]``.
        true_range: (N,) noise-free range along the actual beam (inf: nothing within the image).
        person: (N,) index of the person the beam hit, -1 for the background.
    """

    angle: Float[Array, " N"]
    beam_angle: Float[Array, " N"]
    range: Float[Array, " N"]
    quality: Int[Array, " N"]
    valid: Bool[Array, " N"]
    true_range: Float[Array, " N"]
    person: Int[Array, " N"]


class RobotState(NamedTuple):
    """Carried robot state: true pose, integrated odometry, waypoint index, route finished."""

    pose: Float[Array, " 3"]
    odometry: Float[Array, " 3"]
    waypoint: Int[Array, ""]
    done: Bool[Array, ""]


class SimRun(NamedTuple):
    """What :func:`simulate` returns (one entry per revolution, taken at its start time).

    Attributes:
        time: (T,) seconds; pose: (T, 3) true poses; odometry: (T, 3) wheel-odometry poses
        (starting at the true start); waypoint: (T,) next waypoint index; done: (T,) route
        finished; scans: :class:`LaserScan` with (T, N) leaves; people_position,
        people_velocity: (T, P, 2) the people's true tracks.
    """

    time: Float[Array, " T"]
    pose: Float[Array, "T 3"]
    odometry: Float[Array, "T 3"]
    waypoint: Int[Array, " T"]
    done: Bool[Array, " T"]
    scans: LaserScan
    people_position: Float[Array, "T P 2"]
    people_velocity: Float[Array, "T P 2"]


# --------------------------------------------------------------------------- ray casting
def _to_local(world: GridWorld, xy):
    """World points -> continuous cell coordinates of the image."""
    ox, oy, yaw = world.origin[0], world.origin[1], world.origin[2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    dx, dy = xy[..., 0] - ox, xy[..., 1] - oy
    return (c * dx + s * dy) / world.resolution, (-s * dx + c * dy) / world.resolution


def raycast(
    world: GridWorld, pose: Float[Array, " 3"], bearings: Float[Array, " N"], max_steps=None
) -> Float[Array, " N"]:
    """Range (m) from ``pose`` along each bearing (rad, counter-clockwise from the heading) to
    the first occupied cell; ``inf`` where the beam leaves the image first. A pose inside an
    occupied cell gives 0.

    ``max_steps`` (static) bounds the cells visited (default ``H + W + 2``: the whole image).
    """
    occ = world.occupied
    H, W = occ.shape
    n_steps = int(max_steps) if max_steps is not None else H + W + 2
    dtype = jnp.result_type(pose, bearings)
    gx, gy = _to_local(world, pose[:2].astype(dtype))
    a = pose[2] + bearings - world.origin[2].astype(dtype)
    c, s = jnp.cos(a), jnp.sin(a)
    n = bearings.shape[0]
    ix0 = jnp.broadcast_to(jnp.floor(gx).astype(jnp.int32), (n,))
    iy0 = jnp.broadcast_to(jnp.floor(gy).astype(jnp.int32), (n,))
    tiny = jnp.asarray(1e-12, dtype)
    big = jnp.asarray(jnp.finfo(dtype).max, dtype)
    ac, as_ = jnp.abs(c), jnp.abs(s)
    tdx = jnp.where(ac > tiny, 1.0 / jnp.maximum(ac, tiny), big)  # cells of t per cell in x
    tdy = jnp.where(as_ > tiny, 1.0 / jnp.maximum(as_, tiny), big)
    fx, fy = gx - jnp.floor(gx), gy - jnp.floor(gy)
    tmx = jnp.where(ac > tiny, jnp.where(c >= 0, 1.0 - fx, fx) * tdx, big)
    tmy = jnp.where(as_ > tiny, jnp.where(s >= 0, 1.0 - fy, fy) * tdy, big)
    sx = jnp.where(c >= 0, 1, -1).astype(jnp.int32)
    sy = jnp.where(s >= 0, 1, -1).astype(jnp.int32)
    zero = jnp.zeros(n, dtype)
    inf = jnp.full(n, jnp.inf, dtype)

    def body(_, carry):
        ix, iy, tmx, tmy, t, hit, done = carry
        inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        here = inside & occ[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)]
        hit = jnp.where(~done & here, t, hit)
        done = done | here | ~inside
        use_x = tmx < tmy
        mx, my = ~done & use_x, ~done & ~use_x
        t = jnp.where(mx, tmx, jnp.where(my, tmy, t))
        ix = jnp.where(mx, ix + sx, ix)
        iy = jnp.where(my, iy + sy, iy)
        tmx = jnp.where(mx, tmx + tdx, tmx)
        tmy = jnp.where(my, tmy + tdy, tmy)
        return ix, iy, tmx, tmy, t, hit, done

    init = (ix0, iy0, tmx, tmy, zero, inf, jnp.zeros(n, bool))
    out = jax.lax.fori_loop(0, n_steps, body, init)
    return out[5] * world.resolution.astype(dtype)


def ray_discs(
    origin: Float[Array, " 2"],
    angles: Float[Array, " N"],
    centres: Float[Array, "P 2"],
    radii: Float[Array, " P"],
    mask: Bool[Array, " P"] | None = None,
) -> tuple[Float[Array, " N"], Int[Array, " N"]]:
    """First intersection of each ray (world angle, rad) with the discs: ``(distance, index)``;
    ``(inf, -1)`` where none is hit; 0 for an origin inside a disc."""
    dtype = jnp.result_type(origin, angles)
    n, p = angles.shape[0], centres.shape[0]
    if p == 0:
        return jnp.full(n, jnp.inf, dtype), jnp.full(n, -1, jnp.int32)
    mask = jnp.ones(p, bool) if mask is None else mask
    d = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)  # (N, 2)
    oc = centres.astype(dtype) - origin  # (P, 2)
    b = d @ oc.T  # (N, P)
    c2 = jnp.sum(oc * oc, -1) - radii.astype(dtype) ** 2  # (P,)
    disc = b * b - c2
    ok = mask & (disc >= 0)
    sq = jnp.sqrt(jnp.where(ok, disc, 0.0))
    t = jnp.where(c2 < 0, 0.0, b - sq)
    t = jnp.where(ok & (t >= 0), t, jnp.inf)
    k = jnp.argmin(t, axis=1)
    tmin = jnp.take_along_axis(t, k[:, None], 1)[:, 0]
    return tmin, jnp.where(jnp.isfinite(tmin), k, -1).astype(jnp.int32)


def laser_scan(
    key: Key,
    world: GridWorld,
    people: People,
    pose: Float[Array, " 3"],
    config: LidarConfig,
    bearings: Float[Array, " N"] | None = None,
    max_steps=None,
) -> LaserScan:
    """One revolution from ``pose`` with the A1's noise.

    Args:
        key: PRNG key of the noise.
        bearings: reported bearings (default ``2 pi i / beams``, counter-clockwise).
    """
    dtype = pose.dtype
    if bearings is None:
        bearings = jnp.arange(config.beams, dtype=dtype) * (2 * np.pi / config.beams)
    bearings = bearings.astype(dtype)
    n = bearings.shape[0]
    kn, kd = jax.random.split(key)
    z = jax.random.normal(kn, (3, n), dtype)  # angle, range, quality (one draw compiles faster)
    actual = bearings + config.angle_sigma * z[0]
    wall = raycast(world, pose, actual, max_steps)
    pm = jnp.ones(people.position.shape[0], bool)
    tp, who = ray_discs(pose[:2], pose[2] + actual, people.position, people.radius, pm)
    true_r = jnp.minimum(wall, tp)
    person = jnp.where(tp < wall, who, -1)
    meas = true_r + config.range_bias + config.range_sigma * z[1]
    ok = jnp.isfinite(true_r) & (meas >= config.min_range) & (meas <= config.max_range)
    ok = ok & (jax.random.uniform(kd, (n,), dtype) >= config.dropout)
    q = jnp.round(config.quality_mean + config.quality_std * z[2])
    q = jnp.clip(q, 1, 63).astype(jnp.int32)
    return LaserScan(
        bearings,
        actual,
        jnp.where(ok, meas, 0.0),
        jnp.where(ok, q, 0),
        ok,
        true_r,
        person.astype(jnp.int32),
    )


# --------------------------------------------------------------------------- motion
def _clearance_at(world: GridWorld, xy):
    gx, gy = _to_local(world, xy)
    H, W = world.clearance.shape
    ix, iy = jnp.floor(gx).astype(jnp.int32), jnp.floor(gy).astype(jnp.int32)
    inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    v = world.clearance[jnp.clip(iy, 0, H - 1), jnp.clip(ix, 0, W - 1)]
    return jnp.where(inside, v.astype(xy.dtype), 0.0)


def people_step(world: GridWorld, people: People, dt) -> People:
    """Advance the walkers by ``dt`` seconds.

    Constant-velocity walkers reflect the velocity component that would bring the disc within
    a cell of a wall (x, then y, then both); if all are blocked they reverse in place. Waypoint
    walkers head for their target at ``speed`` and take the next waypoint within one step.
    """
    if people.position.shape[0] == 0:
        return people
    p, r = people.position, people.radius
    has_wp = people.n_waypoints > 0
    tgt = jnp.take_along_axis(
        people.waypoints, jnp.clip(people.target, 0)[:, None, None].repeat(2, -1), 1
    )[:, 0]
    d = tgt - p
    dist = jnp.sqrt(jnp.sum(d * d, -1) + 1e-12)
    v_wp = people.speed[:, None] * d / dist[:, None]
    v = jnp.where(has_wp[:, None], v_wp, people.velocity)
    margin = r + 0.5 * world.resolution.astype(p.dtype)

    def free(vel):
        return _clearance_at(world, p + vel * dt) > margin

    flips = [v, v * jnp.array([-1.0, 1.0], p.dtype), v * jnp.array([1.0, -1.0], p.dtype), -v]
    oks = [free(f) for f in flips]
    v_new = jnp.where(
        oks[0][:, None], flips[0],
        jnp.where(oks[1][:, None], flips[1], jnp.where(oks[2][:, None], flips[2], flips[3])),
    )  # fmt: skip
    moved = oks[0] | oks[1] | oks[2]
    p_new = jnp.where(moved[:, None], p + v_new * dt, p)
    reached = has_wp & (dist <= people.speed * dt)
    p_new = jnp.where(reached[:, None], tgt, p_new)
    target = jnp.where(
        reached, (people.target + 1) % jnp.maximum(people.n_waypoints, 1), people.target
    )
    return people._replace(position=p_new, velocity=v_new, target=target)


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def robot_init(pose: Float[Array, " 3"]) -> RobotState:
    """Standing at ``pose`` before the first waypoint."""
    return RobotState(pose, pose, jnp.asarray(0, jnp.int32), jnp.asarray(False))


def robot_step(
    key: Key,
    state: RobotState,
    route: Float[Array, "K 2"],
    n_route: Int[Array, ""],
    dt,
    config: RobotConfig,
) -> tuple[RobotState, Float[Array, " 2"]]:
    """One control step of ``dt`` seconds: turn towards the waypoint (in place while the heading
    error exceeds ``turn_in_place``), then drive straight to it. Returns the new state and the
    commanded ``[v, omega]``. The odometry integrates the commanded motion with random-walk noise."""
    x, y, th = state.pose[0], state.pose[1], state.pose[2]
    dtype = state.pose.dtype
    i = jnp.clip(state.waypoint, 0, route.shape[0] - 1)
    tgt = route[i].astype(dtype)
    dx, dy = tgt[0] - x, tgt[1] - y
    dist = jnp.sqrt(dx * dx + dy * dy)
    err = _wrap(jnp.arctan2(dy, dx) - th)
    active = ~state.done & (state.waypoint < n_route)
    gain = jnp.minimum(config.heading_gain, 1.0 / dt)  # never overshoot the heading in one step
    w = jnp.clip(gain * err, -config.max_turn_rate, config.max_turn_rate)
    v = jnp.where(
        jnp.abs(err) < config.turn_in_place, jnp.minimum(config.max_speed, dist / dt), 0.0
    )
    near = dist < config.waypoint_tolerance
    v = jnp.where(active & ~near, v, 0.0)
    w = jnp.where(active & ~near, w, 0.0)
    mid = th + 0.5 * w * dt
    pose = jnp.stack([x + v * dt * jnp.cos(mid), y + v * dt * jnp.sin(mid), _wrap(th + w * dt)])
    # odometry: noisy increments in the robot frame, integrated from the odometry pose
    ds, dth = v * dt, w * dt
    ns, nt = jax.random.normal(key, (2,), dtype)
    ds_m = ds + config.slip_sigma * jnp.sqrt(jnp.abs(ds) + 1e-30) * ns
    dth_m = (
        dth
        + jnp.sqrt(
            config.turn_sigma**2 * jnp.abs(dth) + config.drift_sigma**2 * jnp.abs(ds) + 1e-30
        )
        * nt
    )
    ds_m = jnp.where(jnp.abs(ds) + jnp.abs(dth) > 0, ds_m, 0.0)
    dth_m = jnp.where(jnp.abs(ds) + jnp.abs(dth) > 0, dth_m, 0.0)
    o = state.odometry
    om = o[2] + 0.5 * dth_m
    odo = jnp.stack([o[0] + ds_m * jnp.cos(om), o[1] + ds_m * jnp.sin(om), _wrap(o[2] + dth_m)])
    # the waypoint counts as reached once the robot is within tolerance of it
    nd = jnp.hypot(tgt[0] - pose[0], tgt[1] - pose[1])
    reached = active & (nd < config.waypoint_tolerance)
    wp = state.waypoint + reached.astype(jnp.int32)
    done = state.done | (wp >= n_route)
    return RobotState(pose, odo, wp, done), jnp.stack([v, w])


def _advance(key, robot, people, world, route, n_route, lidar, config):
    """Robot and people over one revolution (``substeps`` control steps)."""
    dt = lidar.period / config.substeps

    def sub(carry, k):
        rb, pp = carry
        rb, _ = robot_step(k, rb, route, n_route, dt, config)
        return (rb, people_step(world, pp, dt)), None

    (robot, people), _ = jax.lax.scan(sub, (robot, people), jax.random.split(key, config.substeps))
    return robot, people


def simulate(
    key: Key,
    world: GridWorld,
    start: Float[Array, " 3"],
    route: Float[Array, "K 2"],
    n_route: Int[Array, ""],
    people: People,
    n_scans: int,
    lidar: LidarConfig = LidarConfig(),
    robot: RobotConfig = RobotConfig(),
) -> SimRun:
    """The robot drives ``route[:n_route]`` from ``start`` while the LiDAR turns; ``n_scans``
    (static) revolutions, each taken at the pose at its start time ``k / rate_hz``. After the last
    waypoint the robot stands still and the scans and people go on. Jit with
    ``static_argnames=("n_scans", "lidar", "robot")``."""
    dtype = start.dtype

    def step(carry, k):
        rb, pp = carry
        k_scan, k_move = jax.random.split(k)
        scan = laser_scan(k_scan, world, pp, rb.pose, lidar)
        out = (rb.pose, rb.odometry, rb.waypoint, rb.done, scan, pp.position, pp.velocity)
        rb, pp = _advance(k_move, rb, pp, world, route, n_route, lidar, robot)
        return (rb, pp), out

    keys = jax.random.split(key, n_scans)
    _, (pose, odo, wp, done, scans, ppos, pvel) = jax.lax.scan(
        step, (robot_init(start), people), keys
    )
    t = jnp.arange(n_scans, dtype=dtype) * jnp.asarray(lidar.period, dtype)
    return SimRun(t, pose, odo, wp, done, scans, ppos, pvel)


# --------------------------------------------------------------------------- host side
def check_route(m: OccupancyMap, start, route: np.ndarray, clearance: float = 0.0) -> None:
    """Raise :class:`~jaxslam.errors.ConfigError` when a straight segment of ``start -> route``
    leaves the free cells (the robot drives straight between waypoints)."""
    pts = np.concatenate([np.asarray(start, np.float64)[None, :2], np.asarray(route)], 0)
    for i in range(pts.shape[0] - 1):
        ok, bad = segment_is_free(m, pts[i], pts[i + 1], clearance)
        if not ok:
            what = "start" if i == 0 else f"waypoint {i - 1}"
            raise ConfigError(
                f"route segment {what} {tuple(np.round(pts[i], 3))} -> waypoint {i} "
                f"{tuple(np.round(pts[i + 1], 3))} leaves the free space near "
                f"({bad[0]:.2f}, {bad[1]:.2f}) (waypoints are driven in straight lines)"
            )


@functools.lru_cache(maxsize=8)
def _live_kernels(lidar: LidarConfig, robot: RobotConfig, max_steps: int):
    """Jitted advance and measure for one pair of models (shared by every LiveWorld)."""

    @jax.jit
    def adv(key, i, rb, pp, w, r, n):
        k = jax.random.fold_in(jax.random.fold_in(key, 1), i)
        return _advance(k, rb, pp, w, r, n, lidar, robot)

    @jax.jit
    def measure(key, i, w, pp, pose, b):
        k = jax.random.fold_in(jax.random.fold_in(key, 2), i)
        return laser_scan(k, w, pp, pose, lidar, b, max_steps)

    return adv, measure


class LiveWorld:
    """A world advanced one revolution at a time (host side, for the emulator).

    The robot stands at ``start`` (default: a free cell chosen from ``seed``) for revolution 0,
    then drives ``route``: the waypoints in order, each leg planned on the world
    (:func:`jaxslam.mapping.planning.plan_route`: straight where the segment keeps ``clearance``
    metres from the walls, else the A* path's corners); after the last waypoint it stands and the people
    walk on. Revolution ``k`` is at time ``k / rate_hz`` (the device's clock, so the truth does not
    depend on how fast a client reads). :meth:`measure` casts the beams of a revolution.

    Args:
        world_map: the occupancy map.
        start: ``(x, y, theta)`` or ``None``.
        route: (K, 2) waypoints or ``None`` (stand still).
        people: a :class:`People` or a count to generate from ``seed`` (0: none).
        seed: seed of the start choice, the people and every noise draw.
        lidar, robot: the models.
        capacity: beams per :meth:`measure` call (padding keeps one compiled shape).
        warm: compile the kernels in the constructor.
        clearance: robot radius for the route planning (metres).
        explore: no route: after each revolution the robot updates what it has seen and, at the
            end of each leg, drives to the nearest frontier (:class:`jaxslam.sim.explore.Explorer`)
            until none is left.

    Attributes:
        route: the given waypoints; path: the corners driven (:class:`RoutePlan` ``points``).

    Raises:
        ConfigError: a start off the free cells.
        PlanningError: a waypoint off the free space or unreachable (the message names it).
    """

    def __init__(
        self,
        world_map: OccupancyMap,
        *,
        start=None,
        route=None,
        people: People | int = 0,
        seed: int = 0,
        lidar: LidarConfig | None = None,
        robot: RobotConfig | None = None,
        capacity: int = 512,
        warm: bool = True,
        clearance: float = 0.2,
        explore: bool = False,
    ) -> None:
        self.map = world_map
        self.lidar = lidar or rplidar_a1_config()
        self.robot = robot or RobotConfig()
        self.seed = int(seed)
        if start is None:
            start = choose_free_pose(world_map, self.seed)
        start = np.asarray(start, np.float64).reshape(3)
        ok, _ = segment_is_free(world_map, start[:2], start[:2])
        if not ok:
            raise ConfigError(f"start ({start[0]:.3f}, {start[1]:.3f}) is not on a free cell")
        self.start = start
        if explore and route is not None:
            raise ConfigError("a route and explore exclude each other")
        route = np.zeros((0, 2)) if route is None else np.asarray(route, np.float64).reshape(-1, 2)
        self.route = route
        self.plan = None
        self.explorer = None
        if explore:
            from jaxslam.sim.explore import Explorer

            self.explorer = Explorer(world_map, clearance=clearance)
            self.explorer.observe(start)
            route = self._leg(start)
        elif route.shape[0]:
            from jaxslam.mapping.planning import plan_route, planning_grid

            self.plan = plan_route(planning_grid(world_map, clearance), start, route)
            route = self.plan.points
        self.path = route
        if isinstance(people, int | np.integer):
            people = generate_people(world_map, int(people), self.seed, avoid=start[None, :2])
        self.people_np = people
        self.capacity = int(capacity)
        self.world = grid_world(world_map)
        dt = jnp.float32
        cap = max(16, 1 << int(np.ceil(np.log2(max(route.shape[0], 1)))))  # few compiled shapes
        if explore:
            cap = self._EXPLORE_CAPACITY
        padded = np.zeros((cap, 2))
        padded[: route.shape[0]] = route
        self._route = jnp.asarray(padded, dt)
        self._n_route = jnp.asarray(route.shape[0], jnp.int32)
        self._robot = robot_init(jnp.asarray(start, dt))
        self._people = people_arrays(people if people.position.shape[0] else no_people(), dt)
        self._key = jax.random.PRNGKey(self.seed)
        self.revolution = -1  # index of the revolution whose state is current
        # a beam still going after this many cell crossings is beyond max_range (each crossing
        # advances it by at least resolution / sqrt(2)): stop there
        h, w = world_map.data.shape
        reach = (self.lidar.max_range + self.lidar.range_bias + 0.1) / world_map.resolution
        max_steps = int(min(h + w + 2, np.ceil(np.sqrt(2.0) * reach) + 3))
        self._adv, self._measure = _live_kernels(self.lidar, self.robot, max_steps)
        if warm:  # compile now, not while serving the first scan request
            k = self._key
            self._adv(k, 0, self._robot, self._people, self.world, self._route, self._n_route)
            r = self._measure(k, 0, self.world, self._people, self._robot.pose, jnp.zeros(capacity))
            np.asarray(r.range)

    _EXPLORE_CAPACITY = 64  # corners of one exploration leg (one compiled shape)

    def _leg(self, pose) -> np.ndarray:
        """The explorer's next leg from ``pose`` (empty when exploration is over)."""
        pts = self.explorer.next_route(pose)
        if pts is None:
            return np.zeros((0, 2))
        return pts[-self._EXPLORE_CAPACITY :]  # (a longer leg starts at a later corner)

    def _set_route(self, pts: np.ndarray) -> None:
        padded = np.zeros((self._route.shape[0], 2))
        padded[: pts.shape[0]] = pts
        self._route = jnp.asarray(padded, self._route.dtype)
        self._n_route = jnp.asarray(pts.shape[0], jnp.int32)
        self._robot = self._robot._replace(
            waypoint=jnp.zeros_like(self._robot.waypoint), done=jnp.asarray(pts.shape[0] == 0)
        )
        self.path = np.concatenate([self.path, pts]) if self.path.shape[0] else pts

    @property
    def people_count(self) -> int:
        return int(self.people_np.position.shape[0])

    def next_revolution(self) -> tuple[int, float, np.ndarray, np.ndarray]:
        """Advance to the next revolution: ``(index, t, pose (3,), people positions (P, 2))``."""
        if self.revolution >= 0:
            self._robot, self._people = self._adv(
                self._key, self.revolution, self._robot, self._people, self.world, self._route,
                self._n_route,
            )  # fmt: skip
            if self.explorer is not None and not self.explorer.finished:
                pose = np.asarray(self._robot.pose, np.float64)
                self.explorer.observe(pose)
                if bool(self._robot.done):
                    self._set_route(self._leg(pose))
                elif self.revolution % 3 == 0:
                    left = np.asarray(self._route)[int(self._robot.waypoint) : int(self._n_route)]
                    if not self.explorer.leg_is_clear(pose, left):
                        self._set_route(self._leg(pose))
        self.revolution += 1
        return (
            self.revolution,
            self.revolution * self.lidar.period,
            np.asarray(self._robot.pose, np.float64),
            np.asarray(self._people.position, np.float64)[: self.people_count],
        )

    @property
    def route_done(self) -> bool:
        if self.explorer is not None:
            return self.explorer.finished and bool(self._robot.done)
        return bool(self._robot.done) or self.route.shape[0] == 0

    def measure(self, bearings: np.ndarray, call: int) -> tuple[np.ndarray, np.ndarray]:
        """Ranges (m, 0 = no return) and qualities of the current revolution along the reported
        bearings (counter-clockwise rad); ``call`` numbers the draw (noise key)."""
        b = np.asarray(bearings, np.float64)
        n = b.shape[0]
        cap = self.capacity
        out_r, out_q = np.zeros(n), np.zeros(n, np.int64)
        for a in range(0, n, cap):
            chunk = b[a : a + cap]
            pad = np.zeros(cap, np.float32)
            pad[: chunk.shape[0]] = chunk
            i = call * 64 + a // cap
            sc = self._measure(self._key, i, self.world, self._people, self._robot.pose, pad)
            out_r[a : a + chunk.shape[0]] = np.asarray(sc.range, np.float64)[: chunk.shape[0]]
            out_q[a : a + chunk.shape[0]] = np.asarray(sc.quality)[: chunk.shape[0]]
        return out_r, out_q

    def summary(self) -> dict:
        return {
            "start": self.start.tolist(),
            "route_waypoints": int(self.route.shape[0]),
            "route_corners": int(self.path.shape[0]),
            "route_planned_legs": 0 if self.plan is None else int(self.plan.planned_legs),
            "route_length_m": 0.0 if self.plan is None else self.plan.length_m,
            **(
                {}
                if self.explorer is None
                else {
                    "explore_goals": len(self.explorer.goals),
                    "explore_finished": self.explorer.finished,
                    "explore_coverage": self.explorer.coverage(self.start),
                }
            ),  # fmt: skip
            "people": self.people_count,
            "lidar": dataclasses.asdict(self.lidar),
            "robot": dataclasses.asdict(self.robot),
        }
