"""Nearest-neighbour search on fixed-capacity padded point sets (2D or 3D), inside JAX.

Four strategies, all returning, for each query point, the index of its nearest valid target point
and whether one was found:

- :class:`BruteForce`: exact, chunked all-pairs distances (small clouds: 2D scans of 180-1080 beams).
- :class:`ScanWindow`: for 2D scans ordered by beam angle. A query is projected onto the target's
  beam index by its bearing and only ``2 * half_width + 1`` neighbouring beams are compared:
  O(N w) instead of O(N M).
- :class:`VoxelHash`: a spatial hash of grid cells with a fixed per-cell capacity (large 3D clouds).
  A query looks at the ``block**d`` cells around it. With ``block=3`` the nearest neighbour is exact
  whenever it is closer than ``cell_size`` (and its cell did not overflow); with ``block=2`` whenever it
  is closer than ``cell_size / 2``. With ``exact=True`` the answer is exact at any distance
  (uncertified queries are searched again with a wider block, then by brute force); with
  ``radius`` as well, exact up to that distance only (what ICP's correspondences need).
- :class:`KDTree`: SciPy's KD-tree on the host through ``jax.pure_callback``: exact, fast for
  neighbours far apart (GICP's k nearest points of a sparse LiDAR far field).

The index structures are built once per target and reused across ICP iterations. Distances used
to *choose* neighbours are computed under ``stop_gradient``; the chosen indices are integers.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.registration._band import (  # noqa: F401 - the band search of 2D scans, importable here too
    BandMatch,
    BandNeighbors,
    band_layout,
    band_match,
    band_nearest,
    band_segments,
    to_segments,
    window_ids,
)
from jaxslam.registration._dense import (
    argmin_packed,
    brute_d2,
    chunked,
)
from jaxslam.registration._kdtree import (
    kdtree_query,
)
from jaxslam.registration._search_types import (
    BIG,
    BruteForce,
    KDTree,
    NeighborIndex,
    ScanWindow,
    SearchConfig,
    VoxelHash,
)
from jaxslam.registration._voxel_hash import (
    cell_coords,
    exact_search,
    hash_cells,
    k_nearest_exact,
    table_size,
    voxel_candidates,
    voxel_nearest,
)

__all__ = [
    "BruteForce",
    "ScanWindow",
    "VoxelHash",
    "KDTree",
    "SearchConfig",
    "NeighborIndex",
    "build_index",
    "nearest",
    "k_nearest",
    "knn_candidates",
]


def build_index(
    points: Float[Array, "M d"], mask: Bool[Array, " M"], search: SearchConfig
) -> NeighborIndex:
    """Build the search structure of a target (cheap for BruteForce/ScanWindow)."""
    points = jax.lax.stop_gradient(points)
    d = points.shape[-1]
    if not isinstance(search, VoxelHash):
        return NeighborIndex(
            points,
            mask,
            jnp.zeros((0,), jnp.int32),
            jnp.zeros((d, 0), points.dtype),
            jnp.zeros((0,), bool),
        )
    m = points.shape[0]
    t = table_size(m, search.load)
    k = search.capacity
    b = hash_cells(cell_coords(points, search.cell_size), t)
    b = jnp.where(mask, b, t)
    order = jnp.argsort(b, stable=True)
    bs = b[order]
    first = jnp.searchsorted(bs, bs, side="left")
    rank = jnp.arange(m, dtype=jnp.int32) - first.astype(jnp.int32)
    ok = (bs < t) & (rank < k)
    slot = jnp.where(ok, bs * k + rank, t * k)
    table_idx = jnp.full((t * k,), -1, jnp.int32).at[slot].set(order.astype(jnp.int32), mode="drop")
    safe = jnp.clip(table_idx, 0, m - 1)
    table_pts = jnp.where(table_idx >= 0, points[safe].T, jnp.asarray(BIG, points.dtype))
    dropped = (bs < t) & (rank >= k)
    overflow = jnp.zeros((t,), bool).at[jnp.where(dropped, bs, t)].set(True, mode="drop")
    return NeighborIndex(points, mask, table_idx, table_pts, overflow)


def knn_candidates(
    index: NeighborIndex, q: Float[Array, "C d"], search: SearchConfig
) -> tuple[Int[Array, "C L"], Float[Array, "C L"]]:
    """All candidates of queries q: target indices (C, L) and squared distances (inf if invalid)."""
    q = jax.lax.stop_gradient(q)
    m = index.points.shape[0]
    inf = jnp.asarray(jnp.inf, q.dtype)
    if isinstance(search, VoxelHash):
        idx, d2 = voxel_candidates(index, q, search)
        valid = idx >= 0
    elif isinstance(search, ScanWindow):
        ids = window_ids(q, m, search)
        inside = (ids >= 0) & (ids < m)
        idx = jnp.clip(ids, 0, m - 1)
        valid = inside & index.mask[idx]
        d2 = jnp.sum((index.points[idx] - q[:, None, :]) ** 2, -1)
    else:
        idx = jnp.broadcast_to(jnp.arange(m, dtype=jnp.int32), (q.shape[0], m))
        valid = jnp.broadcast_to(index.mask, (q.shape[0], m))
        d2 = jnp.sum((index.points[None, :, :] - q[:, None, :]) ** 2, -1)
    return jnp.where(valid, idx, 0), jnp.where(valid, d2, inf)


def _chunk_of(search: SearchConfig, m: int) -> int:
    if isinstance(search, ScanWindow):
        return 1 << 30
    if isinstance(search, BruteForce):
        return max(1, min(search.chunk, (1 << 21) // max(m, 1)))
    return search.chunk


def nearest(
    index: NeighborIndex,
    queries: Float[Array, "N d"],
    search: SearchConfig,
    query_mask: Bool[Array, " N"] | None = None,
) -> tuple[Int[Array, " N"], Float[Array, " N"]]:
    """Nearest valid target point of each query (``query_mask`` is used by ScanWindow only).

    Returns:
        idx: (N,) int32 target index (0 where none was found).
        d2: (N,) squared distance to it (m^2; +inf where none was found). Not differentiable.
    """

    if isinstance(search, ScanWindow) and search.band:
        qm = jnp.ones(queries.shape[:1], bool) if query_mask is None else query_mask
        return band_nearest(index, jax.lax.stop_gradient(queries), qm, search)
    if isinstance(search, KDTree):
        j, ok = kdtree_query(index, jax.lax.stop_gradient(queries), 1, search)
        j, ok = j[:, 0], ok[:, 0]
        d2 = jnp.sum((index.points[j] - jax.lax.stop_gradient(queries)) ** 2, -1)
        return j, jnp.where(ok, d2, jnp.inf)

    def one(qc):
        if isinstance(search, VoxelHash):
            return voxel_nearest(index, qc, search, certify=search.exact)
        idx, d2 = knn_candidates(index, qc, search)
        j = argmin_packed(d2)
        best = jnp.take_along_axis(idx, j[:, None], -1)[:, 0].astype(jnp.int32)
        ok = jnp.isfinite(jnp.take_along_axis(d2, j[:, None], -1)[:, 0])
        dbest = jnp.sum((index.points[best] - qc) ** 2, -1)
        return best, jnp.where(ok, dbest, jnp.inf)

    queries = jax.lax.stop_gradient(queries)
    out = chunked(one, queries, _chunk_of(search, index.points.shape[0]))
    if not (isinstance(search, VoxelHash) and search.exact):
        return out

    def voxel_solve(wide):
        return lambda qc: voxel_nearest(index, qc, wide)

    def brute_solve(qc):
        j = argmin_packed(brute_d2(index, qc))
        dj = jnp.where(index.mask[j], jnp.sum((index.points[j] - qc) ** 2, -1), jnp.inf)
        return j, dj, jnp.ones(qc.shape[:1], bool)

    best, dbest, _ = exact_search(index, queries, query_mask, search, voxel_solve, brute_solve, out)
    return best, dbest


def k_nearest(
    index: NeighborIndex,
    queries: Float[Array, "N d"],
    k: int,
    search: SearchConfig,
    query_mask: Bool[Array, " N"] | None = None,
) -> tuple[Int[Array, "N k"], Bool[Array, "N k"]]:
    """The ``k`` nearest valid target points of each query (indices and validity), nearest
    first when ``search`` is an exact :class:`VoxelHash` (which then searches only the queries
    of ``query_mask`` beyond their block; the others get an approximate answer)."""
    if isinstance(search, VoxelHash) and search.exact:
        return k_nearest_exact(index, jax.lax.stop_gradient(queries), k, search, query_mask)
    if isinstance(search, KDTree):
        return kdtree_query(index, jax.lax.stop_gradient(queries), k, search)

    def one(qc):
        idx, d2 = knn_candidates(index, qc, search)
        kk = min(k, d2.shape[-1])
        neg, j = jax.lax.top_k(-d2, kk)
        out = jnp.take_along_axis(idx, j, -1).astype(jnp.int32)
        return out, jnp.isfinite(neg)

    return chunked(one, jax.lax.stop_gradient(queries), _chunk_of(search, index.points.shape[0]))
