"""Dense helpers of the neighbour search: all-pairs distances, k smallest, chunked queries.

Private: the public API is :mod:`jaxslam.registration.neighbors`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Float, Int
from jaxslam.registration._search_types import NeighborIndex


def brute_d2(index: NeighborIndex, qc):
    d2 = jnp.sum((index.points[None, :, :] - qc[:, None, :]) ** 2, -1)
    return jnp.where(index.mask[None, :], d2, jnp.inf)


def k_smallest(d2: Float[Array, "C L"], k: int):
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


def argmin_packed(d2: Float[Array, "C L"]) -> Int[Array, " C"]:
    """argmin over the last axis via one integer min (the float bits of d2 >= 0 are ordered);
    the lowest bits of the key hold the candidate slot. Much faster than argmin on XLA:CPU."""
    return k_smallest(d2, 1)[:, 0]


def chunked(fn, q: Array, chunk: int):
    """Apply fn to chunks of q along axis 0 (pads to a multiple of chunk)."""
    n = q.shape[0]
    if n <= chunk:
        return fn(q)
    nc = -(-n // chunk)
    pad = nc * chunk - n
    qp = jnp.concatenate([q, jnp.zeros((pad,) + q.shape[1:], q.dtype)], 0)
    out = jax.lax.map(fn, qp.reshape((nc, chunk) + q.shape[1:]))
    return jax.tree_util.tree_map(lambda a: a.reshape((nc * chunk,) + a.shape[2:])[:n], out)
