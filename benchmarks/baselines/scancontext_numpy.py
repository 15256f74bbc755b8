"""Plain NumPy Scan Context, written the way the public Python versions are (loops over points,
candidates and column shifts), implementing the same algorithm as ``jaxslam.place.scancontext``.

Used as the speed anchor of ``benchmarks/place_recognition.py`` and, in the tests, as an
independent reference that our jitted kernels must equal on the same input.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "descriptor_np",
    "ring_key_np",
    "sector_key_np",
    "distance_np",
    "distance_fast_np",
    "retrieve_np",
]


def descriptor_np(points, mask, num_rings, num_sectors, max_radius, mode="hits", height_offset=2.0):
    """Descriptor of one scan, a Python loop over the points."""
    R, S = num_rings, num_sectors
    ring_w = max_radius / R
    gap = 2 * math.pi / S
    if mode == "height":
        d = np.full((R, S), -np.inf)
    else:
        d = np.zeros((R, S))
        count = np.zeros(S)
    for p, ok in zip(points, mask, strict=True):
        if not ok:
            continue
        x, y = float(p[0]), float(p[1])
        r = math.hypot(x, y)
        if r <= 0 or r >= max_radius:
            continue
        th = math.atan2(y, x) % (2 * math.pi)
        s = int(math.floor((th + 1e-6) / gap)) % S  # edge beams go to the upper sector
        ring = min(int(math.floor((r + 1e-6) / ring_w)), R - 1)
        if mode == "height":
            d[ring, s] = max(d[ring, s], float(p[2]) + height_offset)
        elif mode == "free":
            count[s] += 1
            for k in range(R):
                d[k, s] += min(max((r - k * ring_w) / ring_w, 0.0), 1.0)
        else:  # soft hits: linear share between the two nearest ring centres
            count[s] += 1
            for k in range(R):
                c = (k + 0.5) * ring_w
                v = 1.0 if (k == 0 and r < c) else max(0.0, 1.0 - abs(r - c) / ring_w)
                d[k, s] += v
    if mode == "height":
        d[~np.isfinite(d)] = 0.0
    else:
        for s in range(S):
            if count[s] > 0:
                d[:, s] /= count[s]
    return d


def ring_key_np(desc):
    return desc.mean(axis=1)


def sector_key_np(desc):
    return desc.mean(axis=0)


def _score_at_shift(q, c_rolled, normalize, min_overlap):
    nq = np.linalg.norm(q, axis=0)
    nc = np.linalg.norm(c_rolled, axis=0)
    both = (nq > 0) & (nc > 0)
    either = (nq > 0) | (nc > 0)
    overlap = int(both.sum())
    denom = int(either.sum()) if normalize == "union" else overlap
    if overlap < min_overlap or denom == 0:
        return 0.0
    total = 0.0
    for j in np.nonzero(both)[0]:
        total += float(q[:, j] @ c_rolled[:, j]) / (nq[j] * nc[j])
    return total / denom


def distance_np(q, c, normalize="union", min_overlap=1):
    """Full shift search: loop over the shifts, ``np.roll`` the candidate. -> (distance, shift)."""
    S = q.shape[1]
    best, best_m = np.inf, 0
    for m in range(S):
        d = 1.0 - _score_at_shift(q, np.roll(c, m, axis=1), normalize, min_overlap)
        if d < best:
            best, best_m = d, m
    return best, best_m


def distance_fast_np(q, c, window, normalize="union", min_overlap=1):
    """Sector-key pre-alignment, then a +-window search. -> (distance, shift)."""
    S = q.shape[1]
    sq, sc = sector_key_np(q), sector_key_np(c)
    errs = [np.sum((sq - np.roll(sc, m)) ** 2) for m in range(S)]
    m0 = int(np.argmin(errs))
    best, best_m = np.inf, 0
    for off in range(-window, window + 1):
        m = (m0 + off) % S
        d = 1.0 - _score_at_shift(q, np.roll(c, m, axis=1), normalize, min_overlap)
        if d < best:
            best, best_m = d, m
    return best, best_m


def retrieve_np(
    descs, num_candidates, exclude_recent, normalize="union", min_overlap=1, fast=False, window=3
):
    """Best match of every frame among its ring-key nearest past frames ``j < i - exclude_recent``.

    Returns:
        match (T,) (-1 when none), distance (T,), shift (T,).
    """
    T = len(descs)
    keys = np.stack([ring_key_np(d) for d in descs])
    match = np.full(T, -1)
    dist = np.ones(T)
    shift = np.zeros(T, int)
    for i in range(T):
        n_allowed = i - exclude_recent
        if n_allowed <= 0:
            continue
        d2 = np.sum((keys[:n_allowed] - keys[i]) ** 2, axis=1)
        cands = np.argsort(d2, kind="stable")[:num_candidates]
        best = (np.inf, -1, 0)
        for j in cands:
            if fast:
                d, m = distance_fast_np(descs[i], descs[j], window, normalize, min_overlap)
            else:
                d, m = distance_np(descs[i], descs[j], normalize, min_overlap)
            if d < best[0]:
                best = (d, int(j), m)
        dist[i], match[i], shift[i] = best
    return match, dist, shift
