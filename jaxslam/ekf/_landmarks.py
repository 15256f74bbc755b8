"""Landmark association distances and initialisation of the EKF-SLAM kernels (private: the
public kernels are in :mod:`jaxslam.ekf.filter`)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from jaxslam.ekf.models import inverse_observation_jacobians, observation_jacobians
from jaxslam.ekf.state import EkfConfig, EkfState
from jaxslam.geometry import wrap_angle
from jaxslam.numerics import symmetrize

__all__ = [
    "known_slot", "nn_distances", "block_distances", "initialize_sequential",
    "initialize_indexed", "initialize_indexed_one",
]  # fmt: skip


def known_slot(state_mask, state_ids, mid):
    match = state_mask & (state_ids == mid)
    return jnp.argmax(match).astype(jnp.int32), jnp.any(match)


def nn_distances(x, P, y, S, mask):
    """Mahalanobis distances of measurement ``y`` to every mapped landmark (inf when unmapped)."""
    C = mask.shape[0]
    Prl = jnp.transpose(P[:3, 3:].reshape(3, C, 2), (1, 0, 2))  # (C, 3, 2)
    idx = jnp.arange(C)
    Pll = P[3:, 3:].reshape(C, 2, C, 2)[idx, :, idx, :]  # (C, 2, 2)
    d2 = block_distances(x[:3], P[:3, :3], x[3:].reshape(C, 2), Prl, Pll, y, S)
    return jnp.where(mask, d2, jnp.inf)


def block_distances(pr, Prr, lms, Prl, Pll, y, S):
    """Mahalanobis distances of ``y`` to landmarks ``lms`` (C, 2) from the covariance blocks
    ``Prr`` (3, 3), ``Prl`` (C, 3, 2) and ``Pll`` (C, 2, 2)."""
    h, Hr, Hl = jax.vmap(observation_jacobians, (None, 0))(pr, lms)
    HrT = jnp.swapaxes(Hr, -1, -2)
    HlT = jnp.swapaxes(Hl, -1, -2)
    cross = Hr @ Prl @ HlT
    E = Hr @ Prr @ HrT + cross + jnp.swapaxes(cross, -1, -2) + Hl @ Pll @ HlT
    Z = E + S
    v = y - h
    v = v.at[:, 1].set(wrap_angle(v[:, 1]))
    det = Z[:, 0, 0] * Z[:, 1, 1] - Z[:, 0, 1] * Z[:, 1, 0]
    return (
        Z[:, 1, 1] * v[:, 0] ** 2 - 2 * Z[:, 0, 1] * v[:, 0] * v[:, 1] + Z[:, 0, 0] * v[:, 1] ** 2
    ) / det


def initialize_sequential(state: EkfState, z, ids, new, S, config: EkfConfig, one: bool):
    """Candidates added one after the other (each re-checked against those added before it and
    given the first free slot), with P written once for the whole step.

    Initialisation leaves the robot rows of P unchanged, so every quantity the sequence needs
    comes from the robot block: landmark ``k``'s row is ``G_k P[:3, :]``, its cross-covariance with
    an earlier new landmark ``j`` is ``G_k P_rr G_j^T``, and its distance to ``j`` (the "still
    new" check) uses only these blocks. The sequence itself is then a loop over K booleans, and
    the selected rows and columns of P are written by one scatter each (a loop carrying P made
    XLA copy the whole matrix once per measurement row).
    """
    x, P = state.x, state.P
    K = z.shape[0]
    C = state.mask.shape[0]
    n = x.shape[0]
    pr, Prr = x[:3], P[:3, :3]
    lm, Gr, Gy = jax.vmap(inverse_observation_jacobians, (None, 0))(pr, z)  # (K,2) (K,2,3) (K,2,2)
    GrT = jnp.swapaxes(Gr, -1, -2)
    Pll = symmetrize(Gr @ Prr @ GrT + Gy @ S @ jnp.swapaxes(Gy, -1, -2))  # (K, 2, 2)
    if config.association == "known":
        mids = ids.astype(jnp.int32)
        new_to_map = ~jax.vmap(lambda m: known_slot(state.mask, state.ids, m)[1])(mids)
        same = mids[:, None] == mids[None, :]  # (K, K): k is landmark j
    else:
        thr = config.new_landmark_threshold
        new_to_map = jax.vmap(lambda y: jnp.min(nn_distances(x, P, y, S, state.mask)))(z) > thr
        Prl = jnp.swapaxes(Gr @ Prr, -1, -2)  # (K, 3, 2): cov(robot, new landmark j)
        d2 = jax.vmap(lambda y: block_distances(pr, Prr, lm, Prl, Pll, y, S))(z)  # (K, K)
        same = ~(d2 > thr)

    n_free = jnp.sum((~state.mask).astype(jnp.int32))

    def body(carry, k):
        added, count, over = carry
        cand = new[k] & new_to_map[k] & ~jnp.any(added & same[k])
        if one:
            cand = cand & (count == 0)
        room = count < n_free
        do = cand & room
        added = added.at[k].set(do)
        return (added, count + do.astype(jnp.int32), over + (cand & ~room).astype(jnp.int32)), None

    zero = jnp.zeros((), jnp.int32)
    (added, count, over), _ = lax.scan(
        body, (jnp.zeros(K, bool), zero, zero), jnp.arange(K), unroll=config.unroll
    )
    if one:  # with a full map every candidate of the step is dropped, not only the first
        over = jnp.where(over > 0, jnp.sum(new.astype(jnp.int32)), 0)

    # the j-th added candidate takes the j-th free slot; the others index past the end (dropped)
    free_slots = jnp.nonzero(~state.mask, size=K, fill_value=C)[0].astype(jnp.int32)
    rank = jnp.cumsum(added.astype(jnp.int32)) - 1
    slot = jnp.where(added, free_slots[jnp.clip(rank, 0, K - 1)], C)  # (K,)
    cols = (3 + 2 * slot)[:, None] + jnp.arange(2, dtype=jnp.int32)  # (K, 2); n when dropped
    M = jnp.einsum("aij,jl,blm->aibm", Gr, Prr, GrT)  # (K, 2, K, 2): G_a P_rr G_b^T
    cross = 0.5 * (M + jnp.transpose(M, (2, 3, 0, 1)))  # exactly symmetric
    eye = jnp.eye(K, dtype=bool)[:, None, :, None]
    cross = jnp.where(eye, Pll[:, :, None, :], cross)
    rows = jnp.einsum("kij,jn->kin", Gr, P[:3, :])  # (K, 2, n): cov(new landmark k, everything)
    rows = rows.at[:, :, cols.reshape(-1)].set(cross.reshape(K, 2, 2 * K), mode="drop")
    flat_rows = rows.reshape(2 * K, n)
    flat_idx = cols.reshape(-1)
    P = P.at[flat_idx, :].set(flat_rows, mode="drop")
    P = P.at[:, flat_idx].set(flat_rows.T, mode="drop")
    x = x.at[flat_idx].set(lm.reshape(-1), mode="drop")
    st = state._replace(
        x=x,
        P=P,
        mask=state.mask.at[slot].set(True, mode="drop"),
        ids=state.ids.at[slot].set(ids.astype(jnp.int32), mode="drop"),
        n=state.n + count,
        first=state.first.at[slot].set(lm.astype(state.first.dtype), mode="drop"),
        seen=state.seen.at[slot].set(1, mode="drop"),
        born=state.born.at[slot].set(state.step, mode="drop"),
    )
    return st, count, over


def initialize_indexed(state: EkfState, z, new, S, one: bool):
    """Vectorised initialisation for the indexed layout (row k -> slot k): no loop over rows.

    Equal to adding the candidates one after the other: initialisation leaves the robot rows of P
    unchanged, so the landmarks added in one step get cross-covariances ``G_a P_rr G_b^T``.
    """
    x, P = state.x, state.P
    K = z.shape[0]
    n = x.shape[0]
    cand = new & ~state.mask
    if one:
        sel = cand & (jnp.cumsum(cand.astype(jnp.int32)) == 1)
        return initialize_indexed_one(state, z, sel, S)
    sel = cand
    lm, Gr, Gy = jax.vmap(inverse_observation_jacobians, (None, 0))(
        x[:3], z
    )  # (K,2) (K,2,3) (K,2,2)
    Prr = P[:3, :3]
    rows = jnp.einsum("kij,jn->kin", Gr, P[:3, :])  # (K, 2, n): cov(new l_k, everything)
    cross = jnp.einsum("aij,jl,bml->abim", Gr, Prr, Gr)  # (K, K, 2, 2): cov(l_a, l_b)
    Pll = cross[jnp.arange(K), jnp.arange(K)] + Gy @ S @ jnp.swapaxes(Gy, -1, -2)
    cross = jnp.where(jnp.eye(K, dtype=bool)[:, :, None, None], Pll[:, None], cross)
    lrows = rows[:, :, 3:].reshape(K, 2, K, 2)
    lrows = jnp.where(sel[None, None, :, None], jnp.transpose(cross, (0, 2, 1, 3)), lrows)
    rows = jnp.concatenate([rows[:, :, :3], lrows.reshape(K, 2, 2 * K)], axis=-1)
    old_rows = P[3:, :].reshape(K, 2, n)
    P1 = jnp.concatenate(
        [P[:3, :], jnp.where(sel[:, None, None], rows, old_rows).reshape(2 * K, n)], axis=0
    )
    colsel = jnp.concatenate([jnp.zeros(3, bool), jnp.repeat(sel, 2)])
    P2 = jnp.where(colsel[None, :], P1.T, P1)
    x2 = x.at[3:].set(jnp.where(jnp.repeat(sel, 2), lm.reshape(-1), x[3:]))
    added = jnp.sum(sel.astype(jnp.int32)).astype(jnp.int32)
    st = state._replace(
        x=x2,
        P=P2,
        mask=state.mask | sel,
        ids=jnp.where(sel, jnp.arange(K, dtype=jnp.int32), state.ids),
        n=state.n + added,
        first=jnp.where(sel[:, None], lm.astype(state.first.dtype), state.first),
        seen=jnp.where(sel, 1, state.seen),
        born=jnp.where(sel, state.step, state.born),
    )
    return st, added, jnp.zeros((), jnp.int32)


def initialize_indexed_one(state: EkfState, z, sel, S):
    """Add the (at most one) landmark selected by the one-hot ``sel`` in one elementwise pass.

    The landmark's row ``r = G_r P[:3, :]`` and block ``P_ll`` come from small dots; P is then
    rewritten by a single select over its elements (rows, columns and block of the new slot), so
    that a batch of runs costs one pass over the covariances per step, not the (K, 2, n) work of
    the general vectorised initialiser.
    """
    x, P = state.x, state.P
    n = x.shape[0]
    lm, Gr, Gy = jax.vmap(inverse_observation_jacobians, (None, 0))(
        x[:3], z
    )  # (K,2) (K,2,3) (K,2,2)
    w = sel.astype(x.dtype)
    lm_s = jnp.sum(w[:, None] * lm, axis=0)
    Gr_s = jnp.sum(w[:, None, None] * Gr, axis=0)
    Gy_s = jnp.sum(w[:, None, None] * Gy, axis=0)
    r = Gr_s @ P[:3, :]  # (2, n): cov(new landmark, everything)
    Pll = symmetrize(Gr_s @ P[:3, :3] @ Gr_s.T + Gy_s @ S @ Gy_s.T)
    sel_n = jnp.concatenate([jnp.zeros(3, bool), jnp.repeat(sel, 2)])  # (n,) rows of the new slot
    first = (jnp.arange(n) % 2) == 1  # the first coordinate of a landmark sits at an odd index
    r_rows = jnp.where(first[:, None], r[0][None, :], r[1][None, :])  # (n, n): r[c(i), j]
    r_cols = jnp.where(first[None, :], r[0][:, None], r[1][:, None])  # (n, n): r[c(j), i]
    ll = jnp.where(
        first[:, None],
        jnp.where(first[None, :], Pll[0, 0], Pll[0, 1]),
        jnp.where(first[None, :], Pll[1, 0], Pll[1, 1]),
    )
    rs, cs = sel_n[:, None], sel_n[None, :]
    P = jnp.where(rs & cs, ll, jnp.where(rs, r_rows, jnp.where(cs, r_cols, P)))
    x = jnp.where(sel_n, jnp.where(first, lm_s[0], lm_s[1]), x)
    added = jnp.sum(sel.astype(jnp.int32)).astype(jnp.int32)
    st = state._replace(
        x=x,
        P=P,
        mask=state.mask | sel,
        ids=jnp.where(sel, jnp.arange(sel.shape[0], dtype=jnp.int32), state.ids),
        n=state.n + added,
        first=jnp.where(sel[:, None], lm_s.astype(state.first.dtype)[None], state.first),
        seen=jnp.where(sel, 1, state.seen),
        born=jnp.where(sel, state.step, state.born),
    )
    return st, added, jnp.zeros((), jnp.int32)
