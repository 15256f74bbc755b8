"""Fixed-capacity Gaussian mixtures: prune, merge, cap and state extraction with static shapes.

A mixture is ``J`` slots of (weight, mean, covariance) plus a boolean mask. Everything here runs
under ``jit``/``vmap``/``grad``: no data-dependent shapes; variable-size results are padded and
masked, and what does not fit is counted, never silently dropped.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int

__all__ = [
    "GaussianMixture",
    "Estimates",
    "empty_mixture",
    "merge_cap",
    "extract_states",
    "mixture_cardinality",
]


class GaussianMixture(NamedTuple):
    """A Gaussian-mixture intensity (PHD) with ``J`` slots.

    Attributes:
        weights: (J,) component weights (expected number of targets each); 0 where masked.
        means: (J, n) component means (state units, e.g. metres and metres/second).
        covs: (J, n, n) component covariances.
        mask: (J,) True for the slots in use.
    """

    weights: Float[Array, " J"]
    means: Float[Array, "J n"]
    covs: Float[Array, "J n n"]
    mask: Bool[Array, " J"]


def empty_mixture(capacity: int, dim: int, dtype=jnp.float32) -> GaussianMixture:
    """A mixture with ``capacity`` unused slots (identity covariances so inverses stay finite)."""
    return GaussianMixture(
        weights=jnp.zeros((capacity,), dtype),
        means=jnp.zeros((capacity, dim), dtype),
        covs=jnp.broadcast_to(jnp.eye(dim, dtype=dtype), (capacity, dim, dim)),
        mask=jnp.zeros((capacity,), bool),
    )


def mixture_cardinality(mix: GaussianMixture) -> Float[Array, ""]:
    """Expected number of targets: the sum of the weights in use."""
    return jnp.sum(jnp.where(mix.mask, mix.weights, 0.0))


def merge_cap(
    weights: Float[Array, " K"],
    means: Float[Array, "K n"],
    covs: Float[Array, "K n n"],
    mask: Bool[Array, " K"],
    merge_threshold: float,
    max_components: int,
    max_weight: float = float("inf"),
) -> tuple[GaussianMixture, Int[Array, ""]]:
    """Vo & Ma (2006) Table II merging on ``K`` candidates, then the ``max_components`` largest.

    Repeatedly takes the heaviest remaining component ``j`` and merges every remaining ``i`` with
    ``(m_i - m_j)^T P_i^-1 (m_i - m_j) <= U`` into one moment-matched component. Pruning is done by
    the caller (it sets ``mask``).

    Args:
        weights, means, covs, mask: the candidate components (already pruned: mask False for the
            ones below the pruning threshold).
        merge_threshold: U, on the squared Mahalanobis distance (dimensionless).
        max_components: J_max, the capacity of the returned mixture.
        max_weight: clip merged weights at this value (inf: the paper; Stone Soup uses 1).

    Returns:
        The merged mixture with ``max_components`` slots (heaviest first) and the number of merged
        components that did not fit in it (dropped by the cap, as in the paper).
    """
    K, n = means.shape
    dtype = weights.dtype
    # merge decisions (discrete) on stop-gradient values; moments below are differentiable
    ws = jax.lax.stop_gradient(weights)
    ms = jax.lax.stop_gradient(means)
    Pinv = jnp.linalg.inv(
        jnp.where(mask[:, None, None], jax.lax.stop_gradient(covs), jnp.eye(n, dtype=dtype))
    )
    neg = jnp.asarray(-jnp.inf, dtype)

    def cond(c):
        remaining, _, count = c
        return jnp.any(remaining) & (count < K)

    def body(c):
        remaining, label, count = c
        j = jnp.argmax(jnp.where(remaining, ws, neg))
        d = ms - ms[j]
        d2 = jnp.einsum("ki,kij,kj->k", d, Pinv, d)
        L = remaining & (d2 <= merge_threshold)
        return remaining & ~L, jnp.where(L, count, label), count + 1

    init = (mask, jnp.full((K,), -1, jnp.int32), jnp.asarray(0, jnp.int32))
    _, label, count = jax.lax.while_loop(cond, body, init)
    A = (label[None, :] == jnp.arange(K, dtype=jnp.int32)[:, None]).astype(dtype)  # (out, in)
    wl = jnp.where(label >= 0, weights, 0.0)
    ow = A @ wl
    wsafe0 = jnp.where(ow > 0, ow, 1.0)
    if max_weight != float("inf"):
        ow = jnp.minimum(ow, max_weight)
    om = (A @ (wl[:, None] * means)) / wsafe0[:, None]
    dm = om[jnp.clip(label, 0, K - 1)] - means
    spread = covs + dm[:, :, None] * dm[:, None, :]
    oP = jnp.einsum("ok,kij->oij", A, wl[:, None, None] * spread) / wsafe0[:, None, None]
    used = jnp.arange(K) < count
    key = jnp.where(used, ow, neg)
    J = min(max_components, K)
    _, idx = jax.lax.top_k(key, J)
    out_mask = used[idx]
    mix = GaussianMixture(
        weights=jnp.where(out_mask, ow[idx], 0.0),
        means=om[idx],
        covs=jnp.where(out_mask[:, None, None], oP[idx], jnp.eye(n, dtype=dtype)),
        mask=out_mask,
    )
    if J < max_components:  # pad to the requested capacity
        pad = empty_mixture(max_components - J, n, dtype)
        mix = GaussianMixture(*(jnp.concatenate([a, b]) for a, b in zip(mix, pad, strict=True)))
    dropped = jnp.maximum(count - J, 0)
    return mix, dropped


class Estimates(NamedTuple):
    """Extracted target states (padded).

    Attributes:
        states: (E, n) estimated states.
        mask: (E,) True for real estimates.
        count: number of estimates wanted (may exceed E; then ``overflow`` > 0).
        overflow: estimates that did not fit in E slots.
    """

    states: Float[Array, "E n"]
    mask: Bool[Array, " E"]
    count: Int[Array, ""]
    overflow: Int[Array, ""]


def extract_states(mix: GaussianMixture, max_estimates: int, threshold: float = 0.5) -> Estimates:
    """Vo & Ma Table III: each component with weight > threshold gives round(weight) estimates.

    Args:
        mix: the posterior mixture.
        max_estimates: E, capacity of the output.
        threshold: weight threshold (0.5 in the paper).

    Returns:
        Estimates with ``max_estimates`` slots, heaviest components first.
    """
    w = jnp.where(mix.mask, jax.lax.stop_gradient(mix.weights), 0.0)
    mult = jnp.where(w > threshold, jnp.maximum(jnp.round(w), 1.0), 0.0).astype(jnp.int32)
    order = jnp.argsort(-w, stable=True)
    mult_o = mult[order]
    csum = jnp.cumsum(mult_o)
    total = csum[-1]
    slots = jnp.arange(max_estimates)
    comp = jnp.searchsorted(csum, slots, side="right")
    comp = jnp.clip(comp, 0, w.shape[0] - 1)
    states = mix.means[order[comp]]
    emask = slots < total
    states = jnp.where(emask[:, None], states, 0.0)
    return Estimates(states, emask, total, jnp.maximum(total - max_estimates, 0))
