"""Multi-object metrics with fixed capacities: OSPA (Schuhmacher et al. 2008) and GOSPA
(Rahmathullah et al. 2017, alpha = 2), with an exact Hungarian solver for the assignment.

All functions take padded point sets with masks and run under ``jit``/``vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int

__all__ = ["hungarian", "ospa", "gospa", "OSPAResult", "GOSPAResult", "cardinality_error"]


def hungarian(cost: Float[Array, "K K"]) -> tuple[Int[Array, " K"], Float[Array, ""]]:
    """Minimum-cost perfect assignment of a square cost matrix (Kuhn-Munkres / Jonker-Volgenant
    shortest augmenting paths, O(K^3), exact).

    K rows are added one at a time; each augmenting-path search is a ``while_loop`` of at most
    K + 1 vectorised steps, so the work is bounded under ``vmap`` (an auction's iteration count
    blows up on the zero-cost ties that padding creates). No gradient flows through it.

    Args:
        cost: (K, K) costs (any units).

    Returns:
        (column assigned to each row, total cost).
    """
    K = cost.shape[0]
    dtype = cost.dtype
    a = jnp.zeros((K + 1, K + 1), dtype).at[1:, 1:].set(jax.lax.stop_gradient(cost))
    big = jnp.asarray(jnp.finfo(dtype).max / 4, dtype)

    def add_row(i, c):
        u, v, p, way = c
        p = p.at[0].set(jnp.asarray(i, jnp.int32))
        minv = jnp.full((K + 1,), big, dtype)
        used = jnp.zeros((K + 1,), bool)

        def cond(s):
            _, _, _, _, _, j0, it = s
            return (s[2][j0] != 0) & (it <= K)

        def body(s):
            u, v, p, way, minv_used, j0, it = s
            minv, used = minv_used
            used = used.at[j0].set(True)
            i0 = p[j0]
            cur = a[i0] - u[i0] - v
            better = (~used) & (cur < minv)
            minv = jnp.where(better, cur, minv)
            way = jnp.where(better, j0, way)
            cand = jnp.where(used, big, minv)
            j1 = jnp.argmin(cand).astype(jnp.int32)
            delta = cand[j1]
            u = u.at[jnp.where(used, p, K + 1)].add(delta, mode="drop")
            v = jnp.where(used, v - delta, v)
            minv = jnp.where(used, minv, minv - delta)
            return u, v, p, way, (minv, used), j1, it + 1

        s = (u, v, p, way, (minv, used), jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))
        # first iteration always runs (do-while): p[0] = i != 0
        u, v, p, way, _, j0, _ = jax.lax.while_loop(cond, body, s)

        def acond(s):
            return s[1] != 0

        def abody(s):
            p, j0 = s
            j1 = way[j0]
            return p.at[j0].set(p[j1]), j1

        p, _ = jax.lax.while_loop(acond, abody, (p, j0))
        return u, v, p, way

    init = (
        jnp.zeros((K + 1,), dtype),
        jnp.zeros((K + 1,), dtype),
        jnp.zeros((K + 1,), jnp.int32),
        jnp.zeros((K + 1,), jnp.int32),
    )
    _, _, p, _ = jax.lax.fori_loop(1, K + 1, add_row, init)
    # p[j] = row of column j (1-based); invert
    row_of_col = p[1:] - 1
    assigned = jnp.zeros((K,), jnp.int32).at[row_of_col].set(jnp.arange(K, dtype=jnp.int32))
    total = jnp.sum(cost[jnp.arange(K), assigned])
    return assigned, total


def _pad_cost(X, Xmask, Y, Ymask, c, p, unmatched):
    K = max(X.shape[0], Y.shape[0])
    dtype = X.dtype
    Xp = jnp.zeros((K, X.shape[1]), dtype).at[: X.shape[0]].set(X)
    Yp = jnp.zeros((K, Y.shape[1]), dtype).at[: Y.shape[0]].set(Y)
    xm = jnp.zeros((K,), bool).at[: X.shape[0]].set(Xmask)
    ym = jnp.zeros((K,), bool).at[: Y.shape[0]].set(Ymask)
    d2 = jnp.sum((Xp[:, None, :] - Yp[None, :, :]) ** 2, -1)
    d = jnp.sqrt(jnp.maximum(d2, 0.0))
    dc = jnp.minimum(d, c) ** p
    both = xm[:, None] & ym[None, :]
    one = xm[:, None] ^ ym[None, :]
    cost = jnp.where(both, dc, jnp.where(one, unmatched, 0.0))
    return cost, xm, ym


class OSPAResult(NamedTuple):
    """OSPA distance and its parts (m): ``ospa^p = localisation^p + cardinality^p``."""

    ospa: Float[Array, ""]
    localisation: Float[Array, ""]
    cardinality: Float[Array, ""]


def ospa(
    X: Float[Array, "Nx d"],
    Xmask: Bool[Array, " Nx"],
    Y: Float[Array, "Ny d"],
    Ymask: Bool[Array, " Ny"],
    p: float = 1.0,
    c: float = 100.0,
) -> OSPAResult:
    """OSPA metric of order ``p`` and cut-off ``c`` between two padded point sets.

    Args:
        X, Y: point sets (same units as ``c``, e.g. metres); Xmask, Ymask: real points.
        p: order (>= 1). c: cut-off.

    Returns:
        OSPAResult; 0 when both sets are empty.
    """
    dtype = X.dtype
    cp = jnp.asarray(c, dtype) ** p
    cost, xm, ym = _pad_cost(X, Xmask, Y, Ymask, c, p, cp)
    _, total = hungarian(cost)
    m, n = jnp.sum(xm), jnp.sum(ym)
    nmax = jnp.maximum(jnp.maximum(m, n), 1).astype(dtype)
    card = cp * jnp.abs(n - m).astype(dtype)
    loc = jnp.maximum(total - card, 0.0)
    f = lambda v: (v / nmax) ** (1.0 / p)  # noqa: E731
    return OSPAResult(f(total), f(loc), f(card))


class GOSPAResult(NamedTuple):
    """GOSPA (alpha = 2) and its parts: localisation^p + (c^p / 2)(missed + false) = gospa^p."""

    gospa: Float[Array, ""]
    localisation: Float[Array, ""]
    missed: Float[Array, ""]
    false: Float[Array, ""]


def gospa(
    X: Float[Array, "Nx d"],
    Xmask: Bool[Array, " Nx"],
    Y: Float[Array, "Ny d"],
    Ymask: Bool[Array, " Ny"],
    p: float = 1.0,
    c: float = 100.0,
) -> GOSPAResult:
    """GOSPA metric with alpha = 2 between the truth ``X`` and the estimates ``Y``.

    Returns:
        GOSPAResult: the metric, the localisation part ``(sum d^p over assigned pairs)^(1/p)``,
        the number of missed (truth unassigned) and false (estimate unassigned) objects.
    """
    dtype = X.dtype
    cp = jnp.asarray(c, dtype) ** p
    cost, xm, ym = _pad_cost(X, Xmask, Y, Ymask, c, p, cp / 2)
    assigned, total = hungarian(cost)
    K = cost.shape[0]
    ar = jnp.arange(K)
    cols = jnp.clip(assigned, 0, K - 1)
    d = cost[ar, cols]
    paired = xm & ym[cols] & (d < cp)
    loc = jnp.sum(jnp.where(paired, d, 0.0))
    n_pair = jnp.sum(paired)
    missed = (jnp.sum(xm) - n_pair).astype(dtype)
    false = (jnp.sum(ym) - n_pair).astype(dtype)
    return GOSPAResult(total ** (1.0 / p), loc ** (1.0 / p), missed, false)


def cardinality_error(n_est: Int[Array, ...], n_true: Int[Array, ...]) -> Float[Array, ...]:
    """|n_est - n_true| (targets)."""
    return jnp.abs(n_est - n_true).astype(jnp.float32)
