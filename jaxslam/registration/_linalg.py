"""Small linear algebra of ICP: residual Jacobians, Gauss-Newton normal equations and their
solve, the Kabsch step, GICP's combined covariances (private: the public API is
:mod:`jaxslam.registration.icp`).

Written for XLA on the CPU: the normal equations are sums of per-point products in one variadic
reduction (:func:`sum_all`) rather than batched tiny ``einsum`` dots, and 3x3 systems are solved by
the adjugate.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import jaxlie

from jaxslam._types import Array, Float

__all__ = [
    "dof",
    "jacobians",
    "information",
    "sym_inverse",
    "gicp_mahalanobis",
    "kabsch",
    "adjugate3",
    "solve3",
    "sum_all",
    "normal_terms",
    "sym_matrix",
    "gn_solve",
    "solve_step",
    "gn_step",
    "jacobian_columns",
    "gicp_step",
]


def dof(dim: int) -> int:
    return 3 if dim == 2 else 6


def jacobians(p: Float[Array, "N d"], n: Float[Array, "N d"] | None):
    """Rows of d residual / d (v, w) for left perturbations: p2plane (N, k) or p2p (N, d, k)."""
    dim = p.shape[-1]
    if n is not None:
        if dim == 2:
            rot = p[:, 0] * n[:, 1] - p[:, 1] * n[:, 0]
            return jnp.concatenate([n, rot[:, None]], -1)
        return jnp.concatenate([n, jnp.cross(p, n)], -1)
    N = p.shape[0]
    eye = jnp.broadcast_to(jnp.eye(dim, dtype=p.dtype), (N, dim, dim))
    if dim == 2:
        rot = jnp.stack([-p[:, 1], p[:, 0]], -1)[..., None]
        return jnp.concatenate([eye, rot], -1)
    z = jnp.zeros_like(p[:, 0])
    x, y, w = p[:, 0], p[:, 1], p[:, 2]
    # -[p]x
    skew = jnp.stack(
        [jnp.stack([z, w, -y], -1), jnp.stack([-w, z, x], -1), jnp.stack([y, -x, z], -1)], -2
    )
    return jnp.concatenate([eye, skew], -1)


def information(p, q, n, w, method: str, maha=None):
    if method == "p2plane":
        J = jacobians(p, n)
        return jnp.einsum("n,ni,nj->ij", w, J, J)
    J = jacobians(p, None)
    if method == "gicp":
        return jnp.einsum("n,nri,nrs,nsj->ij", w, J, maha, J)
    return jnp.einsum("n,nri,nrj->ij", w, J, J)


def sym_inverse(C):
    """Inverse of batched symmetric 2x2 / 3x3 matrices by the adjugate (N, d, d) (the sums of
    plane covariances here are positive definite: no zero determinant)."""
    if C.shape[-1] == 2:
        a, b, d = C[:, 0, 0], C[:, 0, 1], C[:, 1, 1]
        det = a * d - b * b
        M = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-b, a], -1)], -2)
        return M / det[:, None, None]
    adj, det = adjugate3(C)
    return adj / det[:, None, None]


def gicp_mahalanobis(nq, np_rot, eps):
    """(C_q + R C_p R')^-1 with C = I - (1 - eps) n n' (zero normal: C = I), (N, d, d).
    The sum's eigenvalues are at least 2 eps, so the inverse is always finite."""
    d = nq.shape[-1]
    a = 1.0 - eps
    C = 2.0 * jnp.eye(d, dtype=nq.dtype) - a * (
        nq[:, :, None] * nq[:, None, :] + np_rot[:, :, None] * np_rot[:, None, :]
    )
    return sym_inverse(C)


def kabsch(p, q, w, eps):
    """Weighted rigid step T with T p ~ q; returns (T, ok)."""
    dim = p.shape[-1]
    sw = jnp.sum(w)
    swp = jnp.where(sw > 0, sw, 1.0)
    pm = jnp.sum(w[:, None] * p, 0) / swp
    qm = jnp.sum(w[:, None] * q, 0) / swp
    pc, qc = p - pm, q - qm
    if dim == 2:
        s = jnp.sum(w * (pc[:, 0] * qc[:, 1] - pc[:, 1] * qc[:, 0]))
        c = jnp.sum(w * (pc[:, 0] * qc[:, 0] + pc[:, 1] * qc[:, 1]))
        ok = (s * s + c * c) > 0
        th = jnp.arctan2(jnp.where(ok, s, 0.0), jnp.where(ok, c, 1.0))
        cth, sth = jnp.cos(th), jnp.sin(th)
        t = qm - jnp.stack([cth * pm[0] - sth * pm[1], sth * pm[0] + cth * pm[1]])
        T = jaxlie.SE2.from_rotation_and_translation(jaxlie.SO2.from_radians(th), t)
        return T, ok
    H = jnp.einsum("n,ni,nj->ij", w, pc, qc)
    sv = jnp.linalg.svd(jax.lax.stop_gradient(H), compute_uv=False)
    ok = sv[1] > eps * sv[0]
    Hs = jnp.where(ok, H, jnp.eye(3, dtype=H.dtype) + jnp.diag(jnp.arange(3, dtype=H.dtype)))
    U, _, Vt = jnp.linalg.svd(Hs)
    V = Vt.T
    dsign = jnp.sign(jnp.linalg.det(V @ U.T))
    D = jnp.diag(jnp.stack([jnp.ones_like(dsign), jnp.ones_like(dsign), dsign]))
    R = V @ D @ U.T
    t = qm - R @ pm
    T = jaxlie.SE3.from_rotation_and_translation(jaxlie.SO3.from_matrix(R), t)
    return T, ok


def adjugate3(A):
    """Adjugate and determinant of (..., 3, 3) matrices, from cross products of the rows."""
    r0, r1, r2 = A[..., 0, :], A[..., 1, :], A[..., 2, :]
    c0, c1, c2 = jnp.cross(r1, r2), jnp.cross(r2, r0), jnp.cross(r0, r1)
    return jnp.stack([c0, c1, c2], -1), jnp.sum(r0 * c0, -1)


def solve3(A, b):
    """3x3 solve by the adjugate (faster than LAPACK for many tiny systems)."""
    adj, det = adjugate3(A)
    ok = det != 0
    inv = adj / jnp.where(ok, det, 1.0)
    return jnp.where(ok, inv @ b, jnp.nan)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def sum_all(terms, axes):
    """Sums of several arrays in one variadic reduction: its fused loop computes the inputs of a
    point once for all the sums (separate sums each recompute the band search's select chain on
    the CPU). Differentiable: the tangent is the sum of the tangents (JAX's rule for a general
    ``lax.reduce`` fails on terms that do not depend on the input)."""
    zero = jnp.zeros((), terms[0].dtype)
    return jax.lax.reduce(
        tuple(terms),
        (zero,) * len(terms),
        lambda xs, ys: tuple(a + b for a, b in zip(xs, ys, strict=True)),
        axes,
    )


@sum_all.defjvp
def _sum_all_jvp(axes, primals, tangents):
    (terms,), (dterms,) = primals, tangents
    return sum_all(terms, axes), tuple(jnp.sum(d, axis=axes) for d in dterms)


def normal_terms(cols, r, w):
    """The products whose sums are the normal equations: 6 (or 21) entries of H, then g."""
    k = len(cols)
    wc = [w * c for c in cols]
    pairs = [(a, b) for a in range(k) for b in range(a, k)]
    return pairs, tuple(wc[a] * cols[b] for a, b in pairs) + tuple(c * r for c in wc)


def sym_matrix(pairs, sums, k):
    ent = dict(zip(pairs, sums[: len(pairs)], strict=True))
    return jnp.stack([jnp.stack([ent[min(a, b), max(a, b)] for b in range(k)]) for a in range(k)])


def gn_solve(pairs, sums, k, dim):
    """Gauss-Newton step from the sums of :func:`normal_terms`: (exp(delta), ok)."""
    H = sym_matrix(pairs, sums, k)
    g = jnp.stack(sums[len(pairs) : len(pairs) + k])
    return solve_step(H, g, k, dim)


def solve_step(H, g, k, dim):
    """exp(-H^-1 g) (slightly damped), and whether the step is finite and H non-zero."""
    scale = jnp.trace(H) / k
    ok_scale = scale > 0
    damp = jnp.where(ok_scale, scale, 1.0) * jnp.asarray(1e-12, H.dtype)
    Hs = jnp.where(ok_scale, H, jnp.eye(k, dtype=H.dtype)) + damp * jnp.eye(k, dtype=H.dtype)
    delta = -(solve3(Hs, g) if k == 3 else jnp.linalg.solve(Hs, g))
    ok = ok_scale & jnp.all(jnp.isfinite(delta))
    delta = jnp.where(ok, delta, 0.0)
    g_ = jaxlie.SE2 if dim == 2 else jaxlie.SE3
    return g_.exp(delta), ok


def gn_step(p, q, n, w, dim, eps):
    J = jacobians(p, n)
    r = jnp.sum(n * (p - q), -1)
    # the 6 + 3 distinct entries as plain sums: under vmap, einsum here becomes batched tiny dots
    # (or YNN reductions) that were most of a 2D iteration on the CPU
    k = J.shape[-1]
    pairs, terms = normal_terms([J[:, a] for a in range(k)], r, w)
    return gn_solve(pairs, sum_all(terms, (0,)), k, dim)


def jacobian_columns(p):
    """Columns of the p2p Jacobian rows ``[I | -[p]x]`` (3D) or ``[I | perp(p)]`` (2D) as
    lists of per-point arrays, with Python 0 / 1 where constant (folded when traced)."""
    if p.shape[-1] == 2:
        return [[1.0, 0.0], [0.0, 1.0], [-p[:, 1], p[:, 0]]]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    return eye + [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]]


def _mul(a, b):
    if isinstance(a, float):
        return 0.0 if a == 0.0 else (b if a == 1.0 else a * b)
    if isinstance(b, float):
        return _mul(b, a)
    return a * b


def _add(a, b):
    if isinstance(a, float) and a == 0.0:
        return b
    if isinstance(b, float) and b == 0.0:
        return a
    return a + b


def gicp_step(p, q, maha, w, dim):
    """Gauss-Newton step of GICP from per-point products summed in one variadic reduction
    (batched (N, 3, 3) x (N, 3, 6) einsums are slow tiny dots on the CPU)."""
    d = p.shape[-1]
    cols = jacobian_columns(p)
    k = len(cols)
    r = [p[:, a] - q[:, a] for a in range(d)]
    m = [[maha[:, a, b] for b in range(d)] for a in range(d)]
    mj = []  # M J column by column
    for c in cols:
        col = []
        for a in range(d):
            acc = 0.0
            for b in range(d):
                acc = _add(acc, _mul(c[b], m[a][b]))
            col.append(acc)
        mj.append(col)
    pairs = [(a, b) for a in range(k) for b in range(a, k)]
    terms = []
    for a, b in pairs:
        acc = 0.0
        for i in range(d):
            acc = _add(acc, _mul(cols[a][i], mj[b][i]))
        terms.append(w * acc)
    for a in range(k):
        acc = 0.0
        for i in range(d):
            acc = _add(acc, _mul(mj[a][i], r[i]))
        terms.append(w * acc)
    return gn_solve(pairs, sum_all(tuple(terms), (0,)), k, dim)
