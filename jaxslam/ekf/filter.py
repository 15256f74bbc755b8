"""EKF-SLAM kernels: ``predict``, ``update``, ``initialize``, ``step`` and ``run``.

Every kernel is a pure function of an :class:`~jaxslam.ekf.state.EkfState`, the step's inputs, the
:class:`~jaxslam.ekf.state.EkfParams` (differentiable) and a static
:class:`~jaxslam.ekf.state.EkfConfig`; ``run`` is one ``lax.scan`` over a padded sequence, so a whole
run compiles once and ``vmap`` over runs works.

Structure used for speed (see ``../shared/PERFORMANCE.md``): a range-bearing measurement touches
only the robot block and one landmark block of the state, so ``H P`` is computed from 5 rows of P
(O(n) work) and the covariance update is a rank-2 downdate ``P - s_0 s_0^T - s_1 s_1^T`` (one
elementwise pass over P, 4 flops per element), never a dense ``n x n`` product. Measurements are
processed one after the other within a step (the classic algorithm: each update relinearises at
the current estimate). The Joseph form is evaluated exactly, through its 2x2 core (see
:func:`_apply_update`), and the result is symmetric by construction. With ``EkfConfig.block = b``
the downdates of b consecutive updates are deferred and subtracted in one pass (each update
corrects the rows it reads by the pending terms), so P is read and written once per b updates
(:func:`_update_blocked`).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.ekf._landmarks import (
    initialize_indexed,
    initialize_sequential,
    known_slot,
    nn_distances,
)
from jaxslam.ekf.models import (
    MOTION_MODELS,
    ackermann_motion,
    motion_jacobians,
    observation_jacobians,
)
from jaxslam.ekf.state import (
    EkfConfig,
    EkfParams,
    EkfState,
    InitResult,
    StepInfo,
    UpdateResult,
    UpdateStats,
)
from jaxslam.errors import ConfigError
from jaxslam.geometry import wrap_angle
from jaxslam.numerics import inv2x2, safe_sqrt, symmetrize

__all__ = [
    "Measurements", "predict", "update", "initialize", "step", "run", "robot_nees", "motion_fn",
    "remove_tentative",
]  # fmt: skip


class Measurements(NamedTuple):
    """Range-bearing measurements of one step, padded to K.

    Attributes:
        z: (K, 2) range (m) and bearing (rad, robot frame).
        ids: (K,) landmark ids for "known" association (ignored by "nn" and "indexed", where row
            k is landmark k; -1 allowed).
        mask: (K,) which rows are real measurements.
    """

    z: Float[Array, "K 2"]
    ids: Int[Array, " K"]
    mask: Bool[Array, " K"]


def motion_fn(config: EkfConfig):
    """The motion model function ``f(pose, u, noise)`` selected by ``config``."""
    if config.motion == "ackermann":
        return functools.partial(ackermann_motion, geom=config.geometry)
    return MOTION_MODELS[config.motion][0]


def predict(
    state: EkfState, u: Float[Array, " nu"], params: EkfParams, config: EkfConfig
) -> EkfState:
    """Move the robot with control ``u``; propagate the robot rows/columns of P (O(n))."""
    f = motion_fn(config)
    x, P = state.x, state.P
    noise = jnp.zeros(config.noise_dim, x.dtype)
    pose, F, G = motion_jacobians(f, x[:3], u.astype(x.dtype), noise)
    if config.linearization == "fej":
        # every motion model here moves the position by g(heading, u): F = [[I, dp/dtheta], [0, 1]];
        # FEJ evaluates dp/dtheta = J (p_{k+1|k} - p_{k|k}) at the last prior instead of p_{k|k}
        d = pose[:2] - state.prior[:2].astype(x.dtype)
        F = F.at[0, 2].set(-d[1]).at[1, 2].set(d[0])
    # every new block is computed from the 3 x n product F P[:3] (never from P itself after its
    # first read): XLA then updates P in place instead of copying the whole n x n matrix per step
    Pr = F @ P[:3, :]
    Prr = Pr[:, :3] @ F.T + G @ params.Q.astype(x.dtype) @ G.T
    Prm = Pr[:, 3:]
    P = P.at[:3, :3].set(symmetrize(Prr)).at[:3, 3:].set(Prm).at[3:, :3].set(Prm.T)
    return state._replace(x=x.at[:3].set(pose), P=P, prior=pose.astype(state.prior.dtype))


def _innovation(x, P, slot, y, S, pending=(), lin=None):
    """Innovation of measurement ``y`` of the landmark in ``slot``: (v, Z, Zi, det, HP).

    ``lin = (pose, first)``: the Jacobians are taken at the robot pose ``pose`` and the landmark's
    first estimate ``first[slot]`` (FEJ); the predicted measurement always at the current ``x``.

    ``H P`` (2, n) comes from the 5 rows of P that H touches, as broadcast products (one fused
    elementwise kernel on the CPU instead of two batched dots under ``vmap``). ``pending`` lists
    rank-1 terms ``s`` not yet subtracted from ``P`` (the covariance is ``P - sum s s^T``); their
    share of ``H P`` is ``(H s) s^T``, O(n) each.
    """
    n = x.shape[0]
    i = (3 + 2 * slot).astype(jnp.int32)
    zero = jnp.zeros((), jnp.int32)
    pl = lax.dynamic_slice(x, (i,), (2,))
    h, Hr, Hl = observation_jacobians(x[:3], pl)
    if lin is not None:
        _, Hr, Hl = observation_jacobians(lin[0].astype(x.dtype), lin[1][slot].astype(x.dtype))
    Pl = lax.dynamic_slice(P, (i, zero), (2, n))
    HP = (
        Hr[:, 0:1] * P[0][None]
        + Hr[:, 1:2] * P[1][None]
        + Hr[:, 2:3] * P[2][None]
        + Hl[:, 0:1] * Pl[0][None]
        + Hl[:, 1:2] * Pl[1][None]
    )
    for s in pending:
        Hs = Hr @ s[:3] + Hl @ lax.dynamic_slice(s, (i,), (2,))
        HP = HP - Hs[:, None] * s[None, :]
    HPr = HP[:, :3]
    HPl = lax.dynamic_slice(HP, (zero, i), (2, 2))
    E = (
        HPr[:, None, 0] * Hr[None, :, 0]
        + HPr[:, None, 1] * Hr[None, :, 1]
        + HPr[:, None, 2] * Hr[None, :, 2]
        + HPl[:, None, 0] * Hl[None, :, 0]
        + HPl[:, None, 1] * Hl[None, :, 1]
    )  # H P H^T
    Z = symmetrize(E + S)
    v = y - h
    v = v.at[1].set(wrap_angle(v[1]))
    Zi, det = inv2x2(Z)
    return v, Z, Zi, det, HP


def _apply_update(x, P, v, Z, Zi, HP, accept, joseph: bool):
    """Apply one gated update given ``HP = H P`` (2, n).

    With the gain ``K = P H^T A`` (``A = Z^-1`` where accepted, else 0) the Joseph form
    ``(I - K H) P (I - K H)^T + K S K^T`` expands exactly to ``P + (HP)^T C (HP)`` with the 2x2 core
    ``C = A Z A - 2 A``; the classic form ``P - K Z K^T`` has ``C = -A Z A``. The Joseph core keeps
    the Joseph form's property that an error in the computed inverse ``A`` enters only at second
    order (dC/dA = 0 at A = Z^-1). C is negative semidefinite (Z is positive definite), so with
    ``C = -R^T R`` (R upper triangular, from C's LDL^T factors) the update is
    ``P - s_0 s_0^T - s_1 s_1^T`` with ``s = R HP``: exactly symmetric and one elementwise pass of
    4 flops per element of P.

    Written for XLA on the CPU: ``s`` and the state increment come out of one small dot
    ``[R; v A] @ HP`` (feeding the gate logic straight into the elementwise loop makes XLA
    recompute it per element of P; batched ``(n,2)@(2,n)`` dots are 4-5x slower than the broadcast
    form); measured 142 + 89 us per update of 32 vmapped runs before, under 30 us after.
    """
    A = jnp.where(accept, Zi, jnp.zeros_like(Zi))
    AZA = A @ Z @ A
    C = AZA - 2.0 * A if joseph else -AZA
    c00, c01, c11 = C[0, 0], 0.5 * (C[0, 1] + C[1, 0]), C[1, 1]
    nz = c00 < 0
    c00_safe = jnp.where(nz, c00, -1.0)
    ell = jnp.where(nz, c01 / c00_safe, 0.0)
    d0, d1 = c00, c11 - ell * c01  # C = L diag(d) L^T, L = [[1, 0], [ell, 1]]

    r0, r1 = safe_sqrt(-d0), safe_sqrt(-d1)  # finite gradient at 0 (rejected updates)
    R = jnp.stack([jnp.stack([r0, r0 * ell]), jnp.stack([jnp.zeros_like(r1), r1])])  # C = -R^T R
    W = jnp.concatenate([R, (v @ A)[None]], axis=0) @ HP  # (3, n): s_0, s_1, dx
    s0, s1 = W[0], W[1]
    if P is None:  # deferred: the caller subtracts s_0 s_0^T + s_1 s_1^T later
        return x + W[2], (s0, s1)
    return x + W[2], _downdate(P, (s0, s1))


def _downdate(P, terms):
    """``P - sum s s^T`` over the rank-1 ``terms``, as one elementwise pass (a dot ``U^T U``
    measured 2x slower here for the blocked update's rank-4 pass)."""
    dP = terms[0][:, None] * terms[0][None, :]
    for s in terms[1:]:
        dP = dP + s[:, None] * s[None, :]
    return P - dP


def _update_one(
    carry, meas, params: EkfParams, config: EkfConfig, slot, found, pending=None, lin=None
):
    """Gated update of one measurement with its landmark slot; returns carry and stats.

    With ``pending`` (a list of rank-1 terms not yet subtracted from the carried P, see
    :func:`_update_blocked`) P is left as it is and the carry's second item is ``pending`` with
    this update's two terms appended.
    """
    x, P = carry
    y, ok = meas
    S = params.S.astype(x.dtype)
    v, Z, Zi, det, HP = _innovation(x, P, slot, y, S, pending or (), lin)
    d2 = v @ Zi @ v
    valid = ok & found
    accept = valid & (d2 < config.gate)
    if pending is None:
        x, P = _apply_update(x, P, v, Z, Zi, HP, accept, config.joseph)
    else:
        x, terms = _apply_update(x, None, v, Z, Zi, HP, accept, config.joseph)
        P = [*pending, *terms]
    nll = 0.5 * (d2 + jnp.log(det) + 2.0 * jnp.log(2.0 * jnp.pi))
    zero = jnp.zeros((), x.dtype)
    stats = UpdateStats(
        jnp.where(accept, d2, zero),
        jnp.where(accept, nll, zero),
        accept.astype(jnp.int32),
        (valid & ~accept).astype(jnp.int32),
    )
    return (x, P), stats


def update(
    state: EkfState, meas: Measurements, params: EkfParams, config: EkfConfig
) -> UpdateResult:
    """Sequential gated updates with all measurements of a step.

    Returns:
        :class:`~jaxslam.ekf.state.UpdateResult`: ``state`` (updated), ``new`` ((K,) measurements
        that should start a new landmark: an unmapped id for "known"; for "nn", farther than
        ``new_landmark_threshold`` from every mapped landmark) and ``stats``
        (:class:`~jaxslam.ekf.state.UpdateStats`: nis, nll, n_associated, n_rejected summed over
        the step).
    """
    K = meas.z.shape[0]
    if config.association == "indexed" and K != state.mask.shape[0]:
        raise ConfigError(
            f"association='indexed' needs one measurement row per landmark slot: K={K}, capacity={state.mask.shape[0]}"
        )
    if config.block > 1:
        return _update_blocked(state, meas, params, config)
    S = params.S.astype(state.x.dtype)
    dt = state.x.dtype
    indexed = config.association == "indexed"
    lin = _linearization_points(state, config)

    def one(x, P, acc, hits, y, mid, ok):
        if indexed:
            slot, found = mid, state.mask[mid]
            is_new = ok & ~found
            (x, P), st = _update_one((x, P), (y, ok), params, config, slot, found, lin=lin)
        elif config.association == "known":
            slot, found = known_slot(state.mask, state.ids, mid)
            is_new = ok & ~found
            (x, P), st = _update_one((x, P), (y, ok), params, config, slot, found, lin=lin)
        else:
            d2 = nn_distances(x, P, y, S, state.mask)
            slot = jnp.argmin(d2).astype(jnp.int32)
            dmin = d2[slot]
            is_new = ok & (dmin > config.new_landmark_threshold)
            found = jnp.isfinite(dmin)
            (x, P), st = _update_one((x, P), (y, ok), params, config, slot, found, lin=lin)
            # an ambiguous measurement (gate < d2 <= new threshold) counts as rejected; a new one does not
            st = st._replace(n_rejected=jnp.where(is_new, 0, st.n_rejected))
        # the step's sums ride in the carry as one (4,) vector: one small kernel per update
        # instead of four per-measurement outputs (the per-update kernel count is what costs on
        # the CPU)
        acc = acc + _stats_vector(st, dt)
        hits = hits.at[slot].add(st.n_associated)
        return (x, P, acc, hits), (None if indexed else is_new)

    def body(carry, m):
        x, P, acc, hits = carry
        y, mid, ok = m
        if not config.sparse_steps:
            return one(x, P, acc, hits, y, mid, ok)

        def skip(x, P, acc, hits, y, mid, ok):
            return (x, P, acc, hits), (None if indexed else jnp.zeros((), bool))

        return lax.cond(ok, one, skip, x, P, acc, hits, y, mid, ok)

    # "indexed": row k is landmark k, a loop index, never batched
    ids = jnp.arange(K, dtype=jnp.int32) if indexed else meas.ids
    (x, P, acc, hits), new = lax.scan(
        body,
        (state.x, state.P, jnp.zeros(4, dt), jnp.zeros_like(state.seen)),
        (meas.z.astype(dt), ids, meas.mask),
        unroll=config.unroll,
    )
    if indexed:  # row k is new when measured and its slot is still empty
        new = meas.mask & ~state.mask
    return UpdateResult(
        state._replace(x=x, P=P, seen=state.seen + hits), new, _stats_from_vector(acc)
    )


def _linearization_points(state: EkfState, config: EkfConfig):
    """``(robot pose, first landmark estimates)`` of the measurement Jacobians under FEJ, else None."""
    return (state.prior, state.first) if config.linearization == "fej" else None


def _stats_vector(st: UpdateStats, dt):
    """The (nis, nll, n_assoc, n_rejected) of one update as one (4,) float vector."""
    return jnp.stack([st.nis, st.nll, st.n_associated.astype(dt), st.n_rejected.astype(dt)])


def _stats_from_vector(acc) -> UpdateStats:
    """A step's summed :func:`_stats_vector` back as (nis, nll, n_assoc, n_rejected)."""
    return UpdateStats(
        acc[0], acc[1], jnp.round(acc[2]).astype(jnp.int32), jnp.round(acc[3]).astype(jnp.int32)
    )


def _update_blocked(state: EkfState, meas: Measurements, params: EkfParams, config: EkfConfig):
    """:func:`update` with one covariance pass per ``config.block`` measurements.

    The updates of a block are still sequential (each relinearises at the current mean and uses
    the covariance after the previous ones), but the block's rank-2 downdates are subtracted from
    P together, in one elementwise pass: each update reads the 5 rows of P it needs corrected by
    the block's earlier terms (O(n) each), so the n x n array is read and written once per block
    instead of once per update. Equal to the unblocked update up to rounding.
    """
    dt = state.x.dtype
    k = config.block
    K = meas.z.shape[0]
    if config.association == "indexed":  # one row per slot (checked by update)
        slots, found = jnp.arange(K, dtype=jnp.int32), state.mask
    else:  # "known": the map does not change during the update, so every slot is known up front
        slots, found = jax.vmap(known_slot, (None, None, 0))(state.mask, state.ids, meas.ids)
    nb = -(-K // k)
    pad = nb * k - K

    def blocks(a):
        a = jnp.concatenate([a, jnp.zeros((pad,) + a.shape[1:], a.dtype)]) if pad else a
        return a.reshape((nb, k) + a.shape[1:])

    xs = tuple(blocks(a) for a in (meas.z.astype(dt), slots, found, meas.mask))
    lin = _linearization_points(state, config)

    def one_block(x, P, acc, hits, ys, sl, fd, ok):
        pending = []
        for j in range(k):
            (x, pending), st = _update_one(
                (x, P), (ys[j], ok[j]), params, config, sl[j], fd[j], pending, lin
            )
            acc = acc + _stats_vector(st, dt)
            hits = hits.at[sl[j]].add(st.n_associated)
        return x, _downdate(P, pending), acc, hits

    def body(carry, blk):
        if config.sparse_steps:  # skip blocks of padding rows
            out = lax.cond(
                jnp.any(blk[3]),
                one_block,
                lambda x, P, acc, hits, *_: (x, P, acc, hits),
                *carry,
                *blk,
            )
        else:
            out = one_block(*carry, *blk)
        return out, None

    init = (state.x, state.P, jnp.zeros(4, dt), jnp.zeros_like(state.seen))
    (x, P, acc, hits), _ = lax.scan(body, init, xs, unroll=config.unroll)
    return UpdateResult(
        state._replace(x=x, P=P, seen=state.seen + hits),
        meas.mask & ~found,
        _stats_from_vector(acc),
    )


def initialize(
    state: EkfState,
    meas: Measurements,
    new: Bool[Array, " K"],
    params: EkfParams,
    config: EkfConfig,
) -> InitResult:
    """Add new landmarks by the inverse observation model (with its Jacobians).

    ``config.init == "one"`` adds the first candidate of the step only (the others wait for a later
    step); "all" adds every candidate, re-checking each against the landmarks added before it.

    Returns:
        :class:`~jaxslam.ekf.state.InitResult` (state, n_added, n_overflow): overflow counts
        candidates dropped because the map is full.
    """
    S = params.S.astype(state.x.dtype)
    z = meas.z.astype(state.x.dtype)
    one = config.init == "one"
    if config.association == "indexed":
        return InitResult(*initialize_indexed(state, z, new, S, one))
    return InitResult(*initialize_sequential(state, z, meas.ids, new, S, config, one))


def robot_nees(state: EkfState, truth: Float[Array, "3"]) -> Float[Array, ""]:
    """Normalised estimation error squared of the robot pose (3 DoF)."""
    e = state.x[:3] - truth.astype(state.x.dtype)
    e = e.at[2].set(wrap_angle(e[2]))
    L = jnp.linalg.cholesky(state.P[:3, :3])
    y = jax.scipy.linalg.solve_triangular(L, e, lower=True)
    return y @ y


def step(
    state: EkfState,
    u: Float[Array, " nu"],
    meas: Measurements,
    params: EkfParams,
    config: EkfConfig,
    truth: Float[Array, "3"] | None = None,
) -> tuple[EkfState, StepInfo]:
    """predict -> update (gated, sequential) -> initialize new landmarks."""
    state = predict(state, u, params, config)

    def correct(st):
        up = update(st, meas, params, config)
        ini = initialize(up.state, meas, up.new, params, config)
        s = up.stats
        return ini.state, (s.nis, s.nll, s.n_associated, s.n_rejected, ini.n_added, ini.n_overflow)

    if config.sparse_steps:  # steps without measurements skip the correction entirely

        def nothing(st):
            z = jnp.zeros((), st.x.dtype)
            i0 = jnp.zeros((), jnp.int32)
            return st, (z, z, i0, i0, i0, i0)

        state, (nis, nll, n_assoc, n_rej, n_new, n_over) = lax.cond(
            jnp.any(meas.mask), correct, nothing, state
        )
    else:
        state, (nis, nll, n_assoc, n_rej, n_new, n_over) = correct(state)
    n_removed = jnp.zeros((), jnp.int32)
    if config.tentative_steps > 0:
        state, n_removed = remove_tentative(state, config)
    state = state._replace(step=state.step + 1)
    nees = robot_nees(state, truth) if truth is not None else jnp.full((), jnp.nan, state.x.dtype)
    return state, StepInfo(
        nis, nll, n_assoc, n_rej, n_new, n_over, nees, state.x[:3], state.P[:3, :3], n_removed
    )


def remove_tentative(state: EkfState, config: EkfConfig) -> tuple[EkfState, Int[Array, ""]]:
    """Remove the landmarks still tentative ``config.tentative_steps`` steps after their
    initialisation (fewer than ``config.min_sightings`` sightings): their slots become free, their
    rows and columns of P and entries of x zero. Returns the state and the count removed. The
    O(n^2) pass over P runs only at steps that remove something (``lax.cond``)."""
    drop = (
        state.mask
        & (state.seen < config.min_sightings)
        & (state.step - state.born >= config.tentative_steps)
    )

    def remove(st):
        sel = jnp.concatenate([jnp.zeros(3, bool), jnp.repeat(drop, 2)])
        return st._replace(
            x=jnp.where(sel, 0.0, st.x).astype(st.x.dtype),
            P=jnp.where(sel[:, None] | sel[None, :], 0.0, st.P).astype(st.P.dtype),
            mask=st.mask & ~drop,
            ids=jnp.where(drop, -1, st.ids).astype(st.ids.dtype),
            n=(st.n - jnp.sum(drop.astype(jnp.int32))).astype(st.n.dtype),
            seen=jnp.where(drop, 0, st.seen).astype(st.seen.dtype),
        )

    state = lax.cond(jnp.any(drop), remove, lambda st: st, state)
    return state, jnp.sum(drop.astype(jnp.int32)).astype(jnp.int32)


@functools.partial(jax.jit, static_argnames=("config",))
def run(
    state: EkfState,
    controls: Float[Array, "T nu"],
    meas: Measurements,
    params: EkfParams,
    config: EkfConfig,
    truth: Float[Array, "T 3"] | None = None,
) -> tuple[EkfState, StepInfo]:
    """The whole filter as one ``lax.scan`` over T steps.

    Args:
        state: initial state (see :func:`~jaxslam.ekf.state.init_state`).
        controls: (T, nu) controls of each step (see ``EkfConfig.motion``).
        meas: :class:`Measurements` with a leading T axis: z (T, K, 2), ids (T, K), mask (T, K).
        params: noise covariances.
        config: static configuration.
        truth: optional (T, 3) true robot poses after each step, for the NEES.

    Returns:
        (final state, StepInfo with a leading T axis).
    """

    # rematerialise each step in reverse mode: the backward pass then keeps one covariance per
    # step instead of one per measurement update (36x less memory traffic for gradient tuning);
    # it has no effect on the forward computation.
    @jax.checkpoint
    def body(st, inp):
        u, m, tr = inp
        return step(st, u, m, params, config, tr)

    xs = (controls, meas, truth)
    return lax.scan(body, state, xs)
