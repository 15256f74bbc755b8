"""Robust kernels for loop closures, as functions of the squared whitened error ``s = |U r|^2``.

Each loss equals GTSAM's ``noiseModel.mEstimator.<Name>(k).loss(sqrt(s))`` and the IRLS weight
``w = 2 d rho / d s`` equals its ``weight(sqrt(s))`` (tests check both against GTSAM), so a robust
graph here has the same error as the same graph in GTSAM:

- ``huber`` (k): ``s/2`` for ``s <= k^2``, else ``k sqrt(s) - k^2/2``.
- ``cauchy`` (k): ``k^2/2 log(1 + s/k^2)``.
- ``gm`` Geman-McClure (k): ``k^2 s / (2 (k^2 + s))``. This is also the closed form of
  *switchable constraints* (Suenderhauf & Protzel 2012) with a switch prior of weight ``k^2``:
  ``min_{w in [0,1]} 1/2 (w^2 s + k^2 (1 - w)^2)`` has the same minimiser in the poses.
- ``dcs`` dynamic covariance scaling (Agarwal et al. 2013, Phi = k): ``s/2`` for ``s <= k``,
  else ``k (3 s - k) / (2 (k + s))``; scaling ``min(1, 2k/(k+s))``, weight its square.

No sqrt, log or division sees zero in either branch (double-where), so gradients are finite at
``s = 0``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["KERNELS", "robust_loss", "robust_weight"]

KERNELS = ("none", "huber", "cauchy", "gm", "dcs")


def robust_loss(kernel: str, s, k):
    """Loss ``rho(s)`` of squared whitened error ``s`` (``s/2`` for ``kernel="none"``)."""
    k = jnp.asarray(k, dtype=s.dtype)
    if kernel == "none":
        return 0.5 * s
    if kernel == "huber":
        big = s > k * k
        s_safe = jnp.where(big, s, k * k)
        return jnp.where(big, k * jnp.sqrt(s_safe) - 0.5 * k * k, 0.5 * s)
    if kernel == "cauchy":
        return 0.5 * k * k * jnp.log1p(s / (k * k))
    if kernel == "gm":
        return 0.5 * k * k * s / (k * k + s)
    if kernel == "dcs":
        big = s > k
        return jnp.where(big, k * (3.0 * s - k) / (2.0 * (k + s)), 0.5 * s)
    raise ValueError(f"unknown robust kernel {kernel!r}; choose from {KERNELS}")


def robust_weight(kernel: str, s, k):
    """IRLS weight ``2 d rho / d s`` (1 for ``"none"``)."""
    if kernel == "none":
        return jnp.ones_like(s)
    g = jax.grad(lambda t: robust_loss(kernel, t, k))
    flat = jnp.reshape(s, (-1,))
    return 2.0 * jnp.reshape(jax.vmap(g)(flat), jnp.shape(s))
