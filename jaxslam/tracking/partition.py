"""Measurement-set partitioning for the extended-target PHD (Granström, Lundquist, Orguner 2012).

Distance partitioning: for a threshold ``d``, cells are the connected components of the graph
joining measurements closer than ``d`` (squared Mahalanobis distance with R). All thresholds in
``[d_min, d_max]`` give a nested family of partitions: the single-linkage dendrogram, read off the
minimum spanning tree (Prim, then a scan over its sorted edges). Sub-partitioning splits a cell
that probably holds several targets (the Poisson rate argument: N = argmax_n Pois(|W|; n gamma))
by k-means. Everything has fixed capacities; what does not fit is counted.

A result is a set of *cells* (C, M) (boolean membership over the M measurement slots) and a set
of *partitions* (P, C) (which cells form each partition), with validity masks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
from scipy.stats import chi2

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError

__all__ = ["PartitionConfig", "Partitions", "distance_partitions", "chi2_thresholds"]


def chi2_thresholds(p_lower: float, p_upper: float, dim: int = 2) -> tuple[float, float]:
    """(d_min, d_max): chi-square quantiles of ``dim`` degrees of freedom (host-side)."""
    return float(chi2.ppf(p_lower, dim)), float(chi2.ppf(p_upper, dim))


@dataclass(frozen=True)
class PartitionConfig:
    """Static partitioning settings.

    Attributes:
        p_lower, p_upper: P_L, P_U; thresholds d_l in [chi2inv(P_L), chi2inv(P_U)] (squared
            Mahalanobis distance, ``dim`` degrees of freedom).
        dim: measurement dimension.
        max_partitions: distance partitions kept (evenly over the range when there are more).
        subpartition: add k-means sub-partitions of cells with N > 1.
        max_split_cells: how many cells may be split per scan (largest first).
        max_split: largest number of sub-cells of one cell (cap of N).
        kmeans_iters: Lloyd iterations.
    """

    p_lower: float = 0.3
    p_upper: float = 0.8
    dim: int = 2
    max_partitions: int = 16
    subpartition: bool = True
    max_split_cells: int = 6
    max_split: int = 3
    kmeans_iters: int = 8

    def __post_init__(self):
        if not (0.0 < self.p_lower <= self.p_upper < 1.0):
            raise ConfigError(
                f"need 0 < p_lower <= p_upper < 1, got {self.p_lower}, {self.p_upper}"
            )
        if self.max_partitions < 1 or self.max_split_cells < 1 or self.max_split < 2:
            raise ConfigError("max_partitions, max_split_cells >= 1 and max_split >= 2 required")

    @property
    def thresholds(self) -> tuple[float, float]:
        return chi2_thresholds(self.p_lower, self.p_upper, self.dim)


class Partitions(NamedTuple):
    """Cells and partitions of one measurement set.

    Attributes:
        cells: (C, M) membership of measurement slots in each cell; cell_mask: (C,) non-empty
            cells used by at least one valid partition.
        parts: (P, C) which cells form each partition; part_mask: (P,) valid, distinct ones.
        overflow: distance partitions left out (more than max_partitions).
        split_overflow: cells with N > 1 that were not split (more than max_split_cells).
    """

    cells: Bool[Array, "C M"]
    cell_mask: Bool[Array, " C"]
    parts: Bool[Array, "P C"]
    part_mask: Bool[Array, " P"]
    overflow: Int[Array, ""]
    split_overflow: Int[Array, ""]


def _mst(D2, valid):
    """Prim's minimum spanning tree on a dense (M, M) distance matrix; invalid nodes attach at +inf."""
    M = D2.shape[0]
    start = jnp.argmax(valid)
    in_tree = jnp.zeros((M,), bool).at[start].set(True)
    dist = D2[start]
    parent = jnp.full((M,), start, dtype=jnp.int32)

    def body(i, c):
        in_tree, dist, parent, ea, eb, ew = c
        cand = jnp.where(in_tree, jnp.inf, dist)
        big = jnp.finfo(D2.dtype).max
        u = jnp.argmin(jnp.where(in_tree, jnp.inf, jnp.where(jnp.isfinite(cand), cand, big)))
        ea = ea.at[i].set(parent[u].astype(jnp.int32))
        eb = eb.at[i].set(u.astype(jnp.int32))
        ew = ew.at[i].set(cand[u])
        in_tree = in_tree.at[u].set(True)
        closer = D2[u] < dist
        parent = jnp.where(closer, u.astype(jnp.int32), parent)
        dist = jnp.minimum(dist, D2[u])
        return in_tree, dist, parent, ea, eb, ew

    z = jnp.zeros((M - 1,), jnp.int32)
    init = (in_tree, dist, parent, z, z, jnp.zeros((M - 1,), D2.dtype))
    _, _, _, ea, eb, ew = jax.lax.fori_loop(0, M - 1, body, init)
    return ea, eb, ew


def _kmeans(X, member, n_clusters, K, iters):
    """k-means of the member points of X into ``n_clusters`` (<= K) groups; labels (M,)."""
    cnt = jnp.maximum(jnp.sum(member), 1)
    mean = jnp.sum(jnp.where(member[:, None], X, 0.0), 0) / cnt
    d0 = jnp.where(member, jnp.sum((X - mean) ** 2, -1), -1.0)
    cents = jnp.zeros((K, X.shape[1]), X.dtype).at[0].set(X[jnp.argmax(d0)])
    mind = jnp.where(member, jnp.sum((X - cents[0]) ** 2, -1), -1.0)
    for k in range(1, K):  # farthest-point initialisation (deterministic), K is small and static
        i = jnp.argmax(mind)
        cents = cents.at[k].set(X[i])
        mind = jnp.minimum(mind, jnp.where(member, jnp.sum((X - X[i]) ** 2, -1), -1.0))
    active = jnp.arange(K) < n_clusters

    def lloyd(_, cents):
        d = jnp.sum((X[:, None, :] - cents[None]) ** 2, -1)
        lab = jnp.argmin(jnp.where(active[None], d, jnp.inf), axis=1)
        oh = (lab[:, None] == jnp.arange(K)[None]) & member[:, None]
        n = jnp.sum(oh, 0)
        new = (oh.T.astype(X.dtype) @ X) / jnp.maximum(n, 1)[:, None]
        return jnp.where((n > 0)[:, None], new, cents)

    cents = jax.lax.fori_loop(0, iters, lloyd, cents)
    d = jnp.sum((X[:, None, :] - cents[None]) ** 2, -1)
    return jnp.argmin(jnp.where(active[None], d, jnp.inf), axis=1)


def distance_partitions(
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    R: Float[Array, "d d"],
    meas_rate: Float[Array, ""],
    config: PartitionConfig,
) -> Partitions:
    """All distance partitions of Z for thresholds in [d_min, d_max], plus k-means sub-partitions.

    Args:
        Z: (M, d) measurements (m); Zmask: (M,) real ones.
        R: measurement noise covariance (m^2) defining the Mahalanobis distance.
        meas_rate: gamma, expected returns per target (for the sub-partitioning rule).
        config: static settings.

    Returns:
        Partitions with C = 2M - 1 + max_split_cells * max_split cells and
        P = max_partitions (x 2 with sub-partitioning) partitions. No gradient flows through it.
    """
    Z = jax.lax.stop_gradient(Z)
    R = jax.lax.stop_gradient(R)
    gam = jax.lax.stop_gradient(meas_rate)
    M = Z.shape[0]
    dtype = Z.dtype
    d_min, d_max = config.thresholds
    Li = jnp.linalg.inv(jnp.linalg.cholesky(R))
    X = Z @ Li.T  # whitened: squared Euclidean = squared Mahalanobis
    D2 = jnp.sum((X[:, None] - X[None]) ** 2, -1)
    pair = Zmask[:, None] & Zmask[None, :] & ~jnp.eye(M, dtype=bool)
    D2 = jnp.where(pair, D2, jnp.inf)
    ea, eb, ew = _mst(D2, Zmask)
    order = jnp.argsort(ew)
    ea, eb, sw = ea[order], eb[order], ew[order]

    # dendrogram: node M + l is created by merging edge l; partition pi_l has edges 0..l-1 merged
    def merge(root, e):
        a, b, step = e
        ra, rb = root[a], root[b]
        new = (root == ra) | (root == rb)
        return jnp.where(new, M + step, root), (new, ra, rb)

    _, (rows, ra, rb) = jax.lax.scan(
        merge, jnp.arange(M, dtype=jnp.int32), (ea, eb, jnp.arange(M - 1, dtype=jnp.int32))
    )
    nodes = jnp.concatenate([jnp.eye(M, dtype=bool), rows]) & Zmask[None, :]  # (2M-1, M)
    Nn = 2 * M - 1
    born = jnp.concatenate([jnp.zeros((M,), jnp.int32), jnp.arange(1, M, dtype=jnp.int32)])
    died = jnp.full((Nn,), M, jnp.int32)
    died = died.at[ra].set(jnp.arange(1, M, dtype=jnp.int32))
    died = died.at[rb].set(jnp.arange(1, M, dtype=jnp.int32))

    # which pi_l are reached by some threshold in [d_min, d_max]
    l_min = jnp.sum(sw <= d_min)
    l_max = jnp.sum(sw <= d_max)
    ls = jnp.arange(M)
    nxt = jnp.concatenate([sw, jnp.full((1,), jnp.inf, dtype)])  # sw[l] (weight of next edge)
    prv = jnp.concatenate([jnp.full((1,), -jnp.inf, dtype), sw])  # sw[l-1]
    reach = (ls == l_min) | ((ls > l_min) & (ls <= l_max) & (nxt[ls] > prv[ls]))
    n_reach = jnp.sum(reach)
    Pd = config.max_partitions
    ranks = jnp.cumsum(reach) - 1
    k = jnp.arange(Pd)
    target = jnp.where(
        n_reach > Pd, (k * (n_reach - 1)) // max(Pd - 1, 1), k
    )  # evenly spaced ranks when there are too many
    sel_l = jnp.searchsorted(ranks, target, side="left")
    sel_l = jnp.clip(sel_l, 0, M - 1)
    sel_ok = k < jnp.minimum(n_reach, Pd)
    if Pd > 1:
        sel_ok = sel_ok & jnp.concatenate([jnp.ones((1,), bool), sel_l[1:] != sel_l[:-1]])
    overflow = jnp.maximum(n_reach - Pd, 0)
    node_n = jnp.sum(nodes, axis=1)
    alive = (born[None, :] <= sel_l[:, None]) & (sel_l[:, None] < died[None, :])
    alive = alive & (node_n > 0)[None, :] & sel_ok[:, None]  # (Pd, Nn)

    if not config.subpartition:
        used = jnp.any(alive, axis=0)
        return Partitions(nodes, used, alive, sel_ok, overflow, jnp.asarray(0, jnp.int32))

    # sub-partitioning: N = argmax_{n in 1..K} Pois(|W|; n gamma)
    K = config.max_split
    nn = jnp.arange(1, K + 1, dtype=dtype)
    ll = node_n[:, None].astype(dtype) * jnp.log(nn[None] * gam) - nn[None] * gam
    Nhat = jnp.argmax(ll, axis=1) + 1
    cand = jnp.any(alive, axis=0) & (Nhat > 1)
    S = config.max_split_cells
    _, split_idx = jax.lax.top_k(jnp.where(cand, node_n, -1), S)
    split_ok = cand[split_idx]
    split_overflow = jnp.maximum(jnp.sum(cand) - S, 0)
    labels = jax.vmap(lambda u: _kmeans(X, nodes[u], Nhat[u], K, config.kmeans_iters))(split_idx)
    sub = (labels[:, :, None] == jnp.arange(K)[None, None, :]) & nodes[split_idx][:, :, None]
    sub = jnp.transpose(sub, (0, 2, 1)).reshape(S * K, M) & jnp.repeat(split_ok, K)[:, None]
    sub_n = jnp.sum(sub, axis=1)
    # a sub-cell equal to an existing node is that node (avoids duplicate cells)
    same = jnp.all(sub[:, None, :] == nodes[None, :, :], axis=-1) & (node_n > 0)[None, :]
    dup_node = jnp.where(jnp.any(same, axis=1), jnp.argmax(same, axis=1), -1)
    sub_new = (sub_n > 0) & (dup_node < 0)
    cells = jnp.concatenate([nodes, sub])
    # partition k' = partition k with each split node replaced by its sub-cells
    is_split = jnp.zeros((Nn,), bool).at[split_idx].max(split_ok)
    has_split = jnp.any(alive & is_split[None], axis=1)
    alive2 = alive & ~is_split[None]
    owner_split = jnp.repeat(split_idx, K)  # (S*K,) node each sub-cell comes from
    sub_in = alive[:, owner_split] & (sub_n > 0)[None, :]  # (Pd, S*K)
    add_nodes = jnp.zeros((Pd, Nn), bool)
    add_nodes = add_nodes.at[:, jnp.where(dup_node >= 0, dup_node, Nn)].max(sub_in, mode="drop")
    alive2 = alive2 | add_nodes
    sub_part = jnp.concatenate([alive2, sub_in & sub_new[None, :]], axis=1)
    parts = jnp.concatenate([jnp.concatenate([alive, jnp.zeros((Pd, S * K), bool)], 1), sub_part])
    pmask = jnp.concatenate([sel_ok, sel_ok & has_split])
    # drop duplicate partitions (same cells)
    P = parts.shape[0]
    eq = jnp.all(parts[:, None, :] == parts[None, :, :], axis=-1)
    earlier = jnp.tril(jnp.ones((P, P), bool), k=-1)  # [q, p]: p < q
    dup = jnp.any(eq & earlier & pmask[None, :], axis=1)
    pmask = pmask & ~dup
    parts = parts & pmask[:, None]
    used = jnp.any(parts, axis=0)
    return Partitions(cells, used, parts, pmask, overflow, split_overflow.astype(jnp.int32))
