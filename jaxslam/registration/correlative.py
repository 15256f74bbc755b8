"""Batched correlative scan matching in 2D (Olson 2009; Cartographer's real-time CSM), then
Gauss-Newton refinement on the smoothed grid (Hector SLAM's objective).

A target point set (world frame) is splatted bilinearly into a fixed-size grid, blurred with a
Gaussian of ``params.sigma`` metres and squashed to (0, 1): the likelihood field ``G``. A window of
``(x, y, theta)`` candidates around a prior pose is scored by the mean of ``G`` at the transformed
scan points, candidates vmapped:

1. coarse: every angle of the window, translations on a lattice of ``coarse_factor`` cells, scored
   against the sliding-window maximum of ``G`` (an upper bound of the fine scores below each coarse
   cell, as Cartographer's precomputation grids);
2. fine: the ``top_k`` coarse candidates, every fine cell under each, scored by the mean of
   ``G`` interpolated at the points;
3. refine: ``refine_iterations`` Levenberg-Marquardt steps on ``sum (1 - G(T p))^2`` with ``G``
   interpolated bicubically (sub-cell accuracy).

Shapes are static (grid size, window, angle count from the config), so one compile serves a log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float
from jaxslam.errors import ConfigError

__all__ = [
    "CorrelativeConfig",
    "CorrelativeParams",
    "LikelihoodGrid",
    "MatchResult",
    "likelihood_grid",
    "grid_lookup",
    "match_score",
    "correlative_search",
    "refine_pose",
    "correlative_match",
]


@dataclass(frozen=True)
class CorrelativeConfig:
    """Static configuration of the matcher.

    Attributes:
        resolution: grid cell in metres.
        grid_size: cells per side of the likelihood grid (square, centred on ``center``).
        linear_window: half-width of the translation search window, metres.
        angular_window: half-width of the rotation window, radians.
        angular_step: rotation step, radians.
        coarse_factor: coarse lattice spacing in cells (1 = exhaustive fine search).
        top_k: coarse candidates refined at the fine level.
        refine_iterations: Gauss-Newton steps (0 = none).
        blur_radius: half-width of the Gaussian blur kernel in cells.
    """

    resolution: float = 0.05
    grid_size: int = 512
    linear_window: float = 0.3
    angular_window: float = math.radians(10.0)
    angular_step: float = math.radians(0.5)
    coarse_factor: int = 4
    top_k: int = 8
    refine_iterations: int = 30
    blur_radius: int = 4

    def __post_init__(self):
        if self.resolution <= 0 or self.grid_size < 8 or self.angular_step <= 0:
            raise ConfigError("resolution and angular_step must be > 0 and grid_size >= 8")
        if self.linear_window < 0 or self.angular_window < 0:
            raise ConfigError("search windows must be >= 0")
        if self.coarse_factor < 1 or self.top_k < 1 or self.refine_iterations < 0:
            raise ConfigError("coarse_factor, top_k >= 1 and refine_iterations >= 0 required")

    @property
    def window_cells(self) -> int:
        return int(math.ceil(self.linear_window / self.resolution))

    @property
    def num_angles(self) -> int:
        return 2 * int(math.ceil(self.angular_window / self.angular_step)) + 1


class CorrelativeParams(NamedTuple):
    """Continuous parameters (array leaves, differentiable).

    Attributes:
        sigma: Gaussian smoothing of the likelihood field, metres.
        gain: squashing ``G = 1 - exp(-gain * blurred)``; a lone point's peak is ``1 - exp(-gain)``.
        damping: initial Levenberg-Marquardt damping of the refinement (times diag(H)).
        prior_translation, prior_rotation: weights (1/m, 1/rad) of the motion prior: the fine
            search ranks by ``mean G - (wt |dxy|)^2 - (wr dtheta)^2`` and the refinement adds the
            same terms, so a flat score (a corridor) does not slide the pose away from the prior
            (Olson's motion prior; Cartographer's translation/rotation weights). 0 disables.
    """

    sigma: Float[Array, ""]
    gain: Float[Array, ""]
    damping: Float[Array, ""]
    prior_translation: Float[Array, ""]
    prior_rotation: Float[Array, ""]

    @classmethod
    def default(cls, dtype=jnp.float32) -> CorrelativeParams:
        a = lambda v: jnp.asarray(v, dtype)  # noqa: E731
        return cls(a(0.05), a(0.3), a(0.01), a(0.5), a(0.5))


class LikelihoodGrid(NamedTuple):
    """Likelihood field ``values[ix, iy]`` of cell centres ``origin + (i + 0.5) * resolution``.

    Attributes:
        values: (G, G) likelihood in [0, 1).
        coarse: (G, G) sliding max of ``values`` over ``coarse_factor`` cells towards +x, +y.
        origin: (2,) world coordinates of the lower-left corner, metres.
    """

    values: Float[Array, "G G"]
    coarse: Float[Array, "G G"]
    origin: Float[Array, "2"]


class MatchResult(NamedTuple):
    """Result of :func:`correlative_match`.

    Attributes:
        pose: (3,) ``[x, y, theta]`` after refinement (world frame).
        search_pose: (3,) best candidate of the discrete search.
        score: mean likelihood of the scan points at ``pose`` (0..1).
        search_score: the same at ``search_pose``.
    """

    pose: Float[Array, "3"]
    search_pose: Float[Array, "3"]
    score: Float[Array, ""]
    search_score: Float[Array, ""]


def _gaussian_kernel(sigma_cells, radius: int, dtype):
    u = jnp.arange(-radius, radius + 1, dtype=dtype)
    k = jnp.exp(-0.5 * (u / sigma_cells) ** 2)
    return k / jnp.max(k)


def likelihood_grid(
    points: Float[Array, "M 2"],
    mask: Bool[Array, " M"],
    center: Float[Array, "2"],
    params: CorrelativeParams,
    config: CorrelativeConfig,
) -> LikelihoodGrid:
    """Build the likelihood field of target points (world frame, metres) around ``center``."""
    dtype = points.dtype
    G, res = config.grid_size, config.resolution
    # snap the origin to the global lattice so that grids built at different centres agree
    origin = jnp.floor(center / res) * res - 0.5 * G * res
    u = (points - origin) / res - 0.5  # continuous index of cell centres
    i0 = jnp.floor(u)
    f = u - i0
    i0 = i0.astype(jnp.int32)
    acc = jnp.zeros((G, G), dtype)
    for dx in (0, 1):  # bilinear splat keeps the sub-cell position of each point
        for dy in (0, 1):
            w = (f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1])
            ix, iy = i0[:, 0] + dx, i0[:, 1] + dy
            ok = mask & (ix >= 0) & (ix < G) & (iy >= 0) & (iy < G)
            acc = acc.at[jnp.clip(ix, 0, G - 1), jnp.clip(iy, 0, G - 1)].add(jnp.where(ok, w, 0.0))
    k = _gaussian_kernel(params.sigma / res, config.blur_radius, dtype)
    img = acc[None, None]
    dn = ("NCHW", "OIHW", "NCHW")
    img = jax.lax.conv_general_dilated(
        img, k[None, None, :, None], (1, 1), "SAME", dimension_numbers=dn
    )
    img = jax.lax.conv_general_dilated(
        img, k[None, None, None, :], (1, 1), "SAME", dimension_numbers=dn
    )
    values = 1.0 - jnp.exp(-params.gain * img[0, 0])
    c = config.coarse_factor
    padded = jnp.pad(values, ((0, c - 1), (0, c - 1)))
    # the c x c maximum as a maximum over c rows, then over c columns (the same values): XLA:CPU
    # runs a c x c window as c^2 comparisons per cell, 2.9x slower at c = 6 on a 512 grid
    rows = jax.lax.reduce_window(padded, -jnp.inf, jax.lax.max, (c, 1), (1, 1), "VALID")
    coarse = jax.lax.reduce_window(rows, -jnp.inf, jax.lax.max, (1, c), (1, 1), "VALID")
    return LikelihoodGrid(values, coarse, origin.astype(dtype))


def _transform(pose, points):
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = c * points[:, 0] - s * points[:, 1] + pose[0]
    y = s * points[:, 0] + c * points[:, 1] + pose[1]
    return jnp.stack([x, y], -1)


def _catmull_rom(t):
    t2, t3 = t * t, t * t * t
    return (
        0.5 * (-t3 + 2 * t2 - t),
        0.5 * (3 * t3 - 5 * t2 + 2),
        0.5 * (-3 * t3 + 4 * t2 + t),
        0.5 * (t3 - t2),
    )


def grid_lookup(
    grid: LikelihoodGrid, xy: Float[Array, "N 2"], resolution: float
) -> Float[Array, " N"]:
    """Bicubic (Catmull-Rom) interpolation of the likelihood at world points (0 outside the grid).

    Bicubic rather than bilinear so that the field is C1 and Gauss-Newton converges to sub-cell
    accuracy (Cartographer interpolates its grids the same way for Ceres).
    """
    G = grid.values.shape[0]
    u = (xy - grid.origin) / resolution - 0.5
    i0 = jnp.floor(u)
    f = u - i0
    i0 = i0.astype(jnp.int32)
    wx, wy = _catmull_rom(f[:, 0]), _catmull_rom(f[:, 1])
    out = 0.0
    for a in range(4):
        ix = i0[:, 0] + a - 1
        okx = (ix >= 0) & (ix < G)
        for b in range(4):
            iy = i0[:, 1] + b - 1
            ok = okx & (iy >= 0) & (iy < G)
            v = grid.values[jnp.clip(ix, 0, G - 1), jnp.clip(iy, 0, G - 1)]
            out = out + jnp.where(ok, wx[a] * wy[b] * v, 0.0)
    return out


def match_score(grid, points, mask, pose, config: CorrelativeConfig):
    """Mean interpolated likelihood of the valid scan points (laser frame) placed at ``pose``."""
    v = grid_lookup(grid, _transform(pose, points), config.resolution)
    n = jnp.maximum(jnp.sum(mask), 1)
    return jnp.sum(jnp.where(mask, v, 0.0)) / n


def _cells(grid, xy, resolution):
    G = grid.values.shape[0]
    return jnp.floor((xy - grid.origin) / resolution).astype(jnp.int32), G


def correlative_search(
    grid: LikelihoodGrid,
    points: Float[Array, "N 2"],
    mask: Bool[Array, " N"],
    prior: Float[Array, "3"],
    config: CorrelativeConfig,
    params: CorrelativeParams | None = None,
) -> tuple[Float[Array, "3"], Float[Array, ""]]:
    """Discrete coarse-to-fine search of the window around ``prior``; -> (best pose, its score)."""
    dtype = points.dtype
    if params is None:
        params = CorrelativeParams.default(dtype)._replace(
            prior_translation=jnp.zeros((), dtype), prior_rotation=jnp.zeros((), dtype)
        )
    res, c, W = config.resolution, config.coarse_factor, config.window_cells
    A = config.num_angles
    half = (A - 1) // 2
    thetas = prior[2] + config.angular_step * jnp.arange(-half, half + 1, dtype=dtype)
    n = jnp.maximum(jnp.sum(mask), 1).astype(dtype)

    def rotated_cells(theta):
        xy = _transform(jnp.stack([prior[0], prior[1], theta]), points)
        return _cells(grid, xy, res)[0]

    cells = jax.vmap(rotated_cells)(thetas)  # (A, N, 2)
    G = grid.values.shape[0]

    def score(table, cell, off):
        ix, iy = cell[:, 0] + off[0], cell[:, 1] + off[1]
        ok = mask & (ix >= 0) & (ix < G) & (iy >= 0) & (iy < G)
        v = table[jnp.clip(ix, 0, G - 1), jnp.clip(iy, 0, G - 1)]
        return jnp.sum(jnp.where(ok, v, 0.0)) / n

    lat = jnp.arange(-W, W + 1, c, dtype=jnp.int32)
    offs = jnp.stack(jnp.meshgrid(lat, lat, indexing="ij"), -1).reshape(-1, 2)  # (T, 2)
    coarse = jax.vmap(lambda cell: jax.vmap(lambda o: score(grid.coarse, cell, o))(offs))(cells)
    k = min(config.top_k, coarse.size)
    _, idx = jax.lax.top_k(coarse.reshape(-1), k)
    a_idx, t_idx = idx // offs.shape[0], idx % offs.shape[0]
    sub = jnp.arange(c, dtype=jnp.int32)
    sub = jnp.stack(jnp.meshgrid(sub, sub, indexing="ij"), -1).reshape(-1, 2)  # (c*c, 2)
    fine_offs = offs[t_idx][:, None, :] + sub[None]  # (k, c*c, 2)
    fine_offs = jnp.clip(fine_offs, -W, W)

    def fine_score(a, o):  # interpolated: the fine level ranks candidates below one cell apart
        pose = jnp.stack([prior[0] + o[0] * res, prior[1] + o[1] * res, thetas[a]])
        return match_score(grid, points, mask, pose, config) - _prior_cost(pose, prior, params)

    fine_offs_f = fine_offs.astype(dtype)
    fine = jax.vmap(lambda a, os: jax.vmap(lambda o: fine_score(a, o))(os))(a_idx, fine_offs_f)
    best = jnp.argmax(fine.reshape(-1))
    bk, bs = best // fine.shape[1], best % fine.shape[1]
    off = fine_offs[bk, bs].astype(dtype) * res
    pose = jnp.stack([prior[0] + off[0], prior[1] + off[1], thetas[a_idx[bk]]])
    return pose, fine[bk, bs]


def _prior_cost(pose, prior, params):
    d = pose - prior
    dt = jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2]))
    return (params.prior_translation**2) * (d[0] ** 2 + d[1] ** 2) + (
        params.prior_rotation * dt
    ) ** 2


def refine_pose(
    grid, points, mask, pose, params: CorrelativeParams, config: CorrelativeConfig, prior=None
):
    """Levenberg-Marquardt on ``mean_i (1 - G(T(pose) p_i))^2`` (Hector SLAM) plus the motion
    prior's terms around ``prior`` (default: the start pose), fixed iterations."""
    w = mask.astype(points.dtype) / jnp.sqrt(jnp.maximum(jnp.sum(mask), 1).astype(points.dtype))
    prior = pose if prior is None else prior

    def residual(p):
        r = w * (1.0 - grid_lookup(grid, _transform(p, points), config.resolution))
        d = p - prior
        dt = jnp.arctan2(jnp.sin(d[2]), jnp.cos(d[2]))
        extra = jnp.stack(
            [
                params.prior_translation * d[0],
                params.prior_translation * d[1],
                params.prior_rotation * dt,
            ]
        )
        return jnp.concatenate([r, extra])

    def body(carry, _):
        p, lam = carry
        r = residual(p)
        J = jax.jacfwd(residual)(p)  # (N, 3)
        H = J.T @ J
        g = J.T @ r
        # Marquardt's diagonal scaling: the theta column is ~range^2 larger than x, y
        D = jnp.diag(jnp.diagonal(H) + 1e-12)
        dp = -jnp.linalg.solve(H + lam * D, g)
        new = p + dp
        better = jnp.sum(residual(new) ** 2) < jnp.sum(r**2)
        # Levenberg-Marquardt schedule: relax the damping after a decrease, raise it otherwise
        lam = jnp.where(better, lam * 0.3, lam * 10.0)
        return (jnp.where(better, new, p), lam), None

    (out, _), _ = jax.lax.scan(body, (pose, params.damping), None, length=config.refine_iterations)
    return out


def correlative_match(
    grid: LikelihoodGrid,
    points: Float[Array, "N 2"],
    mask: Bool[Array, " N"],
    prior: Float[Array, "3"],
    params: CorrelativeParams,
    config: CorrelativeConfig,
) -> MatchResult:
    """Search the window around ``prior`` (world frame) and refine; scan points in the laser frame."""
    search_pose, search_score = correlative_search(grid, points, mask, prior, config, params)
    pose = refine_pose(grid, points, mask, search_pose, params, config, prior)
    return MatchResult(
        pose, search_pose, match_score(grid, points, mask, pose, config), search_score
    )
