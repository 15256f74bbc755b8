"""Log-odds occupancy grid from 2D scans and poses, ray casting vectorised over beams and scans.

Each beam adds ``logit(p_hit)`` to the cell of its end point (when the range is below
``max_range``) and ``logit(p_miss)`` to the cells it passes through, sampled at one-cell spacing from
the sensor to one cell short of the end point; log-odds are clamped to
``[logit(p_min), logit(p_max)]``. The defaults are Cartographer's 2D probabilities: hit 0.55,
miss 0.49, clamped to [0.12, 0.97]. Scans are folded in with ``lax.scan`` over chunks, each chunk
one vectorised scatter-add (the clamp is applied per chunk, an approximation of the per-scan clamp
that only matters for cells seen in many consecutive scans).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float
from jaxslam.errors import ConfigError

__all__ = ["OccupancyConfig", "OccupancyGrid", "grid_bounds", "occupancy_grid", "probabilities"]


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


@dataclass(frozen=True)
class OccupancyConfig:
    """Static grid configuration.

    Attributes:
        resolution: cell size, metres.
        width, height: cells along x and y.
        max_range: beams at or beyond this range (metres) add misses only, up to it.
        p_hit, p_miss: probabilities of one hit / one miss (Cartographer: 0.55 / 0.49).
        p_min, p_max: clamp of the cell probability.
        chunk: scans per scatter-add.
    """

    resolution: float = 0.05
    width: int = 1024
    height: int = 1024
    max_range: float = 20.0
    p_hit: float = 0.55
    p_miss: float = 0.49
    p_min: float = 0.12
    p_max: float = 0.97
    chunk: int = 16

    def __post_init__(self):
        if self.resolution <= 0 or self.width < 1 or self.height < 1 or self.max_range <= 0:
            raise ConfigError("resolution, width, height and max_range must be positive")
        if not (0 < self.p_miss < 0.5 < self.p_hit < 1 and 0 < self.p_min < self.p_max < 1):
            raise ConfigError("need 0 < p_miss < 0.5 < p_hit < 1 and 0 < p_min < p_max < 1")
        if self.chunk < 1:
            raise ConfigError("chunk must be >= 1")

    @property
    def samples(self) -> int:
        return int(math.ceil(self.max_range / self.resolution))


class OccupancyGrid(NamedTuple):
    """Log-odds grid ``log_odds[iy, ix]`` (row = y), cell centres at ``origin + (i + 0.5) * res``.

    Attributes:
        log_odds: (H, W) clamped log-odds (0 = unknown).
        observed: (H, W) bool, a cell was hit or passed through at least once.
        origin: (2,) world ``[x, y]`` of the lower-left corner of cell (0, 0), metres.
        resolution: cell size, metres.
    """

    log_odds: Float[Array, "H W"]
    observed: Bool[Array, "H W"]
    origin: Float[Array, "2"]
    resolution: float


def grid_bounds(
    poses: np.ndarray, points_world: np.ndarray | None, resolution: float, margin: float = 1.0
) -> tuple[np.ndarray, int, int]:
    """Host helper: origin and (width, height) of a grid covering the poses (and points)."""
    xy = np.asarray(poses)[:, :2]
    if points_world is not None and len(points_world):
        xy = np.concatenate([xy, np.asarray(points_world)], 0)
    lo = np.floor((xy.min(0) - margin) / resolution) * resolution
    hi = xy.max(0) + margin
    w, h = (np.ceil((hi - lo) / resolution)).astype(int) + 1
    return lo, int(w), int(h)


def probabilities(grid: OccupancyGrid) -> Float[Array, "H W"]:
    """Occupancy probability of each cell (0.5 where unknown)."""
    return jax.nn.sigmoid(grid.log_odds)


def _chunk_update(log_odds, observed, origin, poses, ranges, angles, valid, config):
    H, W = log_odds.shape
    res, S = config.resolution, config.samples
    dtype = log_odds.dtype
    ang = poses[:, 2:3] + angles[None, :]  # (C, N)
    dirx, diry = jnp.cos(ang), jnp.sin(ang)
    r = jnp.minimum(ranges, config.max_range)
    hit = valid & (ranges < config.max_range)
    t = (jnp.arange(S, dtype=dtype) + 0.5) * res  # sample distances
    along = t[None, None, :] < (r[..., None] - res)  # (C, N, S) strictly before the end cell
    along = along & valid[..., None]
    sx = poses[:, 0, None, None] + dirx[..., None] * t
    sy = poses[:, 1, None, None] + diry[..., None] * t
    ex = poses[:, 0, None] + dirx * r
    ey = poses[:, 1, None] + diry * r

    def cells(x, y):
        ix = jnp.floor((x - origin[0]) / res).astype(jnp.int32)
        iy = jnp.floor((y - origin[1]) / res).astype(jnp.int32)
        inside = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
        return jnp.clip(iy, 0, H - 1) * W + jnp.clip(ix, 0, W - 1), inside

    miss_idx, miss_in = cells(sx, sy)
    hit_idx, hit_in = cells(ex, ey)
    miss_w = jnp.where(along & miss_in, _logit(config.p_miss), 0.0).astype(dtype)
    hit_w = jnp.where(hit & hit_in, _logit(config.p_hit), 0.0).astype(dtype)
    flat = log_odds.reshape(-1)
    flat = flat.at[miss_idx.reshape(-1)].add(miss_w.reshape(-1))
    flat = flat.at[hit_idx.reshape(-1)].add(hit_w.reshape(-1))
    seen = observed.reshape(-1)
    seen = seen.at[miss_idx.reshape(-1)].max((along & miss_in).reshape(-1))
    seen = seen.at[hit_idx.reshape(-1)].max((hit & hit_in).reshape(-1))
    flat = jnp.clip(flat, _logit(config.p_min), _logit(config.p_max))
    return flat.reshape(H, W), seen.reshape(H, W)


def occupancy_grid(
    poses: Float[Array, "S 3"],
    ranges: Float[Array, "S N"],
    angles: Float[Array, " N"],
    valid: Bool[Array, "S N"],
    origin: Float[Array, "2"],
    config: OccupancyConfig,
) -> OccupancyGrid:
    """Integrate scans (laser poses ``[x, y, theta]`` in the world frame, ranges in metres).

    ``valid`` marks usable beams (range above the sensor minimum); beams at or beyond
    ``max_range`` count as free space up to it. Jittable; ``S`` is padded to a multiple of
    ``config.chunk`` with invalid scans.
    """
    dtype = ranges.dtype
    C = config.chunk
    S = poses.shape[0]
    pad = (-S) % C
    if pad:
        poses = jnp.concatenate([poses, jnp.zeros((pad, 3), poses.dtype)])
        ranges = jnp.concatenate([ranges, jnp.zeros((pad,) + ranges.shape[1:], dtype)])
        valid = jnp.concatenate([valid, jnp.zeros((pad,) + valid.shape[1:], bool)])
    n = (S + pad) // C
    xs = (poses.reshape(n, C, 3), ranges.reshape(n, C, -1), valid.reshape(n, C, -1))
    init = (
        jnp.zeros((config.height, config.width), dtype),
        jnp.zeros((config.height, config.width), bool),
    )
    origin = jnp.asarray(origin, dtype)

    def body(carry, x):
        lo, seen = _chunk_update(carry[0], carry[1], origin, x[0], x[1], angles, x[2], config)
        return (lo, seen), None

    (lo, seen), _ = jax.lax.scan(body, init, xs)
    return OccupancyGrid(lo, seen, origin, config.resolution)
