"""GTSAM backend (host side, imported lazily): the same :class:`PoseGraph` as a GTSAM
``NonlinearFactorGraph`` + ``Values`` and back.

Keys are the pose rows 0..N-1 (padded poses and masked factors are left out). Information is
reordered from our (t, R) tangent order to GTSAM's Pose3 (R, t) order; 2D needs no reordering.
Loop closures flagged ``robust`` get ``noiseModel.Robust`` with the mEstimator that has the same
loss as ours (Huber, Cauchy, GemanMcClure, DCS). Landmark observations have no GTSAM factor
with the same measurement model in the Python wrapper, so graphs with landmarks are refused.
"""

from __future__ import annotations

import time

import numpy as np

from jaxslam.errors import ConfigError

__all__ = ["to_gtsam", "values_from_gtsam", "optimize_gtsam", "gtsam_error"]

_KERNELS = {
    "huber": "Huber",
    "cauchy": "Cauchy",
    "gm": "GemanMcClure",
    "geman_mcclure": "GemanMcClure",
    "dcs": "DCS",
}


def _np(x):
    return np.asarray(x)


def _info_gtsam(U: np.ndarray, dim: int) -> np.ndarray:
    info = U.T @ U
    if dim == 3:
        p = np.array([3, 4, 5, 0, 1, 2])
        info = info[np.ix_(p, p)]
    return 0.5 * (info + info.T)


def _pose(gtsam, par: np.ndarray, dim: int):
    if dim == 2:
        return gtsam.Pose2(par[2], par[3], float(np.arctan2(par[1], par[0])))
    w, x, y, z = par[:4]
    return gtsam.Pose3(gtsam.Rot3.Quaternion(w, x, y, z), gtsam.Point3(*par[4:7]))


def to_gtsam(graph, kernel: str = "none", kernel_k: float = 1.0):
    """Convert to ``(gtsam.NonlinearFactorGraph, gtsam.Values)`` (float64).

    Args:
        graph: an unbatched :class:`PoseGraph`.
        kernel, kernel_k: robust kernel for the factors flagged ``robust``.
    """
    import gtsam
    import jaxlie

    if np.any(_np(graph.points.mask)) or np.any(_np(graph.landmark_mask)):
        raise ConfigError("the gtsam backend does not support landmark (EDGE_SE2_XY) factors")
    dim = 2 if isinstance(graph.values.poses, jaxlie.SE2) else 3
    fg = gtsam.NonlinearFactorGraph()
    vals = gtsam.Values()
    pm = _np(graph.pose_mask)
    P = _np(graph.values.poses.parameters()).astype(np.float64)
    for k in np.nonzero(pm)[0]:
        vals.insert(int(k), _pose(gtsam, P[k], dim))
    Between = gtsam.BetweenFactorPose2 if dim == 2 else gtsam.BetweenFactorPose3
    Prior = gtsam.PriorFactorPose2 if dim == 2 else gtsam.PriorFactorPose3
    b = graph.between
    bi, bj, bm = _np(b.i), _np(b.j), _np(b.mask)
    bU, br = _np(b.sqrt_info).astype(np.float64), _np(b.robust)
    bZ = _np(b.measurement.parameters()).astype(np.float64)
    if kernel != "none" and kernel not in _KERNELS:
        raise ConfigError(f"unknown kernel {kernel!r}")
    for e in np.nonzero(bm)[0]:
        model = gtsam.noiseModel.Gaussian.Information(_info_gtsam(bU[e], dim))
        if br[e] and kernel != "none":
            est = getattr(gtsam.noiseModel.mEstimator, _KERNELS[kernel])(kernel_k)
            model = gtsam.noiseModel.Robust.Create(est, model)
        fg.add(Between(int(bi[e]), int(bj[e]), _pose(gtsam, bZ[e], dim), model))
    p = graph.prior
    pi, pmk = _np(p.i), _np(p.mask)
    pU = _np(p.sqrt_info).astype(np.float64)
    pZ = _np(p.measurement.parameters()).astype(np.float64)
    for e in np.nonzero(pmk)[0]:
        model = gtsam.noiseModel.Gaussian.Information(_info_gtsam(pU[e], dim))
        fg.add(Prior(int(pi[e]), _pose(gtsam, pZ[e], dim), model))
    return fg, vals


def values_from_gtsam(values, graph):
    """GTSAM ``Values`` -> our :class:`Values` (padded like ``graph``, its dtype)."""
    import jax.numpy as jnp
    import jaxlie

    from jaxslam.posegraph.graph import Values

    dim = 2 if isinstance(graph.values.poses, jaxlie.SE2) else 3
    par = np.array(_np(graph.values.poses.parameters()), dtype=np.float64)
    for k in np.nonzero(_np(graph.pose_mask))[0]:
        if dim == 2:
            q = values.atPose2(int(k))
            par[k] = [np.cos(q.theta()), np.sin(q.theta()), q.x(), q.y()]
        else:
            q = values.atPose3(int(k))
            quat = q.rotation().toQuaternion()
            par[k] = [quat.w(), quat.x(), quat.y(), quat.z(), *np.asarray(q.translation())]
    dtype = graph.between.sqrt_info.dtype
    G = jaxlie.SE2 if dim == 2 else jaxlie.SE3
    return Values(poses=G(jnp.asarray(par, dtype=dtype)), landmarks=graph.values.landmarks)


def gtsam_error(graph, values=None, kernel: str = "none", kernel_k: float = 1.0) -> float:
    """GTSAM's ``graph.error`` of our graph at ``values`` (default: its initial values)."""
    import copy

    g = graph if values is None else copy.copy(graph)._replace(values=values)
    fg, vals = to_gtsam(g, kernel, kernel_k)
    return float(fg.error(vals))


def optimize_gtsam(graph, config):
    """Run GTSAM's LM (or GN) with parameters taken from a :class:`SolverConfig`.

    Returns:
        ``(SolveResult with NumPy leaves, seconds)``; time covers optimiser construction and
        ``optimize()`` (as in GTSAM_REFERENCE.md), not the conversion.
    """
    import gtsam

    from jaxslam.posegraph.solver import ResultCode, SolveResult

    fg, vals = to_gtsam(graph, config.kernel, config.kernel_k)
    e0 = fg.error(vals)
    t0 = time.perf_counter()
    if config.method == "lm":
        params = gtsam.LevenbergMarquardtParams()
        params.setlambdaInitial(config.lambda_init)
        params.setlambdaFactor(config.lambda_factor)
        params.setlambdaUpperBound(config.lambda_max)
        params.setDiagonalDamping(config.damping == "diagonal")
        opt_cls = gtsam.LevenbergMarquardtOptimizer
    else:
        params = gtsam.GaussNewtonParams()
        opt_cls = gtsam.GaussNewtonOptimizer
    params.setMaxIterations(config.max_iterations)
    params.setRelativeErrorTol(config.rel_tol)
    params.setAbsoluteErrorTol(config.abs_tol)
    code = ResultCode.CONVERGED
    try:
        opt = opt_cls(fg, vals, params)
        out = opt.optimize()
        iters = opt.iterations()
    except RuntimeError:  # IndeterminantLinearSystemException and friends
        out, iters, code = vals, 0, ResultCode.NONFINITE
    dt = time.perf_counter() - t0
    e1 = fg.error(out)
    if code == ResultCode.CONVERGED and iters >= config.max_iterations:
        code = ResultCode.MAX_ITERATIONS
    if code == ResultCode.CONVERGED and iters == 0 and e1 >= e0 and e0 > 0:
        code = ResultCode.LAMBDA_LIMIT
    res = SolveResult(
        values=values_from_gtsam(out, graph),
        initial_error=np.asarray(e0),
        final_error=np.asarray(e1),
        iterations=np.asarray(iters),
        solves=np.asarray(iters),
        code=np.asarray(code),
        lam=np.asarray(np.nan),
        grad_norm=np.asarray(np.nan),
    )
    return res, dt
