"""The pose-graph pytree: stacked, padded factors grouped by type.

A :class:`PoseGraph` holds the initial values and every factor as fixed-capacity arrays plus a
boolean mask, so that graphs whose sizes fall in the same bucket (see :func:`bucket`) share one
compilation of the solver. Poses are jaxlie ``SE2``/``SE3`` groups with one leading batch axis.

Factors (all residuals whitened by an upper-triangular square-root information ``U``, with
``U^T U`` = information, so that ``0.5 |U r|^2`` is GTSAM's factor error):

- :class:`Between`: ``r = log(Z^-1 X_i^-1 X_j)`` (GTSAM ``BetweenFactor``; jaxlie tangent order,
  i.e. (x, y, theta) in 2D and (t, omega) in 3D).
- :class:`Prior`: ``r = log(Z^-1 X_i)`` (GTSAM ``PriorFactor``).
- :class:`PointObs`: 2D landmark ``l`` seen from pose ``i``: ``r = X_i^-1 l - z`` (metres, pose
  frame; g2o ``EDGE_SE2_XY``).

Padded entries point at variable 0 with ``mask=False``; they add nothing to the cost or the
normal equations. Padded poses are the identity with ``pose_mask=False``; the solver pins them.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError

__all__ = [
    "Between",
    "Prior",
    "PointObs",
    "PoseGraph",
    "Values",
    "bucket",
    "from_arrays",
    "from_g2o",
    "poses_to_array",
    "poses_from_array",
    "graph_sizes",
]


class Between(NamedTuple):
    """Relative-pose factors ``Z ~ X_i^-1 X_j`` (E of them, padded)."""

    i: Int[Array, "E"]  # noqa: F821, UP037
    j: Int[Array, "E"]  # noqa: F821, UP037
    measurement: jaxlie.SE2 | jaxlie.SE3
    sqrt_info: Float[Array, "E d d"]
    robust: Bool[Array, "E"]  # noqa: F821, UP037
    mask: Bool[Array, "E"]  # noqa: F821, UP037


class Prior(NamedTuple):
    """Unary pose factors ``Z ~ X_i`` (P of them, padded)."""

    i: Int[Array, "P"]  # noqa: F821, UP037
    measurement: jaxlie.SE2 | jaxlie.SE3
    sqrt_info: Float[Array, "P d d"]
    mask: Bool[Array, "P"]  # noqa: F821, UP037


class PointObs(NamedTuple):
    """2D landmark observations ``z ~ X_pose^-1 l`` (K of them, padded), metres, pose frame."""

    pose: Int[Array, "K"]  # noqa: F821, UP037
    landmark: Int[Array, "K"]  # noqa: F821, UP037
    measurement: Float[Array, "K 2"]
    sqrt_info: Float[Array, "K 2 2"]
    robust: Bool[Array, "K"]  # noqa: F821, UP037
    mask: Bool[Array, "K"]  # noqa: F821, UP037


class Values(NamedTuple):
    """The variables: poses (N, padded) and 2D landmarks (L, padded, metres, world frame)."""

    poses: jaxlie.SE2 | jaxlie.SE3
    landmarks: Float[Array, "L 2"]


class PoseGraph(NamedTuple):
    """Initial values plus all factors. Every leaf is an array (jit/vmap/grad friendly)."""

    values: Values
    pose_mask: Bool[Array, "N"]  # noqa: F821, UP037
    landmark_mask: Bool[Array, "L"]  # noqa: F821, UP037
    between: Between
    prior: Prior
    points: PointObs


def bucket(n: int, minimum: int = 8) -> int:
    """Padded capacity for ``n`` items: the smallest of {2^k, 1.5 * 2^k} >= n (0 stays 0).

    At most 33 % padding, and few distinct shapes, so graphs of similar size share a compile.
    """
    if n <= 0:
        return 0
    c = minimum
    while True:
        if c >= n:
            return c
        if c * 3 // 2 >= n and (c * 3) % 2 == 0:
            return c * 3 // 2
        c *= 2


def poses_from_array(p: np.ndarray, dim: int, dtype=np.float64):
    """jaxlie group from (N, 3) ``[x, y, theta]`` or (N, 7) ``[x, y, z, qx, qy, qz, qw]``."""
    p = np.asarray(p, dtype=np.float64)
    if dim == 2:
        params = np.stack([np.cos(p[:, 2]), np.sin(p[:, 2]), p[:, 0], p[:, 1]], axis=-1)
        return jaxlie.SE2(jnp.asarray(params, dtype=dtype))
    q = p[:, 3:7] / np.linalg.norm(p[:, 3:7], axis=-1, keepdims=True)
    params = np.concatenate([q[:, 3:4], q[:, 0:3], p[:, 0:3]], axis=-1)  # wxyz_xyz
    return jaxlie.SE3(jnp.asarray(params, dtype=dtype))


def poses_to_array(T) -> np.ndarray:
    """Inverse of :func:`poses_from_array` (host NumPy, float64)."""
    par = np.asarray(T.parameters(), dtype=np.float64)
    if isinstance(T, jaxlie.SE2):
        return np.stack([par[..., 2], par[..., 3], np.arctan2(par[..., 1], par[..., 0])], axis=-1)
    q = par[..., 0:4]
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)  # canonical w >= 0
    return np.concatenate([par[..., 4:7], q[..., 1:4], q[..., 0:1]], axis=-1)


def _sqrt_info(info: np.ndarray) -> np.ndarray:
    L = np.linalg.cholesky(info)  # info = L L^T
    return np.swapaxes(L, -1, -2)  # U = L^T, U^T U = info


def _pad(a: np.ndarray, n: int, fill=0) -> np.ndarray:
    a = np.asarray(a)
    out = np.full((n,) + a.shape[1:], fill, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


def from_arrays(
    *,
    poses: np.ndarray,
    edge_i: np.ndarray,
    edge_j: np.ndarray,
    edge_meas: np.ndarray,
    edge_info: np.ndarray,
    landmarks: np.ndarray | None = None,
    lm_pose: np.ndarray | None = None,
    lm_landmark: np.ndarray | None = None,
    lm_meas: np.ndarray | None = None,
    lm_info: np.ndarray | None = None,
    prior_i: np.ndarray | None = None,
    prior_meas: np.ndarray | None = None,
    prior_info: np.ndarray | None = None,
    anchor_sigma: float | None = 1e-4,
    robust_mask: np.ndarray | None = None,
    pad: bool = True,
    capacity: tuple[int, int] | None = None,
    dtype=np.float64,
) -> PoseGraph:
    """Build a padded :class:`PoseGraph` from host arrays (layout of :class:`jaxslam.io.g2o.G2OData`).

    Args:
        poses: (N, 3) ``[x, y, theta]`` or (N, 7) ``[x, y, z, qx, qy, qz, qw]`` initial values.
        edge_i, edge_j: (E,) row indices of the two poses of each relative measurement.
        edge_meas: (E, 3|7) pose of j in i's frame; edge_info: (E, d, d) information.
        landmarks, lm_pose, lm_landmark, lm_meas, lm_info: optional 2D landmark part.
        prior_i, prior_meas, prior_info: optional explicit pose priors.
        anchor_sigma: add a prior on pose 0 at its initial value with isotropic sigma (GTSAM
            reference convention, 1e-4); ``None`` adds none.
        robust_mask: (E,) which edges the robust kernel applies to; default: loop closures,
            i.e. ``|edge_i - edge_j| != 1``.
        pad: pad every set to :func:`bucket` capacity (else exact sizes).
        capacity: minimum padded (nodes, edges), so that graphs of different sizes share one
            compiled solver (e.g. all small test graphs padded to (128, 384)).
        dtype: float dtype of the leaves (float32 needs no x64).

    Returns:
        The graph (JAX arrays).
    """
    poses = np.asarray(poses, dtype=np.float64)
    dim = 2 if poses.shape[-1] == 3 else 3
    d = 3 if dim == 2 else 6
    N = poses.shape[0]
    E = int(np.asarray(edge_i).shape[0])
    edge_i = np.asarray(edge_i, dtype=np.int32)
    edge_j = np.asarray(edge_j, dtype=np.int32)
    if robust_mask is None:
        robust_mask = np.abs(edge_i.astype(np.int64) - edge_j) != 1
    landmarks = np.zeros((0, 2)) if landmarks is None else np.asarray(landmarks, np.float64)
    K = 0 if lm_pose is None else int(np.asarray(lm_pose).shape[0])
    pi = [] if prior_i is None else list(np.asarray(prior_i))
    pm = [] if prior_meas is None else list(np.asarray(prior_meas, np.float64))
    pinfo = [] if prior_info is None else list(np.asarray(prior_info, np.float64))
    if anchor_sigma is not None:
        pi.append(0)
        pm.append(poses[0])
        pinfo.append(np.eye(d) / anchor_sigma**2)
    L = landmarks.shape[0]
    cap = bucket if pad else (lambda n: n)
    Np, Ep = cap(N), cap(E)
    if capacity is not None:
        if capacity[0] < N or capacity[1] < E:
            raise ConfigError(f"capacity {capacity} smaller than the graph ({N} nodes, {E} edges)")
        Np, Ep = max(Np, capacity[0]), max(Ep, capacity[1])
    ident = _identity_row(poses.shape[1])
    pose_arr = np.concatenate([poses, np.repeat(ident, Np - N, 0)], 0)
    between = _between_factors(edge_i, edge_j, edge_meas, edge_info, robust_mask, Ep, dim, dtype)
    prior = _prior_factors(pi, pm, pinfo, cap, dim, dtype)
    points = _point_factors(lm_pose, lm_landmark, lm_meas, lm_info, K, cap(K), dtype)
    values = Values(
        poses=poses_from_array(pose_arr, dim, dtype),
        landmarks=jnp.asarray(_pad(landmarks, cap(L)), dtype=dtype),
    )
    return PoseGraph(
        values=values,
        pose_mask=jnp.asarray(_pad(np.ones(N, bool), Np, False)),
        landmark_mask=jnp.asarray(_pad(np.ones(L, bool), cap(L), False)),
        between=between,
        prior=prior,
        points=points,
    )


def _identity_row(width: int) -> np.ndarray:
    """(1, width) identity pose: [0, 0, 0] in 2D, [0, 0, 0, 0, 0, 0, 1] in 3D (padding rows)."""
    ident = np.zeros((1, width))
    if width == 7:
        ident[0, 6] = 1.0
    return ident


def _between_factors(edge_i, edge_j, edge_meas, edge_info, robust_mask, Ep, dim, dtype) -> Between:
    """Relative-pose factors padded to ``Ep`` (identity measurements, masked out)."""
    E = edge_i.shape[0]
    d = 3 if dim == 2 else 6
    ident = _identity_row(3 if dim == 2 else 7)
    meas_arr = np.concatenate(
        [np.asarray(edge_meas, np.float64).reshape(E, -1), np.repeat(ident, Ep - E, 0)], 0
    )
    U = _pad(_sqrt_info(np.asarray(edge_info, np.float64).reshape(E, d, d)), Ep)
    return Between(
        i=jnp.asarray(_pad(edge_i, Ep)),
        j=jnp.asarray(_pad(edge_j, Ep)),
        measurement=poses_from_array(meas_arr, dim, dtype),
        sqrt_info=jnp.asarray(U, dtype=dtype),
        robust=jnp.asarray(_pad(np.asarray(robust_mask, bool), Ep, False)),
        mask=jnp.asarray(_pad(np.ones(E, bool), Ep, False)),
    )


def _prior_factors(pi, pm, pinfo, cap, dim, dtype) -> Prior:
    """Pose priors (the explicit ones and the anchor) padded to ``cap(P)``."""
    P = len(pi)
    Pp = cap(P)
    d, width = (3, 3) if dim == 2 else (6, 7)
    pm_arr = np.concatenate(
        [np.asarray(pm, np.float64).reshape(P, width), np.repeat(_identity_row(width), Pp - P, 0)],
        0,
    )
    return Prior(
        i=jnp.asarray(_pad(np.asarray(pi, np.int32).reshape(P), Pp)),
        measurement=poses_from_array(pm_arr, dim, dtype),
        sqrt_info=jnp.asarray(
            _pad(_sqrt_info(np.asarray(pinfo, np.float64).reshape(P, d, d)), Pp), dtype=dtype
        ),
        mask=jnp.asarray(_pad(np.ones(P, bool), Pp, False)),
    )


def _point_factors(lm_pose, lm_landmark, lm_meas, lm_info, K, Kp, dtype) -> PointObs:
    """2D landmark observations (pose, landmark, measured position in the pose's frame)."""
    if K:
        lm_U = _sqrt_info(np.asarray(lm_info, np.float64).reshape(K, 2, 2))
        lm_meas_a = np.asarray(lm_meas, np.float64).reshape(K, 2)
    else:
        lm_U = np.zeros((0, 2, 2))
        lm_meas_a = np.zeros((0, 2))
    return PointObs(
        pose=jnp.asarray(
            _pad(np.asarray([] if lm_pose is None else lm_pose, np.int32).reshape(K), Kp)
        ),
        landmark=jnp.asarray(
            _pad(np.asarray([] if lm_landmark is None else lm_landmark, np.int32).reshape(K), Kp)
        ),
        measurement=jnp.asarray(_pad(lm_meas_a, Kp), dtype=dtype),
        sqrt_info=jnp.asarray(_pad(lm_U, Kp), dtype=dtype),
        robust=jnp.asarray(np.zeros(Kp, bool)),
        mask=jnp.asarray(_pad(np.ones(K, bool), Kp, False)),
    )


def graph_sizes(graph: PoseGraph) -> dict[str, int]:
    """Unpadded counts (host side): nodes, edges, priors, landmarks, landmark observations."""
    return {
        "nodes": int(np.sum(np.asarray(graph.pose_mask))),
        "edges": int(np.sum(np.asarray(graph.between.mask))),
        "priors": int(np.sum(np.asarray(graph.prior.mask))),
        "landmarks": int(np.sum(np.asarray(graph.landmark_mask))),
        "landmark_edges": int(np.sum(np.asarray(graph.points.mask))),
    }


def from_g2o(
    data,
    *,
    anchor_sigma: float | None = 1e-4,
    capacity: tuple[int, int] | None = None,
    dtype=np.float64,
) -> PoseGraph:
    """The padded :class:`PoseGraph` of what :func:`jaxslam.io.g2o.read_g2o` read (a ``G2OData``:
    the reader returns the file's contents, the pose-graph package builds its own structure).

    Args:
        data: the ``G2OData`` (poses, edges and the optional landmark part).
        anchor_sigma: isotropic sigma of a prior on the lowest-id pose at its initial value (the
            GTSAM reference convention); ``None`` adds no prior.
        capacity: minimum padded (nodes, edges) (see :func:`from_arrays`).
        dtype: float dtype of the graph's leaves.
    """
    return from_arrays(
        poses=data.poses, edge_i=data.edge_i, edge_j=data.edge_j, edge_meas=data.edge_meas,
        edge_info=data.edge_info, landmarks=data.landmarks, lm_pose=data.lm_pose,
        lm_landmark=data.lm_landmark, lm_meas=data.lm_meas, lm_info=data.lm_info,
        anchor_sigma=anchor_sigma, capacity=capacity, dtype=dtype,
    )  # fmt: skip
