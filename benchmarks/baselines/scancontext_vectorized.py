"""Vectorised NumPy Scan Context: what a competent NumPy user writes for a whole log.

The same algorithm as ``jaxslam.place.scancontext`` and the loop reference
(``benchmarks/baselines/scancontext_numpy.py``), with no Python loop over points, candidates or
shifts: the descriptors of every scan come from one ``np.bincount`` (``np.maximum.at`` in
"height" mode), the ring-key candidates of every query from one masked distance matrix and a
stable ``argsort``, and the distances at all column shifts of all (query, candidate) pairs from
real FFTs along the sectors (a circular cross-correlation), a block of queries at a time.

Used as the speed anchor of ``benchmarks/place_recognition.py``; tested equal to the loop
reference on real scans (``tests/place/test_scancontext.py``).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["descriptors_vec", "retrieve_vec", "shift_distances_vec"]

_EDGE_EPS = 1e-6  # as in the loop reference: beams on a sector edge go to the upper sector


def descriptors_vec(
    points, mask, num_rings, num_sectors, max_radius, mode="hits", height_offset=2.0
):
    """Descriptors (T, R, S) of a whole sequence of scans (T, N, 2 or 3) with masks (T, N)."""
    points = np.asarray(points, np.float64)
    mask = np.asarray(mask, bool)
    T, N = mask.shape
    R, S = num_rings, num_sectors
    ring_w = max_radius / R
    gap = 2 * math.pi / S
    x, y = points[..., 0], points[..., 1]
    r = np.hypot(x, y)
    th = np.mod(np.arctan2(y, x), 2 * math.pi)
    sector = np.mod(np.floor((th + _EDGE_EPS) / gap).astype(np.int64), S)
    ring = np.minimum(np.floor((r + _EDGE_EPS) / ring_w).astype(np.int64), R - 1)
    valid = mask & (r > 0) & (r < max_radius)
    t = np.broadcast_to(np.arange(T)[:, None], (T, N))
    if mode == "height":
        d = np.full(T * R * S, -np.inf)
        flat = (t * R + ring) * S + sector
        np.maximum.at(d, flat[valid], points[..., 2][valid] + height_offset)
        d[~np.isfinite(d)] = 0.0
        return d.reshape(T, R, S)
    ts = (t * S + sector)[valid]  # (V,) scan-sector bin of every valid beam
    rv = r[valid]
    count = np.bincount(ts, minlength=T * S).astype(np.float64)
    if mode == "free":
        per = np.clip((rv[:, None] - np.arange(R) * ring_w) / ring_w, 0.0, 1.0)
    else:  # soft hits between the two nearest ring centres
        c = (np.arange(R) + 0.5) * ring_w
        per = np.maximum(0.0, 1.0 - np.abs(rv[:, None] - c) / ring_w)
        per[:, 0] = np.where(rv < c[0], 1.0, per[:, 0])
    flat = (ts[:, None] * R + np.arange(R)).reshape(-1)  # ((t, s), k)
    acc = np.bincount(flat, weights=per.reshape(-1), minlength=T * S * R).reshape(T, S, R)
    acc /= np.where(count > 0, count, 1.0).reshape(T, S, 1)
    return acc.transpose(0, 2, 1)


def _spectra(descs):
    n2 = np.sum(descs * descs, axis=-2)  # (T, S)
    nonempty = n2 > 0
    inv = np.where(nonempty, 1.0 / np.sqrt(np.where(nonempty, n2, 1.0)), 0.0)
    fa = np.fft.rfft(descs * inv[..., None, :], axis=-1)  # (T, R, F)
    fv = np.fft.rfft(nonempty.astype(np.float64), axis=-1)  # (T, F)
    return fa, fv, nonempty.sum(-1).astype(np.float64)


def shift_distances_vec(fa_q, fv_q, n_q, fa_c, fv_c, n_c, S, normalize="union", min_overlap=1):
    """Distances at every shift ``m`` (candidate rolled by ``m``) of query spectra (Q, R, F)
    against candidate spectra (Q, K, R, F): (Q, K, S).

    ``corr[m] = sum_j <a_j, b_(j-m)> = irfft(A conj(B))[m]``; the common-column count likewise.
    """
    corr = np.fft.irfft(np.einsum("qrf,qkrf->qkf", fa_q, np.conj(fa_c)), n=S, axis=-1)
    overlap = np.rint(np.fft.irfft(fv_q[:, None, :] * np.conj(fv_c), n=S, axis=-1))
    if normalize == "union":
        denom = n_q[:, None, None] + n_c[..., None] - overlap
    else:
        denom = overlap
    ok = (overlap >= min_overlap) & (denom > 0)
    return 1.0 - np.where(ok, corr / np.where(ok, denom, 1.0), 0.0)


def retrieve_vec(
    descs, num_candidates, exclude_recent, normalize="union", min_overlap=1, chunk=128
):
    """Best match of every frame among its ring-key nearest past frames ``j < i - exclude_recent``
    (the loop reference's ``retrieve_np`` with the full shift search).

    Returns:
        match (T,) (-1 when none), distance (T,), shift (T,).
    """
    descs = np.asarray(descs, np.float64)
    T, R, S = descs.shape
    k = min(num_candidates, T)
    keys = descs.mean(axis=2)  # (T, R) ring keys
    fa, fv, nn = _spectra(descs)
    match = np.full(T, -1)
    dist = np.ones(T)
    shift = np.zeros(T, int)
    j = np.arange(T)
    for i0 in range(0, T, chunk):
        i = np.arange(i0, min(i0 + chunk, T))
        d2 = np.sum((keys[None, :, :] - keys[i, None, :]) ** 2, axis=2)  # (Q, T)
        allowed = j[None, :] < (i - exclude_recent)[:, None]
        d2 = np.where(allowed, d2, np.inf)
        cands = np.argsort(d2, axis=1, kind="stable")[:, :k]  # (Q, k)
        real = np.take_along_axis(allowed, cands, axis=1)
        dsh = shift_distances_vec(
            fa[i], fv[i], nn[i], fa[cands], fv[cands], nn[cands], S, normalize, min_overlap
        )
        m = np.argmin(dsh, axis=2)  # first best shift, as the loop
        dbest = np.take_along_axis(dsh, m[..., None], axis=2)[..., 0]
        dbest = np.where(real, dbest, np.inf)
        c = np.argmin(dbest, axis=1)  # first best candidate in ring-key order, as the loop
        has = real.any(axis=1)
        q = np.nonzero(has)[0]
        match[i[q]] = cands[q, c[q]]
        dist[i[q]] = dbest[q, c[q]]
        shift[i[q]] = m[q, c[q]]
    return match, dist, shift
