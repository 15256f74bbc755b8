"""Runs split into equal parts, so that one compiled program serves every part (shared by the
EKF-SLAM and tracking Monte Carlo pipelines)."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["equal_groups", "equal_parts"]


def equal_groups(n: int, batch_size: int) -> tuple[int, int]:
    """(number of groups, items per group) for ``n`` items in groups of at most ``batch_size``,
    the groups equal (the last padded)."""
    n_groups = -(-n // batch_size)
    return n_groups, -(-n // n_groups)


def equal_parts(keys, n_parts: int, multiple: int = 1) -> list:
    """``keys`` split into ``n_parts`` parts of equal length (a multiple of ``multiple``), the last
    padded with copies of the last key (so that one compiled program runs every part, and
    ``lax.map`` in chunks of ``multiple`` has no remainder to compile a second body for); the
    caller drops the padding."""
    n = keys.shape[0]
    size = -(-n // n_parts)
    size = -(-size // multiple) * multiple
    pad = size * n_parts - n
    if pad:
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
    return [keys[i * size : (i + 1) * size] for i in range(n_parts)]
