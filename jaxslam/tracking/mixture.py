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
from jaxslam.errors import ConfigError
from jaxslam.numerics import inv2x2_entries
from jaxslam.tracking._merging import ranks, running_groups, table2_groups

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


def _mm2(x, y):
    """Product of 2x2 matrices given as (a, b, c, d) tuples of arrays (row-major)."""
    return (
        x[0] * y[0] + x[1] * y[2],
        x[0] * y[1] + x[1] * y[3],
        x[2] * y[0] + x[3] * y[2],
        x[2] * y[1] + x[3] * y[3],
    )


def spd_inverse(P: Float[Array, "... n n"]) -> Float[Array, "... n n"]:
    """Inverse of symmetric positive-definite matrices; 2x2 and 4x4 in closed form (block
    inverse through the Schur complement), elementwise over the batch: on the CPU, batched
    LAPACK inverses of a hundred 4x4 covariances cost more than the rest of a merge step."""
    n = P.shape[-1]
    if n == 2:
        i = inv2x2_entries(P[..., 0, 0], P[..., 0, 1], P[..., 1, 0], P[..., 1, 1])
        return jnp.stack([jnp.stack(i[:2], -1), jnp.stack(i[2:], -1)], -2)
    if n != 4:
        return jnp.linalg.inv(P)
    blk = lambda r, c: (P[..., r, c], P[..., r, c + 1], P[..., r + 1, c], P[..., r + 1, c + 1])  # noqa: E731
    A, B, C, D = blk(0, 0), blk(0, 2), blk(2, 0), blk(2, 2)
    Ai = inv2x2_entries(*A)
    AiB = _mm2(Ai, B)
    CAi = _mm2(C, Ai)
    Sc = tuple(d - e for d, e in zip(D, _mm2(C, AiB), strict=True))  # Schur complement D - C A^-1 B
    Si = inv2x2_entries(*Sc)
    tr = tuple(-e for e in _mm2(AiB, Si))  # -A^-1 B S^-1
    bl = tuple(-e for e in _mm2(Si, CAi))  # -S^-1 C A^-1
    tl = tuple(a + e for a, e in zip(Ai, _mm2(_mm2(AiB, Si), CAi), strict=True))
    rows = [
        [tl[0], tl[1], tr[0], tr[1]],
        [tl[2], tl[3], tr[2], tr[3]],
        [bl[0], bl[1], Si[0], Si[1]],
        [bl[2], bl[3], Si[2], Si[3]],
    ]
    return jnp.stack([jnp.stack(r, -1) for r in rows], -2)


def merge_cap(
    weights: Float[Array, " K"],
    means: Float[Array, "K n"],
    covs: Float[Array, "K n n"],
    mask: Bool[Array, " K"],
    merge_threshold: float,
    max_components: int,
    max_weight: float = float("inf"),
    rule: str = "table2",
) -> tuple[GaussianMixture, Int[Array, ""]]:
    """Merging of ``K`` candidates (Vo & Ma 2006 Table II, or Stone Soup's rule), then the
    ``max_components`` largest.

    ``rule="table2"`` (the paper): repeatedly take the heaviest remaining component ``j`` and
    merge every remaining ``i`` with ``(m_i - m_j)^T P_i^-1 (m_i - m_j) <= U`` into one
    moment-matched component.

    ``rule="running"`` (Stone Soup's ``GaussianMixtureReducer``): take the heaviest remaining
    component as the running merged component, then go through the remaining ones from the
    lightest up and merge each ``i`` with ``(m_i - m)^T P_i^-1 (m_i - m) < U``, ``m`` the mean
    of the running component so far, by a pairwise moment update whose weight is clipped at
    ``max_weight`` after every pair. The result differs from Table II when the merged mean
    moves away from the head's during a merge.

    Pruning is done by the caller (it sets ``mask``). The merge decisions are taken on values
    with the gradient stopped; the merged moments are differentiable in the inputs.

    Args:
        weights, means, covs, mask: the candidate components (already pruned: mask False for the
            ones below the pruning threshold).
        merge_threshold: U, on the squared Mahalanobis distance (dimensionless).
        max_components: J_max, the capacity of the returned mixture.
        max_weight: clip merged weights at this value (inf: the paper; Stone Soup uses 1).
        rule: ``"table2"`` or ``"running"`` (see above).

    Returns:
        The merged mixture with ``max_components`` slots, the slots in use first, in merging
        order (heads by decreasing weight; if more than ``max_components`` were merged, the
        heaviest ones, heaviest first), and the number of merged components that did not fit
        (dropped by the cap, as in the paper).
    """
    K, n = means.shape
    dtype = weights.dtype
    # merge decisions (discrete) on stop-gradient values; moments below are differentiable
    ws = jax.lax.stop_gradient(weights)
    ms = jax.lax.stop_gradient(means)
    Pinv = spd_inverse(
        jnp.where(mask[:, None, None], jax.lax.stop_gradient(covs), jnp.eye(n, dtype=dtype))
    )
    neg = jnp.asarray(-jnp.inf, dtype)

    if rule == "table2":
        code, count = table2_groups(ws, ms, Pinv, mask, merge_threshold)
        label = jnp.where(code >= 0, code // K, -1)
        ref = jnp.where(code >= 0, code % K, 0)
        coef = None
    elif rule == "running":
        label, ref, coef, count = running_groups(
            ws, ms, Pinv, mask, merge_threshold, max_weight, weights
        )
    else:
        raise ConfigError(f"merge rule must be 'table2' or 'running', got {rule!r}")

    # moments of each merged group about its head, summed by one scatter-add
    # (``coef``: each member's share of the merged moments when it is not w_i / sum w)
    merged = label >= 0
    wl = jnp.where(merged, weights, 0.0)
    a = wl if coef is None else coef
    mref = means[ref]
    dm = means - mref
    spread = covs + dm[:, :, None] * dm[:, None, :]
    cols = [wl[:, None]] + ([] if coef is None else [a[:, None]])
    o = len(cols)
    vals = jnp.concatenate(
        cols + [a[:, None] * mref, a[:, None] * dm, a[:, None] * spread.reshape(K, n * n)], axis=1
    )
    sums = jnp.zeros_like(vals).at[jnp.where(merged, label, K)].add(vals, mode="drop")
    ow = sums[:, 0]
    asum = sums[:, o - 1]
    asafe = jnp.where(asum > 0, asum, 1.0)
    delta = sums[:, o + n : o + 2 * n] / asafe[:, None]  # merged mean minus the head's mean
    om = sums[:, o : o + n] / asafe[:, None] + delta
    oP = (
        sums[:, o + 2 * n :].reshape(K, n, n) / asafe[:, None, None]
        - delta[:, :, None] * delta[:, None, :]
    )
    if max_weight != float("inf"):
        ow = jnp.minimum(ow, max_weight)
    used = jnp.arange(K) < count
    # outputs are in merging order (heads by decreasing weight); only when more than J were
    # merged, the J heaviest are kept, heaviest first (ties: lower slot, as lax.top_k), by ranks
    # from pairwise comparisons (a sort of K keys costs several times more here)
    J = min(max_components, K)
    if J < K:
        idx = jax.lax.cond(
            count > J,
            lambda: (
                jnp.zeros((J,), jnp.int32)
                .at[ranks(jnp.where(used, ow, neg))]
                .set(jnp.arange(K, dtype=jnp.int32), mode="drop")
            ),
            lambda: jnp.arange(J, dtype=jnp.int32),
        )
    else:
        idx = jnp.arange(K, dtype=jnp.int32)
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
    J = w.shape[0]
    order = jnp.zeros((J,), jnp.int32).at[ranks(w)].set(jnp.arange(J, dtype=jnp.int32))
    mult_o = mult[order]
    csum = jnp.cumsum(mult_o)
    total = csum[-1]
    slots = jnp.arange(max_estimates)
    comp = jnp.searchsorted(csum, slots, side="right", method="compare_all")  # tiny: no loop
    comp = jnp.clip(comp, 0, w.shape[0] - 1)
    states = mix.means[order[comp]]
    emask = slots < total
    states = jnp.where(emask[:, None], states, 0.0)
    return Estimates(states, emask, total, jnp.maximum(total - max_estimates, 0))
