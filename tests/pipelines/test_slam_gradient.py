"""Gradients of a SLAM front-end loss through a whole ``lax.scan`` of the front end, against
central finite differences: the matcher's smoothing (``sigma``, which also sets the polishing
field's), squashing (``gain``) and the motion prior's weights are differentiable parameters."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.pipelines import _slam_frontend as frontend
from jaxslam.registration.correlative import CorrelativeConfig, CorrelativeParams
from jaxslam.sim.odometry import noisy_odometry

NAMES = ("sigma", "gain", "prior_translation", "prior_rotation")


def test_front_end_loss_gradient_matches_finite_differences(data_file):
    from jaxslam.io.carmen import read_carmen, scans_to_points

    jax.config.update("jax_enable_x64", True)
    log = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=12)
    pts, mask = scans_to_points(log, max_range=20.0, min_range=0.05)
    odo = noisy_odometry(log.poses, seed=1)
    ref = jnp.asarray(log.poses)
    cfg = frontend.FrontEndConfig(
        matcher=CorrelativeConfig(
            grid_size=256, linear_window=0.2, angular_window=math.radians(4.0),
            angular_step=math.radians(1.0), refine_iterations=8,
        ),
        beams=log.ranges.shape[1], keyframes=4, polish_scale=0.4, polish_iterations=4,
    )  # fmt: skip
    X = frontend.FrontEndInputs(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(odo))
    base = CorrelativeParams.default(jnp.float64)._replace(
        prior_translation=jnp.asarray(3.0), prior_rotation=jnp.asarray(3.0)
    )

    def loss(theta):
        """Mean squared error of consecutive relative poses against the reference (m^2 + rad^2)."""
        p = base._replace(**{k: jnp.exp(theta[i]) for i, k in enumerate(NAMES)})
        est = frontend.run_sequence(X, p, cfg).pose  # init on scan 0, one lax.scan over the rest
        d_est = jax.vmap(frontend._between)(est[:-1], est[1:])
        d_ref = jax.vmap(frontend._between)(ref[:-1], ref[1:])
        e = d_est - d_ref
        e = e.at[:, 2].set(jnp.arctan2(jnp.sin(e[:, 2]), jnp.cos(e[:, 2])))
        return jnp.mean(jnp.sum(e**2, -1))

    theta = jnp.log(jnp.asarray([float(getattr(base, k)) for k in NAMES]))
    f = jax.jit(loss)
    # forward mode (4 tangents through the scan): compiles faster than reverse mode here
    g = np.asarray(jax.jit(jax.jacfwd(loss))(theta))
    eps = 1e-5
    fd = np.array(
        [(float(f(theta.at[i].add(eps))) - float(f(theta.at[i].add(-eps)))) / (2 * eps)
         for i in range(len(NAMES))]
    )  # fmt: skip
    np.testing.assert_allclose(g, fd, rtol=2e-3, atol=1e-9)
    assert np.all(np.isfinite(g)) and np.count_nonzero(np.abs(g) > 1e-8) >= 3
