"""Scan Context place descriptors (Kim & Kim, IROS 2018), written from the paper, batched and jitted.

A descriptor is a polar grid of ``num_rings x num_sectors`` bins around the sensor (laser frame,
rings of equal width out to ``max_radius`` metres, sector 0 starting at bearing 0 and turning
counter-clockwise). What a bin holds depends on ``mode``:

- ``"height"`` (3D LiDAR, as in the paper): the maximum of ``z + height_offset`` (metres) over the
  points of the bin; empty bins are 0.
- ``"hits"`` (2D laser, our default): the fraction of the sector's valid beams that end in the bin,
  each end point shared linearly between the two nearest ring centres (a "soft" hit count, so the
  descriptor is continuous and differentiable in the ranges). Measured on the Intel log: the
  pair-level ROC AUC of the distance is 0.89 with soft hits (0.86 with hard hit counts).
- ``"free"`` (2D alternative): the free-space fraction of the bin, ``clip((r - r_in) / ring_width,
  0, 1)`` averaged over the sector's beams. Its ring key is a good rotation-invariant signature (AUC
  0.92 on Intel) but its column cosines are nearly 1 everywhere (distance AUC 0.70): not the default.

Distance between a query ``A`` and a candidate ``B``: for each column shift ``m`` the candidate is
rolled by ``m`` sectors (``roll(B, m)[:, j] = B[:, j - m]``) and the cosine similarity of every
column pair non-empty in both is summed. The sum is divided by the number of columns non-empty in
*either* descriptor (``normalize="union"``, the default) or in both (``"overlap"``, the paper's
choice for full 360-degree scans), and shifts with fewer than ``min_overlap`` common columns score 0.
On 180-degree laser scans the "overlap" normalisation makes a shift that overlaps one or two columns
score a perfect match: the union normalisation is what keeps the distance honest on a partial field of
view. ``distance = 1 - score`` minimised over shifts, in [0, 1] for non-negative descriptors.

The best shift gives a yaw estimate: ``yaw = wrap(-m * 2 pi / num_sectors)`` is the heading of the
query laser frame relative to the candidate's (the rotation part of ``T_candidate_query``), the initial
guess to hand to ICP that aligns the query scan onto the candidate.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from jaxslam.errors import ConfigError
from jaxslam.geometry import wrap_angle

__all__ = [
    "ScanContextConfig",
    "Retrieval",
    "descriptor",
    "descriptors",
    "ring_key",
    "sector_key",
    "shift_distances",
    "distance",
    "distance_fast",
    "distance_matrix",
    "yaw_from_shift",
    "retrieve",
]

_MODES = ("height", "free", "hits")
_EDGE_EPS = 1e-6  # radians / metres
_NORMS = ("union", "overlap")


@dataclass(frozen=True)
class ScanContextConfig:
    """Static configuration of Scan Context (hashable: pass it as a static argument).

    Attributes:
        num_rings: radial bins.
        num_sectors: angular bins over 360 degrees.
        max_radius: outer radius of the grid, metres; points beyond are ignored.
        mode: bin statistic, ``"height"`` (3D), ``"free"`` or ``"hits"`` (2D); see the module doc.
        height_offset: added to z before the maximum (sensor height, metres; "height" mode).
        normalize: ``"union"`` or ``"overlap"`` (see the module doc).
        min_overlap: shifts with fewer columns non-empty in both descriptors score 0 (distance 1).
        search_window: half-width (sectors) of the fine search around the sector-key alignment.
        num_candidates: ring-key nearest neighbours examined per query in :func:`retrieve`.
        exclude_recent: the most recent frames a query may not match (only ``j < i - N``).
        fast: :func:`retrieve` uses the sector-key pre-alignment instead of the full shift search.
        chunk: queries per vectorised block in :func:`retrieve` / :func:`distance_matrix` (memory).
    """

    num_rings: int = 20
    num_sectors: int = 60
    max_radius: float = 80.0
    mode: str = "height"
    height_offset: float = 2.0
    normalize: str = "union"
    min_overlap: int = 1
    search_window: int = 3
    num_candidates: int = 10
    exclude_recent: int = 50
    fast: bool = False
    chunk: int = 128

    def __post_init__(self):
        if self.num_rings < 1 or self.num_sectors < 2:
            raise ConfigError(
                f"need num_rings >= 1 and num_sectors >= 2, got {self.num_rings}, {self.num_sectors}"
            )
        if not (self.max_radius > 0 and np.isfinite(self.max_radius)):
            raise ConfigError(f"max_radius must be a positive finite number, got {self.max_radius}")
        if self.mode not in _MODES:
            raise ConfigError(f"mode must be one of {_MODES}, got {self.mode!r}")
        if self.normalize not in _NORMS:
            raise ConfigError(f"normalize must be one of {_NORMS}, got {self.normalize!r}")
        if self.min_overlap < 1 or self.min_overlap > self.num_sectors:
            raise ConfigError(f"min_overlap must be in [1, num_sectors], got {self.min_overlap}")
        if self.search_window < 0 or 2 * self.search_window + 1 > self.num_sectors:
            raise ConfigError(
                f"search_window must be in [0, num_sectors // 2), got {self.search_window}"
            )
        if self.num_candidates < 1:
            raise ConfigError(f"num_candidates must be >= 1, got {self.num_candidates}")
        if self.exclude_recent < 0:
            raise ConfigError(f"exclude_recent must be >= 0, got {self.exclude_recent}")
        if self.chunk < 1:
            raise ConfigError(f"chunk must be >= 1, got {self.chunk}")

    @classmethod
    def for_2d(cls, max_radius: float = 20.0, **kw) -> ScanContextConfig:
        """Defaults for a 2D laser (180 or 360 degrees, 10-30 m): soft hit bins, union norm."""
        kw.setdefault("mode", "hits")
        kw.setdefault("num_rings", 20)
        kw.setdefault("num_sectors", 60)
        kw.setdefault("min_overlap", 5)
        return cls(max_radius=max_radius, **kw)

    @classmethod
    def for_3d(cls, **kw) -> ScanContextConfig:
        """The paper's 3D defaults: 20 x 60 bins, 80 m, max height with a 2 m sensor offset."""
        return cls(**kw)

    @property
    def sector_width(self) -> float:
        """Angular width of a sector, radians."""
        return 2.0 * np.pi / self.num_sectors


class Retrieval(NamedTuple):
    """Result of :func:`retrieve` for every query frame of a sequence.

    Attributes:
        match: (T,) index of the best candidate (-1 when the query has no candidate).
        distance: (T,) its Scan Context distance (1 when no candidate).
        shift: (T,) its best column shift, sectors.
        yaw: (T,) yaw estimate, radians (query heading relative to the match).
        has_candidate: (T,) whether any frame was allowed as a candidate.
        candidates: (T, k) ring-key nearest neighbours (-1 padded).
        candidate_distance: (T, k) their exact distances (1 for padding).
    """

    match: Int[Array, " T"]
    distance: Float[Array, " T"]
    shift: Int[Array, " T"]
    yaw: Float[Array, " T"]
    has_candidate: Bool[Array, " T"]
    candidates: Int[Array, "T k"]
    candidate_distance: Float[Array, "T k"]


# --------------------------------------------------------------------------------------------
# descriptor


def _polar_bins(points, mask, cfg: ScanContextConfig):
    x, y = points[:, 0], points[:, 1]
    r2 = x * x + y * y
    pos = r2 > 0
    r = jnp.sqrt(jnp.where(pos, r2, 1.0))
    r = jnp.where(pos, r, 0.0)
    theta = jnp.arctan2(jnp.where(pos, y, 0.0), jnp.where(pos, x, 1.0))
    theta = jnp.mod(theta, 2.0 * jnp.pi)
    # a beam exactly on a sector edge (1-degree beams, 6-degree sectors) goes to the upper sector
    # whatever the last bit of atan2: nudge by _EDGE_EPS before the floor (same in the NumPy baseline)
    sector = jnp.floor((theta + _EDGE_EPS) / cfg.sector_width).astype(jnp.int32)
    sector = jnp.mod(sector, cfg.num_sectors)
    ring_w = cfg.max_radius / cfg.num_rings
    ring = jnp.clip(jnp.floor((r + _EDGE_EPS) / ring_w).astype(jnp.int32), 0, cfg.num_rings - 1)
    valid = mask & pos & (r < cfg.max_radius)
    return r, sector, ring, valid


def descriptor(
    points: Float[Array, "N D"], mask: Bool[Array, " N"], cfg: ScanContextConfig
) -> Float[Array, "R S"]:
    """Scan Context of one scan.

    Args:
        points: (N, 2) or (N, 3) points in the sensor frame, metres ("height" mode needs z).
        mask: (N,) which points are real (padding and invalid beams False).
        cfg: static configuration.

    Returns:
        (num_rings, num_sectors) descriptor, dtype of ``points``; empty bins 0.
    """
    dtype = points.dtype
    R, S = cfg.num_rings, cfg.num_sectors
    r, sector, ring, valid = _polar_bins(points, mask, cfg)
    if cfg.mode == "height":
        z = points[:, 2] + jnp.asarray(cfg.height_offset, dtype)
        flat = ring * S + sector
        vals = jnp.where(valid, z, -jnp.inf)
        d = jnp.full((R * S,), -jnp.inf, dtype).at[flat].max(vals)
        d = jnp.where(jnp.isfinite(d), d, 0.0).reshape(R, S)
        return d.astype(dtype)
    w = valid.astype(dtype)
    count = jax.ops.segment_sum(w, sector, num_segments=S)  # (S,)
    ring_w = cfg.max_radius / cfg.num_rings
    if cfg.mode == "free":
        edges = jnp.arange(R, dtype=dtype) * jnp.asarray(ring_w, dtype)
        per_beam = jnp.clip((r[:, None] - edges[None, :]) / ring_w, 0.0, 1.0)  # (N, R)
    else:  # hits, shared linearly between the two nearest ring centres
        centres = (jnp.arange(R, dtype=dtype) + 0.5) * jnp.asarray(ring_w, dtype)
        per_beam = jnp.clip(1.0 - jnp.abs(r[:, None] - centres[None, :]) / ring_w, 0.0, 1.0)
        per_beam = per_beam.at[:, 0].set(jnp.where(r < centres[0], 1.0, per_beam[:, 0]))
    acc = jax.ops.segment_sum(per_beam * w[:, None], sector, num_segments=S)  # (S, R)
    acc = acc / jnp.where(count > 0, count, 1.0)[:, None]
    return acc.T.astype(dtype)


def descriptors(
    points: Float[Array, "T N D"], mask: Bool[Array, "T N"], cfg: ScanContextConfig
) -> Float[Array, "T R S"]:
    """Descriptors of a whole sequence (vmapped, jitted; ``cfg`` static)."""
    return _descriptors(points, mask, cfg)


@partial(jax.jit, static_argnums=2)
def _descriptors(points, mask, cfg):
    return jax.vmap(descriptor, in_axes=(0, 0, None))(points, mask, cfg)


def ring_key(desc: Float[Array, "... R S"]) -> Float[Array, "... R"]:
    """Rotation-invariant ring key: the mean of every ring over the sectors."""
    return jnp.mean(desc, axis=-1)


def sector_key(desc: Float[Array, "... R S"]) -> Float[Array, "... S"]:
    """Sector key: the mean of every column over the rings (rotates with the scan)."""
    return jnp.mean(desc, axis=-2)


# --------------------------------------------------------------------------------------------
# distance


def _normalize_columns(desc):
    n2 = jnp.sum(desc * desc, axis=-2)  # (..., S)
    nonempty = n2 > 0
    inv = jnp.where(nonempty, 1.0 / jnp.sqrt(jnp.where(nonempty, n2, 1.0)), 0.0)
    return desc * inv[..., None, :], nonempty


def _scores(corr, overlap, n_a, n_b, cfg: ScanContextConfig):
    """Shift scores from summed cosines ``corr`` and common-column counts ``overlap``."""
    if cfg.normalize == "union":
        denom = n_a + n_b - overlap
    else:
        denom = overlap
    ok = (overlap >= cfg.min_overlap) & (denom > 0)
    return jnp.where(ok, corr / jnp.where(ok, denom, 1.0), 0.0)


def shift_distances(
    query: Float[Array, "R S"], cand: Float[Array, "R S"], cfg: ScanContextConfig
) -> Float[Array, " S"]:
    """Distance at every column shift ``m`` (candidate rolled by ``m``), shape (num_sectors,)."""
    S = cfg.num_sectors
    an, va = _normalize_columns(query)
    bn, vb = _normalize_columns(cand)
    j = jnp.arange(S)
    idx = jnp.mod(j[None, :] - j[:, None], S)  # idx[m, j] = (j - m) mod S
    cos = an.T @ bn  # (S, S): cos[j, k] = <a_j, b_k>
    corr = jnp.sum(jnp.take_along_axis(cos, idx.T, axis=1).T, axis=1)  # sum_j cos[j, (j-m)]
    vbf = vb.astype(query.dtype)
    overlap = jnp.sum(va.astype(query.dtype)[None, :] * vbf[idx], axis=1)
    n_a = jnp.sum(va).astype(query.dtype)
    n_b = jnp.sum(vb).astype(query.dtype)
    return 1.0 - _scores(corr, overlap, n_a, n_b, cfg)


def distance(
    query: Float[Array, "R S"], cand: Float[Array, "R S"], cfg: ScanContextConfig
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Scan Context distance with the full shift search: ``(distance, best_shift)``."""
    d = shift_distances(query, cand, cfg)
    m = jnp.argmin(d)
    return d[m], m.astype(jnp.int32)


def _sector_key_shift(query, cand, cfg):
    sq, sc = sector_key(query), sector_key(cand)
    S = cfg.num_sectors
    j = jnp.arange(S)
    idx = jnp.mod(j[None, :] - j[:, None], S)
    rolled = sc[idx]  # (S, S): rolled[m, j] = sc[j - m]
    err = jnp.sum((sq[None, :] - rolled) ** 2, axis=1)
    return jnp.argmin(err).astype(jnp.int32)


def distance_fast(
    query: Float[Array, "R S"], cand: Float[Array, "R S"], cfg: ScanContextConfig
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Distance with the sector-key pre-alignment and a +-``search_window`` fine search."""
    S = cfg.num_sectors
    m0 = _sector_key_shift(query, cand, cfg)
    shifts = jnp.mod(m0 + jnp.arange(-cfg.search_window, cfg.search_window + 1), S)
    an, va = _normalize_columns(query)
    bn, vb = _normalize_columns(cand)
    j = jnp.arange(S)
    idx = jnp.mod(j[None, :] - shifts[:, None], S)  # (W, S)
    corr = jnp.einsum("rj,wrj->w", an, bn[:, idx].transpose(1, 0, 2))
    dt = query.dtype
    overlap = jnp.sum(va.astype(dt)[None, :] * vb.astype(dt)[idx], axis=1)
    sc = _scores(corr, overlap, jnp.sum(va).astype(dt), jnp.sum(vb).astype(dt), cfg)
    d = 1.0 - sc
    w = jnp.argmin(d)
    return d[w], shifts[w].astype(jnp.int32)


def yaw_from_shift(shift: Int[Array, ...], cfg: ScanContextConfig, dtype=jnp.float32):
    """Yaw (radians) of the query frame relative to the candidate for a column shift."""
    return wrap_angle(-jnp.asarray(shift, dtype) * jnp.asarray(cfg.sector_width, dtype))


def distance_matrix(
    queries: Float[Array, "Q R S"], database: Float[Array, "D R S"], cfg: ScanContextConfig
) -> tuple[Float[Array, "Q D"], Int[Array, "Q D"]]:
    """All-pairs distances with the full shift search, in one jitted call.

    The shift search is a circular cross-correlation along the sectors, done with real FFTs
    (``O(R S log S)`` per pair); queries are processed ``cfg.chunk`` at a time to bound memory.

    Returns:
        distances (Q, D) and best shifts (Q, D).
    """
    return _distance_matrix(queries, database, cfg)


def _spectra(desc):
    """Column-normalised descriptors in the Fourier domain along the sectors, plus their masks."""
    dn, nonempty = _normalize_columns(desc)
    dt = desc.dtype
    return (
        jnp.fft.rfft(dn, axis=-1),  # (..., R, F)
        jnp.fft.rfft(nonempty.astype(dt), axis=-1),  # (..., F)
        jnp.sum(nonempty, axis=-1).astype(dt),  # (...,)
    )


def _fft_shift_distances(qa, cands, cfg, dt):
    """Distances (K, S) of one query spectrum ``qa`` against K candidate spectra, every shift.

    ``corr[m] = sum_j a[j + m] b[j] = irfft(fa * conj(fb))[m]``: the same pairing as our shift ``m``
    (``a[j]`` with ``b[j - m]``).
    """
    fa, fva, na = qa
    fd, fdv, nd = cands
    S = cfg.num_sectors
    corr = jnp.fft.irfft(jnp.einsum("rf,krf->kf", fa, jnp.conj(fd)), n=S, axis=-1)
    overlap = jnp.round(jnp.fft.irfft(fva[None, :] * jnp.conj(fdv), n=S, axis=-1))
    return (1.0 - _scores(corr.astype(dt), overlap.astype(dt), na, nd[:, None], cfg)).astype(dt)


@partial(jax.jit, static_argnums=2)
def _distance_matrix(queries, database, cfg):
    dt = queries.dtype
    qs = _spectra(queries)
    ds = _spectra(database)

    def one(qa):
        d = _fft_shift_distances(qa, ds, cfg, dt)
        m = jnp.argmin(d, axis=-1)
        return jnp.take_along_axis(d, m[:, None], axis=-1)[:, 0], m.astype(jnp.int32)

    return jax.lax.map(one, qs, batch_size=cfg.chunk)


def _dft_matrices(S: int, dtype):
    """Real DFT along the sectors as matrices: forward ``(S, F)`` cos / -sin, inverse ``(F, S)``.

    For 60 sectors XLA:CPU's FFT calls cost more than the arithmetic (measured on the Intel log:
    the FFT shift search of 910 x 10 pairs 0.47 s); the same transforms as small matmuls are one
    GEMM each."""
    F = S // 2 + 1
    ang = 2.0 * np.pi * np.outer(np.arange(S), np.arange(F)) / S  # (S, F)
    w = np.full(F, 2.0)
    w[0] = 1.0
    if S % 2 == 0:
        w[-1] = 1.0
    fwd_c, fwd_s = np.cos(ang), -np.sin(ang)
    inv_c, inv_s = (w[:, None] * np.cos(ang).T) / S, (-w[:, None] * np.sin(ang).T) / S
    return tuple(jnp.asarray(m, dtype) for m in (fwd_c, fwd_s, inv_c, inv_s))


def _real_spectra(desc, mats):
    """:func:`_spectra` with real and imaginary parts apart, by matmul with the DFT matrices."""
    fc, fs, _, _ = mats
    dn, nonempty = _normalize_columns(desc)
    v = nonempty.astype(desc.dtype)
    # (..., F, R): the ring sum of _dft_shift_distances runs along the minor axis (3x faster on
    # XLA:CPU than reducing the middle axis of (..., R, F))
    re = jnp.swapaxes(dn @ fc, -1, -2)
    im = jnp.swapaxes(dn @ fs, -1, -2)
    return (re, im, v @ fc, v @ fs, jnp.sum(v, axis=-1))


def _dft_shift_distances(qa, cands, cfg, mats):
    """:func:`_fft_shift_distances` on real spectra: ``A conj(B)`` summed over the rings, then the
    inverse real DFT, for one query ``qa`` against K candidates; (K, S)."""
    qre, qim, qvr, qvi, na = qa
    cre, cim, cvr, cvi, nd = cands
    _, _, ic, is_ = mats
    # elementwise products summed over the rings (as einsums XLA:CPU ran them slower)
    pre = jnp.sum(qre[None] * cre + qim[None] * cim, axis=-1)
    pim = jnp.sum(qim[None] * cre - qre[None] * cim, axis=-1)
    corr = pre @ ic + pim @ is_
    ore = qvr[None, :] * cvr + qvi[None, :] * cvi
    oim = qvi[None, :] * cvr - qvr[None, :] * cvi
    overlap = jnp.round(ore @ ic + oim @ is_)
    return 1.0 - _scores(corr, overlap, na, nd[:, None], cfg)


# --------------------------------------------------------------------------------------------
# retrieval


def retrieve(descs: Float[Array, "T R S"], cfg: ScanContextConfig) -> Retrieval:
    """Loop candidates of every frame of a sequence against its own past (online order).

    For query ``i`` the candidates are the ``cfg.num_candidates`` frames ``j < i - exclude_recent``
    nearest in ring key (Euclidean); each gets the exact distance (full shift search, or the fast
    sector-key search when ``cfg.fast``) and the closest is the match. One jitted call.
    """
    return _retrieve(descs, cfg)


@partial(jax.jit, static_argnums=1)
def _retrieve(descs, cfg):
    T = descs.shape[0]
    k = min(cfg.num_candidates, T)
    dt = descs.dtype
    keys = ring_key(descs)  # (T, R)
    mats = _dft_matrices(cfg.num_sectors, dt)
    spectra = _real_spectra(descs, mats)
    fast_pair = jax.vmap(distance_fast, in_axes=(None, 0, None))

    def one(args):
        i, q, kq, qa = args
        d2 = jnp.sum((keys - kq[None, :]) ** 2, axis=-1)
        allowed = jnp.arange(T) < i - cfg.exclude_recent
        neg = jnp.where(allowed, -d2, -jnp.inf)
        top, cand = jax.lax.top_k(neg, k)
        ok = jnp.isfinite(top)
        cand = jnp.where(ok, cand, 0)
        if cfg.fast:
            dist, shift = fast_pair(q, descs[cand], cfg)
        else:  # full shift search: circular cross-correlation by real DFT along the sectors
            ds = _dft_shift_distances(qa, jax.tree.map(lambda x: x[cand], spectra), cfg, mats)
            shift = jnp.argmin(ds, axis=-1).astype(jnp.int32)
            dist = jnp.take_along_axis(ds, shift[:, None], axis=-1)[:, 0]
        dist = jnp.where(ok, dist, 1.0)
        best = jnp.argmin(jnp.where(ok, dist, jnp.inf))
        any_ok = jnp.any(ok)
        return (
            jnp.where(any_ok, cand[best], -1).astype(jnp.int32),
            jnp.where(any_ok, dist[best], 1.0).astype(dt),
            jnp.where(any_ok, shift[best], 0).astype(jnp.int32),
            any_ok,
            jnp.where(ok, cand, -1).astype(jnp.int32),
            dist.astype(dt),
        )

    match, dist, shift, has, cands, cdist = jax.lax.map(
        one, (jnp.arange(T), descs, keys, spectra), batch_size=cfg.chunk
    )
    yaw = yaw_from_shift(shift, cfg, dt)
    return Retrieval(match, dist, shift, yaw, has, cands, cdist)
