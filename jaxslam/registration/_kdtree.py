"""SciPy's KD-tree on the host through ``jax.pure_callback`` (exact, for sparse far fields).

Private: the public API is :mod:`jaxslam.registration.neighbors`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.registration._search_types import KDTree, NeighborIndex


def _kdtree_host(points, mask, queries, k: int, search: KDTree):
    from scipy.spatial import cKDTree

    points = np.array(points, dtype=np.float64, order="C")
    queries = np.array(queries, dtype=np.float64, order="C")
    # non-finite coordinates would send the tree's recursion astray: such points and queries
    # take no part (the latter find nothing)
    valid = np.flatnonzero(np.asarray(mask, bool) & np.all(np.isfinite(points), -1))
    n = queries.shape[0]
    idx = np.zeros((n, k), np.int32)
    ok = np.zeros((n, k), bool)
    kk = min(k, valid.size)
    qok = np.flatnonzero(np.all(np.isfinite(queries), -1))
    if kk and qok.size:
        bound = np.inf if search.radius is None or k > 1 else float(search.radius)
        # balanced_tree=False (sliding midpoint): the median build recursed without end inside
        # XLA's callback threads (a segfault), the sliding-midpoint build does not
        tree = cKDTree(np.ascontiguousarray(points[valid]), balanced_tree=False)
        d, j = tree.query(
            np.ascontiguousarray(queries[qok]),
            k=kk,
            distance_upper_bound=bound,
            workers=search.workers,
        )
        d, j = d.reshape(qok.size, kk), j.reshape(qok.size, kk)
        found = np.isfinite(d)
        idx[qok, :kk] = np.where(found, valid[np.minimum(j, valid.size - 1)], 0)
        ok[qok, :kk] = found
    return idx, ok


def kdtree_query(index: NeighborIndex, queries, k: int, search: KDTree):
    """(N, k) indices of the k nearest valid target points (nearest first) and their validity."""
    n = queries.shape[0]
    shapes = (jax.ShapeDtypeStruct((n, k), jnp.int32), jax.ShapeDtypeStruct((n, k), jnp.bool_))
    host = functools.partial(_kdtree_host, k=k, search=search)
    return jax.pure_callback(
        host, shapes, index.points, index.mask, queries, vmap_method="sequential"
    )
