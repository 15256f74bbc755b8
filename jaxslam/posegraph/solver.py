"""Gauss-Newton / Levenberg-Marquardt on a :class:`PoseGraph`, inside ``lax.while_loop``.

One iteration: solve the damped normal equations ``(H + lambda D) delta = -g`` with the sparse
direct solver of :mod:`jaxslam.posegraph.linsolve`, retract, evaluate the new cost; accept when
the gain ratio ``(cost - new_cost) / model_decrease`` exceeds ``min_model_fidelity`` (GTSAM's
rule), then divide lambda by ``lambda_factor`` and relinearise; else multiply lambda by it.
Gauss-Newton is the same loop with ``lambda = 0`` that stops at the first non-decreasing step.
The defaults follow GTSAM's ``LevenbergMarquardtParams`` (lambda 1e-5, factor 10, upper bound
1e5, D = I) except the stopping tolerances, which are tighter (relative 1e-10 instead of 1e-5)
so that the final error is at or below GTSAM's; this costs one or two extra iterations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam.errors import ConfigError
from jaxslam.posegraph.factors import (
    Linearization,
    factor_indices,
    linearize,
    num_unknowns,
    retract,
    tangent_dim,
    total_cost,
)
from jaxslam.posegraph.graph import PoseGraph, Values
from jaxslam.posegraph.linsolve import available_backends, sparse_solve
from jaxslam.posegraph.robust import KERNELS

__all__ = ["SolverConfig", "SolveResult", "ResultCode", "solve", "pad_diagonal"]


class ResultCode:
    """Result codes of :class:`SolveResult` (``code``)."""

    CONVERGED = 0  #: relative/absolute decrease below tolerance (or gradient ~ 0)
    MAX_ITERATIONS = 1  #: ``max_iterations`` accepted steps or ``max_solves`` solves used
    LAMBDA_LIMIT = 2  #: no decreasing step up to ``lambda_max`` (GN: first non-decrease)
    NONFINITE = 3  #: the initial cost or the linear system is not finite

    NAMES = {0: "converged", 1: "max_iterations", 2: "lambda_limit", 3: "nonfinite"}


@dataclass(frozen=True)
class SolverConfig:
    """Static solver configuration (hashable; a jit static argument).

    Attributes:
        method: ``"lm"`` or ``"gn"``.
        max_iterations: maximum number of accepted steps (GTSAM's iteration count).
        max_solves: maximum number of linear solves, accepted or rejected (each LM try counts).
        rel_tol, abs_tol: stop when an accepted step decreases the cost by less than
            ``rel_tol * cost`` or ``abs_tol``.
        lambda_init, lambda_factor, lambda_min, lambda_max: LM damping schedule.
        damping: ``"identity"`` (GTSAM default, D = I) or ``"diagonal"`` (D = diag(H) clipped to
            [1e-6, 1e32], scale invariant; useful for badly scaled graphs).
        min_model_fidelity: minimum gain ratio of an accepted step (GTSAM: 1e-3).
        kernel: robust kernel of the factors flagged ``robust`` (loop closures): one of
            ``none huber cauchy gm dcs`` (:mod:`jaxslam.posegraph.robust`).
        kernel_k: kernel parameter (whitened units; for ``dcs`` it is Phi).
        linear_solver: ``"auto"`` (dense in XLA for small graphs, else CHOLMOD through cvxopt
            for SE(3) graphs and qdldl for SE(2)), ``"cvxopt"``, ``"qdldl"``, ``"splu"`` or
            ``"dense"``.
    """

    method: str = "lm"
    max_iterations: int = 100
    max_solves: int = 500
    rel_tol: float = 1e-10
    abs_tol: float = 1e-12
    lambda_init: float = 1e-5
    lambda_factor: float = 10.0
    lambda_min: float = 0.0
    lambda_max: float = 1e5
    damping: str = "identity"
    min_model_fidelity: float = 1e-3
    kernel: str = "none"
    kernel_k: float = 1.0
    linear_solver: str = "auto"

    def __post_init__(self):
        if self.method not in ("lm", "gn"):
            raise ConfigError(f"method must be 'lm' or 'gn', got {self.method!r}")
        if self.max_iterations < 1 or self.max_solves < 1:
            raise ConfigError("max_iterations and max_solves must be >= 1")
        if self.kernel not in KERNELS:
            raise ConfigError(f"kernel must be one of {KERNELS}, got {self.kernel!r}")
        if not self.kernel_k > 0:
            raise ConfigError("kernel_k must be > 0")
        if self.damping not in ("identity", "diagonal"):
            raise ConfigError("damping must be 'identity' or 'diagonal'")
        if self.lambda_factor <= 1 or self.lambda_init < 0 or self.lambda_max <= 0:
            raise ConfigError("need lambda_factor > 1, lambda_init >= 0, lambda_max > 0")
        if self.linear_solver not in ("auto", "dense", *available_backends()):
            raise ConfigError(
                f"linear_solver {self.linear_solver!r} unavailable; have {available_backends()}"
            )


class SolveResult(NamedTuple):
    """Outcome of :func:`solve` (a pytree; batched under vmap).

    Attributes:
        values: optimised poses (jaxlie group) and landmarks.
        initial_error, final_error: GTSAM ``graph.error`` (0.5 chi2, robust loss where used).
        iterations: accepted steps (GTSAM's iteration count).
        solves: linear solves done (accepted + rejected).
        code: :class:`ResultCode`.
        lam: final LM damping.
        grad_norm: infinity norm of the gradient at the final point (last linearisation).
    """

    values: Values
    initial_error: jax.Array
    final_error: jax.Array
    iterations: jax.Array
    solves: jax.Array
    code: jax.Array
    lam: jax.Array
    grad_norm: jax.Array


class _State(NamedTuple):
    values: Values
    lin: Linearization
    cost: jax.Array
    lam: jax.Array
    iterations: jax.Array
    solves: jax.Array
    code: jax.Array
    done: jax.Array


def pad_diagonal(graph: PoseGraph, dtype):
    """1 on the unknowns of padded poses/landmarks (pins them), 0 elsewhere."""
    d = tangent_dim(graph)
    pm = jnp.repeat(~graph.pose_mask, d)
    lm = jnp.repeat(~graph.landmark_mask, 2)
    return jnp.concatenate([pm, lm]).astype(dtype)


def _lm_step(s: _State, graph: PoseGraph, config: SolverConfig, idx, pad) -> _State:
    """One Gauss-Newton / Levenberg-Marquardt iteration of :func:`solve`: solve the damped normal
    equations, try the step, accept or reject it on the cost decrease and the model fidelity,
    update the damping and the stopping code."""
    kernel, kk = config.kernel, config.kernel_k
    lm = config.method == "lm"
    lin = s.lin
    if config.damping == "diagonal":
        D = jnp.clip(lin.hdiag, 1e-6, 1e32)
    else:
        D = jnp.ones_like(lin.hdiag)
    diag = s.lam * D + pad
    delta = sparse_solve(idx, lin.blocks, diag, -lin.grad, backend=config.linear_solver)
    ok_lin = jnp.all(jnp.isfinite(delta))
    delta = jnp.where(ok_lin, delta, 0.0)
    new_values = retract(graph, s.values, delta)
    new_cost = total_cost(graph, new_values, kernel, kk)
    model_dec = 0.5 * (s.lam * jnp.sum(D * delta * delta) - jnp.dot(lin.grad, delta))
    dec = s.cost - new_cost
    fidelity = dec / jnp.where(model_dec > 0, model_dec, 1.0)
    accept = ok_lin & jnp.isfinite(new_cost) & (dec > 0) & (model_dec > 0)
    if lm:
        accept = accept & (fidelity > config.min_model_fidelity)
    converged_step = accept & ((dec <= config.abs_tol) | (dec <= config.rel_tol * jnp.abs(s.cost)))
    # Round-off stop: a rejected, nearly undamped step whose quadratic model promises less
    # than max(10 tol, 1e-8 cost) means the optimum is reached to working precision (the
    # cost's own round-off is ~1e-9 relative on large graphs with large coordinates).
    tol = config.rel_tol * jnp.abs(s.cost) + config.abs_tol
    floor = jnp.maximum(10.0 * tol, 1e-8 * jnp.abs(s.cost))
    at_opt = (~accept) & ok_lin & (model_dec <= floor) & (s.lam <= 1e-3)
    values = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), new_values, s.values)
    lin_new = jax.lax.cond(accept, lambda v: linearize(graph, v, kernel, kk), lambda v: lin, values)
    cost = jnp.where(accept, new_cost, s.cost)
    if lm:
        lam = jnp.where(
            accept,
            jnp.maximum(s.lam / config.lambda_factor, config.lambda_min),
            s.lam * config.lambda_factor,
        )
        lam_out = (~accept) & (lam > config.lambda_max)
    else:
        lam = s.lam
        lam_out = ~accept
    nonfinite = ~ok_lin
    code = jnp.where(
        nonfinite,
        ResultCode.NONFINITE,
        jnp.where(
            converged_step | at_opt,
            ResultCode.CONVERGED,
            jnp.where(lam_out, ResultCode.LAMBDA_LIMIT, s.code),
        ),
    ).astype(jnp.int32)
    done = nonfinite | converged_step | at_opt | lam_out
    return _State(
        values=values,
        lin=lin_new,
        cost=cost,
        lam=lam,
        iterations=s.iterations + accept.astype(jnp.int32),
        solves=s.solves + 1,
        code=code,
        done=done,
    )


def solve(graph: PoseGraph, config: SolverConfig = SolverConfig()) -> SolveResult:
    """Optimise the graph from its initial values (jit/vmap-able; ``config`` static).

    Args:
        graph: the pose graph (float32 or float64 leaves; the result follows).
        config: :class:`SolverConfig`.

    Returns:
        :class:`SolveResult`.
    """
    kernel, kk = config.kernel, config.kernel_k
    dtype = graph.between.sqrt_info.dtype
    n = num_unknowns(graph)
    idx = factor_indices(graph)
    pad = pad_diagonal(graph, dtype)
    lm = config.method == "lm"
    lin0 = linearize(graph, graph.values, kernel, kk)
    lam0 = jnp.asarray(config.lambda_init if lm else 0.0, dtype)
    finite0 = jnp.isfinite(lin0.cost)
    state = _State(
        values=graph.values,
        lin=lin0,
        cost=lin0.cost,
        lam=lam0,
        iterations=jnp.asarray(0, jnp.int32),
        solves=jnp.asarray(0, jnp.int32),
        code=jnp.where(finite0, ResultCode.MAX_ITERATIONS, ResultCode.NONFINITE).astype(jnp.int32),
        done=~finite0,
    )

    def cond(s):
        return (~s.done) & (s.iterations < config.max_iterations) & (s.solves < config.max_solves)

    def body(s):
        return _lm_step(s, graph, config, idx, pad)

    out = jax.lax.while_loop(cond, body, state)
    return SolveResult(
        values=out.values,
        initial_error=lin0.cost,
        final_error=out.cost,
        iterations=out.iterations,
        solves=out.solves,
        code=out.code,
        lam=out.lam,
        grad_norm=jnp.max(jnp.abs(out.lin.grad)) if n else jnp.asarray(0.0, dtype),
    )
