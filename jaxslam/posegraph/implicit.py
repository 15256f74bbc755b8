"""Gradients of the optimised values through the implicit function theorem (custom VJP).

At the optimum ``x*(theta)`` the gradient of the cost in the local perturbations vanishes,
``G(x*, theta) = d/d(delta) cost(x* (+) delta; theta) |_0 = 0``. Hence for a loss ``l(x*)``:
``dl/dtheta = -lambda^T dG/dtheta`` with ``H lambda = (d x*(+)delta / d delta)^T dl/dx*``, where
``H = dG/d(delta)`` is the *exact* Hessian of the cost (assembled per factor, same sparsity as
Gauss-Newton) solved by the same sparse direct solver. ``theta`` is every float leaf of the
graph: measurements, square-root informations (and the initial values, whose gradient is 0).
No iteration of the solver is differentiated.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.posegraph.factors import (
    exact_hessian_blocks,
    factor_indices,
    num_unknowns,
    retract,
    total_cost,
)
from jaxslam.posegraph.graph import PoseGraph, Values
from jaxslam.posegraph.linsolve import sparse_solve
from jaxslam.posegraph.solver import SolverConfig, pad_diagonal, solve

__all__ = ["optimized_values"]


@partial(jax.custom_vjp, nondiff_argnums=(1,))
def optimized_values(graph: PoseGraph, config: SolverConfig = SolverConfig()) -> Values:
    """Optimised :class:`Values` of ``graph``, differentiable by the implicit function theorem.

    Args:
        graph: the pose graph (float leaves are differentiable).
        config: static solver configuration.

    Returns:
        The optimised values (same as ``solve(graph, config).values``).
    """
    return solve(graph, config).values


def _fwd(graph, config):
    values = solve(graph, config).values
    return values, (graph, values)


def _directional_grad(graph, values, config, direction):
    """``direction . G(x*, theta)``: the cost's derivative along ``direction`` at ``x*``.

    Its gradient in ``theta`` is ``(dG/dtheta)^T direction``; forward-over-reverse of a scalar
    compiles faster than the reverse-over-reverse ``vjp`` of ``grad``.
    """
    n = num_unknowns(graph)
    dtype = graph.between.sqrt_info.dtype

    def cost(delta):
        return total_cost(graph, retract(graph, values, delta), config.kernel, config.kernel_k)

    return jax.jvp(cost, (jnp.zeros((n,), dtype),), (direction,))[1]


def _bwd(config, res, v_bar):
    graph, values = res
    n = num_unknowns(graph)
    dtype = graph.between.sqrt_info.dtype
    # cotangent on the values' parameters -> cotangent in the local perturbations
    _, pull = jax.vjp(lambda dl: retract(graph, values, dl), jnp.zeros((n,), dtype))
    (v_t,) = pull(v_bar)
    blocks = exact_hessian_blocks(graph, values, config.kernel, config.kernel_k)
    lam = sparse_solve(
        factor_indices(graph), blocks, pad_diagonal(graph, dtype), v_t, backend=config.linear_solver
    )
    lam = jax.lax.stop_gradient(lam)
    g_bar = jax.grad(lambda g: -_directional_grad(g, values, config, lam), allow_int=True)(graph)
    g_bar = jax.tree_util.tree_map(_fix_int_cotangent, g_bar, graph)
    return (g_bar,)


def _fix_int_cotangent(ct, x):
    if jnp.issubdtype(x.dtype, jnp.inexact):
        return ct
    return np.zeros(x.shape, dtype=jax.dtypes.float0)


optimized_values.defvjp(_fwd, _bwd)
