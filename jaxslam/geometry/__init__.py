"""SE(2)/SE(3) helpers on top of jaxlie, angle wrapping and frame changes.

Poses in the public API are jaxlie ``SE2``/``SE3`` objects or, for the 2D filters, flat
``[x, y, theta]`` vectors (metres, radians). All functions follow the dtype of their inputs and are
safe under ``jit``/``vmap``/``grad``, except :func:`compose_poses` and :func:`between_poses`, the
host NumPy versions for code that loops over poses outside JAX.
"""

from __future__ import annotations

import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxslam._types import Array, Float

__all__ = [
    "wrap_angle",
    "se2_from_xytheta",
    "xytheta_from_se2",
    "compose_xytheta",
    "inverse_xytheta",
    "between_xytheta",
    "to_frame",
    "from_frame",
    "rot2",
    "compose_poses",
    "between_poses",
]


def wrap_angle(a: Float[Array, "..."]) -> Float[Array, "..."]:
    """Wrap angles to [-pi, pi). Gradient is 1 everywhere (no arctan2 at the origin)."""
    a = jnp.asarray(a)
    two_pi = jnp.asarray(2.0 * jnp.pi, dtype=a.dtype)
    return a - two_pi * jnp.floor((a + two_pi / 2) / two_pi)


def rot2(theta: Float[Array, "..."]) -> Float[Array, "... 2 2"]:
    """2x2 rotation matrices of angles ``theta`` (radians)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def se2_from_xytheta(p: Float[Array, "... 3"]) -> jaxlie.SE2:
    """jaxlie SE2 from ``[x, y, theta]``."""
    p = jnp.asarray(p)
    return jaxlie.SE2.from_xy_theta(p[..., 0], p[..., 1], p[..., 2])


def xytheta_from_se2(T: jaxlie.SE2) -> Float[Array, "... 3"]:
    """``[x, y, theta]`` of a jaxlie SE2 (theta in [-pi, pi])."""
    xy = T.translation()
    theta = T.rotation().as_radians()
    return jnp.concatenate([xy, theta[..., None]], axis=-1)


def compose_xytheta(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Pose composition ``a (+) b`` on ``[x, y, theta]`` (b expressed in a's frame)."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return jnp.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], axis=-1)


def inverse_xytheta(a: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Pose inverse on ``[x, y, theta]``."""
    c, s = jnp.cos(a[..., 2]), jnp.sin(a[..., 2])
    x = -c * a[..., 0] - s * a[..., 1]
    y = s * a[..., 0] - c * a[..., 1]
    return jnp.stack([x, y, wrap_angle(-a[..., 2])], axis=-1)


def between_xytheta(a: Float[Array, "... 3"], b: Float[Array, "... 3"]) -> Float[Array, "... 3"]:
    """Relative pose ``a^-1 (+) b``: b expressed in a's frame."""
    return compose_xytheta(inverse_xytheta(a), b)


def to_frame(pose: Float[Array, "3"], p: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """Express global points ``p`` in the frame of ``pose`` = [x, y, theta]."""
    R = rot2(pose[2])
    return (p - pose[:2]) @ R


def from_frame(pose: Float[Array, "3"], p: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """Express points ``p`` given in the frame of ``pose`` in the global frame."""
    R = rot2(pose[2])
    return p @ R.T + pose[:2]


def compose_poses(a, b) -> np.ndarray:
    """``a (+) b`` for (..., 3) ``[x, y, theta]`` (host NumPy), the angle wrapped to (-pi, pi]."""
    a, b = np.asarray(a), np.asarray(b)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    t = a[..., 2] + b[..., 2]
    return np.stack(
        [a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1],
         np.arctan2(np.sin(t), np.cos(t))], -1,
    )  # fmt: skip


def between_poses(a, b) -> np.ndarray:
    """``a^-1 (+) b``: pose ``b`` in the frame of ``a``, for (..., 3) ``[x, y, theta]`` (host
    NumPy), the angle wrapped to (-pi, pi]."""
    a, b = np.asarray(a), np.asarray(b)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    dt = b[..., 2] - a[..., 2]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, np.arctan2(np.sin(dt), np.cos(dt))], -1)
