"""A batch of SLAM front-end runs in one call, optionally sharded over a device mesh.

Each run is a sequence of scans (the same length and beam count for every run: several logs cut
to a common length, or many seeds of :func:`jaxslam.sim.odometry.noisy_odometry` on one log, a
Monte Carlo over the odometry noise). The runs are ``vmap``-ed; with a ``mesh`` they are split over
its axis by ``shard_map`` and each device runs its share, with numbers identical to the unsharded
call. Several hosts run the same code after ``jax.distributed.initialize()``: the mesh is then
built from ``jax.devices()`` (every host's devices), and every host passes the same full batch (or
builds it with ``jax.make_array_from_process_local_data`` from its own part).

The loop search and the pose graph stay per run on the host (:mod:`jaxslam.pipelines.slam`); what
is batched is the part that is one ``lax.scan`` per run.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jaxslam.errors import ConfigError
from jaxslam.pipelines import _slam_frontend as frontend
from jaxslam.registration.correlative import CorrelativeParams

__all__ = ["FrontEndInfo", "frontend_batch"]

FrontEndInfo = frontend.FrontEndInfo


def _batched(inputs, params, config):
    return jax.vmap(lambda x: frontend.run_sequence(x, params, config))(inputs)


_batched_jit = jax.jit(_batched, static_argnames="config")


@functools.lru_cache(maxsize=16)
def _sharded(mesh: Mesh, axis: str, config: frontend.FrontEndConfig):
    """The jitted ``shard_map`` of the batch, one per mesh and configuration (a new function
    object per call would compile every call)."""
    spec = PartitionSpec(axis)
    return jax.jit(
        jax.shard_map(
            lambda x, p: _batched(x, p, config),
            mesh=mesh,
            in_specs=(spec, PartitionSpec()),
            out_specs=spec,
            check_vma=False,
        )
    )


def frontend_batch(
    points,
    mask,
    odometry,
    config: frontend.FrontEndConfig,
    params: CorrelativeParams | None = None,
    *,
    mesh: Mesh | None = None,
    axis: str = "runs",
) -> FrontEndInfo:
    """Run the SLAM front end (:mod:`jaxslam.pipelines._slam_frontend`) on B runs at once.

    Returns the front end's :class:`FrontEndInfo` of every run and scan, (B, S, ...): pose (the
    first scan at the origin), match score (0 for the first scan), keyframe flag (True for it).

    Args:
        points: (B, S, N, 2) scan points in the laser frame (0 where masked); N must equal
            ``config.beams``.
        mask: (B, S, N) valid beams.
        odometry: (B, S, 3) wheel odometry poses (used when ``config.use_odometry``).
        config: the front end's static configuration
            (:func:`jaxslam.pipelines.slam.frontend_config` builds it from a ``SlamConfig``).
        params: matcher parameters (default ``CorrelativeParams.default`` in the points' dtype).
        mesh: optional device mesh; B must be a multiple of its ``axis`` size.
        axis: the mesh axis the runs are split over.

    Raises:
        ConfigError: shapes that do not agree, too few scans, or a B the mesh cannot split.
    """
    points, mask, odometry = jnp.asarray(points), jnp.asarray(mask), jnp.asarray(odometry)
    if points.ndim != 4 or points.shape[-1] != 2:
        raise ConfigError(f"frontend_batch: points must be (B, S, N, 2), got {points.shape}")
    B, S, N, _ = points.shape
    if mask.shape != (B, S, N) or odometry.shape != (B, S, 3):
        raise ConfigError(
            f"frontend_batch: mask {mask.shape} and odometry {odometry.shape} must be "
            f"{(B, S, N)} and {(B, S, 3)} for points {points.shape}"
        )
    if S < 2:
        raise ConfigError(f"frontend_batch: each run needs at least 2 scans, got {S}")
    if N != config.beams:
        raise ConfigError(f"frontend_batch: scans have {N} beams, config.beams is {config.beams}")
    if params is None:
        params = CorrelativeParams.default(points.dtype)
    inputs = frontend.FrontEndInputs(points, mask.astype(bool), odometry.astype(points.dtype))
    if mesh is None:
        return _batched_jit(inputs, params, config)
    if axis not in mesh.axis_names:
        raise ConfigError(f"frontend_batch: mesh has no axis {axis!r} (axes {mesh.axis_names})")
    n_dev = mesh.shape[axis]
    if B % n_dev:
        raise ConfigError(f"frontend_batch: {B} runs do not split over {n_dev} devices")
    inputs = jax.device_put(inputs, NamedSharding(mesh, PartitionSpec(axis)))
    return _sharded(mesh, axis, config)(inputs, params)
