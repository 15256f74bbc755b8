"""``initialize`` against a NumPy reference that adds the candidates one by one with the textbook
dense augmentation ``P' = J P J^T + J_z S J_z^T`` (analytic inverse range-bearing Jacobians).

The library writes P once per step from the robot block (rows, cross-covariances and the "still
new" distances all come from it); this checks that the result equals the sequential algorithm:
the same landmarks kept (including a candidate that duplicates one added earlier in the same
step), the same slots (holes left by removed landmarks filled first, in order), overflow counted
when the map is full, and the same x and P.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.ekf import EkfConfig, EkfParams, EkfState, Measurements, initialize


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _ref_initialize(x, P, mask, ids, z, mids, new, S, assoc, thr, one):
    """One candidate after the other, dense: the reference the library's step must equal."""
    x, P, mask, ids = x.copy(), P.copy(), mask.copy(), ids.copy()
    n = x.size
    added = over = 0
    for k in range(z.shape[0]):
        if not new[k]:
            continue
        r, b = z[k]
        if assoc == "known":
            still_new = not np.any(mask & (ids == mids[k]))
        else:
            d2 = []
            for c in np.flatnonzero(mask):
                i = 3 + 2 * c
                dx, dy = x[i] - x[0], x[i + 1] - x[1]
                q = dx * dx + dy * dy
                h = np.array([np.sqrt(q), _wrap(np.arctan2(dy, dx) - x[2])])
                H = np.zeros((2, n))
                H[:, :3] = [[-dx / np.sqrt(q), -dy / np.sqrt(q), 0], [dy / q, -dx / q, -1]]
                H[:, i : i + 2] = [[dx / np.sqrt(q), dy / np.sqrt(q)], [-dy / q, dx / q]]
                Z = H @ P @ H.T + S
                v = z[k] - h
                v[1] = _wrap(v[1])
                d2.append(v @ np.linalg.solve(Z, v))
            still_new = not d2 or min(d2) > thr
        if not still_new or (one and added):
            continue
        free = np.flatnonzero(~mask)
        if free.size == 0:
            over += 1
            continue
        c = free[0]
        i = 3 + 2 * c
        a = x[2] + b
        J = np.eye(n)
        J[i : i + 2, :] = 0.0
        J[i : i + 2, :3] = [[1, 0, -r * np.sin(a)], [0, 1, r * np.cos(a)]]
        Jz = np.zeros((n, 2))
        Jz[i : i + 2] = [[np.cos(a), -r * np.sin(a)], [np.sin(a), r * np.cos(a)]]
        x[i : i + 2] = [x[0] + r * np.cos(a), x[1] + r * np.sin(a)]
        P = J @ P @ J.T + Jz @ S @ Jz.T
        mask[c], ids[c] = True, mids[k]
        added += 1
    if one and over:
        over = int(np.sum(new))
    return x, P, mask, ids, added, over


def _state(rng, C, mapped):
    """A state with landmarks in the slots ``mapped`` (others free; stale values in free rows)."""
    n = 3 + 2 * C
    A = rng.normal(size=(n, n)) * 0.05
    P = A @ A.T + 0.01 * np.eye(n)
    x = rng.normal(size=n) * 4.0  # stale values in the free slots
    x[:3] = [0.5, -0.3, 0.3]
    for j, c in enumerate(mapped):  # mapped landmarks on a ring of 20 m, far from the new ones
        a = 2 * np.pi * j / len(mapped)
        x[3 + 2 * c : 5 + 2 * c] = [20 * np.cos(a), 20 * np.sin(a)]
    mask = np.zeros(C, bool)
    mask[mapped] = True
    ids = np.where(mask, np.arange(C) + 100, -1).astype(np.int32)
    return x, P, mask, ids


def _measure(x, pt, rng):
    d = pt - x[:2]
    return (
        np.array([np.hypot(*d), _wrap(np.arctan2(d[1], d[0]) - x[2])]) + rng.normal(size=2) * 1e-3
    )


def _to_state(x, P, mask, ids, C):
    z = jnp.zeros
    return EkfState(
        x=jnp.asarray(x), P=jnp.asarray(P), mask=jnp.asarray(mask), ids=jnp.asarray(ids),
        n=jnp.asarray(int(mask.sum()), jnp.int32), first=z((C, 2)), prior=jnp.asarray(x[:3]),
        seen=jnp.asarray(mask.astype(np.int32)), born=z(C, jnp.int32), step=jnp.asarray(7, jnp.int32),
    )  # fmt: skip


S = np.diag([0.1**2, np.deg2rad(1.0) ** 2])
PARAMS = EkfParams(Q=jnp.eye(2) * 0.01, S=jnp.asarray(S))


@pytest.fixture(scope="module")
def jitted():
    cache = {}

    def get(config):
        if config not in cache:
            cache[config] = jax.jit(lambda st, m, new: initialize(st, m, new, PARAMS, config))
        return cache[config]

    return get


@pytest.mark.parametrize("init", ["all", "one"])
@pytest.mark.parametrize("assoc", ["nn", "known"])
def test_initialize_equals_one_by_one_dense_augmentation(jitted, assoc, init):
    rng = np.random.default_rng(3)
    C, K = 9, 6
    x, P, mask, ids = _state(rng, C, mapped=[0, 2, 3, 6])  # holes at 1, 4, 5, 7, 8
    pts = [
        x[3 + 2 * 2 : 3 + 2 * 2 + 2],
        [6.0, 1.0],
        [6.0, 1.0],
        [-5.0, 3.0],
        [2.0, -7.0],
        [9.0, 9.0],
    ]
    z = np.stack([_measure(x, np.asarray(p), rng) for p in pts])
    # known ids: row 0 re-sees mapped landmark 102, rows 1 and 2 the same new landmark 500
    mids = np.array([102, 500, 500, 501, 502, 503], np.int32)
    new = np.array([True, True, True, True, False, True])
    cfg = EkfConfig(capacity=C, association=assoc, init=init, new_landmark_threshold=9.0)
    out = jitted(cfg)(_to_state(x, P, mask, ids, C), Measurements(jnp.asarray(z), jnp.asarray(mids), jnp.ones(K, bool)), jnp.asarray(new))  # fmt: skip
    rx, rP, rmask, rids, radded, rover = _ref_initialize(
        x, P, mask, ids, z, mids, new, S, assoc, 9.0, init == "one"
    )
    # the duplicate (row 2) and the re-seen landmark (row 0) are not added; row 4 is no candidate
    assert radded == (1 if init == "one" else 3)
    assert int(out.n_added) == radded and int(out.n_overflow) == rover == 0
    np.testing.assert_array_equal(np.asarray(out.state.mask), rmask)
    if assoc == "known":
        np.testing.assert_array_equal(np.asarray(out.state.ids), rids)
    np.testing.assert_allclose(np.asarray(out.state.x), rx, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.asarray(out.state.P), rP, rtol=1e-10, atol=1e-12)
    assert np.array_equal(np.asarray(out.state.P), np.asarray(out.state.P).T)
    assert int(out.state.n) == int(rmask.sum())
    born = np.asarray(out.state.born)
    assert np.all(born[rmask & ~mask] == 7) and np.all(born[mask] == 0)


def test_initialize_counts_overflow_when_the_map_fills(jitted):
    rng = np.random.default_rng(5)
    C, K = 4, 5
    x, P, mask, ids = _state(rng, C, mapped=[0, 2])  # two free slots, five new landmarks
    pts = [[5.0 * np.cos(t), 5.0 * np.sin(t)] for t in np.linspace(0, 2.5, K)]
    z = np.stack([_measure(x, x[:2] + np.asarray(p), rng) for p in pts])
    mids = np.arange(K, dtype=np.int32) + 300
    new = np.ones(K, bool)
    cfg = EkfConfig(capacity=C, association="known", init="all")
    out = jitted(cfg)(_to_state(x, P, mask, ids, C), Measurements(jnp.asarray(z), jnp.asarray(mids), jnp.ones(K, bool)), jnp.asarray(new))  # fmt: skip
    rx, rP, rmask, rids, radded, rover = _ref_initialize(
        x, P, mask, ids, z, mids, new, S, "known", 9.0, False
    )
    assert (radded, rover) == (2, 3)
    assert (int(out.n_added), int(out.n_overflow)) == (radded, rover)
    np.testing.assert_array_equal(np.asarray(out.state.ids), rids)
    np.testing.assert_allclose(np.asarray(out.state.P), rP, rtol=1e-10, atol=1e-12)
    one = dataclasses.replace(cfg, init="one")
    out1 = jitted(one)(_to_state(x, P, mask, ids, C), Measurements(jnp.asarray(z), jnp.asarray(mids), jnp.ones(K, bool)), jnp.asarray(new))  # fmt: skip
    assert (int(out1.n_added), int(out1.n_overflow)) == (1, 0)
