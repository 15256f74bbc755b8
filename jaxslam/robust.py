"""Robust kernels, one vocabulary for every estimator (pose-graph factors, ICP residuals).

Functions of the squared whitened error ``s = |U r|^2`` (ICP: the squared residual in m^2, ``k``
in metres). Each loss equals GTSAM's ``noiseModel.mEstimator.<Name>(k).loss(sqrt(s))`` and the IRLS
weight ``w = 2 d rho / d s`` its ``weight(sqrt(s))`` (tests check both against GTSAM and the weight
against autodiff of the loss):

- ``none``: ``s/2``; weight 1.
- ``huber`` (k): ``s/2`` for ``s <= k^2``, else ``k sqrt(s) - k^2/2``; weight ``min(1, k/sqrt(s))``.
- ``cauchy`` (k): ``k^2/2 log(1 + s/k^2)``; weight ``1 / (1 + s/k^2)``.
- ``geman_mcclure`` (alias ``gm``) (k): ``k^2 s / (2 (k^2 + s))``; weight ``(k^2 / (k^2 + s))^2``.
  This is also the closed form of *switchable constraints* (Suenderhauf & Protzel 2012) with a
  switch prior of weight ``k^2``: ``min_{w in [0,1]} 1/2 (w^2 s + k^2 (1 - w)^2)`` has the same
  minimiser in the poses.
- ``dcs`` dynamic covariance scaling (Agarwal et al. 2013, Phi = k): ``s/2`` for ``s <= k``, else
  ``k (3 s - k) / (2 (k + s))``; scaling ``min(1, 2k/(k+s))``, weight its square.

No sqrt, log or division sees zero in either branch (double-where), so gradients are finite at
``s = 0``. The kernel name is static (a Python string); an unknown one is a ``ConfigError``.
"""

from __future__ import annotations

import jax.numpy as jnp

from jaxslam.errors import ConfigError

__all__ = ["KERNELS", "canonical_kernel", "robust_loss", "robust_weight"]

KERNELS = ("none", "huber", "cauchy", "geman_mcclure", "dcs")
_ALIASES = {"gm": "geman_mcclure"}


def canonical_kernel(kernel: str) -> str:
    """The kernel's canonical name (``gm`` -> ``geman_mcclure``).

    Raises:
        ConfigError: an unknown kernel.
    """
    name = _ALIASES.get(kernel, kernel)
    if name not in KERNELS:
        raise ConfigError(f"unknown robust kernel {kernel!r}; choose from {KERNELS} (or 'gm')")
    return name


def robust_loss(kernel: str, s, k):
    """Loss ``rho(s)`` of the squared whitened error ``s`` (``s/2`` for ``"none"``)."""
    kernel = canonical_kernel(kernel)
    k = jnp.asarray(k, dtype=jnp.result_type(s))
    if kernel == "none":
        return 0.5 * s
    if kernel == "huber":
        big = s > k * k
        s_safe = jnp.where(big, s, k * k)
        return jnp.where(big, k * jnp.sqrt(s_safe) - 0.5 * k * k, 0.5 * s)
    if kernel == "cauchy":
        return 0.5 * k * k * jnp.log1p(s / (k * k))
    if kernel == "geman_mcclure":
        return 0.5 * k * k * s / (k * k + s)
    big = s > k  # dcs
    return jnp.where(big, k * (3.0 * s - k) / (2.0 * (k + s)), 0.5 * s)


def robust_weight(kernel: str, s, k):
    """IRLS weight ``2 d rho / d s`` in closed form (1 for ``"none"``)."""
    kernel = canonical_kernel(kernel)
    k = jnp.asarray(k, dtype=jnp.result_type(s))
    if kernel == "none":
        return jnp.ones_like(s)
    k2 = k * k
    if kernel == "huber":
        big = s > k2
        return jnp.where(big, k / jnp.sqrt(jnp.where(big, s, 1.0)), 1.0)
    if kernel == "cauchy":
        return 1.0 / (1.0 + s / k2)
    if kernel == "geman_mcclure":
        return (k2 / (k2 + s)) ** 2
    big = s > k  # dcs
    return jnp.where(big, 4.0 * k2 / jnp.square(k + jnp.where(big, s, k)), 1.0)
