"""The fused 2D point-to-plane pass of ICP with the beam-band search (private: ``icp`` and
``icp_batch`` choose it for 2D point-to-plane with a band ``ScanWindow``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam.registration._band import band_segments, to_segments
from jaxslam.registration._linalg import normal_terms, sum_all
from jaxslam.registration._search_types import ScanWindow
from jaxslam.robust import robust_weight

__all__ = ["fused_band", "band_p2plane_sums"]


def fused_band(config, dim: int) -> bool:
    """Whether ``config`` (an ``ICPConfig``) takes the fused pass: 2D point-to-plane with the band search."""
    s = config.search
    return dim == 2 and config.method == "p2plane" and isinstance(s, ScanWindow) and s.band


def band_p2plane_sums(src, tgt, T, params, config, points=False):
    """Point-to-plane normal equations of a 2D scan pair with the band search, as one fused
    pass over the (segment, beam) layout: transform, band match, residual, robust weight and the
    sums are computed per point without materialising (N, 2) arrays (3-4x faster per iteration
    on the CPU than matching, stacking and summing apart). Equal to the generic association of
    :mod:`jaxslam.registration.icp` + ``gn_step`` up to summation order. ``src`` is a ``Cloud``,
    ``tgt`` a ``PreparedTarget``, ``params`` / ``config`` ``ICPParams`` / ``ICPConfig``.

    Returns (pairs, sums): the 6 entries of H and 3 of g (:func:`normal_terms`), then the
    number of inliers and the sum of their squared point distances (differentiable with respect
    to the source points when ``points``: the matched points are then carried as well, two more
    selects per candidate, which the iterations do without).
    """
    c, s = T.rotation().unit_complex[0], T.rotation().unit_complex[1]
    t = T.translation()
    sx, sy = src.points[:, 0], src.points[:, 1]
    x = c * sx - s * sy + t[0]
    y = s * sx + c * sy + t[1]
    # fields carried through the band's running minimum: the normal and the plane offset
    # n . q of each target point (zero normal where it has none), so the residual is
    # n . p - n . q and the matched point itself need not be carried
    nok = tgt.normal_ok
    tq = tgt.index.points
    nx_t, ny_t = jnp.where(nok, tgt.normals[:, 0], 0.0), jnp.where(nok, tgt.normals[:, 1], 0.0)
    fields = (nx_t, ny_t, nx_t * tq[:, 0] + ny_t * tq[:, 1])
    r2 = sx * sx + sy * sy
    qweight = jnp.where(r2 > 0, jax.lax.rsqrt(jnp.where(r2 > 0, r2, 1.0)), 0.0)  # loop-invariant
    m = band_segments(
        tgt.index,
        (x, y),
        src.mask,
        config.search,
        fields,
        with_index=False,
        with_points=points,
        qweight=qweight,
    )
    S, L = m.d2.shape
    xs, ys = to_segments(x, S, L), to_segments(y, S, L)  # with their gradient
    nx, ny, nq = m.fields
    maxd2 = params.max_correspondence_distance**2
    inl = m.qmask & (m.d2 <= maxd2) & ((nx * nx + ny * ny) > 0)
    r = nx * xs + ny * ys - nq
    w = jnp.where(inl, robust_weight(config.kernel, r * r, params.kernel_scale), 0.0)
    pairs, terms = normal_terms([nx, ny, xs * ny - ys * nx], r, w)
    d2 = (xs - m.px) ** 2 + (ys - m.py) ** 2 if points else m.d2  # m.d2 carries no gradient
    extra = (inl.astype(x.dtype), jnp.where(inl, d2, 0.0))
    return pairs, sum_all(terms + extra, (0, 1))
