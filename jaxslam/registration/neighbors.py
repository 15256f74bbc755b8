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

import functools
from dataclasses import dataclass, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float, Int

__all__ = [
    "band_match",
    "band_segments",
    "band_layout",
    "to_segments",
    "BandMatch",
    "BruteForce",
    "ScanWindow",
    "VoxelHash",
    "KDTree",
    "NeighborIndex",
    "build_index",
    "nearest",
    "k_nearest",
    "knn_candidates",
    "cell_coords",
    "hash_cells",
]

_BIG = 1.0e6  # coordinate of empty table slots (metres); its square is finite in float32


@dataclass(frozen=True)
class BruteForce:
    """Exact all-pairs search, ``chunk`` query points at a time."""

    chunk: int = 1024


@dataclass(frozen=True)
class ScanWindow:
    """Band search between two 2D scans of the same sensor, ordered by beam angle.

    Query i (source beam i, transformed into the target frame) is compared with target beams
    ``i + s + o`` for ``|o| <= half_width``, where the beam shift ``s`` (per pair, or per
    segment) is a robust mean, over the valid queries, of the angle between a query's bearing
    and its own beam's direction, in beams (a trimmed circular mean: see
    ``neighbors._band_shift``). The band is a set of static shifts of contiguous arrays (no
    per-candidate gather): O(N w) and fast on the CPU.

    Attributes:
        angle_min: bearing of beam 0 (radians, sensor frame).
        angle_increment: bearing step between beams (radians, > 0).
        half_width: beams compared on each side of the shifted beam.
        normal_radius: neighbours farther than this from a point are left out of its normal
            (metres; keeps depth discontinuities apart).
        band: True: the per-pair band above (fast). False: each query's window is centred on
            its own projected beam (closer to the exact nearest neighbour for near points, but one
            gather per candidate: several times slower on the CPU).
        segment_beams: (band) when > 0, the scan is split into runs of this many consecutive
            beams, each with its own shift: it follows the parallax of near and far structure
            along the scan, which one shift per pair cannot (on the Intel log, 15-beam segments
            with half_width 4 are as accurate as the per-point window and faster than it).
        shift_stride: (band) the shift of a band is estimated from every ``shift_stride``-th
            query of it (the estimate was half of a 2D ICP iteration's time at every query; on
            1024 Intel pairs every other beam is as accurate and 20-30 % faster in all).
    """

    angle_min: float = -np.pi / 2
    angle_increment: float = np.pi / 180
    half_width: int = 8
    normal_radius: float = 0.5
    band: bool = True
    segment_beams: int = 0
    shift_stride: int = 2


@dataclass(frozen=True)
class VoxelHash:
    """Spatial hash grid with fixed per-cell capacity.

    Attributes:
        cell_size: grid cell edge (metres).
        capacity: points kept per hash bucket (later points of a full bucket are dropped; the
            target order decides which are kept).
        block: cells per axis searched around a query (2, or odd: 3, 5, ...). With an odd
            block the nearest neighbour is exact within ``cell_size * (block // 2)``; with 2,
            within ``cell_size / 2``.
        load: hash-table buckets per target point (table size = next power of two of
            ``load * M``).
        chunk: query points processed at a time (memory bound).
        exact: make :func:`nearest` and :func:`k_nearest` exact at any distance. A query's
            answer is certified when its nearest point (k-th nearest) lies closer than the
            boundary of the searched block and no bucket of the block is full; the queries that
            are not certified (isolated points, parts of a scan with nothing near them) are
            searched again by brute force over the whole target, as many at a time as fit in
            about 2^21 distances. The cost grows with the number of such queries. small_gicp's
            KD-tree search is exact, and its GICP result on sparse scans depends on it.
        radius: with ``exact``: exact only up to this distance (metres; None: at any distance).
            Every target point closer than ``radius`` to a query is seen, so the nearest point
            (the k nearest points) within ``radius`` are exact; a query with none there gets a
            distance beyond ``radius`` (or inf). ICP rejects pairs beyond its maximum
            correspondence distance anyway, so with ``radius`` equal to it the correspondences
            are those of an exact search (KISS-ICP's argument for its 27-cell voxel search).
            Uncertified queries are searched again in growing blocks up to one of
            ``2 ceil(radius / cell_size) + 1`` cells per axis, which holds the whole radius;
            only queries whose buckets there overflowed fall back to brute force.
    """

    cell_size: float = 0.5
    capacity: int = 8
    block: int = 3
    load: float = 1.0
    chunk: int = 4096
    exact: bool = False
    radius: float | None = None


@dataclass(frozen=True)
class KDTree:
    """Exact search by SciPy's ``cKDTree`` on the host, through ``jax.pure_callback``.

    A KD-tree of the valid target points is built inside each :func:`nearest` /
    :func:`k_nearest` call and queried there (the indices are integers: nothing to
    differentiate; under ``vmap`` the calls run one after the other). It is what small_gicp does
    with its own KD-tree, and on the CPU it is much faster than an exact voxel-hash search where
    neighbours are far apart (the k nearest points of sparse far-field LiDAR points, GICP's
    covariances). Not for accelerators (a host round trip per call).

    Attributes:
        workers: threads of the query (SciPy's ``workers``; -1: all cores).
        radius: :func:`nearest` only looks this far (metres; None: any distance); a query with
            nothing there gets an infinite distance.
    """

    workers: int = 1
    radius: float | None = None


SearchConfig = BruteForce | ScanWindow | VoxelHash | KDTree


class NeighborIndex(NamedTuple):
    """Search structure of one target (a pytree; vmap over it for batches).

    Attributes:
        points: (M, d) target points.
        mask: (M,) valid target points.
        table_idx: (T*K,) int32 target indices, K slots per hash bucket, -1 where empty
            (VoxelHash only, else shape (0,)).
        table_pts: (d, T*K) the points of ``table_idx``, one row per coordinate (a far sentinel
            where empty). This layout is several times faster to gather on the CPU.
        overflow: (T,) True where a bucket was given more than K points and dropped some
            (VoxelHash only, else shape (0,)): only those make an exact search look further.
    """

    points: Float[Array, "M d"]
    mask: Bool[Array, " M"]
    table_idx: Int[Array, " TK"]
    table_pts: Float[Array, "d TK"]
    overflow: Bool[Array, " T"]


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


def _table_size(m: int, load: float) -> int:
    n = max(int(np.ceil(load * m)), 16)
    return 1 << int(np.ceil(np.log2(n)))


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
    t = _table_size(m, search.load)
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
    table_pts = jnp.where(table_idx >= 0, points[safe].T, jnp.asarray(_BIG, points.dtype))
    dropped = (bs < t) & (rank >= k)
    overflow = jnp.zeros((t,), bool).at[jnp.where(dropped, bs, t)].set(True, mode="drop")
    return NeighborIndex(points, mask, table_idx, table_pts, overflow)


def _block_offsets(d: int, block: int) -> np.ndarray:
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
    ho = hash_cells(jnp.asarray(_block_offsets(d, search.block)), 1 << 31).astype(jnp.uint32)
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
    cells = (base[:, None, :] + jnp.asarray(_block_offsets(d, search.block))[None]).astype(q.dtype) * c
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


def _exact_search(index: NeighborIndex, queries, query_mask, search: VoxelHash, voxel_solve, brute_solve, out):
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


def _brute_d2(index: NeighborIndex, qc):
    d2 = jnp.sum((index.points[None, :, :] - qc[:, None, :]) ** 2, -1)
    return jnp.where(index.mask[None, :], d2, jnp.inf)


def _k_smallest(d2: Float[Array, "C L"], k: int):
    """Positions (C, k) of the k smallest entries of each row, ascending, by k passes of a
    packed integer minimum (XLA:CPU's top_k is a sort, several times slower for k << L)."""
    L = d2.shape[-1]
    bits = max(1, int(np.ceil(np.log2(L))))
    it = jnp.int64 if d2.dtype == jnp.float64 else jnp.int32
    key = jax.lax.bitcast_convert_type(d2, it)
    key = ((key >> bits) << bits) | jnp.arange(L, dtype=it)
    out, last = [], None
    for _ in range(k):
        cur = key if last is None else jnp.where(key > last[:, None], key, jnp.iinfo(it).max)
        last = jnp.min(cur, -1)
        out.append((last & ((1 << bits) - 1)).astype(jnp.int32))
    return jnp.stack(out, -1)


def _voxel_d2(index: NeighborIndex, q, j):
    d2 = (index.table_pts[0][j] - q[:, 0, None]) ** 2
    for a in range(1, q.shape[-1]):
        d2 = d2 + (index.table_pts[a][j] - q[:, a, None]) ** 2
    return d2


def _voxel_candidates(index: NeighborIndex, q: Float[Array, "C d"], search: VoxelHash):
    """Candidate target indices (C, B*K) and squared distances for queries q."""
    _, j = _voxel_slots(index, q, search)
    return index.table_idx[j], _voxel_d2(index, q, j)


def _argmin_packed(d2: Float[Array, "C L"]) -> Int[Array, " C"]:
    """argmin over the last axis via one integer min (the float bits of d2 >= 0 are ordered);
    the lowest bits of the key hold the candidate slot. Much faster than argmin on XLA:CPU."""
    return _k_smallest(d2, 1)[:, 0]


def _chunked(fn, q: Array, chunk: int):
    """Apply fn to chunks of q along axis 0 (pads to a multiple of chunk)."""
    n = q.shape[0]
    if n <= chunk:
        return fn(q)
    nc = -(-n // chunk)
    pad = nc * chunk - n
    qp = jnp.concatenate([q, jnp.zeros((pad,) + q.shape[1:], q.dtype)], 0)
    out = jax.lax.map(fn, qp.reshape((nc, chunk) + q.shape[1:]))
    return jax.tree_util.tree_map(lambda a: a.reshape((nc * chunk,) + a.shape[2:])[:n], out)


def _window_ids(q: Float[Array, "C 2"], m: int, search: ScanWindow) -> Int[Array, "C W"]:
    x, y = q[:, 0], q[:, 1]
    r2 = x * x + y * y
    ok = r2 > 0
    bearing = jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0))
    centre = jnp.round((bearing - search.angle_min) / search.angle_increment).astype(jnp.int32)
    offs = jnp.arange(-search.half_width, search.half_width + 1, dtype=jnp.int32)
    return centre[:, None] + offs[None, :]


def knn_candidates(
    index: NeighborIndex, q: Float[Array, "C d"], search: SearchConfig
) -> tuple[Int[Array, "C L"], Float[Array, "C L"]]:
    """All candidates of queries q: target indices (C, L) and squared distances (inf if invalid)."""
    q = jax.lax.stop_gradient(q)
    m = index.points.shape[0]
    inf = jnp.asarray(jnp.inf, q.dtype)
    if isinstance(search, VoxelHash):
        idx, d2 = _voxel_candidates(index, q, search)
        valid = idx >= 0
    elif isinstance(search, ScanWindow):
        ids = _window_ids(q, m, search)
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


def _atan2(y, x):
    """atan2 by octant folding and a minimax polynomial for atan on [0, 1] (|error| < 1e-5 rad,
    enough to round a band shift): XLA:CPU's atan2 costs ~10 ns per element."""
    ax, ay = jnp.abs(x), jnp.abs(y)
    den = jnp.maximum(ax, ay)
    t = jnp.minimum(ax, ay) / jnp.where(den > 0, den, 1.0)
    t2 = t * t
    acc = jnp.full_like(t, -0.01172120)
    for c in (0.05265332, -0.11643287, 0.19354346, -0.33262347, 0.99997726):
        acc = acc * t2 + c
    a = t * acc
    a = jnp.where(ay > ax, 0.5 * np.pi - a, a)
    a = jnp.where(x < 0, np.pi - a, a)
    return jnp.where(y < 0, -a, a)


def _band_shift(x, y, qmask, search: ScanWindow, beams, limit, weight=None):
    """Beam shifts of bands (see :class:`ScanWindow`).

    ``x, y, qmask`` (S, L): S bands of L queries of beams ``beams`` (a NumPy array of static
    beam numbers, same shape). The offset of a query is the angle between its bearing and its
    own beam's direction. A band's shift is a robust circular mean of its offsets, without a
    sort (slow on XLA:CPU) and without a per-point arctangent (XLA:CPU's atan2 was the slowest
    kernel of a 2D ICP iteration): the mean direction of the valid queries' offset vectors
    ``|q| (cos, sin)``, each scaled by ``weight`` (default ``1 / |q|``: unit vectors), then
    twice the mean direction of those within ``max(half_width, 1)`` beams of it (an exact test on
    the squared dot product, no normalisation). Each pass is one fused reduction. Returns int32
    shifts (S,) in beams, rounded, in ``[-limit, limit]``.
    """
    w = search.half_width
    dt = x.dtype
    b = search.angle_min + search.angle_increment * np.asarray(beams, np.float64)
    ux, uy = jnp.asarray(np.cos(b), dt), jnp.asarray(np.sin(b), dt)  # compile-time constants
    sn, cs = ux * y - uy * x, ux * x + uy * y  # |q| (sin, cos) of the offset
    r2 = sn * sn + cs * cs
    ok = qmask & (r2 > 0)
    if weight is None:
        weight = jax.lax.rsqrt(jnp.where(ok, r2, 1.0))
    weight = jnp.where(ok, weight, 0.0)
    zero = jnp.zeros((), dt)

    def direction_sum(sel):
        return jax.lax.reduce(
            (jnp.where(sel, sn * weight, zero), jnp.where(sel, cs * weight, zero), sel.astype(dt)),
            (zero,) * 3, lambda a, b: (a[0] + b[0], a[1] + b[1], a[2] + b[2]), (1,),
        )  # fmt: skip

    s_, c_, _ = direction_sum(ok)
    cos_w2 = float(np.cos(max(w, 1) * search.angle_increment) ** 2)
    for _ in range(2):
        # within the window: cos(offset - centre) >= cos(w inc), i.e. dot > 0 and
        # dot^2 >= cos^2(w inc) |q|^2 |centre|^2
        dot = cs * c_[:, None] + sn * s_[:, None]
        h2 = (c_ * c_ + s_ * s_)[:, None]
        near = ok & (dot > 0) & (dot * dot >= cos_w2 * r2 * h2)
        s2, c2, nn = direction_sum(near)
        s_, c_ = jnp.where(nn > 0, s2, s_), jnp.where(nn > 0, c2, c_)
    shift = _atan2(s_, c_) / search.angle_increment
    return jnp.clip(jnp.round(shift), -limit, limit).astype(jnp.int32)


class BandMatch(NamedTuple):
    """Band nearest neighbours of queries laid out as (S, L): S segments of L consecutive beams.

    Attributes:
        d2: squared distance to the best candidate (a huge value where none was valid).
        qmask: valid queries (False in the padding).
        px, py: the matched target point (None when not asked for).
        fields: the matched per-target fields (each (S, L) or (S, L, k)).
        j: matched target index (unclipped), or None when not asked for.
    """

    d2: Array
    qmask: Array
    px: Array
    py: Array
    fields: tuple
    j: Array | None


def band_layout(n: int, search: ScanWindow) -> tuple[int, int]:
    """(S, L): the segments of ``n`` queries for a band search (the last segment padded)."""
    L = n if search.segment_beams <= 0 else min(search.segment_beams, n)
    return -(-n // L), L


def to_segments(a, S: int, L: int):
    """(n, ...) -> (S, L, ...), padding with zeros / False."""
    n = a.shape[0]
    if S * L > n:
        a = jnp.pad(a, [(0, S * L - n)] + [(0, 0)] * (a.ndim - 1))
    return a.reshape((S, L) + a.shape[1:])


def band_segments(
    index: NeighborIndex,
    q,
    qmask,
    search: ScanWindow,
    fields=(),
    with_index=True,
    with_points=True,
    qweight=None,
) -> BandMatch:
    """Band search of 2D queries (query i is source beam i), in segment layout (no gather
    per candidate).

    ``q``: (N, 2) queries or a tuple (x, y) of (N,) coordinates.

    Each of the ``2 * half_width + 1`` band offsets is a contiguous slice of the padded target
    arrays; a running minimum keeps the best candidate's coordinates and ``fields`` (each (M,) or
    (M, k)), so the matched target points come out directly. Returned arrays keep the (S, L)
    layout so that a consumer (the ICP normal equations) reduces them in the same fused loop.
    """
    x, y = (q[:, 0], q[:, 1]) if not isinstance(q, tuple) else q
    x, y = jax.lax.stop_gradient(x), jax.lax.stop_gradient(y)
    n = x.shape[0]
    m = index.points.shape[0]
    w = search.half_width
    S, L = band_layout(n, search)
    npad = S * L
    dt = x.dtype
    x, y, qmask = (to_segments(a, S, L) for a in (x, y, qmask))
    # pads of one band width: a band reaching past the target sees only the far sentinel, and
    # one entirely outside it is clamped by dynamic_slice onto a pad, all sentinel, as well, so
    # wider pads would change nothing (and cost 2.5x the padding work at 180 beams)
    pad = tail = L + 2 * w
    big = jnp.asarray(_BIG, dt)

    def padded(a, fill):  # 1-D pads: independent of the loop, XLA hoists them out of ICP's loop
        return jnp.pad(a, (pad, tail), constant_values=fill)

    tx = padded(jnp.where(index.mask, index.points[:, 0], big), big)
    ty = padded(jnp.where(index.mask, index.points[:, 1], big), big)
    fs = []
    for f in fields:
        f2 = f.reshape(m, -1)
        fs.append([padded(f2[:, c], jnp.zeros((), f2.dtype)) for c in range(f2.shape[1])])
    qw = None if qweight is None else to_segments(jax.lax.stop_gradient(qweight), S, L)
    sl = (slice(None), slice(None, None, search.shift_stride))  # the beams the shift looks at
    beams = np.arange(npad).reshape(S, L)[sl]
    sft = _band_shift(x[sl], y[sl], qmask[sl], search, beams, npad, None if qw is None else qw[sl])  # (S,)
    base = jnp.arange(S, dtype=jnp.int32) * L
    start = pad + base + sft - w

    def cut(a):  # (S, L + 2w): each segment's band
        return jax.vmap(lambda st: jax.lax.dynamic_slice(a, (st,), (L + 2 * w,)))(start)

    # one slice per segment and column (XLA fuses these gathers into the matching loop below;
    # one packed gather kernel instead was slower)
    bx, by = cut(tx), cut(ty)
    bf = [[cut(c) for c in cols] for cols in fs]
    best = best_k = None
    for k in range(2 * w + 1):
        sx, sy = bx[:, k : k + L], by[:, k : k + L]
        d2 = (sx - x) ** 2 + (sy - y) ** 2
        if best is None:
            best, px, py = d2, sx, sy
            pf = [[c[:, k : k + L] for c in cols] for cols in bf]
            best_k = jnp.zeros((S, L), jnp.int32) if with_index else None
        else:
            better = d2 < best
            best = jnp.where(better, d2, best)
            if with_points:
                px, py = jnp.where(better, sx, px), jnp.where(better, sy, py)
            pf = [
                [jnp.where(better, c[:, k : k + L], g) for c, g in zip(cols, gs, strict=True)]
                for cols, gs in zip(bf, pf, strict=True)
            ]
            if with_index:
                best_k = jnp.where(better, k, best_k)
    out_f = []
    for f, cols in zip(fields, pf, strict=True):
        out_f.append(cols[0] if f.ndim == 1 else jnp.stack(cols, -1))
    j = None
    if with_index:
        j = base[:, None] + jnp.arange(L, dtype=jnp.int32)[None, :] + sft[:, None] - w + best_k
    if not with_points:
        px = py = None
    return BandMatch(best, qmask, px, py, tuple(out_f), j)


def band_match(index: NeighborIndex, q, qmask, search: ScanWindow, fields=()):
    """Band nearest neighbours with per-target fields carried along, without any gather.

    See :func:`band_segments`; this flattens its result to one row per query.

    Returns:
        (idx (N,) int32, d2 (N,) with inf where none, matched points (N, 2), matched fields).
    """
    n = q.shape[0] if not isinstance(q, tuple) else q[0].shape[0]
    m = index.points.shape[0]
    r = band_segments(index, q, qmask, search, fields, with_index=True)
    j, best = r.j.reshape(-1)[:n], r.d2.reshape(-1)[:n]
    px, py = r.px.reshape(-1)[:n], r.py.reshape(-1)[:n]
    found = (j >= 0) & (j < m) & (best < _BIG)
    j = jnp.clip(j, 0, m - 1)
    pf = [
        g.reshape((-1,) + g.shape[2:])[:n].reshape((n,) + f.shape[1:]).astype(f.dtype)
        for g, f in zip(r.fields, fields, strict=True)
    ]
    return j, jnp.where(found, best, jnp.inf), jnp.stack([px, py], -1), pf


def _band_nearest(index: NeighborIndex, q, qmask, search: ScanWindow):
    j, d2, _, _ = band_match(index, q, qmask, search)
    return j, d2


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
        return _band_nearest(index, jax.lax.stop_gradient(queries), qm, search)
    if isinstance(search, KDTree):
        j, ok = _kdtree_query(index, jax.lax.stop_gradient(queries), 1, search)
        j, ok = j[:, 0], ok[:, 0]
        d2 = jnp.sum((index.points[j] - jax.lax.stop_gradient(queries)) ** 2, -1)
        return j, jnp.where(ok, d2, jnp.inf)

    def one(qc):
        if isinstance(search, VoxelHash):
            return _voxel_nearest(index, qc, search, certify=search.exact)
        idx, d2 = knn_candidates(index, qc, search)
        j = _argmin_packed(d2)
        best = jnp.take_along_axis(idx, j[:, None], -1)[:, 0].astype(jnp.int32)
        ok = jnp.isfinite(jnp.take_along_axis(d2, j[:, None], -1)[:, 0])
        dbest = jnp.sum((index.points[best] - qc) ** 2, -1)
        return best, jnp.where(ok, dbest, jnp.inf)

    queries = jax.lax.stop_gradient(queries)
    out = _chunked(one, queries, _chunk_of(search, index.points.shape[0]))
    if not (isinstance(search, VoxelHash) and search.exact):
        return out

    def voxel_solve(wide):
        return lambda qc: _voxel_nearest(index, qc, wide)

    def brute_solve(qc):
        j = _argmin_packed(_brute_d2(index, qc))
        dj = jnp.where(index.mask[j], jnp.sum((index.points[j] - qc) ** 2, -1), jnp.inf)
        return j, dj, jnp.ones(qc.shape[:1], bool)

    best, dbest, _ = _exact_search(index, queries, query_mask, search, voxel_solve, brute_solve, out)
    return best, dbest


def _voxel_nearest(index: NeighborIndex, qc, search: VoxelHash, certify: bool = True):
    """Nearest candidate of the block: (index, d2 (inf if none)), and whether it is certified
    exact when ``certify``."""
    h, jj = _voxel_slots(index, qc, search)
    d2 = _voxel_d2(index, qc, jj)
    slot = _argmin_packed(d2)
    k = search.capacity
    hbest = jnp.take_along_axis(h, (slot // k)[:, None], -1)[:, 0]
    best = index.table_idx[hbest * k + slot % k]
    ok = best >= 0
    best = jnp.where(ok, best, 0)
    dbest = jnp.where(ok, jnp.sum((index.points[best] - qc) ** 2, -1), jnp.inf)
    if not certify:
        return best, dbest
    return best, dbest, _certified(index, qc, h, dbest, search)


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
        return _k_nearest_exact(index, jax.lax.stop_gradient(queries), k, search, query_mask)
    if isinstance(search, KDTree):
        return _kdtree_query(index, jax.lax.stop_gradient(queries), k, search)

    def one(qc):
        idx, d2 = knn_candidates(index, qc, search)
        kk = min(k, d2.shape[-1])
        neg, j = jax.lax.top_k(-d2, kk)
        out = jnp.take_along_axis(idx, j, -1).astype(jnp.int32)
        return out, jnp.isfinite(neg)

    return _chunked(one, jax.lax.stop_gradient(queries), _chunk_of(search, index.points.shape[0]))


def _k_nearest_exact(index: NeighborIndex, queries, k: int, search: VoxelHash, query_mask=None):
    """k nearest neighbours, exact at any distance (see ``VoxelHash.exact``)."""
    m = index.points.shape[0]
    kk = min(k, m)

    def voxel_solve(s):
        return lambda qc: _voxel_knn(index, qc, kk, s)

    def brute_solve(qc):
        d2 = _brute_d2(index, qc)
        pos = _k_smallest(d2, kk)
        return pos, jnp.isfinite(jnp.take_along_axis(d2, pos, -1)), jnp.ones(qc.shape[:1], bool)

    out = _chunked(voxel_solve(search), queries, search.chunk)
    nb, valid, _ = _exact_search(index, queries, query_mask, search, voxel_solve, brute_solve, out)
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
    offs = _block_offsets(d, search.block)
    same = jnp.ones(jj.shape, bool)
    for a in range(d):
        want = jnp.repeat(base[:, a, None] + jnp.asarray(offs[:, a])[None, :], cap, -1)
        got = jnp.floor(index.table_pts[a][jj] / search.cell_size).astype(jnp.int32)
        same = same & (got == want)
    idx = index.table_idx[jj]
    d2 = jnp.where(same & (idx >= 0), d2, jnp.inf)
    pos = _k_smallest(d2, kk)
    dk = jnp.take_along_axis(d2, pos, -1)
    valid = jnp.isfinite(dk)
    sel = jnp.where(valid, jnp.take_along_axis(idx, pos, -1), 0)
    return sel, valid, _certified(index, qc, h, dk[:, -1], search)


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
        d, j = tree.query(np.ascontiguousarray(queries[qok]), k=kk, distance_upper_bound=bound, workers=search.workers)
        d, j = d.reshape(qok.size, kk), j.reshape(qok.size, kk)
        found = np.isfinite(d)
        idx[qok, :kk] = np.where(found, valid[np.minimum(j, valid.size - 1)], 0)
        ok[qok, :kk] = found
    return idx, ok


def _kdtree_query(index: NeighborIndex, queries, k: int, search: KDTree):
    """(N, k) indices of the k nearest valid target points (nearest first) and their validity."""
    n = queries.shape[0]
    shapes = (jax.ShapeDtypeStruct((n, k), jnp.int32), jax.ShapeDtypeStruct((n, k), jnp.bool_))
    host = functools.partial(_kdtree_host, k=k, search=search)
    return jax.pure_callback(host, shapes, index.points, index.mask, queries, vmap_method="sequential")
