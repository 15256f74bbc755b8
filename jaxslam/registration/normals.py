"""Surface normals from nearest-neighbour PCA (2D lines or 3D planes), inside JAX.

The normal of a point is the eigenvector of the smallest eigenvalue of the covariance of its ``k``
nearest neighbours (itself included). Closed-form eigen-solutions (2x2: the principal angle; 3x3:
the trigonometric eigenvalue formula and a cross product of rows) avoid one LAPACK call per point.
Normals are computed under ``stop_gradient``: they are constants for differentiation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float
from jaxslam.registration._dense import chunked
from jaxslam.registration._voxel_hash import block_offsets, cell_coords, hash_cells, table_size
from jaxslam.registration.neighbors import (
    NeighborIndex,
    ScanWindow,
    SearchConfig,
    VoxelHash,
    build_index,
    k_nearest,
)

__all__ = ["smallest_eigvec", "estimate_normals"]


def _eig2_smallest(c: Float[Array, "... 2 2"]) -> Float[Array, "... 2"]:
    a, b, dd = c[..., 0, 0], c[..., 0, 1], c[..., 1, 1]
    return jnp.stack(_normal2(a, b, dd), -1)


def _normal2(a, b, dd):
    """Unit normal (-sin phi, cos phi) of the principal axis at angle phi = atan2(2b, a - d) / 2
    of [[a, b], [b, d]], from half-angle formulas (square roots only: no atan2/sin/cos, which
    cost most of the 2D normal estimation on the CPU). cos phi >= 0; sin phi takes the sign of b
    (phi = pi/2 when b = 0 and a < d). Isotropic input gives (0, 1) as the atan2 form does."""
    u, v = a - dd, 2.0 * b
    h2 = u * u + v * v
    ok = h2 > 0
    h = jnp.sqrt(jnp.where(ok, h2, 1.0))
    c2 = jnp.where(ok, u / h, 1.0)  # cos(2 phi)
    cp = jnp.sqrt(jnp.maximum(0.5 * (1.0 + c2), 0.0))
    sp = jnp.sqrt(jnp.maximum(0.5 * (1.0 - c2), 0.0))
    sp = jnp.where(v < 0, -sp, sp)
    return -sp, cp


def _eig3_smallest(a: Float[Array, "... 3 3"]) -> Float[Array, "... 3"]:
    dt = a.dtype
    tiny = jnp.finfo(dt).tiny
    q = jnp.trace(a, axis1=-2, axis2=-1) / 3
    p1 = a[..., 0, 1] ** 2 + a[..., 0, 2] ** 2 + a[..., 1, 2] ** 2
    dq = jnp.diagonal(a, axis1=-2, axis2=-1) - q[..., None]
    p2 = jnp.sum(dq**2, -1) + 2 * p1
    p = jnp.sqrt(jnp.maximum(p2 / 6, tiny))
    eye = jnp.eye(3, dtype=dt)
    b = (a - q[..., None, None] * eye) / p[..., None, None]
    r = jnp.linalg.det(b) / 2
    # arccos guarded at |r| >= 1 (repeated eigenvalues) so that its gradient stays finite
    inside = jnp.abs(r) < 1
    phi = (
        jnp.where(inside, jnp.arccos(jnp.where(inside, r, 0.0)), jnp.where(r >= 1, 0.0, jnp.pi)) / 3
    )
    lam = q + 2 * p * jnp.cos(phi + 2 * jnp.pi / 3)  # smallest eigenvalue
    m = a - lam[..., None, None] * eye
    r0, r1, r2 = m[..., 0, :], m[..., 1, :], m[..., 2, :]
    cands = jnp.stack([jnp.cross(r0, r1), jnp.cross(r0, r2), jnp.cross(r1, r2)], -2)
    nrm = jnp.sum(cands**2, -1)
    j = jnp.argmax(nrm, -1)
    v = jnp.take_along_axis(cands, j[..., None, None], -2)[..., 0, :]
    vn = jnp.take_along_axis(nrm, j[..., None], -1)[..., 0]
    good = vn > tiny
    v = jnp.where(good[..., None], v, jnp.asarray([0.0, 0.0, 1.0], dt))
    return v / jnp.sqrt(jnp.where(good, vn, 1.0))[..., None]


def smallest_eigvec(c: Float[Array, "... d d"]) -> Float[Array, "... d"]:
    """Unit eigenvector of the smallest eigenvalue of symmetric 2x2 or 3x3 matrices."""
    return _eig2_smallest(c) if c.shape[-1] == 2 else _eig3_smallest(c)


def _cell_block_covariance(pts, mask, search: VoxelHash):
    """Covariance of all points in the 2^d cells around each point, from per-cell moments.

    Moments (count, sums and products of coordinates relative to the cell centre) are summed per
    hash bucket once (O(M)); each point then adds the moments of its 2^d block shifted to its own
    position: O(M 2^d) gathers instead of one per candidate point.
    """
    m, d = pts.shape
    s = search.cell_size
    t = table_size(m, search.load)
    cells = cell_coords(pts, s)
    rel = pts - (cells.astype(pts.dtype) + 0.5) * s
    pairs = [(a, b) for a in range(d) for b in range(a, d)]
    w = mask.astype(pts.dtype)
    feats = jnp.stack(
        [w] + [w * rel[:, a] for a in range(d)] + [w * rel[:, a] * rel[:, b] for a, b in pairs], 0
    )
    bkt = jnp.where(mask, hash_cells(cells, t), t)
    mom = jax.ops.segment_sum(feats.T, bkt, num_segments=t + 1)[:t].T  # (F, t)
    offs = jnp.asarray(block_offsets(d, 2))
    ho = hash_cells(offs, 1 << 31).astype(jnp.uint32)

    def one(q):
        base = jnp.floor(q / s - 0.5).astype(jnp.int32)
        hb = hash_cells(base, t).astype(jnp.uint32)
        h = ((hb[:, None] + ho[None, :]) & jnp.uint32(t - 1)).astype(jnp.int32)  # (C, B)
        # shift of each cell centre relative to the query point
        dl = [
            (base[:, a, None] + offs[None, :, a]).astype(q.dtype) * s + 0.5 * s - q[:, a, None]
            for a in range(d)
        ]
        f = [mom[i][h] for i in range(mom.shape[0])]
        n = f[0]
        s1 = [f[1 + a] for a in range(d)]
        cnt = jnp.sum(n, -1)
        inv = 1.0 / jnp.maximum(cnt, 1.0)
        m1 = [jnp.sum(s1[a] + n * dl[a], -1) * inv for a in range(d)]
        m2 = {}
        for i, (a, b) in enumerate(pairs):
            v = f[1 + d + i] + s1[a] * dl[b] + s1[b] * dl[a] + n * dl[a] * dl[b]
            m2[(a, b)] = jnp.sum(v, -1) * inv - m1[a] * m1[b]
        cov = jnp.stack(
            [jnp.stack([m2[(min(a, b), max(a, b))] for b in range(d)], -1) for a in range(d)], -2
        )
        return cov, cnt

    return chunked(one, pts, search.chunk)


def _beam_normals(pts, mask, search: ScanWindow):
    """PCA normals of beams i-h..i+h (static shifts) closer than normal_radius to beam i.

    The moments are accumulated over the 2h + 1 shifts as elementwise sums (no (M, 2h + 1)
    stacks), and the normal comes from :func:`_normal2`: one fused pass per scan.
    Returns (normals (M, 2), neighbour count (M,)).
    """
    m = pts.shape[0]
    h = search.half_width
    big = 1.0e6
    x0, y0 = pts[:, 0], pts[:, 1]
    px = jnp.pad(jnp.where(mask, x0, big), (h, h), constant_values=big)
    py = jnp.pad(jnp.where(mask, y0, big), (h, h), constant_values=big)
    r2 = search.normal_radius**2
    cnt = sx = sy = sxx = sxy = syy = 0.0
    for k in range(2 * h + 1):
        xs, ys = px[k : k + m] - x0, py[k : k + m] - y0
        ok = (xs * xs + ys * ys) <= r2
        xs, ys = jnp.where(ok, xs, 0.0), jnp.where(ok, ys, 0.0)
        cnt = cnt + ok.astype(pts.dtype)
        sx, sy = sx + xs, sy + ys
        sxx, sxy, syy = sxx + xs * xs, sxy + xs * ys, syy + ys * ys
    inv = 1.0 / jnp.maximum(cnt, 1.0)
    mx, my = sx * inv, sy * inv
    nx, ny = _normal2(sxx * inv - mx * mx, sxy * inv - mx * my, syy * inv - my * my)
    return jnp.stack([nx, ny], -1), cnt


def estimate_normals(
    points: Float[Array, "M d"],
    mask: Bool[Array, " M"],
    search: SearchConfig,
    k: int = 10,
    index: NeighborIndex | None = None,
    knn: bool = False,
    differentiable: bool = False,
) -> tuple[Float[Array, "M d"], Bool[Array, " M"]]:
    """PCA normals of a padded point set.

    Args:
        points: (M, d) points (metres).
        mask: (M,) valid points.
        search: neighbour search used to find the k nearest points.
        k: neighbours per point (itself included) for BruteForce / ScanWindow. With VoxelHash the
            neighbourhood is every point of the 2^d cells of ``search.cell_size`` around the point
            (a box of side 2 * cell_size holding at least the points within cell_size / 2).
            With ScanWindow: beams i - half_width .. i + half_width closer than normal_radius.
        index: a prebuilt index of ``points`` (built here when None).
        knn: with VoxelHash, use the ``k`` nearest points (the candidates of the block; exact at
            any distance with ``VoxelHash(exact=True)``) instead of the 2^d cells' moments. This
            is what GICP's covariances need (small_gicp: 10 nearest).
        differentiable: (kNN path) let gradients flow from the normals to the points (the
            neighbour choice stays piecewise constant); otherwise the normals are constants.

    Returns:
        normals: (M, d) unit normals (sign arbitrary), in the frame of ``points``.
        ok: (M,) True where at least ``d`` valid neighbours were found.
    """
    pts = jax.lax.stop_gradient(points)
    knn = knn or not isinstance(search, (VoxelHash, ScanWindow))
    if index is None and knn:
        index = build_index(pts, mask, search)
    if isinstance(search, VoxelHash) and not knn:
        cov, cnt = _cell_block_covariance(pts, mask, search)
    elif isinstance(search, ScanWindow):
        n, cnt = _beam_normals(pts, mask, search)
        ok = mask & (cnt >= points.shape[-1])
        return jnp.where(ok[:, None], n, 0.0), ok
    else:
        nb, valid = k_nearest(index, pts, k, search, query_mask=mask)
        w = valid.astype(pts.dtype)
        cnt = jnp.sum(w, -1)
        q = (points if differentiable else pts)[nb]  # (M, k, d)
        mean = jnp.sum(q * w[..., None], 1) / jnp.maximum(cnt, 1)[:, None]
        dq = (q - mean[:, None, :]) * w[..., None]
        cov = jnp.einsum("mki,mkj->mij", dq, dq) / jnp.maximum(cnt, 1)[:, None, None]
    n = smallest_eigvec(cov)
    ok = mask & (cnt >= points.shape[-1])
    return jnp.where(ok[:, None], n, 0.0), ok
