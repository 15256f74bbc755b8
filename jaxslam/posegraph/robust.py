"""Robust kernels of pose-graph factors: :mod:`jaxslam.robust` (one vocabulary for every estimator),
re-exported here where the pose-graph code has always found them.

``KERNELS`` lists the names a :class:`~jaxslam.posegraph.solver.SolverConfig` accepts: the
canonical ones and the GTSAM-style short name ``gm`` for Geman-McClure.
"""

from __future__ import annotations

from jaxslam.robust import KERNELS as _CANONICAL
from jaxslam.robust import canonical_kernel, robust_loss, robust_weight

__all__ = ["KERNELS", "canonical_kernel", "robust_loss", "robust_weight"]

KERNELS = (*_CANONICAL, "gm")
