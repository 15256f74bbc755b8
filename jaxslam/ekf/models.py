"""Motion and observation models of 2D EKF-SLAM, with Jacobians from ``jax.jacfwd``.

Frames and units: the robot pose is ``[x, y, theta]`` in the world frame (metres, radians);
landmarks are world points ``[x, y]``; a range-bearing measurement is ``[range_m, bearing_rad]``
with the bearing measured in the robot frame, counter-clockwise from its x axis.

Every motion model has the signature ``f(pose, u, noise) -> pose`` where the additive Gaussian
``noise`` perturbs the first ``noise_dim`` entries of ``u`` (its covariance is ``Q``).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Float
from jaxslam.geometry import wrap_angle

__all__ = [
    "MotionModel",
    "odometry_motion",
    "unicycle_motion",
    "ackermann_motion",
    "range_bearing",
    "inverse_range_bearing",
    "motion_jacobians",
    "observation_jacobians",
    "inverse_observation_jacobians",
    "MOTION_MODELS",
]


def odometry_motion(pose: Float[Array, "3"], u: Float[Array, "2"], noise: Float[Array, "2"]):
    """The classic course model: ``u = [dx, dalpha]``; move ``dx`` forward along the current
    heading, then turn by ``dalpha`` (both perturbed by ``noise``)."""
    dx = u[0] + noise[0]
    da = u[1] + noise[1]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([pose[0] + c * dx, pose[1] + s * dx, wrap_angle(pose[2] + da)])


def unicycle_motion(pose: Float[Array, "3"], u: Float[Array, "3"], noise: Float[Array, "2"]):
    """Unicycle ``u = [v (m/s), omega (rad/s), dt (s)]``, noise on (v, omega).

    Midpoint integration (second order, exact for straight lines, no 1/omega singularity):
    ``x += v dt cos(theta + omega dt / 2)``.
    """
    v = u[0] + noise[0]
    w = u[1] + noise[1]
    dt = u[2]
    mid = pose[2] + 0.5 * w * dt
    return jnp.stack(
        [
            pose[0] + v * dt * jnp.cos(mid),
            pose[1] + v * dt * jnp.sin(mid),
            wrap_angle(pose[2] + w * dt),
        ]
    )


@dataclass(frozen=True)
class AckermannGeometry:
    """Car geometry of the Ackermann model (metres), defaults of the Victoria Park car.

    Attributes:
        L: distance between the axles.
        H: lateral offset of the rear-left wheel encoder from the centreline.
        a: longitudinal offset of the laser from the rear axle (0.95 ahead of the front axle + L).
        b: lateral offset of the laser from the centreline (left positive).
    """

    L: float = 2.83
    H: float = 0.76
    a: float = 3.78
    b: float = 0.5


def ackermann_motion(
    pose: Float[Array, "3"],
    u: Float[Array, "3"],
    noise: Float[Array, "2"],
    geom: AckermannGeometry = AckermannGeometry(),
):
    """Guivant & Nebot's car model; the state is the *laser* pose (so that observations are plain
    range-bearing). ``u = [v_encoder (m/s), steering (rad), dt (s)]``, noise on (v, steering).

    The encoder speed is converted to the rear-axle centre, ``v_c = v / (1 - tan(steer) H / L)``,
    and the laser, offset by (a, b) from the rear-axle centre, moves with
    ``v_c [cos phi, sin phi] + omega x r`` where ``omega = v_c tan(steer) / L``.
    """
    v = u[0] + noise[0]
    st = u[1] + noise[1]
    dt = u[2]
    tan = jnp.tan(st)
    vc = v / (1.0 - tan * geom.H / geom.L)
    w = vc * tan / geom.L
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    xd = vc * c - w * (geom.a * s + geom.b * c)
    yd = vc * s + w * (geom.a * c - geom.b * s)
    return jnp.stack([pose[0] + dt * xd, pose[1] + dt * yd, wrap_angle(pose[2] + dt * w)])


MOTION_MODELS: dict[str, tuple[Callable, int, int]] = {
    # name: (function, control dimension, noise dimension)
    "odometry": (odometry_motion, 2, 2),
    "unicycle": (unicycle_motion, 3, 2),
    "ackermann": (ackermann_motion, 3, 2),
}

MotionModel = Callable[[Array, Array, Array], Array]


def range_bearing(pose: Float[Array, "3"], lm: Float[Array, "2"]) -> Float[Array, "2"]:
    """Range and bearing of world point ``lm`` seen from ``pose``.

    NaN-safe: at zero range the value is [0, -theta] and the Jacobian finite (double-where).
    """
    d = lm - pose[:2]
    r2 = d[0] * d[0] + d[1] * d[1]
    ok = r2 > 0
    d_safe = jnp.where(ok, d, jnp.ones_like(d))
    r = jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    b = jnp.where(ok, jnp.arctan2(d_safe[1], d_safe[0]), 0.0)
    return jnp.stack([r, wrap_angle(b - pose[2])])


def inverse_range_bearing(pose: Float[Array, "3"], z: Float[Array, "2"]) -> Float[Array, "2"]:
    """World point at range-bearing ``z`` from ``pose`` (the inverse observation model)."""
    a = pose[2] + z[1]
    return jnp.stack([pose[0] + z[0] * jnp.cos(a), pose[1] + z[0] * jnp.sin(a)])


def motion_jacobians(f: Callable, pose, u, noise):
    """``(f(pose, u, noise), df/dpose, df/dnoise)`` by forward-mode autodiff."""
    out = f(pose, u, noise)
    F_x, F_n = jax.jacfwd(f, argnums=(0, 2))(pose, u, noise)
    return out, F_x, F_n


def observation_jacobians(pose, lm):
    """``(h, dh/dpose (2x3), dh/dlm (2x2))`` of :func:`range_bearing`."""
    h = range_bearing(pose, lm)
    H_r, H_l = jax.jacfwd(range_bearing, argnums=(0, 1))(pose, lm)
    return h, H_r, H_l


def inverse_observation_jacobians(pose, z):
    """``(g, dg/dpose (2x3), dg/dz (2x2))`` of :func:`inverse_range_bearing`."""
    g = inverse_range_bearing(pose, z)
    G_r, G_z = jax.jacfwd(inverse_range_bearing, argnums=(0, 1))(pose, z)
    return g, G_r, G_z
