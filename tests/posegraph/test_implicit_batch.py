"""Implicit-function-theorem gradients vs finite differences; vmap over noisy copies vs a loop."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np
import pytest

from jaxslam.io.g2o import load_posegraph
from jaxslam.posegraph import SolverConfig, optimize, optimized_values, solve

SMALL = (128, 384)
CFG = SolverConfig()


@pytest.fixture(scope="module")
def graph(data_file):
    g, _ = load_posegraph(data_file("posegraph", "gtsam", "pose2example.txt"), capacity=SMALL)
    return g


def _perturbed(g, eps, scale):
    Z = g.between.measurement @ jaxlie.SE2.exp(eps)
    U = g.between.sqrt_info * scale[:, None, None]
    return g._replace(between=g.between._replace(measurement=Z, sqrt_info=U))


def _loss_of_values(v):
    t = v.poses.translation()
    th = v.poses.rotation().as_radians()
    w = jnp.arange(t.shape[0], dtype=t.dtype) / t.shape[0]
    return jnp.sum(w * t[:, 0] ** 2) + jnp.sum(t[:, 1]) + jnp.sum(0.3 * w * th)


def test_implicit_gradient_matches_finite_differences(graph):
    E = graph.between.mask.shape[0]
    eps0 = jnp.zeros((E, 3))
    s0 = jnp.ones((E,))

    def loss(eps, scale):
        return _loss_of_values(optimized_values(_perturbed(graph, eps, scale), CFG))

    g_eps, g_s = jax.jit(jax.grad(loss, argnums=(0, 1)))(eps0, s0)

    def loss_fd(eps, scale):  # forward only, through the (cached) jitted solver
        return float(_loss_of_values(optimize(_perturbed(graph, eps, scale), CFG).values))

    h = 1e-6
    rng = np.random.default_rng(0)
    n_edges = int(np.sum(np.asarray(graph.between.mask)))
    for e in rng.choice(n_edges, 4, replace=False):
        for c in range(3):
            ep = np.zeros((E, 3))
            ep[e, c] = h
            fd = (loss_fd(eps0 + ep, s0) - loss_fd(eps0 - ep, s0)) / (2 * h)
            np.testing.assert_allclose(float(g_eps[e, c]), fd, rtol=1e-4, atol=1e-5)
        sp = np.zeros(E)
        sp[e] = h
        fd = (loss_fd(eps0, s0 + sp) - loss_fd(eps0, s0 - sp)) / (2 * h)
        np.testing.assert_allclose(float(g_s[e]), fd, rtol=1e-4, atol=1e-5)
    # padded (masked) edges get exactly zero gradient
    assert np.all(np.asarray(g_eps)[n_edges:] == 0.0)
    assert np.isfinite(np.asarray(g_eps)).all() and np.abs(np.asarray(g_eps)).max() > 1e-3


def test_vmap_over_256_noisy_copies_of_w100(data_file):
    g, _ = load_posegraph(data_file("posegraph", "gtsam", "w100.graph"), capacity=SMALL)
    E = g.between.mask.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(0), 256)

    def noisy(k):
        eps = 0.02 * jax.random.normal(k, (E, 3), dtype=jnp.float64)
        return _perturbed(g, eps, jnp.ones((E,)))

    batch = jax.vmap(noisy)(keys)
    res = jax.jit(jax.vmap(lambda x: solve(x, CFG)))(batch)
    assert res.final_error.shape == (256,)
    assert np.all(np.asarray(res.code) == 0)
    for b in (0, 77, 255):
        one = optimize(jax.tree_util.tree_map(lambda a, b=b: a[b], batch), CFG)
        np.testing.assert_allclose(float(res.final_error[b]), float(one.final_error), rtol=1e-9)
        np.testing.assert_allclose(
            np.asarray(res.values.poses.parameters()[b]),
            np.asarray(one.values.poses.parameters()),
            atol=1e-8,
        )
    # the copies differ: noise changes the optimum
    assert float(jnp.std(res.final_error)) > 0.01 * float(jnp.mean(res.final_error))
