"""The shared robust kernels and numerics: closed-form IRLS weights against autodiff of the loss
(the GTSAM comparison of both is in tests/posegraph/test_solver.py), safe functions' values
against NumPy and their gradients finite where the naive form is not."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.errors import ConfigError
from jaxslam.numerics import inv2x2, inv2x2_entries, safe_div, safe_norm, safe_sqrt
from jaxslam.robust import KERNELS, canonical_kernel, robust_loss, robust_weight

S = np.array([0.0, 1e-6, 0.01, 0.3, 0.9, 1.0, 1.7, 4.0, 9.0, 100.0])


@pytest.mark.parametrize("kernel", [*KERNELS, "gm"])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_weight_is_twice_the_loss_derivative(kernel, dtype):
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        pytest.skip("float64 needs x64 (conftest enables it for the suite)")
    k = 1.3
    s = jnp.asarray(S, dtype)
    auto = 2.0 * jax.vmap(jax.grad(lambda t: robust_loss(kernel, t, k)))(s)
    w = robust_weight(kernel, s, k)
    assert w.dtype == dtype
    tol = 1e-5 if dtype == jnp.float32 else 1e-12
    np.testing.assert_allclose(np.asarray(w), np.asarray(auto), rtol=tol, atol=tol)
    # the weight itself is differentiable at zero error (IRLS inside an implicit gradient)
    g = jax.grad(lambda t: robust_weight(kernel, t, k))(jnp.asarray(0.0, dtype))
    assert np.isfinite(float(g))
    assert float(robust_weight(kernel, s[0], k)) == 1.0  # no down-weighting of a perfect fit


def test_kernel_names():
    assert canonical_kernel("gm") == "geman_mcclure"
    np.testing.assert_array_equal(
        robust_weight("gm", jnp.asarray(S), 0.7),
        robust_weight("geman_mcclure", jnp.asarray(S), 0.7),
    )
    with pytest.raises(ConfigError, match="unknown robust kernel 'tukey'"):
        robust_weight("tukey", jnp.asarray(S), 1.0)
    with pytest.raises(ConfigError):
        robust_loss("Huber", jnp.asarray(S), 1.0)


def test_safe_numerics():
    x = jnp.asarray([0.0, 2.0, -1.0, 4.0])
    y = jnp.asarray([0.0, 4.0, 2.0, 0.0])
    np.testing.assert_allclose(safe_div(x, y), [0.0, 0.5, -0.5, 0.0])
    np.testing.assert_allclose(safe_sqrt(x), [0.0, np.sqrt(2.0), 0.0, 2.0])
    np.testing.assert_allclose(safe_norm(jnp.asarray([9.0, 0.0])), [3.0, 0.0])
    assert np.isfinite(jax.grad(lambda t: safe_sqrt(t))(0.0))
    assert not np.isfinite(jax.grad(jnp.sqrt)(0.0))  # the naive form the safe one replaces
    assert np.isfinite(jax.grad(lambda t: safe_div(1.0, t))(0.0))
    Z = np.array([[2.0, 0.3], [0.3, 0.5]])
    inv, det = inv2x2(jnp.asarray(Z))
    np.testing.assert_allclose(inv, np.linalg.inv(Z), rtol=1e-6)
    np.testing.assert_allclose(det, np.linalg.det(Z), rtol=1e-6)
    np.testing.assert_allclose(
        np.reshape(inv2x2_entries(*Z.ravel()), (2, 2)), np.linalg.inv(Z), rtol=1e-12
    )
