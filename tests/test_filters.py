from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import multivariate_normal

from jaxslam.filters import gaussian_logpdf, joseph_update, mahalanobis2


def _spd(rng, n):
    A = rng.normal(size=(n, n))
    return A @ A.T + n * np.eye(n)


def test_joseph_equals_textbook_kalman():
    rng = np.random.default_rng(0)
    n, m = 5, 2
    x, P = rng.normal(size=n), _spd(rng, n)
    H, R, v = rng.normal(size=(m, n)), _spd(rng, m), rng.normal(size=m)
    xn, Pn, S = joseph_update(
        jnp.asarray(x), jnp.asarray(P), jnp.asarray(v), jnp.asarray(H), jnp.asarray(R)
    )
    S_ref = H @ P @ H.T + R
    K = P @ H.T @ np.linalg.inv(S_ref)
    np.testing.assert_allclose(S, S_ref, rtol=1e-12)
    np.testing.assert_allclose(xn, x + K @ v, rtol=1e-10)
    np.testing.assert_allclose(Pn, P - K @ S_ref @ K.T, rtol=1e-9, atol=1e-10)


def test_logpdf_and_mahalanobis_match_scipy():
    rng = np.random.default_rng(1)
    S, v = _spd(rng, 3), rng.normal(size=3)
    np.testing.assert_allclose(
        gaussian_logpdf(jnp.asarray(v), jnp.asarray(S)),
        multivariate_normal(np.zeros(3), S).logpdf(v),
        rtol=1e-12,
    )
    np.testing.assert_allclose(
        mahalanobis2(jnp.asarray(v), jnp.asarray(S)), v @ np.linalg.solve(S, v), rtol=1e-12
    )
    g = jax.grad(lambda s: gaussian_logpdf(jnp.asarray(v), s * jnp.asarray(S)))(1.0)
    eps = 1e-6
    fd = (
        float(gaussian_logpdf(jnp.asarray(v), (1 + eps) * jnp.asarray(S)))
        - float(gaussian_logpdf(jnp.asarray(v), (1 - eps) * jnp.asarray(S)))
    ) / (2 * eps)
    np.testing.assert_allclose(g, fd, rtol=1e-6)
