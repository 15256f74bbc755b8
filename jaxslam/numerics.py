"""Small numerics shared by the kernels (one home, as optax's ``numerics``): gradient-safe
elementwise helpers, 2 x 2 inverses and :func:`symmetrize`.

The safe helpers use the double-``where`` pattern: the unsafe branch never sees the value that would make its
derivative infinite or NaN, so ``grad`` through a masked or empty input stays finite.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["safe_div", "safe_sqrt", "safe_norm", "inv2x2", "inv2x2_entries", "symmetrize"]


def symmetrize(P):
    """(P + P^T) / 2 over the last two axes."""
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def safe_div(a, b):
    """``a / b`` where ``b != 0``, else 0."""
    ok = b != 0
    return jnp.where(ok, a / jnp.where(ok, b, 1.0), 0.0)


def safe_sqrt(x):
    """``sqrt(x)`` for ``x > 0``, else 0 (gradient 0 there, not inf)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(d2):
    """Norm from a squared norm ``d2`` (same as :func:`safe_sqrt`; named for the reader)."""
    return safe_sqrt(d2)


def inv2x2(Z):
    """Inverse and determinant of a 2x2 matrix ``Z`` (no pivoting: for covariances)."""
    det = Z[0, 0] * Z[1, 1] - Z[0, 1] * Z[1, 0]
    return jnp.stack([jnp.stack([Z[1, 1], -Z[0, 1]]), jnp.stack([-Z[1, 0], Z[0, 0]])]) / det, det


def inv2x2_entries(a, b, c, d):
    """Inverse of batched 2x2 matrices given by their row-major entries, as entries."""
    det = a * d - b * c
    return d / det, -b / det, -c / det, a / det
