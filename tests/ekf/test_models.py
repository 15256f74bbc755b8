"""Jacobians of the EKF-SLAM models: jacfwd vs finite differences and vs the course's analytic forms."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.baselines import ekf_numpy as ref
from jaxslam.ekf.models import (
    AckermannGeometry,
    ackermann_motion,
    inverse_observation_jacobians,
    motion_jacobians,
    observation_jacobians,
    odometry_motion,
    range_bearing,
    unicycle_motion,
)

RNG = np.random.default_rng(0)
POSES = [np.array([0.3, -1.2, 0.4]), np.array([-2.0, 0.5, -2.9]), np.array([1.0, 1.0, 3.1])]


def _fd(f, x, eps=1e-6):
    x = np.asarray(x, float)
    cols = []
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        cols.append((np.asarray(f(x + d)) - np.asarray(f(x - d))) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize("pose", POSES)
def test_observation_jacobians_vs_fd_and_course(pose):
    lm = pose[:2] + np.array([2.0, -1.5])
    h, Hr, Hl = observation_jacobians(jnp.asarray(pose), jnp.asarray(lm))
    y, Y_r, Y_p = ref.observe(pose, lm)
    np.testing.assert_allclose(h[0], y[0], rtol=1e-12)
    assert abs(np.sin(h[1] - y[1])) < 1e-12
    np.testing.assert_allclose(Hr, Y_r, atol=1e-12)
    np.testing.assert_allclose(Hl, Y_p, atol=1e-12)
    np.testing.assert_allclose(
        Hr, _fd(lambda p: range_bearing(jnp.asarray(p), jnp.asarray(lm)), pose), atol=1e-7
    )
    np.testing.assert_allclose(
        Hl, _fd(lambda q: range_bearing(jnp.asarray(pose), jnp.asarray(q)), lm), atol=1e-7
    )


@pytest.mark.parametrize("pose", POSES)
def test_inverse_observation_jacobians_vs_course(pose):
    z = np.array([3.2, -0.7])
    g, Gr, Gz = inverse_observation_jacobians(jnp.asarray(pose), jnp.asarray(z))
    p, P_r, P_y = ref.inv_observe(pose, z)
    np.testing.assert_allclose(g, p, atol=1e-12)
    np.testing.assert_allclose(Gr, P_r, atol=1e-12)
    np.testing.assert_allclose(Gz, P_y, atol=1e-12)
    # inverse of the observation model
    np.testing.assert_allclose(range_bearing(jnp.asarray(pose), g), z, atol=1e-12)


@pytest.mark.parametrize("pose", POSES)
def test_odometry_motion_jacobians_vs_course(pose):
    u = np.array([0.1, 0.05])
    out, F, G = motion_jacobians(odometry_motion, jnp.asarray(pose), jnp.asarray(u), jnp.zeros(2))
    ro, RO_r, RO_n = ref.move(pose, u, np.zeros(2))
    np.testing.assert_allclose(out[:2], ro[:2], atol=1e-12)
    np.testing.assert_allclose(F, RO_r, atol=1e-12)
    np.testing.assert_allclose(G, RO_n, atol=1e-12)


@pytest.mark.parametrize(
    "f, u",
    [
        (unicycle_motion, np.array([0.5, 0.3, 0.1])),
        (unicycle_motion, np.array([0.5, 0.0, 0.1])),
        (
            functools.partial(ackermann_motion, geom=AckermannGeometry()),
            np.array([3.0, 0.2, 0.025]),
        ),
    ],
)
def test_dt_models_jacobians_vs_fd(f, u):
    pose = POSES[0]
    _, F, G = motion_jacobians(f, jnp.asarray(pose), jnp.asarray(u), jnp.zeros(2))
    np.testing.assert_allclose(
        F, _fd(lambda p: f(jnp.asarray(p), jnp.asarray(u), jnp.zeros(2)), pose), atol=1e-7
    )
    np.testing.assert_allclose(
        G,
        _fd(lambda n: f(jnp.asarray(pose), jnp.asarray(u), jnp.asarray(n)), np.zeros(2)),
        atol=1e-7,
    )


def test_unicycle_exact_on_a_straight_line_and_close_on_an_arc():
    p = unicycle_motion(jnp.array([1.0, 2.0, 0.3]), jnp.array([2.0, 0.0, 0.5]), jnp.zeros(2))
    np.testing.assert_allclose(p, [1 + np.cos(0.3), 2 + np.sin(0.3), 0.3], atol=1e-12)
    # arc of radius v/w: exact endpoint vs the midpoint rule, whose error is v w^2 dt^3 / 24
    v, w, dt = 1.0, 0.5, 0.02
    q = unicycle_motion(jnp.zeros(3), jnp.array([v, w, dt]), jnp.zeros(2))
    exact = [v / w * np.sin(w * dt), v / w * (1 - np.cos(w * dt)), w * dt]
    np.testing.assert_allclose(q, exact, rtol=0, atol=1.01 * v * w**2 * dt**3 / 24)


def test_ackermann_straight_and_turning_rate():
    geom = AckermannGeometry(L=2.83, H=0.76, a=3.78, b=0.5)
    p = ackermann_motion(jnp.zeros(3), jnp.array([2.0, 0.0, 0.5]), jnp.zeros(2), geom)
    np.testing.assert_allclose(p, [1.0, 0.0, 0.0], atol=1e-12)
    st = 0.1
    vc = 2.0 / (1 - np.tan(st) * geom.H / geom.L)
    p = ackermann_motion(jnp.zeros(3), jnp.array([2.0, st, 0.01]), jnp.zeros(2), geom)
    np.testing.assert_allclose(p[2], 0.01 * vc * np.tan(st) / geom.L, rtol=1e-12)


def test_range_bearing_grad_finite_at_zero_range():
    g = jax.jacfwd(range_bearing, argnums=(0, 1))(jnp.array([1.0, 1.0, 0.0]), jnp.array([1.0, 1.0]))
    assert all(np.isfinite(np.asarray(x)).all() for x in g)
    gr = jax.grad(lambda lm: jnp.sum(range_bearing(jnp.zeros(3), lm)))(jnp.zeros(2))
    assert np.isfinite(np.asarray(gr)).all()
