"""A simulated 3D spinning LiDAR in a street grid of boxes, with a route that closes loops.

Kernels (pure, jittable, dtype follows the inputs):

- :func:`ray_directions`: the unit beam directions of a ``rings x azimuths`` spinning sensor in
  its own frame (x forward, z up), ring-major.
- :func:`raycast_boxes`: exact range along each ray to the nearest axis-aligned box (slab method)
  or the ground plane ``z = 0``; ``inf`` where nothing is hit.
- :func:`lidar_scan`: one instantaneous revolution from a world pose, with Gaussian range noise
  and dropouts; points in the sensor frame and a validity mask (out of range -> masked).
- :func:`scan_sequence`: :func:`lidar_scan` from every pose of a trajectory (``lax.map``).

Host side: :func:`street_world` builds the world (a grid of city blocks of buildings with random
footprints and heights, poles and parked cars along the kerbs) from a seed; :func:`street_route`
samples a smooth drive (rounded corners, constant speed, a lane offset to the right) through a
list of intersections; :func:`street_sequence` puts both together into a :class:`Sequence3D`
(ground-truth poses, scans, masks, stamps), by default a figure-of-eight around two blocks whose
last leg drives a street of the first loop the other way (a reverse revisit).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float, Key
from jaxslam.errors import ConfigError

__all__ = [
    "Lidar3DConfig",
    "BoxWorld",
    "StreetConfig",
    "Sequence3D",
    "ray_directions",
    "raycast_boxes",
    "lidar_scan",
    "scan_sequence",
    "street_world",
    "street_route",
    "street_sequence",
    "DEFAULT_ROUTE",
]


@dataclass(frozen=True)
class Lidar3DConfig:
    """A spinning multi-ring LiDAR (default: 32 rings from -25 to +15 degrees, 1024 azimuths, as
    an Ouster OS1-32 / Velodyne HDL-32E class sensor).

    Attributes:
        rings: laser rings (elevations, evenly spaced from ``elevation_min_deg`` to ``_max_deg``).
        azimuths: samples per revolution (evenly spaced over 360 degrees, starting at 0 = +x).
        elevation_min_deg, elevation_max_deg: lowest and highest ring (degrees).
        min_range, max_range: returns outside [min, max] are dropped (m).
        range_sigma: Gaussian range noise (m).
        dropout: probability that a return is lost.
    """

    rings: int = 32
    azimuths: int = 1024
    elevation_min_deg: float = -25.0
    elevation_max_deg: float = 15.0
    min_range: float = 1.0
    max_range: float = 80.0
    range_sigma: float = 0.02
    dropout: float = 0.0

    def __post_init__(self):
        if self.rings < 1 or self.azimuths < 3:
            raise ConfigError(
                f"need rings >= 1 and azimuths >= 3, got {self.rings}, {self.azimuths}"
            )
        if not -90.0 < self.elevation_min_deg <= self.elevation_max_deg < 90.0:
            raise ConfigError(
                "need -90 < elevation_min_deg <= elevation_max_deg < 90, got "
                f"{self.elevation_min_deg}, {self.elevation_max_deg}"
            )
        if not 0.0 <= self.min_range < self.max_range or not np.isfinite(self.max_range):
            raise ConfigError(
                f"need 0 <= min_range < max_range < inf, got {self.min_range}, {self.max_range}"
            )
        if not self.range_sigma >= 0 or not 0.0 <= self.dropout < 1.0:
            raise ConfigError(
                f"need range_sigma >= 0 and 0 <= dropout < 1, got {self.range_sigma}, {self.dropout}"
            )

    @property
    def beams(self) -> int:
        """Rays per revolution."""
        return self.rings * self.azimuths


class BoxWorld(NamedTuple):
    """Axis-aligned boxes standing on the ground plane ``z = 0`` (world frame, metres).

    Attributes:
        lower, upper: (B, 3) opposite corners.
        mask: (B,) which boxes exist (padding False).
    """

    lower: Float[Array, "B 3"]
    upper: Float[Array, "B 3"]
    mask: Bool[Array, " B"]


def ray_directions(config: Lidar3DConfig, dtype=jnp.float32) -> Float[Array, "N 3"]:
    """Unit beam directions in the sensor frame, ring-major: row ``r * azimuths + a``."""
    el = jnp.deg2rad(
        jnp.linspace(config.elevation_min_deg, config.elevation_max_deg, config.rings, dtype=dtype)
    )
    az = jnp.arange(config.azimuths, dtype=dtype) * (2 * jnp.pi / config.azimuths)
    ce, se = jnp.cos(el)[:, None], jnp.sin(el)[:, None]
    d = jnp.stack(
        [ce * jnp.cos(az)[None], ce * jnp.sin(az)[None], jnp.broadcast_to(se, (el.size, az.size))],
        -1,
    )
    return d.reshape(-1, 3)


def raycast_boxes(
    origin: Float[Array, "3"], directions: Float[Array, "N 3"], world: BoxWorld
) -> Float[Array, " N"]:
    """Distance along each unit ray from ``origin`` to the first box face or the ground ``z = 0``.

    Slab method per box (Kay and Kajiya 1986); a box that contains the origin is not hit (the
    sensor is never inside a building). ``inf`` where the ray hits nothing.
    """
    dt = directions.dtype
    tiny = jnp.asarray(1e-12, dt)
    d = jnp.where(jnp.abs(directions) < tiny, tiny, directions)  # no exact zeros: no 0 * inf
    inv = 1.0 / d
    t1 = (world.lower[None] - origin) * inv[:, None]  # (N, B, 3)
    t2 = (world.upper[None] - origin) * inv[:, None]
    t_near = jnp.max(jnp.minimum(t1, t2), -1)
    t_far = jnp.min(jnp.maximum(t1, t2), -1)
    hit = world.mask[None] & (t_near <= t_far) & (t_near > 0)
    t_box = jnp.min(jnp.where(hit, t_near, jnp.inf), -1)
    down = directions[:, 2] < -tiny
    t_ground = jnp.where(down, -origin[2] / jnp.where(down, directions[:, 2], -1.0), jnp.inf)
    t_ground = jnp.where(t_ground > 0, t_ground, jnp.inf)
    return jnp.minimum(t_box, t_ground)


def lidar_scan(
    key: Key[Array, ""],
    pose: Float[Array, "4 4"],
    world: BoxWorld,
    config: Lidar3DConfig,
) -> tuple[Float[Array, "N 3"], Bool[Array, " N"]]:
    """One revolution from ``pose`` (``T_world_sensor``, 4x4): points in the sensor frame (N, 3),
    ring-major, and the mask of valid returns (in range, not dropped). Masked rows are 0."""
    dt = pose.dtype
    dirs = ray_directions(config, dt)
    R, o = pose[:3, :3], pose[:3, 3]
    r = raycast_boxes(o, dirs @ R.T, world)
    k1, k2 = jax.random.split(key)
    r = r + config.range_sigma * jax.random.normal(k1, r.shape, dt)
    ok = jnp.isfinite(r) & (r >= config.min_range) & (r <= config.max_range)
    if config.dropout > 0:
        ok = ok & (jax.random.uniform(k2, r.shape, dt) >= config.dropout)
    pts = jnp.where(ok[:, None], dirs * jnp.where(ok, r, 0.0)[:, None], 0.0)
    return pts, ok


@functools.partial(jax.jit, static_argnums=3)
def scan_sequence(
    key: Key[Array, ""], poses: Float[Array, "S 4 4"], world: BoxWorld, config: Lidar3DConfig
) -> tuple[Float[Array, "S N 3"], Bool[Array, "S N"]]:
    """:func:`lidar_scan` from every pose (one key per scan, split from ``key``); ``lax.map`` keeps
    one scan's (rays x boxes) intersection table in memory at a time."""
    keys = jax.random.split(key, poses.shape[0])
    return jax.lax.map(lambda a: lidar_scan(a[0], a[1], world, config), (keys, poses))


# ------------------------------------------------------------------------------------------------
# host side: the street world, the route, the sequence


@dataclass(frozen=True)
class StreetConfig:
    """The street grid.

    Attributes:
        blocks: (nx, ny) city blocks; the street centre lines are at ``x = i * pitch`` and
            ``y = j * pitch`` (``pitch = block + street``), i in 0..nx, j in 0..ny.
        block: side of a block (m); street: width between blocks (m).
        lots: each block is split into ``lots x lots`` lots, each with a building (probability
            ``building_probability``) of random setbacks and a height in ``heights``.
        sidewalk: width of the raised pavement (0.15 m kerb) around each block (m); poles stand
            on it, parked cars and clutter (bins, benches, boxes) along it.
        pole_spacing: mean distance between poles along a kerb (m); car_probability: chance of a
            parked car per 8 m of kerb; clutter: small objects per kerb on average; balconies:
            slabs standing out of each facade on average (relief along the walls).
    """

    blocks: tuple[int, int] = (3, 3)
    block: float = 30.0
    street: float = 14.0
    lots: int = 2
    building_probability: float = 0.9
    heights: tuple[float, float] = (4.0, 25.0)
    setback: tuple[float, float] = (0.5, 3.0)
    sidewalk: float = 2.0
    pole_spacing: float = 15.0
    car_probability: float = 0.3
    clutter: float = 3.0
    balconies: float = 3.0

    def __post_init__(self):
        if min(self.blocks) < 1 or self.lots < 1:
            raise ConfigError(
                f"need blocks >= (1, 1) and lots >= 1, got {self.blocks}, {self.lots}"
            )
        if not (self.block > 0 and self.street > 2 * self.sidewalk + 8.0 and self.sidewalk >= 0):
            raise ConfigError(
                "need block > 0, sidewalk >= 0 and street > 2 sidewalk + 8 m (two lanes and "
                f"parked cars), got {self.block}, {self.sidewalk}, {self.street}"
            )
        lot = self.block / self.lots
        if not 0 <= self.setback[0] <= self.setback[1] < lot / 2:
            raise ConfigError(f"setbacks {self.setback} must fit in a lot of {lot:.1f} m")
        if not 0 < self.heights[0] <= self.heights[1]:
            raise ConfigError(f"heights must be 0 < low <= high, got {self.heights}")

    @property
    def pitch(self) -> float:
        return self.block + self.street


def _balconies(rng, a, b, config, lo, hi):
    """Slabs standing out of the four facades of the building ``a``-``b`` (balconies, sills,
    signs): relief along the walls, as real facades have, so that a flat wall is not the only
    thing a scan sees of a street."""
    for face in range(4):
        axis, side = face % 2, face // 2  # facade normal along x (axis 0) or y; low or high side
        along = 1 - axis
        for _ in range(rng.poisson(config.balconies)):
            width = rng.uniform(1.5, 4.0)
            depth = rng.uniform(0.3, 1.0)
            z0 = rng.uniform(2.5, max(b[2] - 1.0, 2.6))
            c = rng.uniform(a[along] + width / 2, max(b[along] - width / 2, a[along] + width / 2))
            p_lo, p_hi = np.empty(3), np.empty(3)
            p_lo[along], p_hi[along] = c - width / 2, c + width / 2
            wall = b[axis] if side else a[axis]
            p_lo[axis], p_hi[axis] = (wall, wall + depth) if side else (wall - depth, wall)
            p_lo[2], p_hi[2] = z0, z0 + rng.uniform(0.3, 1.2)
            lo.append(list(p_lo))
            hi.append(list(p_hi))


def street_world(seed: int = 0, config: StreetConfig = StreetConfig()) -> BoxWorld:
    """A grid of city blocks (NumPy float64 leaves; ``jax.tree.map(jnp.asarray, ...)`` for
    kernels): buildings with random footprints and heights, poles and parked cars by the kerbs."""
    rng = np.random.default_rng(seed)
    nx, ny = config.blocks
    P, b, half = config.pitch, config.block, config.street / 2
    lot = b / config.lots
    lo, hi = [], []
    for i in range(nx):
        for j in range(ny):
            x0, y0 = i * P + half, j * P + half  # lower-left corner of block (i, j)
            w = config.sidewalk
            lo.append([x0 - w, y0 - w, 0.0])  # the pavement: a 0.15 m kerb all round
            hi.append([x0 + b + w, y0 + b + w, 0.15])
            for u in range(config.lots):
                for v in range(config.lots):
                    if rng.uniform() > config.building_probability:
                        continue
                    s = rng.uniform(*config.setback, size=4)
                    h = rng.uniform(*config.heights)
                    lo.append([x0 + u * lot + s[0], y0 + v * lot + s[1], 0.0])
                    hi.append([x0 + (u + 1) * lot - s[2], y0 + (v + 1) * lot - s[3], h])
                    _balconies(rng, np.array(lo[-1]), np.array(hi[-1]), config, lo, hi)
                    if rng.uniform() < 0.5:  # a shop-front podium, wider than the tower above it
                        g = np.minimum(s, 0.6)
                        lo.append([lo[-1][0] - g[0], lo[-1][1] - g[1], 0.0])
                        hi.append([hi[-1][0] + g[2], hi[-1][1] + g[3], min(h, rng.uniform(3, 5))])
            # poles and parked cars along the four kerbs of the block
            for side in range(4):
                axis = side % 2  # 0: kerb along x (south/north), 1: along y (west/east)
                along0 = x0 if axis == 0 else y0
                out = -1.0 if side in (0, 3) else 1.0  # away from the block
                edge = [y0, x0 + b, y0 + b, x0][side]
                across = edge + out * 0.6 * w
                t = rng.uniform(0, config.pole_spacing)
                while t < b:
                    c = along0 + t
                    hgt = rng.uniform(4.0, 7.0)
                    p = [c, across] if axis == 0 else [across, c]
                    lo.append([p[0] - 0.2, p[1] - 0.2, 0.0])
                    hi.append([p[0] + 0.2, p[1] + 0.2, hgt])
                    t += rng.uniform(0.6, 1.4) * config.pole_spacing
                for _ in range(rng.poisson(config.clutter)):  # bins, benches, boxes
                    c = along0 + rng.uniform(0, b)
                    e = rng.uniform(0.2, 0.8, size=2)
                    p = np.array([c, edge + out * rng.uniform(0.2, 0.8) * w])
                    p = p if axis == 0 else p[::-1]
                    lo.append([*(p - e), 0.0])
                    hi.append([*(p + e), rng.uniform(0.5, 1.5)])
                car_across = edge + out * (w + 1.15)
                for k in range(int(b // 8)):
                    if rng.uniform() > config.car_probability:
                        continue
                    c = along0 + 8 * k + 4 + rng.uniform(-1.5, 1.5)
                    ext = np.array([2.25, 0.95]) if axis == 0 else np.array([0.95, 2.25])
                    p = np.array([c, car_across]) if axis == 0 else np.array([car_across, c])
                    lo.append([*(p - ext), 0.0])
                    hi.append([*(p + ext), rng.uniform(1.4, 1.9)])
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    return BoxWorld(lower=lo, upper=hi, mask=np.ones(len(lo), bool))


# intersections (i, j): a loop around block (1, 1) anticlockwise; south and round block (1, 0)
# into the loop's east and north streets again (the same direction); west and round block (0, 1);
# then the loop's west street northwards, which the loop drove southwards (a reverse revisit)
DEFAULT_ROUTE = (
    (1, 1), (2, 1), (2, 2), (1, 2), (1, 1),
    (1, 0), (2, 0), (2, 1), (2, 2), (1, 2),
    (0, 2), (0, 1), (1, 1), (1, 2),
)  # fmt: skip


def street_route(
    route=DEFAULT_ROUTE,
    config: StreetConfig = StreetConfig(),
    *,
    speed: float = 10.0,
    rate: float = 10.0,
    lateral_acceleration: float = 2.5,
    acceleration: float = 1.5,
    corner_radius: float = 6.0,
    lane_offset: float = 1.75,
    sensor_height: float = 1.8,
) -> np.ndarray:
    """Poses (S, 4, 4) ``T_world_sensor`` of a drive through the intersections ``route``, one
    per scan at ``rate`` Hz.

    The path follows the street centre lines shifted ``lane_offset`` to the right of the
    direction of travel and turns on circular arcs of ``corner_radius`` (U-turns are not allowed:
    consecutive legs must not reverse). The car drives at ``speed`` (m/s) on the straights and
    slows for the corners to ``sqrt(lateral_acceleration * corner_radius)``, braking and
    accelerating at ``acceleration`` (m/s^2); heading along the path, the sensor
    ``sensor_height`` above the ground, no roll or pitch.
    """

    def cross(u, v):  # z of the 2D cross product
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    route = [tuple(int(c) for c in r) for r in route]
    if len(route) < 2:
        raise ConfigError("a route needs at least two intersections")
    nx, ny = config.blocks
    for r in route:
        if not (0 <= r[0] <= nx and 0 <= r[1] <= ny):
            raise ConfigError(f"intersection {r} is outside the grid 0..{nx} x 0..{ny}")
    nodes = np.asarray(route, np.float64) * config.pitch
    legs = np.diff(nodes, axis=0)
    if np.any(np.count_nonzero(legs, axis=1) != 1):
        raise ConfigError(
            "each leg of the route must join two different intersections on one street"
        )
    dirs = legs / np.linalg.norm(legs, axis=1, keepdims=True)
    if np.any(np.sum(dirs[1:] * dirs[:-1], axis=1) < -0.5):
        raise ConfigError("the route reverses on a street (U-turns are not simulated)")
    if not (
        min(speed, rate, lateral_acceleration, acceleration) > 0
        and 0 < corner_radius < config.street
        and abs(lane_offset) < config.street / 2
    ):
        raise ConfigError(
            "need speed, rate and accelerations > 0, 0 < corner_radius < street and "
            "|lane_offset| < street / 2"
        )
    right = np.stack([dirs[:, 1], -dirs[:, 0]], 1)
    a = nodes[:-1] + lane_offset * right  # leg lines in the lane
    pieces = []  # (kind, data): ("line", (p0, p1)) / ("arc", (centre, radius, th0, dth))
    start = a[0]
    for k in range(len(dirs)):
        end = a[k] + legs[k]
        if k + 1 < len(dirs) and abs(cross(dirs[k], dirs[k + 1])) > 0.5:
            # the lanes of legs k and k+1 meet at the corner c; round it with an arc of radius rr
            turn = np.sign(cross(dirs[k], dirs[k + 1]))  # +1 left, -1 right
            p, d1, q, d2 = a[k], dirs[k], a[k + 1], dirs[k + 1]
            s = cross(q - p, d2) / cross(d1, d2)
            c = p + s * d1
            rr = max(corner_radius, 1e-3)
            p_in, p_out = c - rr * d1, c + rr * d2
            centre = p_in + turn * rr * np.array([-d1[1], d1[0]])
            th0 = np.arctan2(*(p_in - centre)[::-1])
            pieces.append(("line", (start, p_in)))
            pieces.append(("arc", (centre, rr, th0, turn * np.pi / 2)))
            start = p_out
        elif k + 1 < len(dirs):
            continue  # straight on through the intersection
        else:
            pieces.append(("line", (start, end)))
    lengths = [
        np.linalg.norm(d[1] - d[0]) if kind == "line" else abs(d[1] * d[3]) for kind, d in pieces
    ]
    total = float(np.sum(lengths))
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    arcs = [(cum[k], cum[k + 1]) for k, (kind, _) in enumerate(pieces) if kind == "arc"]
    v_corner = min(speed, np.sqrt(lateral_acceleration * corner_radius))

    def v_at(s):
        v = speed
        for a0, a1 in arcs:
            dist = max(a0 - s, s - a1, 0.0)
            v = min(v, np.sqrt(v_corner**2 + 2 * acceleration * dist))
        return v

    s_list = [0.0]
    while s_list[-1] + v_at(s_list[-1]) / rate <= total + 1e-9:
        s_list.append(s_list[-1] + v_at(s_list[-1]) / rate)
    s_all = np.asarray(s_list)
    xy, yaw = np.zeros((len(s_all), 2)), np.zeros(len(s_all))
    idx = np.clip(np.searchsorted(cum, s_all, side="right") - 1, 0, len(pieces) - 1)
    for n, (s, k) in enumerate(zip(s_all, idx, strict=True)):
        kind, d = pieces[k]
        u = s - cum[k]
        if kind == "line":
            t = (d[1] - d[0]) / max(lengths[k], 1e-12)
            xy[n], yaw[n] = d[0] + u * t, np.arctan2(t[1], t[0])
        else:
            centre, rr, th0, dth = d
            th = th0 + np.sign(dth) * u / rr
            xy[n] = centre + rr * np.array([np.cos(th), np.sin(th)])
            yaw[n] = th + np.sign(dth) * np.pi / 2
    T = np.zeros((len(s_all), 4, 4))
    c, s_ = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s_, s_, c
    T[:, 2, 2] = T[:, 3, 3] = 1.0
    T[:, :2, 3], T[:, 2, 3] = xy, sensor_height
    return T


class Sequence3D(NamedTuple):
    """A simulated drive (host NumPy).

    Attributes:
        poses: (S, 4, 4) ground-truth ``T_world_sensor``.
        points: (S, N, 3) scans in the sensor frame; mask: (S, N) valid returns.
        timestamps: (S,) seconds (``1 / rate`` apart).
        world: the :class:`BoxWorld`.
    """

    poses: np.ndarray
    points: np.ndarray
    mask: np.ndarray
    timestamps: np.ndarray
    world: BoxWorld


def street_sequence(
    seed: int = 0,
    *,
    route=DEFAULT_ROUTE,
    street: StreetConfig = StreetConfig(),
    lidar: Lidar3DConfig = Lidar3DConfig(),
    speed: float = 10.0,
    rate: float = 10.0,
    max_scans: int | None = None,
    dtype=np.float32,
) -> Sequence3D:
    """The world of ``seed``, the route driven at ``speed`` (m/s) with one scan every ``1 / rate``
    s (noise keyed by ``seed``). ``max_scans`` keeps the first scans of the route."""
    world = street_world(seed, street)
    poses = street_route(route, street, speed=speed, rate=rate)
    if max_scans is not None:
        if max_scans < 1:
            raise ConfigError(f"max_scans must be >= 1, got {max_scans}")
        poses = poses[:max_scans]
    w = BoxWorld(*(jnp.asarray(x, dtype if x.dtype != bool else bool) for x in world))
    pts, mask = scan_sequence(jax.random.PRNGKey(seed), jnp.asarray(poses, dtype), w, lidar)
    return Sequence3D(
        poses=poses,
        points=np.asarray(pts),
        mask=np.asarray(mask),
        timestamps=np.arange(len(poses)) / rate,
        world=world,
    )
