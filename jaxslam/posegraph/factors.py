"""Residuals, cost and linearisation of the stacked factors (pure JAX, jit/vmap/grad safe).

Poses are perturbed on the right, ``X (+) delta = X exp(delta)`` (jaxlie tangent order); landmarks
additively. Jacobians come from ``jax.jacfwd`` of each factor's whitened residual in its local
perturbations, vmapped over the stack (one trace per factor type). Robust kernels reweight as
GTSAM's robust noise model does: ``J, r`` scaled by ``sqrt(w)``, cost ``rho(|U r|^2)``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlie

from jaxslam.posegraph.graph import PoseGraph, Values
from jaxslam.posegraph.robust import robust_loss, robust_weight

__all__ = [
    "tangent_dim",
    "num_unknowns",
    "retract",
    "between_residual",
    "prior_residual",
    "point_residual",
    "factor_costs",
    "total_cost",
    "chi2",
    "Linearization",
    "linearize",
    "factor_indices",
    "exact_hessian_blocks",
]


def tangent_dim(graph: PoseGraph) -> int:
    """3 for SE(2), 6 for SE(3)."""
    return 3 if isinstance(graph.values.poses, jaxlie.SE2) else 6


def num_unknowns(graph: PoseGraph) -> int:
    """Scalar unknowns (padded): ``d * N + 2 * L``."""
    d = tangent_dim(graph)
    return d * graph.pose_mask.shape[0] + 2 * graph.landmark_mask.shape[0]


def _group(graph):
    return type(graph.values.poses)


def retract(graph: PoseGraph, values: Values, delta):
    """``values (+) delta``; ``delta`` is the flat (n,) step (poses first, then landmarks)."""
    d = tangent_dim(graph)
    N = graph.pose_mask.shape[0]
    G = _group(graph)
    dp = delta[: d * N].reshape(N, d)
    dl = delta[d * N :].reshape(-1, 2)
    dtype = values.landmarks.dtype
    new = values.poses @ G.exp(dp)
    # jaxlie builds some constants (eye) in the default float dtype: keep the input's dtype
    return Values(poses=G(new.parameters().astype(dtype)), landmarks=values.landmarks + dl)


def between_residual(Xi, Xj, Z, U):
    """Whitened ``U log(Z^-1 Xi^-1 Xj)``."""
    return (U @ (Z.inverse() @ (Xi.inverse() @ Xj)).log()).astype(U.dtype)


def prior_residual(X, Z, U):
    """Whitened ``U log(Z^-1 X)``."""
    return (U @ (Z.inverse() @ X).log()).astype(U.dtype)


def point_residual(X, lm, z, U):
    """Whitened ``U (X^-1 lm - z)`` (2D landmark in the pose frame)."""
    return (U @ (_se2_inv_apply(X, lm) - z)).astype(U.dtype)


def _se2_inv_apply(X, p):
    R = X.rotation().as_matrix()
    return R.T @ (p - X.translation())


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda a: a[idx], tree)


def factor_costs(graph: PoseGraph, values: Values, kernel: str = "none", k=1.0):
    """Per-factor costs (masked): ``(between (E,), prior (P,), points (K,))``."""
    b, p, q = graph.between, graph.prior, graph.points
    Xi = _take(values.poses, b.i)
    Xj = _take(values.poses, b.j)
    r = jax.vmap(between_residual)(Xi, Xj, b.measurement, b.sqrt_info)
    s = jnp.sum(r * r, -1)
    cb = jnp.where(b.robust, robust_loss(kernel, s, k), 0.5 * s)
    cb = jnp.where(b.mask, cb, 0.0)
    rp = jax.vmap(prior_residual)(_take(values.poses, p.i), p.measurement, p.sqrt_info)
    cp = jnp.where(p.mask, 0.5 * jnp.sum(rp * rp, -1), 0.0)
    if q.mask.shape[0]:
        rq = jax.vmap(point_residual)(
            _take(values.poses, q.pose), values.landmarks[q.landmark], q.measurement, q.sqrt_info
        )
        sq = jnp.sum(rq * rq, -1)
        cq = jnp.where(q.robust, robust_loss(kernel, sq, k), 0.5 * sq)
        cq = jnp.where(q.mask, cq, 0.0)
    else:
        cq = jnp.zeros((0,), s.dtype)
    return cb, cp, cq


def total_cost(graph: PoseGraph, values: Values, kernel: str = "none", k=1.0):
    """Total cost: GTSAM's ``graph.error(values)`` (0.5 chi2 for Gaussian factors)."""
    cb, cp, cq = factor_costs(graph, values, kernel, k)
    return jnp.sum(cb) + jnp.sum(cp) + jnp.sum(cq)


def chi2(graph: PoseGraph, values: Values):
    """Sum of squared whitened residuals of all factors (no robust kernel)."""
    return 2.0 * total_cost(graph, values, "none")


def factor_indices(graph: PoseGraph):
    """Global scalar indices per factor type: list of (F, m) int arrays."""
    d = tangent_dim(graph)
    N = graph.pose_mask.shape[0]
    ar = jnp.arange(d, dtype=jnp.int32)
    b, p, q = graph.between, graph.prior, graph.points
    ib = jnp.concatenate([d * b.i[:, None] + ar, d * b.j[:, None] + ar], axis=1)
    ip = d * p.i[:, None] + ar
    out = [ib, ip]
    if q.mask.shape[0]:
        iq = jnp.concatenate(
            [
                d * q.pose[:, None] + ar,
                d * N + 2 * q.landmark[:, None] + jnp.arange(2, dtype=jnp.int32),
            ],
            axis=1,
        )
        out.append(iq)
    return out


class Linearization(NamedTuple):
    """Gauss-Newton system at a point: per-type ``J^T W J`` blocks, gradient, Hessian diagonal."""

    blocks: list
    grad: jax.Array
    hdiag: jax.Array
    cost: jax.Array


def _lin_one(res_fn, nvar, dtype):
    def f(*args):
        z = jnp.zeros((nvar,), dtype)
        r = res_fn(z, *args)
        J = jax.jacfwd(res_fn)(z, *args)
        return r, J

    return f


def _between_analytic(Xi, Xj, Z, U):
    """Whitened residual and its (d, 2d) Jacobian in the right perturbations of Xi and Xj.

    With ``E = Z^-1 Xi^-1 Xj`` and ``r = log E``: ``dr/d(delta_j) = Jr^-1(r)`` (jaxlie's ``jlog``)
    and ``dr/d(delta_i) = -Jr^-1(r) Ad((Xi^-1 Xj)^-1)``. Measured on sphere2500 (8192 padded
    SE(3) edges, this CPU): the whole linearisation takes 0.04 s against 0.39 s with ``jacfwd``
    (0.31 s of it the vmapped jacfwd). Checked against jacfwd and finite differences in the tests.
    """
    Xij = Xi.inverse() @ Xj
    E = Z.inverse() @ Xij
    r = E.log()
    Jl = E.jlog()
    Jj = U @ Jl
    Ji = -Jj @ Xij.inverse().adjoint()
    return (U @ r).astype(U.dtype), jnp.concatenate([Ji, Jj], axis=-1).astype(U.dtype)


def _prior_analytic(X, Z, U):
    E = Z.inverse() @ X
    return (U @ E.log()).astype(U.dtype), (U @ E.jlog()).astype(U.dtype)


def linearize(
    graph: PoseGraph, values: Values, kernel: str = "none", k=1.0, *, analytic: bool = True
) -> Linearization:
    """Blocks ``w J^T J``, gradient ``sum w J^T r`` (n,), diagonal of H and the cost.

    ``analytic=False`` uses ``jax.jacfwd`` for every factor (reference for the tests).
    """
    d = tangent_dim(graph)
    G = _group(graph)
    b, p, q = graph.between, graph.prior, graph.points
    dtype = b.sqrt_info.dtype
    n = num_unknowns(graph)
    idx = factor_indices(graph)

    def rb(z, Xi, Xj, Z, U):
        return between_residual(Xi @ G.exp(z[:d]), Xj @ G.exp(z[d:]), Z, U)

    def rp(z, X, Z, U):
        return prior_residual(X @ G.exp(z), Z, U)

    def rq(z, X, lm, zz, U):
        return point_residual(X @ G.exp(z[:d]), lm + z[d:], zz, U)

    def weigh(r, J, robust, mask):
        s = jnp.sum(r * r, -1)
        w = jnp.where(robust, robust_weight(kernel, s, k), 1.0)
        c = jnp.where(robust, robust_loss(kernel, s, k), 0.5 * s)
        w = jnp.where(mask, w, 0.0)
        c = jnp.where(mask, c, 0.0)
        H = w[:, None, None] * jnp.einsum("fri,frj->fij", J, J)
        g = w[:, None] * jnp.einsum("fri,fr->fi", J, r)
        return H, g, c

    fb = _between_analytic if analytic else _lin_one(rb, 2 * d, dtype)
    r1, J1 = jax.vmap(fb)(
        _take(values.poses, b.i), _take(values.poses, b.j), b.measurement, b.sqrt_info
    )
    H1, g1, c1 = weigh(r1, J1, b.robust, b.mask)
    fp = _prior_analytic if analytic else _lin_one(rp, d, dtype)
    r2, J2 = jax.vmap(fp)(_take(values.poses, p.i), p.measurement, p.sqrt_info)
    H2, g2, c2 = weigh(r2, J2, jnp.zeros_like(p.mask), p.mask)
    blocks, grads, costs = [H1, H2], [g1, g2], [c1, c2]
    if q.mask.shape[0]:
        r3, J3 = jax.vmap(_lin_one(rq, d + 2, dtype))(
            _take(values.poses, q.pose), values.landmarks[q.landmark], q.measurement, q.sqrt_info
        )
        H3, g3, c3 = weigh(r3, J3, q.robust, q.mask)
        blocks.append(H3)
        grads.append(g3)
        costs.append(c3)
    grad = jnp.zeros((n,), dtype)
    hdiag = jnp.zeros((n,), dtype)
    for ix, H, g in zip(idx, blocks, grads, strict=True):
        grad = grad.at[ix.reshape(-1)].add(g.reshape(-1))
        hdiag = hdiag.at[ix.reshape(-1)].add(jnp.diagonal(H, axis1=-2, axis2=-1).reshape(-1))
    cost = sum(jnp.sum(c) for c in costs)
    return Linearization(blocks=blocks, grad=grad, hdiag=hdiag, cost=cost)


def _hess(f):
    """Forward-over-forward Hessian: for these 3..12 inputs it compiles in half the time of
    ``jax.hessian`` (forward-over-reverse), 4.2 s vs 8.1 s here for the SE(2) factor set."""
    return jax.jacfwd(jax.jacfwd(f))


def exact_hessian_blocks(graph: PoseGraph, values: Values, kernel: str = "none", k=1.0):
    """Per-factor exact Hessians of the cost in the local perturbations (for implicit gradients).

    Same sparsity as the Gauss-Newton blocks: a factor's cost depends only on its own variables.
    """
    d = tangent_dim(graph)
    G = _group(graph)
    b, p, q = graph.between, graph.prior, graph.points
    dtype = b.sqrt_info.dtype

    def cb(z, Xi, Xj, Z, U, robust, mask):
        r = between_residual(Xi @ G.exp(z[:d]), Xj @ G.exp(z[d:]), Z, U)
        s = jnp.sum(r * r)
        c = jnp.where(robust, robust_loss(kernel, s, k), 0.5 * s)
        return jnp.where(mask, c, 0.0)

    def cp(z, X, Z, U, mask):
        r = prior_residual(X @ G.exp(z), Z, U)
        return jnp.where(mask, 0.5 * jnp.sum(r * r), 0.0)

    def cq(z, X, lm, zz, U, robust, mask):
        r = point_residual(X @ G.exp(z[:d]), lm + z[d:], zz, U)
        s = jnp.sum(r * r)
        c = jnp.where(robust, robust_loss(kernel, s, k), 0.5 * s)
        return jnp.where(mask, c, 0.0)

    zb = jnp.zeros((2 * d,), dtype)
    H1 = jax.vmap(lambda *a: _hess(cb)(zb, *a))(
        _take(values.poses, b.i),
        _take(values.poses, b.j),
        b.measurement,
        b.sqrt_info,
        b.robust,
        b.mask,
    )
    zp = jnp.zeros((d,), dtype)
    H2 = jax.vmap(lambda *a: _hess(cp)(zp, *a))(
        _take(values.poses, p.i), p.measurement, p.sqrt_info, p.mask
    )
    out = [H1, H2]
    if q.mask.shape[0]:
        zq = jnp.zeros((d + 2,), dtype)
        H3 = jax.vmap(lambda *a: _hess(cq)(zq, *a))(
            _take(values.poses, q.pose),
            values.landmarks[q.landmark],
            q.measurement,
            q.sqrt_info,
            q.robust,
            q.mask,
        )
        out.append(H3)
    return out
