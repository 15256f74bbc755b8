"""Search strategies (static configuration) and the built index of a neighbour search.

Private: the public API is :mod:`jaxslam.registration.neighbors`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from jaxslam._types import Array, Bool, Float, Int

BIG = 1.0e6  # coordinate of empty table slots (metres); its square is finite in float32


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
    ``_band._band_shift``). The band is a set of static shifts of contiguous arrays (no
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
