"""Registration losses between two point sets: Chamfer distance and entropy-regularised EMD.

Both are differentiable in the points (and so in the network weights that moved them). Point
sets are padded arrays with optional masks (Chamfer); the EMD is for small, equal-weight clouds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float

__all__ = ["pairwise_sq_distances", "chamfer_distance", "sinkhorn_emd", "sinkhorn_plan"]


def pairwise_sq_distances(a: Float[Array, "N 3"], b: Float[Array, "M 3"]) -> Float[Array, "N M"]:
    """``|a_i - b_j|^2`` for all pairs (differences, not the expanded form, so no cancellation)."""
    d = a[:, None, :] - b[None, :, :]
    return jnp.sum(d * d, axis=-1)


def chamfer_distance(
    a: Float[Array, "N 3"],
    b: Float[Array, "M 3"],
    a_mask: Bool[Array, " N"] | None = None,
    b_mask: Bool[Array, " M"] | None = None,
) -> Float[Array, ""]:
    """Symmetric Chamfer distance: mean over ``a`` of the squared distance to the nearest point of
    ``b``, plus the same from ``b`` to ``a`` (squared distances: smooth where points coincide).
    """
    d2 = pairwise_sq_distances(a, b)
    big = jnp.asarray(jnp.finfo(d2.dtype).max / 4, d2.dtype)
    if a_mask is None:
        a_mask = jnp.ones(a.shape[0], bool)
    if b_mask is None:
        b_mask = jnp.ones(b.shape[0], bool)
    d2 = jnp.where(a_mask[:, None] & b_mask[None, :], d2, big)
    ab = jnp.where(a_mask, jnp.min(d2, axis=1), 0.0)
    ba = jnp.where(b_mask, jnp.min(d2, axis=0), 0.0)
    na = jnp.maximum(jnp.sum(a_mask), 1)
    nb = jnp.maximum(jnp.sum(b_mask), 1)
    return jnp.sum(ab) / na + jnp.sum(ba) / nb


def sinkhorn_plan(
    a: Float[Array, "N 3"], b: Float[Array, "M 3"], epsilon: float, iterations: int = 200
) -> Float[Array, "N M"]:
    """Entropy-regularised optimal transport plan between uniform weights on ``a`` and ``b``.

    Log-domain Sinkhorn iterations (Cuturi 2013; Peyre & Cuturi 2019, Alg. 4.2 in log form) on the
    squared-Euclidean cost; the plan's rows sum to 1/N and its columns to 1/M at convergence.
    ``epsilon`` is in the cost's units (squared length); small values approach exact EMD but need
    more iterations.
    """
    C = pairwise_sq_distances(a, b)
    n, m = C.shape
    log_mu = jnp.full((n,), -jnp.log(n), C.dtype)
    log_nu = jnp.full((m,), -jnp.log(m), C.dtype)
    eps = jnp.asarray(epsilon, C.dtype)

    def body(_, fg):
        f, g = fg
        f = eps * log_mu - eps * jax.nn.logsumexp((g[None, :] - C) / eps, axis=1)
        g = eps * log_nu - eps * jax.nn.logsumexp((f[:, None] - C) / eps, axis=0)
        return f, g

    f0 = jnp.zeros((n,), C.dtype)
    g0 = jnp.zeros((m,), C.dtype)
    f, g = jax.lax.fori_loop(0, iterations, body, (f0, g0))
    return jnp.exp((f[:, None] + g[None, :] - C) / eps)


def sinkhorn_emd(
    a: Float[Array, "N 3"], b: Float[Array, "M 3"], epsilon: float = 0.01, iterations: int = 200
) -> Float[Array, ""]:
    """Entropy-regularised earth mover's distance ``<P, C>`` (squared-Euclidean cost, uniform
    weights) with ``P`` from :func:`sinkhorn_plan`; tends to the exact EMD as ``epsilon`` -> 0.
    """
    P = sinkhorn_plan(a, b, epsilon, iterations)
    return jnp.sum(P * pairwise_sq_distances(a, b))
