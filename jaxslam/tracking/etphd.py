"""Extended-target Gaussian-mixture PHD filter (Granström, Lundquist, Orguner 2012), jitted.

Each detected target gives Poisson(gamma) measurements around ``H x`` (noise R); clutter is
Poisson with intensity kappa = clutter_rate / clutter_area. The update sums, over partitions p of
the measurement set and cells W of p, the terms

    w_{p,W}^j = omega_p * Gamma^j pD^j Phi_W^j w^j / d_W,   Gamma = e^-gamma gamma^|W|,
    Phi_W^j = phi_W^j / prod_{z in W} kappa,  d_W = delta_{|W|,1} + sum_l Gamma^l pD^l Phi_W^l w^l,
    omega_p = prod_{W in p} d_W / sum_p' prod_{W in p'} d_W,

plus the missed-detection terms ``(1 - (1 - e^-gamma) pD^j) w^j``. With a common R, the stacked
likelihood phi_W factors exactly into ``c(W) N(zbar_W; H m, H P H^T + R / |W|)`` (the scatter of W
about its mean in c(W)), so a cell is one Kalman update with its mean measurement. Terms of the
same cell from different partitions share mean and covariance: their weights are summed.

Variable detection probability (occlusion): ``occlusion_pd`` lowers pD of a component by the
fraction of its angular extent, seen from the sensor, that nearer estimated targets cover.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError
from jaxslam.geometry import wrap_angle
from jaxslam.numerics import symmetrize
from jaxslam.tracking.gmphd import (
    NEG,
    PHDConfig,
    PHDInfo,
    PHDParams,
    finalize,
    gaussian_logpdf_inv,
    inv_logdet,
    log_clutter_intensity,
    phd_info,
    predict,
    scan_filter,
)
from jaxslam.tracking.mixture import GaussianMixture
from jaxslam.tracking.partition import PartitionConfig, Partitions, distance_partitions

__all__ = ["ETPHDConfig", "ETUpdateResult", "occlusion_pd", "update_terms", "update", "step", "run"]


@dataclass(frozen=True)
class ETPHDConfig(PHDConfig):
    """Static configuration of the extended-target GM-PHD filter.

    Attributes (beyond PHDConfig; merge_capacity defaults to 256 here):
        partition: distance / sub-partitioning settings.
        variable_pd: lower pD of components hidden behind estimated targets (occlusion).
        sensor: (x, y) sensor position (m) for the occlusion model.
        occluder_radius: target radius (m) giving its angular extent atan(radius / range).
        occlusion_margin: an occluder must be this much nearer (m) than the occluded component.
        min_pd: floor of the variable pD.
    """

    merge_capacity: int = 256
    partition: PartitionConfig = field(default_factory=PartitionConfig)
    variable_pd: bool = False
    sensor: tuple[float, float] = (0.0, 0.0)
    occluder_radius: float = 0.25
    occlusion_margin: float = 0.5
    min_pd: float = 0.02

    def __post_init__(self):
        super().__post_init__()
        if self.gate != float("inf"):
            raise ConfigError(
                "ETPHDConfig: the measurement gate is not used by the extended filter"
            )
        if not self.birth_missed_detection:
            raise ConfigError(
                "ETPHDConfig: birth_missed_detection=False is implemented for the point filter only"
            )
        if not (0.0 <= self.min_pd <= 1.0):
            raise ConfigError(f"min_pd must be in [0, 1], got {self.min_pd}")
        if self.occluder_radius <= 0:
            raise ConfigError(f"occluder_radius must be > 0, got {self.occluder_radius}")


def occlusion_pd(
    pred: GaussianMixture,
    p_detect: Float[Array, ""],
    sensor: tuple[float, float],
    radius: float,
    margin: float,
    min_pd: float,
    weight_threshold: float = 0.5,
) -> Float[Array, " J"]:
    """Detection probability of each component given occlusion by the estimated targets.

    Components with weight > ``weight_threshold`` are occluders (discs of ``radius`` m). Each
    component j is a disc too; pD_j = pD * prod_i (1 - f_ij), f_ij the fraction of j's bearing
    interval covered by occluder i nearer than ``r_j - margin``; floored at ``min_pd``.

    Returns:
        (J,) detection probabilities.
    """
    dtype = pred.means.dtype
    rel = pred.means[:, :2] - jnp.asarray(sensor, dtype)
    r2 = jnp.sum(rel**2, -1)
    ok = r2 > 1e-12
    rel_s = jnp.where(ok[:, None], rel, jnp.ones_like(rel))
    r = jnp.where(ok, jnp.sqrt(jnp.where(ok, r2, 1.0)), 0.0)
    th = jnp.arctan2(rel_s[:, 1], rel_s[:, 0])
    half = jnp.arctan(radius / jnp.maximum(r, radius))
    w = jax.lax.stop_gradient(pred.weights)
    occl = pred.mask & (w > weight_threshold)
    dth = wrap_angle(th[None, :] - th[:, None])  # [i, j]: bearing of j relative to i
    lo = jnp.maximum(dth - half[None, :], -half[:, None])
    hi = jnp.minimum(dth + half[None, :], half[:, None])
    frac = jnp.clip((hi - lo) / (2 * half[None, :]), 0.0, 1.0)
    nearer = r[:, None] + margin < r[None, :]
    frac = jnp.where(occl[:, None] & nearer, frac, 0.0)
    vis = jnp.prod(1.0 - frac, axis=0)
    return jnp.maximum(p_detect * vis, min_pd).astype(dtype)


def _cell_stats(cells, Z, R):
    d = Z.shape[-1]
    n = jnp.sum(cells, axis=1).astype(Z.dtype)
    ns = jnp.maximum(n, 1.0)
    zbar = (cells.astype(Z.dtype) @ Z) / ns[:, None]
    Ri = jnp.linalg.inv(R)
    dz = Z[None, :, :] - zbar[:, None, :]
    q = jnp.einsum("cmi,ij,cmj->cm", dz, Ri, dz)
    scatter = jnp.sum(jnp.where(cells, q, 0.0), axis=1)
    logdetR = jnp.linalg.slogdet(R)[1]
    logc = (
        -(ns - 1) * (d / 2) * jnp.log(2 * jnp.pi).astype(Z.dtype)
        - (ns - 1) / 2 * logdetR
        - (d / 2) * jnp.log(ns)
        - scatter / 2
    )
    return n, zbar, logc


def update_terms(
    pred: GaussianMixture,
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    params: PHDParams,
    config: ETPHDConfig,
    p_detect: Float[Array, " J"] | None = None,
) -> tuple[
    Float[Array, "C1 J"], Float[Array, "C d"], Float[Array, " C"], Float[Array, ""], Partitions
]:
    """The extended-target update weights before pruning and merging.

    Returns:
        (logw (1 + C, J): row 0 missed detections, row c + 1 cell c; cell mean measurements
        (C, d); cell sizes (C,); loglik; the partitions). ``loglik`` is the Poisson
        cluster-process likelihood restricted to the partitions used:
        ``-lambda - sum_j (1 - e^-gamma) pD_j w_j + |Z| log kappa + log sum_p prod_{W in p} d_W``.
    """
    dtype = pred.weights.dtype
    J = pred.weights.shape[0]
    pd = jnp.broadcast_to(params.p_detect if p_detect is None else p_detect, (J,)).astype(dtype)
    gam = params.meas_rate
    parts = distance_partitions(Z, Zmask, params.R, gam, config.partition)
    cells = parts.cells & Zmask[None, :]
    n, zbar, logc = _cell_stats(cells, Z, params.R)
    ns = jnp.maximum(n, 1.0)
    H = params.H
    eta = pred.means @ H.T  # (J, d)
    HPH = H @ pred.covs @ H.T  # (J, d, d)
    S = symmetrize(HPH[None] + params.R[None, None] / ns[:, None, None, None])  # (C, J, d, d)
    Sinv, logdet = inv_logdet(S)
    logN = gaussian_logpdf_inv(zbar[:, None, :] - eta[None], Sinv, logdet)  # (C, J)
    log_kappa = log_clutter_intensity(params)
    logGamma = -gam + n * jnp.log(gam)
    wj = jnp.where(pred.mask, pred.weights, 0.0)
    pos = pred.mask & (wj > 0)
    logwj = jnp.where(pos, jnp.log(jnp.where(pos, wj, 1.0)), NEG)
    a = (logGamma + logc - n * log_kappa)[:, None] + (jnp.log(pd) + logwj)[None, :] + logN
    cvalid = parts.cell_mask & (n > 0)
    a = jnp.where(cvalid[:, None] & pos[None, :], a, NEG)
    log_d = jnp.logaddexp(jnp.where(n == 1, 0.0, NEG), jax.nn.logsumexp(a, axis=1))
    log_d = jnp.where(cvalid, log_d, 0.0)
    score = parts.parts.astype(dtype) @ log_d  # (P,)
    score = jnp.where(parts.part_mask, score, NEG)
    lse = jax.nn.logsumexp(score)
    omega = jnp.exp(score - lse) * parts.part_mask
    rho = parts.parts.astype(dtype).T @ omega  # (C,)
    rpos = cvalid & (rho > 0)
    log_rho = jnp.where(rpos, jnp.log(jnp.where(rpos, rho, 1.0)), NEG)
    log_det = jnp.where(rpos[:, None], log_rho[:, None] + a - log_d[:, None], NEG)
    pdet = (1.0 - jnp.exp(-gam)) * pd
    log_miss = logwj + jnp.log1p(-pdet)
    logw = jnp.concatenate([log_miss[None, :], log_det], axis=0)
    n_meas = jnp.sum(Zmask).astype(dtype)
    loglik = -params.clutter_rate - jnp.sum(pdet * wj) + n_meas * log_kappa + lse
    return logw, zbar, n, loglik, parts


class ETUpdateResult(NamedTuple):
    """Result of the extended-target :func:`update` (unpacks as the 5-tuple it replaces).

    Attributes:
        posterior: the updated, pruned, merged and capped mixture.
        loglik: the scan's log-likelihood (see :func:`update_terms`).
        partitions: the measurement partitions used.
        prune_overflow: pruned survivors beyond ``config.merge_capacity`` (left out of merging).
        cap_dropped: merged components beyond ``config.max_components``.
    """

    posterior: GaussianMixture
    loglik: Float[Array, ""]
    partitions: Partitions
    prune_overflow: Int[Array, ""]
    cap_dropped: Int[Array, ""]


def update(
    pred: GaussianMixture,
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    params: PHDParams,
    config: ETPHDConfig,
    p_detect: Float[Array, " J"] | None = None,
) -> ETUpdateResult:
    """Extended-target PHD update (``update_terms``), then prune/merge/cap.

    Returns:
        :class:`ETUpdateResult` (posterior, loglik, partitions, prune_overflow, cap_dropped).
    """
    logw, zbar, n, loglik, parts = update_terms(pred, Z, Zmask, params, config, p_detect)
    mix, po, cd = finalize(pred, jnp.exp(logw), zbar, n, params, config)
    return ETUpdateResult(mix, loglik, parts, po, cd)


def step(
    state: GaussianMixture,
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    params: PHDParams,
    config: ETPHDConfig,
) -> tuple[GaussianMixture, PHDInfo]:
    """One scan of the extended-target filter: predict, (occlusion pD), update, extract."""
    pred = predict(state, params, config.use_spawn)
    pd = None
    if config.variable_pd:
        pd_occ = occlusion_pd(
            pred,
            params.p_detect,
            config.sensor,
            config.occluder_radius,
            config.occlusion_margin,
            config.min_pd,
            config.extract_threshold,
        )
        pd = params.p_detect + params.occlusion * (pd_occ - params.p_detect)
    up = update(pred, Z, Zmask, params, config, pd)
    return up.posterior, phd_info(up, config)


@partial(jax.jit, static_argnames=("config",))
def run(
    params: PHDParams,
    Z: Float[Array, "T M d"],
    Zmask: Bool[Array, "T M"],
    config: ETPHDConfig = ETPHDConfig(),
) -> tuple[GaussianMixture, PHDInfo]:
    """Filter a whole sequence (``lax.scan``) from an empty prior; returns (final, stacked info)."""
    return scan_filter(step, params, Z, Zmask, config)
