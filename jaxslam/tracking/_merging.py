"""Merging groups of a fixed-capacity Gaussian mixture (private: :func:`jaxslam.tracking.mixture.merge_cap`
chooses them): the Table II greedy groups and Stone Soup's running pairwise merge, whose shares
get their derivative from a closed form.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Float, Int

__all__ = [
    "heaviest", "mahal2", "table2_groups", "running_groups", "running_shares",
    "running_shares_closed", "ranks",
]  # fmt: skip


def heaviest(ws, avail, iota):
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


def mahal2(d, Pinv):
    # written out: as an einsum this is a batched tiny dot, slow on the CPU in a loop
    n = d.shape[-1]
    return sum(d[:, a] * Pinv[:, a, b] * d[:, b] for a in range(n) for b in range(n))


def table2_groups(ws, ms, Pinv, mask, U):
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
        d2 = mahal2(ms - ms[j], Pinv)
        # the head itself always leaves (even with a NaN distance), so at most K passes
        take = mask & (code < 0) & ((d2 <= U) | (iota == j))
        code = jnp.where(take, count * K + j, code)
        wmax, jn = heaviest(ws, mask & (code < 0), iota)
        return code, count + 1, wmax, jn

    code0 = jnp.full((K,), -1, jnp.int32)
    wmax0, j0 = heaviest(ws, mask, iota)
    code, count, _, _ = jax.lax.while_loop(
        lambda c: c[2] > neg, body, (code0, jnp.asarray(0, jnp.int32), wmax0, j0)
    )
    return code, count


def running_groups(ws, ms, Pinv, mask, U, cap, weights):
    """Stone Soup's merge decisions and each member's share of its merged moments.

    One loop pass per merged candidate and per head: the first remaining candidate (lightest
    first) after the last one merged whose distance to the running mean is below ``U`` joins
    the running component; when there is none, the group ends and the heaviest remaining one
    starts the next.

    Member t of a group (in merging order, the head t = 0) enters with r_t = W / (W + w_t), W
    the running (clipped) weight before it; pairwise moment matching is moment matching of the
    whole group with shares (1 - r_t) prod_{s > t} r_s = q_t R_L, with R_t = prod_{s <= t} r_s
    and q_t = (1 - r_t) / R_t = w_t / (W R_{t-1}) (q = 1 for the head). The shares are
    differentiable in ``weights`` (``running_shares``).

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
    rank = ((K - 1) - ranks(jnp.where(mask, ws, -jnp.inf))).astype(dtype)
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
        d2 = mahal2(ms - st[:n], Pinv)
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

    _, j0 = heaviest(ws, mask, iota)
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
    coef = running_shares(weights, coef, seq, ref, merged, capv)
    return label, ref, coef, st[N_C].astype(jnp.int32)


@jax.custom_jvp
def running_shares(weights, coef, seq, ref, merged, cap):
    """The shares computed by the merging loop (``coef``), with the derivative of their
    closed form in ``weights`` (``running_shares_closed``; only evaluated when differentiating:
    it costs pairwise (K, K) passes)."""
    return coef


@running_shares.defjvp
def _running_shares_jvp(primals, tangents):
    weights, coef, seq, ref, merged, cap = primals
    dw = tangents[0]
    _, dcoef = jax.jvp(lambda w: running_shares_closed(w, seq, ref, merged, cap), (weights,), (dw,))
    return coef, dcoef


def running_shares_closed(weights, seq, ref, merged, cap):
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


def ranks(key: Float[Array, " K"]) -> Int[Array, " K"]:
    """Position of each key in a descending stable sort (ties: lower index first)."""
    K = key.shape[0]
    i = jnp.arange(K)
    before = (key[None, :] > key[:, None]) | (
        (key[None, :] == key[:, None]) & (i[None, :] < i[:, None])
    )
    return jnp.sum(before, axis=1, dtype=jnp.int32)
