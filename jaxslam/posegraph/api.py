"""Host-side entry point: ``optimize(graph, backend="jax" | "gtsam")``."""

from __future__ import annotations

import time

import jax

from jaxslam.errors import ConfigError, ConvergenceError
from jaxslam.posegraph.graph import PoseGraph
from jaxslam.posegraph.solver import ResultCode, SolverConfig, SolveResult, solve

__all__ = [
    "optimize",
    "optimize_chain",
    "solve_jit",
    "check_result",
    "information_range",
    "timed_optimize",
]

solve_jit = jax.jit(solve, static_argnames=("config",))


def information_range(graph: PoseGraph) -> tuple[float, float]:
    """Smallest and largest eigenvalue over all edge informations (host side diagnostic)."""
    import numpy as np

    U = np.asarray(graph.between.sqrt_info, dtype=np.float64)[np.asarray(graph.between.mask)]
    ev = np.linalg.eigvalsh(np.swapaxes(U, -1, -2) @ U)
    return float(ev.min()), float(ev.max())


def check_result(res: SolveResult, graph: PoseGraph | None = None) -> None:
    """Raise :class:`ConvergenceError` unless ``res.code`` is CONVERGED (unbatched result).

    The message names the stop reason, iterations, errors, the final gradient norm and, when
    ``graph`` is given, the span of its information eigenvalues (bad conditioning is the usual
    reason why LM needs many small steps).
    """
    code = int(res.code)
    if code != ResultCode.CONVERGED:
        msg = (
            f"pose-graph solve stopped with {ResultCode.NAMES.get(code, code)} after "
            f"{int(res.iterations)} accepted steps ({int(res.solves)} linear solves): error "
            f"{float(res.initial_error):.6g} -> {float(res.final_error):.6g}, "
            f"gradient inf-norm {float(res.grad_norm):.3g}"
        )
        if graph is not None:
            lo, hi = information_range(graph)
            msg += f"; edge information eigenvalues span {lo:.3g} .. {hi:.3g} ({hi / lo:.2g}x)"
        raise ConvergenceError(msg)


def optimize(
    graph: PoseGraph,
    config: SolverConfig = SolverConfig(),
    *,
    backend: str = "jax",
    throw: bool = False,
) -> SolveResult:
    """Optimise a pose graph with our JAX solver or with GTSAM.

    Args:
        graph: an unbatched :class:`PoseGraph` (e.g. from :func:`jaxslam.io.g2o.load_posegraph`).
        config: :class:`SolverConfig` (the GTSAM backend maps method, tolerances, lambda
            schedule, damping and robust kernel onto GTSAM's parameters).
        backend: ``"jax"`` (jitted :func:`solve`, one compile per padded shape and config) or
            ``"gtsam"`` (LM/GN of gtsam, float64).
        throw: raise :class:`ConvergenceError` unless the result code is CONVERGED.

    Returns:
        :class:`SolveResult` (JAX arrays for ``"jax"``, NumPy for ``"gtsam"``).
    """
    if backend == "jax":
        res = solve_jit(graph, config)
    elif backend == "gtsam":
        from jaxslam.posegraph.gtsam_backend import optimize_gtsam

        res, _ = optimize_gtsam(graph, config)
    else:
        raise ConfigError(f"backend must be 'jax' or 'gtsam', got {backend!r}")
    if throw:
        check_result(res, graph)
    return res


def timed_optimize(graph, config=SolverConfig(), *, backend="jax"):
    """``(result, seconds)``; for the JAX backend the time excludes nothing (call twice to
    separate compile time, which the benchmark reports in its own column)."""
    t0 = time.perf_counter()
    res = optimize(graph, config, backend=backend)
    jax.block_until_ready(res.final_error)
    return res, time.perf_counter() - t0


def optimize_chain(
    init,
    odometry,
    loop_i,
    loop_j,
    loop_meas,
    odometry_info,
    loop_info,
    config: SolverConfig = SolverConfig(),
    *,
    backend: str = "jax",
    capacity: tuple[int, int] | None = None,
):
    """Solve a chain of poses closed by loops: the graph of the SLAM back ends (2D or 3D).

    Args:
        init: (K, p) initial poses (``[x, y, theta]`` or ``[x, y, z, qx, qy, qz, qw]``).
        odometry: (K - 1, p) measurements of the edges ``k -> k + 1`` (plain).
        loop_i, loop_j, loop_meas: (L,), (L,), (L, p) loop edges ``loop_i -> loop_j``, robust
            (``config.kernel``).
        odometry_info: information matrix shared by every odometry edge.
        loop_info: information matrix shared by every loop edge, or (L, d, d) one per edge.
        backend: as :func:`optimize`.
        capacity: padded ``(poses, edges)`` (see :func:`from_arrays`), so that graphs of
            different sizes share one compiled solver.

    Returns:
        (K, p) NumPy poses of the solution.
    """
    import numpy as np

    from jaxslam.posegraph.graph import from_arrays, poses_to_array

    init = np.asarray(init, float)
    K = init.shape[0]
    loop_i, loop_j = np.asarray(loop_i, int).reshape(-1), np.asarray(loop_j, int).reshape(-1)
    L = loop_i.size
    odometry_info = np.asarray(odometry_info, float)
    loop_info = np.asarray(loop_info, float)
    if loop_info.ndim == 2:
        loop_info = np.repeat(loop_info[None], L, 0)
    g = from_arrays(
        poses=init,
        edge_i=np.concatenate([np.arange(K - 1), loop_i]),
        edge_j=np.concatenate([np.arange(1, K), loop_j]),
        edge_meas=np.concatenate([odometry, np.asarray(loop_meas, float).reshape(L, -1)]),
        edge_info=np.concatenate([np.repeat(odometry_info[None], K - 1, 0), loop_info]),
        robust_mask=np.concatenate([np.zeros(K - 1, bool), np.ones(L, bool)]),
        capacity=capacity,
    )
    res = optimize(g, config, backend=backend)
    return np.asarray(poses_to_array(res.values.poses))[:K]
