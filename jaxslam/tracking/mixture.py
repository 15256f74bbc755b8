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
        code, count = _table2_groups(ws, ms, Pinv, mask, merge_threshold)
        label = jnp.where(code >= 0, code // K, -1)
        ref = jnp.where(code >= 0, code % K, 0)
        coef = None
    elif rule == "running":
        label, ref, coef, count = _running_groups(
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
                .at[_ranks(jnp.where(used, ow, neg))]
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


def _heaviest(ws, avail, iota):
    """(weight, index) of the heaviest available candidate (ties: lower index) by one variadic
    max/argmax reduction; weight -inf when none is available."""
    K = ws.shape[0]
    neg = jnp.asarray(-jnp.inf, ws.dtype)
    return jax.lax.reduce(
        (jnp.where(avail, ws, neg), iota),
        (neg, jnp.asarray(K, jnp.int32)),
        lambda x, y: (
            jnp.where(y[0] > x[0], y[0], x[0]),
            jnp.where((y[0] > x[0]) | ((y[0] == x[0]) & (y[1] < x[1])), y[1], x[1]),
        ),
        (0,),
    )


def _mahal2(d, Pinv):
    # written out: as an einsum this is a batched tiny dot, slow on the CPU in a loop
    n = d.shape[-1]
    return sum(d[:, a] * Pinv[:, a, b] * d[:, b] for a in range(n) for b in range(n))


def _table2_groups(ws, ms, Pinv, mask, U):
    """Table II merge decisions: per candidate ``label * K + head`` (-1: not merged) and the
    number of merged components.

    One pass per merged component, with as few kernels as possible (each launch costs more than
    its K elements here; passes that examine several heads at once measured slower): the carry
    is one code per candidate, -1 while it remains, else ``label * K + head`` (its output slot
    and its head: the moments are taken about the head, so the spread needs no cancelling
    difference of large second moments), plus the next head and its weight."""
    K = ws.shape[0]
    iota = jnp.arange(K, dtype=jnp.int32)
    neg = jnp.asarray(-jnp.inf, ws.dtype)

    def body(c):
        code, count, _, j = c
        d2 = _mahal2(ms - ms[j], Pinv)
        # the head itself always leaves (even with a NaN distance), so at most K passes
        take = mask & (code < 0) & ((d2 <= U) | (iota == j))
        code = jnp.where(take, count * K + j, code)
        wmax, jn = _heaviest(ws, mask & (code < 0), iota)
        return code, count + 1, wmax, jn

    code0 = jnp.full((K,), -1, jnp.int32)
    wmax0, j0 = _heaviest(ws, mask, iota)
    code, count, _, _ = jax.lax.while_loop(
        lambda c: c[2] > neg, body, (code0, jnp.asarray(0, jnp.int32), wmax0, j0)
    )
    return code, count


def _running_groups(ws, ms, Pinv, mask, U, cap, weights):
    """Stone Soup's merge decisions and each member's share of its merged moments.

    One loop pass per merged candidate and per head: the first remaining candidate (lightest
    first) after the last one merged whose distance to the running mean is below ``U`` joins
    the running component; when there is none, the group ends and the heaviest remaining one
    starts the next.

    Member t of a group (in merging order, the head t = 0) enters with r_t = W / (W + w_t), W
    the running (clipped) weight before it; pairwise moment matching is moment matching of the
    whole group with shares (1 - r_t) prod_{s > t} r_s = q_t R_L, with R_t = prod_{s <= t} r_s
    and q_t = (1 - r_t) / R_t = w_t / (W R_{t-1}) (q = 1 for the head). The shares are
    differentiable in ``weights`` (``_running_shares``).

    The loop carries two float arrays so that a pass is a handful of kernels (each launch costs
    more than the work here): per candidate [q (for a head R_L, written when its group ends),
    output slot (heads), head (-1 while it remains), merging order], and the running state [mean,
    weight, R, position of the last candidate merged, head, count, order] (small integers are
    exact in floats). No expensive scalar is shared by two consumers (XLA would give it a
    kernel of its own).

    Returns:
        (label, head, coef, count): output slot and head of each candidate (-1 / 0 when not
        merged), its share of the merged mean and covariance, and the number of merged
        components.
    """
    K, n = ms.shape
    dtype = ws.dtype
    iota = jnp.arange(K, dtype=jnp.int32)
    fi = iota.astype(dtype)
    # ascending-weight position of each candidate (ties: higher index first, so that the
    # heaviest, the last position, is the lower index as in Table II); unused ones lowest
    rank = ((K - 1) - _ranks(jnp.where(mask, ws, -jnp.inf))).astype(dtype)
    # running state: mean, weight, R, position, head, count, order, loop flag, then what the
    # per-candidate update reads (so that it reads only the new state: no copy of the old one)
    N_W, N_R, N_P, N_J, N_C, N_S, N_F = n, n + 1, n + 2, n + 3, n + 4, n + 5, n + 6
    N_Q, N_I, N_JP, N_RP, N_SP = n + 7, n + 8, n + 9, n + 10, n + 11
    S = n + 12
    # (K, S): mean, weight, then zeros -- a row in the layout of the running state
    table = jnp.concatenate([ms, ws[:, None], jnp.zeros((K, S - n - 1), dtype)], axis=1)
    capv = jnp.asarray(cap, dtype)
    fK = jnp.asarray(K, dtype)
    col = jnp.arange(4)
    e = jnp.arange(S)

    def pick(*pairs):
        # the state element by element: pick((index, value), ..., default)
        *pairs, out = pairs
        for k, v in reversed(pairs):
            out = jnp.where(e == k, v, out)
        return out

    def body(c):
        rows, st = c
        d2 = _mahal2(ms - st[:n], Pinv)
        rem = mask & (rows[:, 2] < 0)
        elig = rem & (rank > st[N_P]) & (d2 < U)
        # first eligible (lowest position) and heaviest remaining, in one reduction
        er, ei, hr, hi = jax.lax.reduce(
            (jnp.where(elig, rank, fK), fi, jnp.where(rem, rank, -1.0), fi),
            (fK, fK, jnp.asarray(-1.0, dtype), fK),
            lambda x, y: (
                jnp.minimum(x[0], y[0]),
                jnp.where(y[0] < x[0], y[1], x[1]),
                jnp.maximum(x[2], y[2]),
                jnp.where(y[2] > x[2], y[3], x[3]),
            ),
            (0,),
        )
        found = er < fK
        new = ~found & (hr >= 0)
        i = jnp.where(found, ei, jnp.minimum(hi, K - 1))
        row = table[i.astype(jnp.int32)]
        W, R, j, count, seq = st[N_W], st[N_R], st[N_J], st[N_C], st[N_S]
        wi = row[n]
        tot = W + wi
        # the whole state as one elementwise expression (one kernel): merged (mean, clipped
        # weight, R) or the new head's (its mean and weight, R = 1), and the rest
        # (the divisions as one vector divide: XLA gives a scalar divide a kernel of its own)
        ratio = jnp.where(e < n, W * st + wi * row, jnp.where(e == N_Q, wi, R * W)) / jnp.where(
            e == N_Q, W * R, tot
        )
        use_ratio = found & ((e < n) | (e == N_R) | (e == N_Q))  # one use of the divide
        st = jnp.where(
            use_ratio,
            ratio,
            jnp.where(
                e <= N_R,
                jnp.where(found, jnp.minimum(tot, capv), jnp.where(e == N_R, 1.0, row)),
                pick(
                    (N_P, jnp.where(found, er, -1.0)),
                    (N_J, jnp.where(found, j, i)),
                    (N_C, count + new),
                    (N_S, seq + 1),
                    (N_F, (found | new).astype(dtype)),
                    (N_Q, 1.0),
                    (N_I, i),
                    (N_JP, j),
                    (N_RP, R),
                    count - 1,
                ),
            ),
        )
        # per candidate, from the new state only: a joining one gets [q, -, head, order]; at
        # a group's end its head's q (= 1) becomes R_L and its column 1 the output slot
        found = st[N_P] >= 0
        join = (fi == st[N_I]) & (st[N_F] > 0)
        end = (fi == st[N_JP]) & ~found
        vals = jnp.where(col == 0, st[N_Q], jnp.where(col == 2, st[N_J], st[N_S]))
        ends = jnp.where(col == 0, st[N_RP], st[N_SP])
        rows = jnp.where(
            join[:, None] & (col != 1),
            vals,
            jnp.where(end[:, None] & (col <= 1), ends, rows),
        )
        return rows, st

    _, j0 = _heaviest(ws, mask, iota)
    any0 = jnp.any(mask)
    j0 = jnp.minimum(j0, K - 1)
    fj0 = j0.astype(dtype)
    a0 = any0.astype(dtype)
    rows0 = jnp.zeros((K, 4), dtype).at[:, 2].set(-1.0)
    rows0 = jnp.where(any0 & (iota == j0)[:, None], jnp.stack([1.0, 0.0, fj0, 0.0]), rows0)
    st0 = table[j0].at[N_R : N_F + 1].set(jnp.stack([1.0, -1.0, fj0, a0, 0.0, a0]))
    rows, st = jax.lax.while_loop(lambda c: c[1][N_F] > 0, body, (rows0, st0))
    merged = rows[:, 2] >= 0
    ref = jnp.where(merged, rows[:, 2], 0.0).astype(jnp.int32)
    seq = jnp.where(merged, rows[:, 3], -1.0)
    label = jnp.where(merged, rows[ref, 1].astype(jnp.int32), -1)
    RL = rows[ref, 0]
    coef = jnp.where(merged, jnp.where(ref == iota, RL, rows[:, 0] * RL), 0.0)
    coef = _running_shares(weights, coef, seq, ref, merged, capv)
    return label, ref, coef, st[N_C].astype(jnp.int32)


@jax.custom_jvp
def _running_shares(weights, coef, seq, ref, merged, cap):
    """The shares computed by the merging loop (``coef``), with the derivative of their
    closed form in ``weights`` (``_running_shares_closed``; only evaluated when differentiating:
    it costs pairwise (K, K) passes)."""
    return coef


@_running_shares.defjvp
def _running_shares_jvp(primals, tangents):
    weights, coef, seq, ref, merged, cap = primals
    dw = tangents[0]
    _, dcoef = jax.jvp(
        lambda w: _running_shares_closed(w, seq, ref, merged, cap), (weights,), (dw,)
    )
    return coef, dcoef


def _running_shares_closed(weights, seq, ref, merged, cap):
    """Shares (1 - r_t) prod_{s > t} r_s of each group member from pairwise comparisons of the
    merging order: r_t = W_t / (W_t + w_t), W_t = min(sum of the weights before t, cap) from the
    second member on (clipping at a cap commutes with adding positive weights), the head's
    weight for the first."""
    dtype = weights.dtype
    K = weights.shape[0]
    iota = jnp.arange(K)
    w = jnp.where(merged, weights, 0.0)
    same = merged[:, None] & merged[None, :] & (ref[:, None] == ref[None, :])
    before = (same & (seq[None, :] < seq[:, None])).astype(dtype)
    # (the head's weight is not clipped before the first merge: the first member sees it whole)
    Wprev = before @ w
    Wprev = jnp.where(jnp.sum(before, axis=1) > 1, jnp.minimum(Wprev, cap), Wprev)
    member = merged & (ref != iota)
    r = jnp.where(member, Wprev / jnp.where(member, Wprev + w, 1.0), 0.0)
    logr = jnp.log(jnp.where(member, r, 1.0))
    after = (same & (seq[None, :] > seq[:, None])).astype(dtype)
    return jnp.where(merged, (1.0 - r) * jnp.exp(after @ logr), 0.0)


def _ranks(key: Float[Array, " K"]) -> Int[Array, " K"]:
    """Position of each key in a descending stable sort (ties: lower index first)."""
    K = key.shape[0]
    i = jnp.arange(K)
    before = (key[None, :] > key[:, None]) | (
        (key[None, :] == key[:, None]) & (i[None, :] < i[:, None])
    )
    return jnp.sum(before, axis=1, dtype=jnp.int32)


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
    order = jnp.zeros((J,), jnp.int32).at[_ranks(w)].set(jnp.arange(J, dtype=jnp.int32))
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
