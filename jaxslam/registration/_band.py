"""The beam-band search of 2D scans ordered by bearing: per-segment beam shifts and matches.

Private: the public API is :mod:`jaxslam.registration.neighbors`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Float, Int
from jaxslam.registration._search_types import BIG, NeighborIndex, ScanWindow


def window_ids(q: Float[Array, "C 2"], m: int, search: ScanWindow) -> Int[Array, "C W"]:
    x, y = q[:, 0], q[:, 1]
    r2 = x * x + y * y
    ok = r2 > 0
    bearing = jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0))
    centre = jnp.round((bearing - search.angle_min) / search.angle_increment).astype(jnp.int32)
    offs = jnp.arange(-search.half_width, search.half_width + 1, dtype=jnp.int32)
    return centre[:, None] + offs[None, :]


def atan2(y, x):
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
    shift = atan2(s_, c_) / search.angle_increment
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
    big = jnp.asarray(BIG, dt)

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
    sft = _band_shift(
        x[sl], y[sl], qmask[sl], search, beams, npad, None if qw is None else qw[sl]
    )  # (S,)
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


class BandNeighbors(NamedTuple):
    """:func:`band_match`'s result, one row per query.

    Attributes:
        index: (N,) int32 matched target index (clipped into range; see ``distance_sq``).
        distance_sq: (N,) squared distance, inf where no candidate was valid.
        points: (N, 2) the matched target points.
        fields: the matched per-target fields, in the order given.
    """

    index: Array
    distance_sq: Array
    points: Array
    fields: list


def band_match(index: NeighborIndex, q, qmask, search: ScanWindow, fields=()) -> BandNeighbors:
    """Band nearest neighbours with per-target fields carried along, without any gather.

    See :func:`band_segments`; this flattens its result to one row per query
    (:class:`BandNeighbors`; unpacks as ``idx, d2, points, fields``).
    """
    n = q.shape[0] if not isinstance(q, tuple) else q[0].shape[0]
    m = index.points.shape[0]
    r = band_segments(index, q, qmask, search, fields, with_index=True)
    j, best = r.j.reshape(-1)[:n], r.d2.reshape(-1)[:n]
    px, py = r.px.reshape(-1)[:n], r.py.reshape(-1)[:n]
    found = (j >= 0) & (j < m) & (best < BIG)
    j = jnp.clip(j, 0, m - 1)
    pf = [
        g.reshape((-1,) + g.shape[2:])[:n].reshape((n,) + f.shape[1:]).astype(f.dtype)
        for g, f in zip(r.fields, fields, strict=True)
    ]
    return BandNeighbors(j, jnp.where(found, best, jnp.inf), jnp.stack([px, py], -1), pf)


def band_nearest(index: NeighborIndex, q, qmask, search: ScanWindow):
    j, d2, _, _ = band_match(index, q, qmask, search)
    return j, d2
