"""Voxel-grid downsampling with a fixed output capacity (2D or 3D), inside JAX."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int

__all__ = ["Downsampled", "voxel_downsample"]


class Downsampled(NamedTuple):
    """Result of :func:`voxel_downsample`.

    Attributes:
        points: (C, d) centroid of the valid input points of each occupied voxel (same frame and
            units as the input); zeros where ``mask`` is False.
        mask: (C,) True for the occupied voxels kept.
        num_voxels: number of occupied voxels; when it exceeds C, the voxels after the first C
            (in lexicographic cell order) were dropped.
    """

    points: Float[Array, "C d"]
    mask: Bool[Array, " C"]
    num_voxels: Int[Array, ""]


def voxel_downsample(
    points: Float[Array, "N d"],
    mask: Bool[Array, " N"] | None,
    voxel_size: float | Float[Array, ""],
    capacity: int,
) -> Downsampled:
    """Average the valid points of each voxel ``floor(p / voxel_size)``.

    Args:
        points: (N, d) points (metres), d = 2 or 3.
        mask: (N,) valid points (None: all valid).
        voxel_size: voxel edge (metres).
        capacity: static number of output slots C.

    Returns:
        :class:`Downsampled`, sorted by voxel cell (lexicographic), dtype of ``points``.
        Differentiable with respect to ``points`` (the voxel assignment is piecewise constant).
    """
    n, d = points.shape
    if mask is None:
        mask = jnp.ones((n,), bool)
    cells = jnp.floor(jax.lax.stop_gradient(points) / voxel_size).astype(jnp.int32)
    keys = tuple(cells[:, k] for k in reversed(range(d))) + (~mask,)
    order = jnp.lexsort(keys)
    cs = cells[order]
    ms = mask[order]
    new = jnp.concatenate([jnp.ones((1,), bool), jnp.any(cs[1:] != cs[:-1], axis=-1)])
    seg = jnp.cumsum(new.astype(jnp.int32)) - 1
    num = jnp.sum(jnp.where(ms, new, False).astype(jnp.int32))
    seg = jnp.where(ms, seg, capacity)
    ps = points[order]
    sums = jax.ops.segment_sum(ps, seg, num_segments=capacity + 1)[:capacity]
    counts = jax.ops.segment_sum(ms.astype(points.dtype), seg, num_segments=capacity + 1)[:capacity]
    ok = counts > 0
    cent = sums / jnp.where(ok, counts, 1.0)[:, None]
    return Downsampled(jnp.where(ok[:, None], cent, 0.0), ok, num)
