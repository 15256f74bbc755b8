"""Iterative closest point in 2D and 3D on padded point sets: point-to-point and point-to-plane.

``icp(source, target, init, config, params)`` estimates ``T_target_source`` (a jaxlie ``SE2`` or
``SE3``): the transform that maps source points (source frame) into the target frame. Every
iteration finds, for each valid source point, its nearest valid target point (see
:mod:`jaxslam.registration.neighbors`), rejects pairs farther than the maximum correspondence
distance, weights the rest with a robust kernel, and updates the transform:

- ``method="p2p"``: closed-form weighted Kabsch step (2D: ``atan2`` of the summed cross/dot
  products; 3D: SVD of the 3x3 cross-covariance), minimising ``sum w |T p - q|^2``.
- ``method="p2plane"``: one Gauss-Newton step on ``sum w (n . (T p - q))^2`` with target normals
  from nearest-neighbour PCA, the update applied on the left, ``T <- exp(delta) T``.
- ``method="gicp"``: generalized ICP (Segal et al. 2009), one Gauss-Newton step on
  ``sum w r' (C_q + R C_p R')^-1 r`` with ``r = T p - q``, where each point's covariance is its
  local plane, ``C = I - (1 - eps) n n'`` (eigenvalues 1 along the plane and ``eps`` along the
  normal of its ``normal_k`` nearest neighbours: small_gicp's and fast_gicp's regularisation;
  ``C = I`` where a point has fewer than d neighbours).

It stops when the step's translation and rotation are below ``translation_eps`` / ``rotation_eps``
(converged) or after ``max_iterations``. The function is pure, so ``jit``, ``vmap`` (the normal way
to register many pairs: one compilation per capacity) and, with ``fixed_iterations=True``,
reverse-mode ``grad`` work. Degenerate input (fewer inliers than the degrees of freedom, collinear
3D points, empty target) gives ``converged=False`` and a finite transform (the last good one).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError
from jaxslam.numerics import safe_norm
from jaxslam.registration._band import band_match
from jaxslam.registration._linalg import (
    dof,
    gicp_mahalanobis,
    gicp_step,
    gn_solve,
    gn_step,
    information,
    kabsch,
    sym_matrix,
)
from jaxslam.registration._p2plane_band import band_p2plane_sums, fused_band
from jaxslam.registration.neighbors import (
    BruteForce,
    KDTree,
    NeighborIndex,
    ScanWindow,
    SearchConfig,
    VoxelHash,
    build_index,
    nearest,
)
from jaxslam.registration.normals import estimate_normals
from jaxslam.robust import robust_weight

__all__ = [
    "Cloud",
    "ICPConfig",
    "ICPParams",
    "ICPResult",
    "PreparedTarget",
    "prepare_target",
    "icp",
    "icp_batch",
    "transform_points",
    "normalize",
    "identity_like",
]

_METHODS = ("p2p", "p2plane", "gicp")
_KERNELS = ("none", "huber", "cauchy", "geman_mcclure", "gm")  # jaxslam.robust, on m^2 with k in m


class Cloud(NamedTuple):
    """A padded point set.

    Attributes:
        points: (N, d) points in metres (d = 2 or 3), in the cloud's own sensor frame.
        mask: (N,) True for valid points.
    """

    points: Float[Array, "N d"]
    mask: Bool[Array, " N"]


class PreparedTarget(NamedTuple):
    """A target with its neighbour index and normals, reusable across many ``icp`` calls.

    Attributes:
        index: the neighbour-search structure of the target points.
        normals: (M, d) unit normals (zeros when not computed; for gicp, zeros where a point's
            covariance is the identity).
        normal_ok: (M,) True where the normal is valid (all valid points for p2p and gicp).
    """

    index: NeighborIndex
    normals: Float[Array, "M d"]
    normal_ok: Bool[Array, " M"]


@dataclass(frozen=True)
class ICPConfig:
    """Static ICP configuration (hashable: use it as a static argument).

    Attributes:
        method: ``"p2p"`` (point-to-point, Kabsch), ``"p2plane"`` (point-to-plane, Gauss-Newton)
            or ``"gicp"`` (generalized ICP, Gauss-Newton on plane covariances of both clouds).
        kernel: robust kernel ``"none"``, ``"huber"``, ``"cauchy"`` or ``"geman_mcclure"``.
        max_iterations: iteration cap.
        translation_eps: convergence threshold on the step's translation (metres).
        rotation_eps: convergence threshold on the step's rotation (radians).
        max_correspondence_distance: default of ``ICPParams.max_correspondence_distance`` (m).
        kernel_scale: default of ``ICPParams.kernel_scale`` (metres).
        search: neighbour search (:class:`BruteForce`, :class:`ScanWindow`, :class:`VoxelHash`).
        normal_k: neighbours used for PCA normals (p2plane) and for the covariances (gicp: the
            ``normal_k`` nearest points, as small_gicp's ``num_neighbors``).
        normal_search: search used for the normals (None: the same as ``search``). For p2plane
            a VoxelHash normal search uses every point of the 2^d cells around a point (see
            :func:`~jaxslam.registration.normals.estimate_normals`); for gicp it gives the
            candidates of the ``normal_k`` nearest points (exact with ``VoxelHash(exact=True)``).
        gicp_epsilon: gicp: the covariance's eigenvalue along a point's normal (the others 1).
        fixed_iterations: run exactly ``max_iterations`` iterations with ``lax.scan`` so that
            reverse-mode differentiation works (the convergence flag is still reported).
        degeneracy_eps: the problem is degenerate when the smallest eigenvalue of the
            Gauss-Newton information is below this fraction of the largest.
    """

    method: str = "p2plane"
    kernel: str = "none"
    max_iterations: int = 30
    translation_eps: float = 1e-5
    rotation_eps: float = 1e-5
    max_correspondence_distance: float = 1.0
    kernel_scale: float = 1.0
    search: SearchConfig = field(default_factory=VoxelHash)
    normal_k: int = 10
    normal_search: SearchConfig | None = field(default_factory=lambda: VoxelHash(cell_size=1.0))
    fixed_iterations: bool = False
    degeneracy_eps: float = 1e-9
    gicp_epsilon: float = 1e-3

    def __post_init__(self):
        if self.method not in _METHODS:
            raise ConfigError(f"ICPConfig.method must be one of {_METHODS}, got {self.method!r}")
        if self.kernel not in _KERNELS:
            raise ConfigError(f"ICPConfig.kernel must be one of {_KERNELS}, got {self.kernel!r}")
        if int(self.max_iterations) < 1:
            raise ConfigError(f"ICPConfig.max_iterations must be >= 1, got {self.max_iterations}")
        for name in ("translation_eps", "rotation_eps", "degeneracy_eps"):
            if not float(getattr(self, name)) >= 0:
                raise ConfigError(f"ICPConfig.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_correspondence_distance", "kernel_scale", "gicp_epsilon"):
            if not float(getattr(self, name)) > 0:
                raise ConfigError(f"ICPConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.normal_k < 3:
            raise ConfigError(f"ICPConfig.normal_k must be >= 3, got {self.normal_k}")
        for s in (self.search, self.normal_search):
            if s is None:
                continue
            if not isinstance(s, (BruteForce, ScanWindow, VoxelHash, KDTree)):
                raise ConfigError(f"unknown neighbour search {s!r}")
            if isinstance(s, VoxelHash):
                if (
                    not s.cell_size > 0
                    or s.capacity < 1
                    or not (s.block == 2 or s.block % 2 == 1)
                    or (s.radius is not None and not s.radius > 0)
                ):
                    raise ConfigError(
                        f"invalid VoxelHash {s!r} (cell_size > 0, capacity >= 1, block 2 or odd, radius > 0 or None)"
                    )
            if isinstance(s, ScanWindow) and (
                not s.angle_increment > 0
                or s.half_width < 0
                or s.segment_beams < 0
                or s.shift_stride < 1
            ):
                raise ConfigError(f"invalid ScanWindow {s!r}")
            if isinstance(s, BruteForce) and s.chunk < 1:
                raise ConfigError(f"invalid BruteForce {s!r}")
            if isinstance(s, KDTree) and (
                s.workers == 0 or (s.radius is not None and not s.radius > 0)
            ):
                raise ConfigError(f"invalid KDTree {s!r} (workers != 0, radius > 0 or None)")


class ICPParams(NamedTuple):
    """Array parameters of ICP (traced: may vary per call or per pair, and be differentiated).

    Attributes:
        max_correspondence_distance: pairs farther apart are rejected (metres).
        kernel_scale: scale of the robust kernel (metres).
    """

    max_correspondence_distance: Float[Array, ""]
    kernel_scale: Float[Array, ""]

    @classmethod
    def from_config(cls, config: ICPConfig, dtype) -> ICPParams:
        """The parameters ``icp`` uses when none are given: the config's defaults as arrays."""
        return cls(
            jnp.asarray(config.max_correspondence_distance, dtype),
            jnp.asarray(config.kernel_scale, dtype),
        )


class ICPResult(NamedTuple):
    """Result of :func:`icp` (a pytree; batched under ``vmap``).

    Attributes:
        transform: ``T_target_source`` (jaxlie SE2/SE3): maps source-frame points to the target frame.
        fitness: fraction of valid source points with a target point within the maximum
            correspondence distance, at the final transform.
        rmse: root-mean-square Euclidean distance of those inlier pairs (metres).
        iterations: iterations run.
        converged: the step fell below the thresholds before ``max_iterations`` and the problem is
            not degenerate.
        information: (3, 3) or (6, 6) Gauss-Newton information ``sum w J^T J`` at the final
            transform, for unit residual variance, in jaxlie's left-perturbation tangent order
            (translation then rotation). Divide by a residual variance (m^2) for a pose-graph edge.
            For gicp: ``sum w J^T M J`` with the pairs' Mahalanobis matrices M (unitless
            covariances; the same scaling applies).
        num_inliers: number of inlier pairs at the final transform.
        degenerate: too few inliers or a rank-deficient information.
    """

    transform: jaxlie.SE2 | jaxlie.SE3
    fitness: Float[Array, ""]
    rmse: Float[Array, ""]
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    information: Float[Array, "k k"]
    num_inliers: Int[Array, ""]
    degenerate: Bool[Array, ""]


def identity_like(dim: int, dtype) -> jaxlie.SE2 | jaxlie.SE3:
    """Identity SE2 (dim 2) or SE3 (dim 3) of the given dtype."""
    g = jaxlie.SE2 if dim == 2 else jaxlie.SE3
    return g(jnp.asarray(g.identity().parameters(), dtype))


def normalize(T: jaxlie.SE2 | jaxlie.SE3) -> jaxlie.SE2 | jaxlie.SE3:
    """Renormalise the rotation part (unit complex / unit quaternion) against rounding drift."""
    p = T.parameters()
    if isinstance(T, jaxlie.SE2):
        r = p[..., :2]
        r = r / jnp.sqrt(jnp.sum(r * r, -1, keepdims=True))
        return jaxlie.SE2(jnp.concatenate([r, p[..., 2:]], -1))
    q = p[..., :4]
    q = q / jnp.sqrt(jnp.sum(q * q, -1, keepdims=True))
    return jaxlie.SE3(jnp.concatenate([q, p[..., 4:]], -1))


def transform_points(T: jaxlie.SE2 | jaxlie.SE3, p: Float[Array, "N d"]) -> Float[Array, "N d"]:
    """``T p`` for a batch of points (rotation matrix + translation)."""
    R = T.rotation().as_matrix()
    # written out (broadcast products): batched (N, d) @ (d, d) dots are slow under vmap on the CPU
    d = p.shape[-1]
    out = T.translation()[None, :]
    for k in range(d):
        out = out + p[:, k : k + 1] * R[:, k][None, :]
    return out


def prepare_target(target: Cloud, config: ICPConfig) -> PreparedTarget:
    """Build the target's neighbour index (and normals for ``p2plane`` / ``gicp``) once."""
    target = Cloud(jnp.asarray(target.points), jnp.asarray(target.mask, bool))
    pts = target.points
    index = build_index(pts, target.mask, config.search)
    if config.method in ("p2plane", "gicp"):
        normals, ok = _cloud_normals(pts, target.mask, config, index)
        if config.method == "gicp":
            ok = target.mask  # a point without a normal has the identity covariance
    else:
        normals, ok = jnp.zeros_like(pts), target.mask
    return PreparedTarget(index, jax.lax.stop_gradient(normals), ok)


def _cloud_normals(pts, mask, config: ICPConfig, index=None, differentiable=False):
    ns = config.normal_search or config.search
    nidx = index if (index is not None and ns == config.search) else None
    return estimate_normals(
        pts,
        mask,
        ns,
        config.normal_k,
        index=nidx,
        knn=config.method == "gicp",
        differentiable=differentiable,
    )


def _step_size(T: jaxlie.SE2 | jaxlie.SE3):
    T = jax.lax.stop_gradient(T)
    t = jnp.sqrt(jnp.sum(T.translation() ** 2))
    if isinstance(T, jaxlie.SE2):
        a = jnp.abs(T.rotation().as_radians())
    else:
        R = T.rotation().as_matrix()
        c = jnp.clip((jnp.trace(R) - 1) / 2, -1.0, 1.0)
        a = jnp.arccos(c)
    return t, a


def _associate(
    src: Cloud, tgt: PreparedTarget, T, params: ICPParams, config: ICPConfig, src_normals=None
):
    """Correspondences at T: transformed source points, targets, target normals, weights,
    inliers, and (gicp) the Mahalanobis matrices of the pairs (else None)."""
    p = transform_points(T, src.points)
    if isinstance(config.search, ScanWindow) and config.search.band and p.shape[-1] == 2:
        _, d2n, q, (n, nok) = band_match(
            tgt.index, p, src.mask, config.search, (tgt.normals, tgt.normal_ok)
        )
        nok = nok.reshape(-1)
    else:
        idx, d2n = nearest(tgt.index, p, config.search, src.mask)
        q = tgt.index.points[idx]
        n = tgt.normals[idx]
        nok = tgt.normal_ok[idx]
    maxd2 = params.max_correspondence_distance**2
    inl = src.mask & (d2n <= maxd2) & nok
    maha = None
    if config.method == "p2plane":
        e2 = jnp.sum(n * (p - q), -1) ** 2
    elif config.method == "gicp":
        R = T.rotation().as_matrix()
        ns_rot = sum(src_normals[:, k : k + 1] * R[:, k][None, :] for k in range(p.shape[-1]))
        maha = gicp_mahalanobis(n, ns_rot, config.gicp_epsilon)
        r = p - q
        e2 = jnp.einsum("na,nab,nb->n", r, maha, r)
    else:
        e2 = jnp.sum((p - q) ** 2, -1)
    w = jnp.where(inl, robust_weight(config.kernel, e2, params.kernel_scale), 0.0)
    return p, q, n, w, inl, maha


class _Problem(NamedTuple):
    source: Cloud
    target: PreparedTarget
    params: ICPParams
    source_normals: Float[Array, "N d"]  # gicp: the source points' normals; else (0, d)


def _setup(source, target, init, config: ICPConfig, params):
    """Normalise the arguments of :func:`icp`: (problem, T0)."""
    source = Cloud(jnp.asarray(source.points), jnp.asarray(source.mask, bool))
    pts = source.points
    dim = pts.shape[-1]
    dt = pts.dtype
    if params is None:
        params = ICPParams.from_config(config, dt)
    params = ICPParams(*(jnp.asarray(x, dt) for x in params))
    if not isinstance(target, PreparedTarget):
        target = prepare_target(Cloud(target.points.astype(dt), target.mask), config)
    T0 = identity_like(dim, dt) if init is None else type(init)(jnp.asarray(init.parameters(), dt))
    if config.method == "gicp":
        # the source covariances move with the source points: differentiable (the target's are
        # constants, like the p2plane normals)
        sn = _cloud_normals(pts, source.mask, config, differentiable=True)[0]
    else:
        sn = jnp.zeros((0, dim), dt)
    return _Problem(source, target, params, sn), T0


def _eps_need(config: ICPConfig, dim: int, dt):
    eps = jnp.maximum(jnp.asarray(config.degeneracy_eps, dt), 100 * jnp.finfo(dt).eps)
    need = dof(dim) if config.method == "p2plane" else 3  # p2p, gicp: 3 points
    return eps, need


def _update(pb: _Problem, T, config: ICPConfig):
    """One ICP iteration at T: (next T, converged-by-step-size, failed)."""
    source, target, params, sn = pb
    dim = source.points.shape[-1]
    dt = source.points.dtype
    eps, need = _eps_need(config, dim, dt)
    if fused_band(config, dim):
        pairs, sums = band_p2plane_sums(source, target, T, params, config)
        Ts, ok = gn_solve(pairs, sums, 3, 2)
        enough = sums[-2] >= need
    else:
        p, q, n, w, inl, maha = _associate(source, target, T, params, config, sn)
        enough = jnp.sum(inl) >= need
        if config.method == "p2p":
            Ts, ok = kabsch(p, q, w, eps)
        elif config.method == "gicp":
            Ts, ok = gicp_step(p, q, maha, w, dim)
        else:
            Ts, ok = gn_step(p, q, n, w, dim, eps)
    ok = ok & enough
    Ts = type(Ts)(Ts.parameters().astype(dt))  # jaxlie may promote float32 under x64
    ident = identity_like(dim, dt)
    Ts = jax.tree_util.tree_map(lambda a, b: jnp.where(ok, a, b), Ts, ident)
    st, sr = _step_size(Ts)
    small = (st < config.translation_eps) & (sr < config.rotation_eps)
    Tn = normalize(Ts @ T)
    return type(Tn)(Tn.parameters().astype(dt)), small & ok, ~ok


class _LoopState(NamedTuple):
    T: jaxlie.SE2 | jaxlie.SE3
    it: Int[Array, ""]
    conv: Bool[Array, ""]
    bad: Bool[Array, ""]


def _initial_state(T0) -> _LoopState:
    return _LoopState(T0, jnp.asarray(0, jnp.int32), jnp.asarray(False), jnp.asarray(False))


def _iterate(pb: _Problem, state: _LoopState, config: ICPConfig, until: int) -> _LoopState:
    """Iterate (``while_loop``) until converged, failed, or ``until`` iterations in all."""

    def cond(c):
        return (c.it < until) & ~c.conv & ~c.bad

    def body(c):
        Tn, small, bad = _update(pb, c.T, config)
        Tn = jax.tree_util.tree_map(lambda a, b: jnp.where(bad, b, a), Tn, c.T)
        return _LoopState(Tn, c.it + 1, small, bad)

    return jax.lax.while_loop(cond, body, state)


def _finish(pb: _Problem, state: _LoopState, config: ICPConfig) -> ICPResult:
    source, target, params, sn = pb
    T, iters, conv, bad = state
    dim = source.points.shape[-1]
    dt = source.points.dtype
    eps, need = _eps_need(config, dim, dt)
    nvalid = jnp.sum(source.mask)
    if fused_band(config, dim):
        pairs, sums = band_p2plane_sums(source, target, T, params, config, points=True)
        info = sym_matrix(pairs, sums, 3)
        ninl = jnp.round(sums[-2]).astype(jnp.int32)
        sum_d2 = sums[-1]
    else:
        p, q, n, w, inl, maha = _associate(source, target, T, params, config, sn)
        info = information(p, q, n, w, config.method, maha)
        ninl = jnp.sum(inl)
        sum_d2 = jnp.sum(jnp.where(inl, jnp.sum((p - q) ** 2, -1), 0.0))
    ev = jnp.linalg.eigvalsh(jax.lax.stop_gradient(info))
    rank_bad = ~(ev[0] > eps * ev[-1])
    rmse = safe_norm(sum_d2 / jnp.maximum(ninl, 1).astype(dt))
    fitness = ninl.astype(dt) / jnp.maximum(nvalid, 1).astype(dt)
    degenerate = bad | rank_bad | (ninl < need)
    return ICPResult(
        transform=T,
        fitness=fitness,
        rmse=rmse,
        iterations=iters,
        converged=conv & ~degenerate,
        information=info,
        num_inliers=ninl.astype(jnp.int32),
        degenerate=degenerate,
    )


def icp(
    source: Cloud,
    target: Cloud | PreparedTarget,
    init: jaxlie.SE2 | jaxlie.SE3 | None = None,
    config: ICPConfig = ICPConfig(),
    params: ICPParams | None = None,
) -> ICPResult:
    """Register ``source`` to ``target``: estimate ``T_target_source``.

    Args:
        source: padded source points (source frame).
        target: padded target points (target frame), or a :class:`PreparedTarget`.
        init: initial guess of ``T_target_source`` (identity when None).
        config: static configuration.
        params: array parameters (defaults from ``config``); dtype follows the points.

    Returns:
        :class:`ICPResult`.
    """
    pb, T0 = _setup(source, target, init, config, params)
    if config.fixed_iterations:

        def body(c, _):
            Tn, small, badn = _update(pb, c.T, config)
            Tn = jax.tree_util.tree_map(lambda a, b: jnp.where(c.bad, b, a), Tn, c.T)
            it = jnp.where(c.conv | c.bad, c.it, c.it + 1)
            return _LoopState(Tn, it, c.conv | (small & ~c.bad), c.bad | badn), None

        state, _ = jax.lax.scan(body, _initial_state(T0), None, length=config.max_iterations)
    else:
        state = _iterate(pb, _initial_state(T0), config, config.max_iterations)
    return _finish(pb, state, config)


_AUTO_STAGES = ((0.4, 1.0), (0.6, 0.75), (1.0, 0.5))


def _stage_plan(stages, config: ICPConfig, B: int):
    """[(iterations until, capacity)] from ``stages`` (see :func:`icp_batch`)."""
    if stages is None:
        return [(config.max_iterations, B)]
    if stages == "auto":
        stages = _AUTO_STAGES if B >= 64 else ((1.0, 1.0),)
    plan, last = [], 0
    for frac_it, frac_cap in stages:
        if not (0 < frac_it <= 1 and 0 < frac_cap <= 1):
            raise ConfigError(f"icp_batch stages need fractions in (0, 1], got {stages!r}")
        until = min(
            config.max_iterations, max(last + 1, int(np.ceil(frac_it * config.max_iterations)))
        )
        plan.append((until, max(1, min(B, int(np.ceil(frac_cap * B))))))
        last = until
    if last < config.max_iterations:
        plan.append((config.max_iterations, plan[-1][1]))
    return plan


def icp_batch(
    sources: Cloud,
    targets: Cloud | PreparedTarget,
    inits: jaxlie.SE2 | jaxlie.SE3 | None = None,
    config: ICPConfig = ICPConfig(),
    params: ICPParams | None = None,
    chunk: int | None = None,
    stages="auto",
) -> ICPResult:
    """:func:`icp` over a leading batch axis of every argument (config is shared).

    ``params`` may be unbatched (shared) or batched (leading axis); ``inits`` None means identity.

    Every pair's result equals :func:`icp` on it. Under ``vmap`` an iteration loop runs until
    the slowest pair of the batch is done, so by default the batch is compacted as it goes
    (``stages="auto"``): all pairs iterate up to 40 % of ``max_iterations``, then the pairs still
    running are gathered into a batch of 75 % of the size and iterate to 60 %, then into one of
    50 % to the end (more rounds of a stage run if more pairs are left than it holds). On the
    Intel scan pairs a fifth of them never meet the stopping rule, and this does 25-30 % fewer
    pair-iterations than the plain vmap. ``stages``: a sequence of (fraction of
    ``max_iterations``, fraction of the batch), or None for the plain vmap (the right shape on
    a GPU); ignored with ``fixed_iterations``.

    ``chunk``: when set (it must divide the batch), pairs are processed ``chunk`` at a time under
    ``lax.map`` (each chunk a plain vmap; ``stages`` is then not used).
    """
    dim = sources.points.shape[-1]
    B = sources.points.shape[0]
    dt = sources.points.dtype
    if inits is None:
        g = jaxlie.SE2 if dim == 2 else jaxlie.SE3
        inits = g(
            jnp.broadcast_to(jnp.asarray(g.identity().parameters(), dt), (B, g.parameters_dim))
        )
    if params is None:
        params = ICPParams.from_config(config, dt)
    p_axes = 0 if jnp.ndim(params.max_correspondence_distance) == 1 else None
    vm = jax.vmap(lambda s, t, i, p: icp(s, t, i, config, p), in_axes=(0, 0, 0, p_axes))

    if chunk is not None and chunk < B:
        if B % chunk:
            raise ConfigError(f"chunk {chunk} must divide the batch size {B}")

        def split(a):
            return a.reshape((B // chunk, chunk) + a.shape[1:])

        args = jax.tree_util.tree_map(split, (sources, targets, inits))
        if p_axes == 0:
            ps = jax.tree_util.tree_map(split, params)
            out = jax.lax.map(lambda x: vm(*x[0], x[1]), (args, ps))
        else:
            out = jax.lax.map(lambda x: vm(*x, params), args)
        return jax.tree_util.tree_map(lambda a: a.reshape((B,) + a.shape[2:]), out)

    if config.fixed_iterations:  # every pair runs every iteration: nothing to compact
        return vm(sources, targets, inits, params)
    plan = _stage_plan(stages, config, B)

    pbs, T0s = jax.vmap(lambda s, t, i, p: _setup(s, t, i, config, p), in_axes=(0, 0, 0, p_axes))(
        sources, targets, inits, params
    )
    state = jax.vmap(_initial_state)(T0s)
    run = jax.vmap(lambda pb, st, until: _iterate(pb, st, config, until), in_axes=(0, 0, None))
    for until, cap in plan:
        if cap >= B:
            state = run(pbs, state, until)
            continue
        active = (state.it < until) & ~state.conv & ~state.bad
        # the running pairs first; a pair that is done passes through a round unchanged
        order = jnp.argsort(~active, stable=True).astype(jnp.int32)
        rounds = (jnp.sum(active.astype(jnp.int32)) + cap - 1) // cap

        def one_round(r, st, order=order, cap=cap, until=until):
            idx = jax.lax.dynamic_slice(order, (jnp.minimum(r * cap, B - cap),), (cap,))
            take = functools.partial(jax.tree_util.tree_map, lambda a: jnp.asarray(a)[idx])
            new = run(take(pbs), take(st), until)
            return jax.tree_util.tree_map(lambda a, b: a.at[idx].set(b), st, new)

        state = jax.lax.fori_loop(0, rounds, one_round, state)
    return jax.vmap(lambda pb, st: _finish(pb, st, config))(pbs, state)
