"""OSPA / GOSPA with the Hungarian solver against scipy's optimal assignment."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from jaxslam.tracking.metrics import gospa, hungarian, ospa

K = 7


@pytest.fixture(scope="module")
def fns():
    return (
        jax.jit(hungarian),
        jax.jit(ospa, static_argnames=("p", "c")),
        jax.jit(gospa, static_argnames=("p", "c")),
    )


def _ospa_ref(X, Y, p, c):
    m, n = len(X), len(Y)
    if m == n == 0:
        return 0.0
    if m > n:
        X, Y, m, n = Y, X, n, m
    if m == 0:
        return c
    D = np.minimum(np.linalg.norm(X[:, None] - Y[None], axis=-1), c) ** p
    r, col = linear_sum_assignment(D)
    return ((D[r, col].sum() + c**p * (n - m)) / n) ** (1 / p)


def _gospa_ref(X, Y, p, c):
    m, n = len(X), len(Y)
    if m == 0 or n == 0:
        return (c**p / 2 * (m + n)) ** (1 / p)
    D = np.minimum(np.linalg.norm(X[:, None] - Y[None], axis=-1) ** p, c**p)
    r, col = linear_sum_assignment(D)
    return (D[r, col].sum() + c**p / 2 * (m + n - 2 * len(r))) ** (1 / p)


def test_hungarian_is_optimal(fns):
    solve = fns[0]
    rng = np.random.default_rng(0)
    for t in range(40):
        C = rng.uniform(0, 50, (K, K)) ** rng.choice([1, 2])
        if t % 3 == 0:  # the ties that padding creates
            C[4:, :] = 0.0
            C[:, 5:] = 7.0
        cols, total = solve(jnp.asarray(C))
        assert sorted(np.asarray(cols).tolist()) == list(range(K))
        r, c = linear_sum_assignment(C)
        np.testing.assert_allclose(float(total), C[r, c].sum(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(C[np.arange(K), np.asarray(cols)].sum(), float(total))


@pytest.mark.parametrize("p", [1.0, 2.0])
def test_ospa_gospa_equal_scipy(fns, p):
    _, f_ospa, f_gospa = fns
    rng = np.random.default_rng(int(p))
    c = 60.0
    for _ in range(20):
        m, n = rng.integers(0, K + 1, 2)
        X = rng.uniform(0, 150, (K, 2))
        Y = X + rng.normal(0, 30, (K, 2))
        Y = rng.permutation(Y)
        xm, ym = np.arange(K) < m, np.arange(K) < n
        o = f_ospa(X, xm, Y, ym, p=p, c=c)
        np.testing.assert_allclose(
            float(o.ospa), _ospa_ref(X[:m], Y[:n], p, c), rtol=1e-6, atol=1e-9
        )
        # localisation^p + cardinality^p = ospa^p
        np.testing.assert_allclose(
            float(o.localisation) ** p + float(o.cardinality) ** p,
            float(o.ospa) ** p,
            rtol=1e-9,
            atol=1e-9,
        )
        g = f_gospa(X, xm, Y, ym, p=p, c=c)
        np.testing.assert_allclose(
            float(g.gospa), _gospa_ref(X[:m], Y[:n], p, c), rtol=1e-6, atol=1e-9
        )
        np.testing.assert_allclose(
            float(g.localisation) ** p + c**p / 2 * (float(g.missed) + float(g.false)),
            float(g.gospa) ** p,
            rtol=1e-6,
            atol=1e-9,
        )


def test_edge_cases(fns):
    _, f_ospa, f_gospa = fns
    X = np.zeros((K, 2))
    none = np.zeros(K, bool)
    one = np.arange(K) < 1
    assert float(f_ospa(X, none, X, none, p=1.0, c=10.0).ospa) == 0.0
    assert float(f_ospa(X, one, X, none, p=1.0, c=10.0).ospa) == pytest.approx(10.0)
    assert float(f_ospa(X, one, X, one, p=1.0, c=10.0).ospa) == pytest.approx(0.0, abs=1e-12)
    g = f_gospa(X, one, X, none, p=1.0, c=10.0)
    assert float(g.missed) == 1 and float(g.false) == 0 and float(g.gospa) == pytest.approx(5.0)
