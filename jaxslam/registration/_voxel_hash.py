"""The voxel-hash neighbour search: cell hashing, bucket tables, certified and exact queries.

Private: the public API is :mod:`jaxslam.registration.neighbors`.
"""

from __future__ import annotations

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Float, Int
from jaxslam.registration._dense import argmin_packed, brute_d2, chunked, k_smallest
from jaxslam.registration._search_types import NeighborIndex, VoxelHash


def cell_coords(points: Float[Array, "N d"], cell_size) -> Int[Array, "N d"]:
    """Integer grid cells ``floor(p / cell_size)`` (int32)."""
    return jnp.floor(points / cell_size).astype(jnp.int32)


_PRIMES = (73856093, 19349663, 83492791)


def hash_cells(cells: Int[Array, "... d"], table_size: int) -> Int[Array, ...]:
    """Linear spatial hash ``(sum_k c_k P_k) mod table_size`` (uint32 wrap-around, power-of-2
    table). Linear so that a neighbour cell's hash is the base hash plus a constant offset."""
    c = cells.astype(jnp.uint32)
    h = c[..., 0] * jnp.uint32(_PRIMES[0])
    for k in range(1, cells.shape[-1]):
        h = h + c[..., k] * jnp.uint32(_PRIMES[k])
    return (h & jnp.uint32(table_size - 1)).astype(jnp.int32)


def table_size(m: int, load: float) -> int:
    n = max(int(np.ceil(load * m)), 16)
    return 1 << int(np.ceil(np.log2(n)))


def block_offsets(d: int, block: int) -> np.ndarray:
    r = np.arange(block) - (block // 2 if block % 2 == 1 else 0)
    grids = np.meshgrid(*([r] * d), indexing="ij")
    return np.stack([g.ravel() for g in grids], -1).astype(np.int32)


def _voxel_slots(index: NeighborIndex, q: Float[Array, "C d"], search: VoxelHash):
    """Hash buckets (C, B) of the block around each query and the flat slots (C, B*K)."""
    d = q.shape[-1]
    k = search.capacity
    t = index.table_idx.shape[0] // k
    shift = 0.5 if search.block == 2 else 0.0
    base = jnp.floor(q / search.cell_size - shift).astype(jnp.int32)
    hb = hash_cells(base, t).astype(jnp.uint32)
    ho = hash_cells(jnp.asarray(block_offsets(d, search.block)), 1 << 31).astype(jnp.uint32)
    h = ((hb[:, None] + ho[None, :]) & jnp.uint32(t - 1)).astype(jnp.int32)  # (C, B)
    c = q.shape[0]
    j = (h[:, :, None] * k + jnp.arange(k, dtype=jnp.int32)).reshape(c, -1)
    return h, j


def _voxel_base(q, search: VoxelHash):
    """Cell of the block's first offset axis origin: floor(q / c) (odd block) or
    floor(q / c - 1/2) (block 2), and the block's lower/upper corners (C, d)."""
    c = search.cell_size
    if search.block == 2:
        base = jnp.floor(q / c - 0.5).astype(jnp.int32)
        lo, hi = base, base + 2
    else:
        base = jnp.floor(q / c).astype(jnp.int32)
        h = search.block // 2
        lo, hi = base - h, base + h + 1
    return base, lo.astype(q.dtype) * c, hi.astype(q.dtype) * c


def _certified(index: NeighborIndex, q, h, dk, search: VoxelHash):
    """Whether the block around each query holds every target point closer than ``dk`` (C,):
    ``dk`` is within the distance to the block's boundary, and every bucket of the block that
    dropped points belongs to a cell farther than ``dk`` from the query."""
    d = q.shape[-1]
    c = search.cell_size
    if search.radius is not None:  # farther points need not be seen (see VoxelHash.radius)
        dk = jnp.minimum(dk, jnp.asarray(search.radius * search.radius, dk.dtype))
    base, lo, hi = _voxel_base(q, search)
    r = jnp.min(jnp.minimum(q - lo, hi - q), -1)
    ok = dk <= r * r
    full = index.overflow[h]  # (C, B): buckets that dropped points
    cells = (base[:, None, :] + jnp.asarray(block_offsets(d, search.block))[None]).astype(
        q.dtype
    ) * c
    gap = jnp.maximum(jnp.maximum(cells - q[:, None, :], q[:, None, :] - (cells + c)), 0.0)
    far = jnp.sum(gap * gap, -1) > dk[:, None]
    return ok & jnp.all(~full | far, -1)


def _refine_rounds(queries, todo, solve, out, per_round: int):
    """Answer the queries flagged ``todo`` again with ``solve``, ``per_round`` at a time.

    ``solve(qc)`` maps (F, d) queries to a tuple of (F, ...) arrays like ``out`` (N, ...),
    whose last entry is the certification flag. The flagged queries are gathered first (stable
    order) and only as many rounds run as there are flagged queries.
    """
    n = queries.shape[0]
    f = max(1, min(n, per_round))
    order = jnp.argsort(~todo, stable=True).astype(jnp.int32)
    rounds = (jnp.sum(todo.astype(jnp.int32)) + f - 1) // f

    def body(r, out):
        ids = jax.lax.dynamic_slice(order, (jnp.minimum(r * f, n - f),), (f,))
        new = solve(queries[ids])
        use = todo[ids]

        def put(a, b):
            sel = use.reshape(use.shape + (1,) * (a.ndim - 1))
            return a.at[ids].set(jnp.where(sel, b, a[ids]))

        return tuple(put(a, b) for a, b in zip(out, new, strict=True))

    return jax.lax.fori_loop(0, rounds, body, tuple(out))


def _wider_blocks(search: VoxelHash) -> list[int]:
    """Blocks of the exact-search cascade after ``search.block``: one ring of cells more (most
    uncertified queries are certified there), then (with ``radius``) the block that holds the
    whole radius from anywhere in the query's cell."""
    first = max(search.block, 3) + 2
    if search.radius is None:
        return [first]
    final = 2 * int(np.ceil(search.radius / search.cell_size - 1e-9)) + 1
    if final <= search.block:
        return []
    return [first, final] if first < final else [final]


def exact_search(
    index: NeighborIndex, queries, query_mask, search: VoxelHash, voxel_solve, brute_solve, out
):
    """The exact-search cascade of ``VoxelHash(exact=True)``: queries that the block did not
    certify are searched with wider blocks (:func:`_wider_blocks`), and the rest by brute
    force over the whole target."""
    m = max(index.points.shape[0], 1)
    d = queries.shape[-1]
    stages = []
    for b in _wider_blocks(search):
        wide = replace(search, block=b)
        stages.append((voxel_solve(wide), (1 << 21) // (b**d * search.capacity)))
    stages.append((brute_solve, (1 << 21) // m))
    for solve, per_round in stages:
        todo = ~out[-1] if query_mask is None else (query_mask & ~out[-1])
        out = _refine_rounds(queries, todo, solve, out, per_round)
    return out


def _voxel_d2(index: NeighborIndex, q, j):
    d2 = (index.table_pts[0][j] - q[:, 0, None]) ** 2
    for a in range(1, q.shape[-1]):
        d2 = d2 + (index.table_pts[a][j] - q[:, a, None]) ** 2
    return d2


def voxel_candidates(index: NeighborIndex, q: Float[Array, "C d"], search: VoxelHash):
    """Candidate target indices (C, B*K) and squared distances for queries q."""
    _, j = _voxel_slots(index, q, search)
    return index.table_idx[j], _voxel_d2(index, q, j)


def voxel_nearest(index: NeighborIndex, qc, search: VoxelHash, certify: bool = True):
    """Nearest candidate of the block: (index, d2 (inf if none)), and whether it is certified
    exact when ``certify``."""
    h, jj = _voxel_slots(index, qc, search)
    d2 = _voxel_d2(index, qc, jj)
    slot = argmin_packed(d2)
    k = search.capacity
    hbest = jnp.take_along_axis(h, (slot // k)[:, None], -1)[:, 0]
    best = index.table_idx[hbest * k + slot % k]
    ok = best >= 0
    best = jnp.where(ok, best, 0)
    dbest = jnp.where(ok, jnp.sum((index.points[best] - qc) ** 2, -1), jnp.inf)
    if not certify:
        return best, dbest
    return best, dbest, _certified(index, qc, h, dbest, search)


def k_nearest_exact(index: NeighborIndex, queries, k: int, search: VoxelHash, query_mask=None):
    """k nearest neighbours, exact at any distance (see ``VoxelHash.exact``)."""
    m = index.points.shape[0]
    kk = min(k, m)

    def voxel_solve(s):
        return lambda qc: _voxel_knn(index, qc, kk, s)

    def brute_solve(qc):
        d2 = brute_d2(index, qc)
        pos = k_smallest(d2, kk)
        return pos, jnp.isfinite(jnp.take_along_axis(d2, pos, -1)), jnp.ones(qc.shape[:1], bool)

    out = chunked(voxel_solve(search), queries, search.chunk)
    nb, valid, _ = exact_search(index, queries, query_mask, search, voxel_solve, brute_solve, out)
    return nb, valid


def _voxel_knn(index: NeighborIndex, qc, kk: int, search: VoxelHash):
    """The kk nearest candidates of the block: (indices, valid, certified). A candidate counts
    only in the slot of its own cell (two cells of the block that share a bucket would
    otherwise list its points twice)."""
    d = qc.shape[-1]
    cap = search.capacity
    h, jj = _voxel_slots(index, qc, search)
    if jj.shape[-1] < kk:  # fewer candidates than k: never certified
        z = jnp.zeros((qc.shape[0], kk), jnp.int32)
        return z, z > 0, jnp.zeros(qc.shape[:1], bool)
    d2 = _voxel_d2(index, qc, jj)
    base, _, _ = _voxel_base(qc, search)
    offs = block_offsets(d, search.block)
    same = jnp.ones(jj.shape, bool)
    for a in range(d):
        want = jnp.repeat(base[:, a, None] + jnp.asarray(offs[:, a])[None, :], cap, -1)
        got = jnp.floor(index.table_pts[a][jj] / search.cell_size).astype(jnp.int32)
        same = same & (got == want)
    idx = index.table_idx[jj]
    d2 = jnp.where(same & (idx >= 0), d2, jnp.inf)
    pos = k_smallest(d2, kk)
    dk = jnp.take_along_axis(d2, pos, -1)
    valid = jnp.isfinite(dk)
    sel = jnp.where(valid, jnp.take_along_axis(idx, pos, -1), 0)
    return sel, valid, _certified(index, qc, h, dk[:, -1], search)
