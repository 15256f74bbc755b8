"""Distance partitioning equals single-linkage clustering (scipy) at every threshold; k-means
sub-partitioning splits a cell holding two targets; capacities are counted."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.cluster.hierarchy import fcluster, linkage
from scipy.spatial.distance import pdist

from jaxslam.tracking.partition import PartitionConfig, distance_partitions

M = 24
R = np.diag([4.0, 1.0])
CFG = PartitionConfig(max_partitions=24, max_split_cells=4, max_split=3)


@pytest.fixture(scope="module")
def part():
    return jax.jit(distance_partitions, static_argnames="config")


def _as_sets(cells, cell_idx, n_valid):
    return frozenset(frozenset(np.flatnonzero(cells[c][:n_valid]).tolist()) for c in cell_idx)


def _scipy_partitions(Z, d_min, d_max):
    Li = np.linalg.inv(np.linalg.cholesky(R))
    X = Z @ Li.T
    D2 = pdist(X, "sqeuclidean")
    L = linkage(np.sqrt(D2), method="single")
    thresholds = [d_min] + sorted(set(D2[(D2 > d_min) & (D2 <= d_max)].tolist()))
    out = set()
    for t in thresholds:
        lab = fcluster(L, np.sqrt(t) * (1 + 1e-12), criterion="distance")
        out.add(frozenset(frozenset(np.flatnonzero(lab == v).tolist()) for v in np.unique(lab)))
    return out


def test_distance_partitions_equal_single_linkage(part):
    rng = np.random.default_rng(3)
    d_min, d_max = CFG.thresholds
    for trial in range(4):
        n = 15 + trial
        centres = rng.uniform(0, 12, (3, 2))
        Z = centres[rng.integers(0, 3, n)] + rng.normal(0, 1.0, (n, 2)) * [2.0, 1.0]
        Zp = np.zeros((M, 2))
        Zp[:n] = Z
        mask = np.arange(M) < n
        P = part(jnp.asarray(Zp), jnp.asarray(mask), jnp.asarray(R), jnp.asarray(100.0), config=CFG)
        cells = np.asarray(P.cells)
        pd = CFG.max_partitions
        ours = set()
        for k in range(pd):
            if P.part_mask[k]:
                ours.add(_as_sets(cells, np.flatnonzero(np.asarray(P.parts[k])), n))
        ref = _scipy_partitions(Z, d_min, d_max)
        assert int(P.overflow) == max(len(ref) - pd, 0)
        assert ours == ref
        # every valid partition (distance or sub-partition) covers each measurement exactly once
        for k in np.flatnonzero(np.asarray(P.part_mask)):
            cover = cells[np.asarray(P.parts[k])].sum(0)
            np.testing.assert_array_equal(cover, mask.astype(int))


def test_subpartition_splits_two_targets(part):
    rng = np.random.default_rng(0)
    # two targets 2.5 sigma apart, 10 returns each: distance partitioning merges them into one cell
    Z = np.concatenate([rng.normal([0, 0], 0.6, (10, 2)), rng.normal([2.5, 0], 0.6, (10, 2))])
    Z = Z * [2.0, 1.0]
    Zp = np.zeros((M, 2))
    Zp[:20] = Z
    mask = np.arange(M) < 20
    P = part(jnp.asarray(Zp), jnp.asarray(mask), jnp.asarray(R), jnp.asarray(10.0), config=CFG)
    cells = np.asarray(P.cells)
    truth = frozenset([frozenset(range(10)), frozenset(range(10, 20))])
    found = [
        _as_sets(cells, np.flatnonzero(np.asarray(P.parts[k])), 20)
        for k in np.flatnonzero(np.asarray(P.part_mask))
    ]
    pd = CFG.max_partitions
    dist_parts = [
        _as_sets(cells, np.flatnonzero(np.asarray(P.parts[k])), 20)
        for k in range(pd)
        if P.part_mask[k]
    ]
    # the coarsest distance partition has a cell mixing both targets
    assert any(any(min(len(a & b) for b in truth) > 0 for a in f) for f in dist_parts)
    best = max(
        (f for f in found if len(f) == 2),
        key=lambda f: max(len(a & b) for a in f for b in truth),
    )
    agree = sum(max(len(a & b) for b in truth) for a in best)
    assert agree >= 19  # k-means recovers the two targets (at most one return misassigned)
    assert int(P.split_overflow) == 0


def test_config_validation():
    from jaxslam.errors import ConfigError

    with pytest.raises(ConfigError):
        PartitionConfig(p_lower=0.9, p_upper=0.3)
