"""Kalman update in Joseph form, Mahalanobis gating and Gaussian log-likelihoods."""

from __future__ import annotations

import jax.numpy as jnp
import jax.scipy.linalg as jsl

from jaxslam._types import Array, Bool, Float

__all__ = [
    "symmetrize",
    "kalman_gain",
    "joseph_update",
    "mahalanobis2",
    "gaussian_logpdf",
    "chi2_gate",
]


def symmetrize(P: Float[Array, "... n n"]) -> Float[Array, "... n n"]:
    """(P + P^T) / 2."""
    return 0.5 * (P + jnp.swapaxes(P, -1, -2))


def kalman_gain(
    P: Float[Array, "n n"], H: Float[Array, "m n"], R: Float[Array, "m m"]
) -> tuple[Float[Array, "n m"], Float[Array, "m m"]]:
    """Gain K = P H^T S^-1 and innovation covariance S = H P H^T + R (Cholesky solve)."""
    PHt = P @ H.T
    S = symmetrize(H @ PHt + R)
    c = jsl.cho_factor(S, lower=True)
    K = jsl.cho_solve(c, PHt.T).T
    return K, S


def joseph_update(
    x: Float[Array, " n"],
    P: Float[Array, "n n"],
    innovation: Float[Array, " m"],
    H: Float[Array, "m n"],
    R: Float[Array, "m m"],
) -> tuple[Float[Array, " n"], Float[Array, "n n"], Float[Array, "m m"]]:
    """Kalman measurement update with the Joseph-form covariance.

    ``P+ = (I - K H) P (I - K H)^T + K R K^T``, symmetrised. Returns (x+, P+, S).
    """
    K, S = kalman_gain(P, H, R)
    x_new = x + K @ innovation
    IKH = jnp.eye(P.shape[-1], dtype=P.dtype) - K @ H
    P_new = symmetrize(IKH @ P @ IKH.T + K @ R @ K.T)
    return x_new, P_new, S


def mahalanobis2(v: Float[Array, "... m"], S: Float[Array, "... m m"]) -> Float[Array, "..."]:
    """Squared Mahalanobis distance v^T S^-1 v (Cholesky solve)."""
    L = jnp.linalg.cholesky(S)
    y = jsl.solve_triangular(L, v[..., None], lower=True)[..., 0]
    return jnp.sum(y * y, axis=-1)


def gaussian_logpdf(v: Float[Array, "... m"], S: Float[Array, "... m m"]) -> Float[Array, "..."]:
    """log N(v; 0, S)."""
    L = jnp.linalg.cholesky(S)
    y = jsl.solve_triangular(L, v[..., None], lower=True)[..., 0]
    m = v.shape[-1]
    logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * (jnp.sum(y * y, axis=-1) + logdet + m * jnp.log(2.0 * jnp.pi).astype(v.dtype))


def chi2_gate(d2: Float[Array, "..."], threshold: float | Float[Array, ""]) -> Bool[Array, "..."]:
    """Individual-compatibility gate: d2 < threshold."""
    return d2 < threshold
