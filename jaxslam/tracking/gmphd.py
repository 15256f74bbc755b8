"""Point-target Gaussian-mixture PHD filter (Vo & Ma 2006), jitted with static shapes.

Linear-Gaussian models: ``x_k = F x_{k-1} + v``, ``v ~ N(0, Q)``; ``z = H x + e``, ``e ~ N(0, R)``;
clutter Poisson with rate ``clutter_rate`` (per scan) uniform over a region of area
``clutter_area`` (m^2), i.e. intensity ``kappa = clutter_rate / clutter_area``.

``step(state, Z, Zmask, params, config) -> (state, info)``; ``run`` is ``lax.scan`` over scans.
Configuration (capacities, thresholds) is a frozen dataclass used as a static argument; the model
(matrices, probabilities, rates, birth and spawn components) is a ``PHDParams`` pytree of arrays,
so the log-likelihood of a run can be differentiated with respect to it.

The defaults follow the paper; ``stonesoup_settings`` gives the parameters and configuration
under which the filter computes what Stone Soup 1.9's GM-PHD computes (same estimates on every
scan in the tests).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.errors import ConfigError
from jaxslam.numerics import symmetrize
from jaxslam.tracking.mixture import GaussianMixture, empty_mixture, extract_states, merge_cap

__all__ = [
    "PHDParams",
    "PHDConfig",
    "PHDInfo",
    "UpdateResult",
    "cv_model",
    "vo_ma_params",
    "init",
    "predict",
    "update",
    "step",
    "run",
]

NEG = -1e30  # finite "log 0": keeps gradients of logsumexp finite


class PHDParams(NamedTuple):
    """Model of a (point or extended) GM-PHD filter; every leaf is an array (tunable by gradient).

    Attributes:
        F: (n, n) transition matrix. Q: (n, n) process noise covariance.
        H: (d, n) measurement matrix. R: (d, d) measurement noise covariance (m^2).
        p_survival: survival probability pS. p_detect: detection probability pD.
        clutter_rate: expected clutter returns per scan (lambda). clutter_area: area (m^2) of the
            region the clutter is uniform over.
        birth_weights (B,), birth_means (B, n), birth_covs (B, n, n): birth intensity.
        spawn_weights (S,), spawn_F (S, n, n), spawn_offsets (S, n), spawn_Q (S, n, n): spawn
            intensity beta(x|zeta) = sum_s w_s N(x; F_s zeta + d_s, Q_s).
        meas_rate: gamma, expected measurements per detected extended target (extended filter
            only; ignored by the point filter).
        occlusion: in [0, 1], how much the occlusion model lowers pD (extended filter with
            ``variable_pd``): pD_j = pD + occlusion * (pD_occluded_j - pD); 0 gives a constant pD.
    """

    F: Float[Array, "n n"]
    Q: Float[Array, "n n"]
    H: Float[Array, "d n"]
    R: Float[Array, "d d"]
    p_survival: Float[Array, ""]
    p_detect: Float[Array, ""]
    clutter_rate: Float[Array, ""]
    clutter_area: Float[Array, ""]
    birth_weights: Float[Array, " B"]
    birth_means: Float[Array, "B n"]
    birth_covs: Float[Array, "B n n"]
    spawn_weights: Float[Array, " S"]
    spawn_F: Float[Array, "S n n"]
    spawn_offsets: Float[Array, "S n"]
    spawn_Q: Float[Array, "S n n"]
    meas_rate: Float[Array, ""]
    occlusion: Float[Array, ""]


@dataclass(frozen=True)
class PHDConfig:
    """Static configuration of the point GM-PHD filter.

    Attributes:
        max_components: J_max, mixture capacity after merging (100 in the paper).
        prune_threshold: T, weights below it are dropped (1e-5).
        merge_threshold: U, squared Mahalanobis merging distance (4).
        merge_capacity: how many pruned survivors enter merging (heaviest first); survivors
            beyond it are counted in ``info.prune_overflow``.
        extract_threshold: weight above which a component is reported as a target (0.5).
        max_estimates: capacity of the extracted-state array.
        use_spawn: include the spawn intensity in the prediction.
        max_merged_weight: clip each merged weight at this value; inf (default) is the paper,
            1.0 is Stone Soup's reducer (a heuristic against over-counting).
        merge_rule: ``"table2"`` (default, Vo & Ma's Table II: distances to the heaviest
            component of the group) or ``"running"`` (Stone Soup's reducer: candidates from the
            lightest up against the running merged mean, pairwise updates, the weight clipped
            at ``max_merged_weight`` after each pair); see ``mixture.merge_cap``.
        birth_missed_detection: give birth components a missed-detection term (True, the
            paper); False drops a birth component that no measurement updates, as Stone Soup's
            ``PHDUpdater`` does (the scan's log-likelihood is the same either way).
        spread_pruned_weight: share the weight of the pruned terms equally among the
            survivors (Stone Soup's reducer; keeps the expected number of targets); False
            (default) drops it, as the paper does.
        gate: Mahalanobis distance (not squared) beyond which a measurement gives a component
            no detection term; inf (default) is the paper, Stone Soup's GM-PHD examples gate
            at a few sigma (its ``DistanceHypothesiser`` ``missed_distance``).
    """

    max_components: int = 100
    prune_threshold: float = 1e-5
    merge_threshold: float = 4.0
    merge_capacity: int = 128
    extract_threshold: float = 0.5
    max_estimates: int = 16
    use_spawn: bool = True
    max_merged_weight: float = float("inf")
    merge_rule: str = "table2"
    birth_missed_detection: bool = True
    spread_pruned_weight: bool = False
    gate: float = float("inf")

    def __post_init__(self):
        for name in ("max_components", "merge_capacity", "max_estimates"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 1:
                raise ConfigError(f"PHDConfig.{name} must be a positive int, got {v!r}")
        if not (0.0 <= self.prune_threshold < 1.0):
            raise ConfigError(f"prune_threshold must be in [0, 1), got {self.prune_threshold}")
        if self.merge_threshold < 0:
            raise ConfigError(f"merge_threshold must be >= 0, got {self.merge_threshold}")
        if self.extract_threshold <= 0:
            raise ConfigError(f"extract_threshold must be > 0, got {self.extract_threshold}")
        if self.merge_rule not in ("table2", "running"):
            raise ConfigError(f"merge_rule must be 'table2' or 'running', got {self.merge_rule!r}")
        if not self.gate > 0:
            raise ConfigError(f"gate must be > 0 (inf: no gate), got {self.gate}")


class UpdateResult(NamedTuple):
    """Result of the point-target :func:`update` (unpacks as the 4-tuple it replaces).

    Attributes:
        posterior: the updated, pruned, merged and capped mixture.
        loglik: the scan's log-likelihood (see :func:`update`).
        prune_overflow: pruned survivors beyond ``config.merge_capacity`` (left out of merging).
        cap_dropped: merged components beyond ``config.max_components``.
    """

    posterior: GaussianMixture
    loglik: Float[Array, ""]
    prune_overflow: Int[Array, ""]
    cap_dropped: Int[Array, ""]


class PHDInfo(NamedTuple):
    """Per-scan diagnostics.

    Attributes:
        estimates: (E, n) extracted states; estimate_mask: (E,) which are real.
        n_estimates: number of extracted states (may exceed E, see estimate_overflow).
        cardinality: sum of posterior weights (expected number of targets).
        loglik: log p(Z_k | Z_{1:k-1}) under the Poisson (PHD) approximation.
        n_components: slots in use after merging and capping.
        prune_overflow: pruned survivors that did not enter merging (merge_capacity too small).
        cap_dropped: merged components dropped by the J_max cap (as the paper does).
        estimate_overflow: estimates that did not fit in max_estimates.
        partition_overflow, split_overflow: (extended filter) partitions/cells over capacity.
        n_partitions: (extended filter) partitions used this scan.
    """

    estimates: Float[Array, "E n"]
    estimate_mask: Bool[Array, " E"]
    n_estimates: Int[Array, ""]
    cardinality: Float[Array, ""]
    loglik: Float[Array, ""]
    n_components: Int[Array, ""]
    prune_overflow: Int[Array, ""]
    cap_dropped: Int[Array, ""]
    estimate_overflow: Int[Array, ""]
    partition_overflow: Int[Array, ""]
    split_overflow: Int[Array, ""]
    n_partitions: Int[Array, ""]


def cv_model(dt: float, sigma_v: float, sigma_z: float, dtype=jnp.float32):
    """Nearly-constant-velocity model on ``[px, py, vx, vy]`` with position measurements.

    Args:
        dt: scan period (s). sigma_v: acceleration noise std (m/s^2). sigma_z: measurement noise
            std (m).

    Returns:
        (F, Q, H, R) as in Vo & Ma (2006), Section V.
    """
    I2 = jnp.eye(2, dtype=dtype)
    Z2 = jnp.zeros((2, 2), dtype)
    F = jnp.block([[I2, dt * I2], [Z2, I2]])
    G = jnp.concatenate([dt**2 / 2 * I2, dt * I2], axis=0)
    Q = sigma_v**2 * (G @ G.T)
    H = jnp.concatenate([I2, Z2], axis=1)
    R = sigma_z**2 * I2
    return F, Q, H, R


def vo_ma_params(
    *,
    clutter_rate: float = 50.0,
    p_detect: float = 0.98,
    meas_rate: float = 1.0,
    sigma_z: float = 10.0,
    dtype=jnp.float32,
) -> PHDParams:
    """The Vo & Ma (2006) Section V example: region [-1000, 1000]^2 m, T = 1 s.

    sigma_v = 5 m/s^2, sigma_z = 10 m, pS = 0.99, pD = 0.98, 50 clutter returns per scan; births
    0.1 N(.; [250, 250, 0, 0], P_g) + 0.1 N(.; [-250, -250, 0, 0], P_g), P_g = diag(100, 100, 25,
    25); spawn 0.05 N(.; zeta, diag(100, 100, 400, 400)).
    """
    F, Q, H, R = cv_model(1.0, 5.0, sigma_z, dtype)
    Pg = jnp.diag(jnp.asarray([100.0, 100.0, 25.0, 25.0], dtype))
    f = partial(jnp.asarray, dtype=dtype)
    return PHDParams(
        F=F,
        Q=Q,
        H=H,
        R=R,
        p_survival=f(0.99),
        p_detect=f(p_detect),
        clutter_rate=f(clutter_rate),
        clutter_area=f(2000.0 * 2000.0),
        birth_weights=f([0.1, 0.1]),
        birth_means=f([[250.0, 250.0, 0.0, 0.0], [-250.0, -250.0, 0.0, 0.0]]),
        birth_covs=jnp.stack([Pg, Pg]),
        spawn_weights=f([0.05]),
        spawn_F=F[None],
        spawn_offsets=jnp.zeros((1, 4), dtype),
        spawn_Q=jnp.diag(f([100.0, 100.0, 400.0, 400.0]))[None],
        meas_rate=f(meas_rate),
        occlusion=f(1.0),
    )


def stonesoup_settings(params: PHDParams, gate: float = 5.0) -> tuple[PHDParams, PHDConfig]:
    """Parameters and configuration under which this filter computes what Stone Soup 1.9's
    GM-PHD (``GaussianMixtureHypothesiser`` + ``PHDUpdater`` + ``GaussianMixtureReducer``)
    computes, for users who compare with it or move from it.

    Stone Soup departs from Vo & Ma (2006) in five places: it gates measurements (here at
    Mahalanobis ``gate``, its ``missed_distance``); its updater gives birth components no
    missed-detection term and (they are re-tagged before its "birth" test) scales their
    detection terms by pS, i.e. birth weights pS w_b; its reducer shares the pruned weight
    among the survivors, merges each candidate against the running merged mean and clips the
    merged weight at 1 after each pair. It has no spawning.

    Returns:
        (params with birth weights pS w_b, the matching PHDConfig).
    """
    p = params._replace(birth_weights=params.p_survival * params.birth_weights)
    cfg = PHDConfig(
        use_spawn=False,
        max_merged_weight=1.0,
        merge_rule="running",
        birth_missed_detection=False,
        spread_pruned_weight=True,
        gate=gate,
    )
    return p, cfg


def init(params: PHDParams, config: PHDConfig) -> GaussianMixture:
    """An empty posterior (no targets) with ``config.max_components`` slots."""
    n = params.F.shape[0]
    return empty_mixture(config.max_components, n, params.F.dtype)


def predict(mix: GaussianMixture, params: PHDParams, use_spawn: bool = True) -> GaussianMixture:
    """Prediction: surviving + spawned + birth components (Vo & Ma Table I, steps 1-2).

    Returns a mixture of ``J + B (+ S J)`` slots (survivors first, then births, then spawns).
    """
    F, Q = params.F, params.Q
    w = jnp.where(mix.mask, params.p_survival * mix.weights, 0.0)
    m = mix.means @ F.T
    P = symmetrize(F @ mix.covs @ F.T + Q)
    parts = [
        GaussianMixture(w, m, P, mix.mask),
        GaussianMixture(
            params.birth_weights,
            params.birth_means,
            params.birth_covs,
            jnp.ones(params.birth_weights.shape, bool),
        ),
    ]
    if use_spawn and params.spawn_weights.shape[0] > 0:
        S = params.spawn_weights.shape[0]
        J = mix.weights.shape[0]
        sw = params.spawn_weights[:, None] * jnp.where(mix.mask, mix.weights, 0.0)[None, :]
        sm = jnp.einsum("sij,kj->ski", params.spawn_F, mix.means) + params.spawn_offsets[:, None]
        sP = symmetrize(
            jnp.einsum("sij,kjl,sml->skim", params.spawn_F, mix.covs, params.spawn_F)
            + params.spawn_Q[:, None]
        )
        n = m.shape[-1]
        parts.append(
            GaussianMixture(
                sw.reshape(S * J),
                sm.reshape(S * J, n),
                sP.reshape(S * J, n, n),
                jnp.broadcast_to(mix.mask[None], (S, J)).reshape(S * J),
            )
        )
    return GaussianMixture(*(jnp.concatenate(x) for x in zip(*parts, strict=True)))


def inv_logdet(S: Float[Array, "... d d"]) -> tuple[Float[Array, "... d d"], Float[Array, ...]]:
    """Inverse and log-determinant of SPD matrices; closed form for 2x2 (measured faster on the
    CPU than batched LAPACK calls for the thousands of 2x2 innovation covariances per scan)."""
    if S.shape[-1] == 2:
        a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
        det = a * d - b * c
        inv = jnp.stack([jnp.stack([d, -b], -1), jnp.stack([-c, a], -1)], -2) / det[..., None, None]
        return inv, jnp.log(det)
    return jnp.linalg.inv(S), jnp.linalg.slogdet(S)[1]


def gaussian_logpdf_inv(
    v: Float[Array, "... d"], Sinv: Float[Array, "... d d"], logdet: Float[Array, ...]
) -> Float[Array, ...]:
    """log N(v; 0, S) from a precomputed S^-1 and log|S| (broadcasting over leading axes)."""
    d = v.shape[-1]
    return -0.5 * (_quad(v, Sinv) + logdet + d * jnp.log(2.0 * jnp.pi).astype(v.dtype))


def _quad(v: Float[Array, "... d"], Sinv: Float[Array, "... d d"]) -> Float[Array, ...]:
    """``v^T S^-1 v`` broadcasting over leading axes."""
    # written out for d = 2: the batched einsum becomes a slow small-dot kernel on the CPU
    if v.shape[-1] == 2:
        return _quad2(v[..., 0], v[..., 1], Sinv)
    return jnp.einsum("...i,...ij,...j->...", v, Sinv, v)


def _quad2(v0, v1, Sinv):
    """``v^T S^-1 v`` for d = 2 from the components ``v0, v1`` (broadcasting against the
    entries of ``Sinv`` (..., 2, 2))."""
    return (
        Sinv[..., 0, 0] * v0 * v0
        + (Sinv[..., 0, 1] + Sinv[..., 1, 0]) * v0 * v1
        + Sinv[..., 1, 1] * v1 * v1
    )


def _mm(a, b):
    """``a @ b`` for small static shapes as a sum of broadcast products (pure elementwise): the
    component updates are vmapped over the mixture, where batched tiny dots, and reductions
    over a length-4 axis, are several times slower on the CPU."""
    return sum(a[:, k : k + 1] * b[k : k + 1, :] for k in range(a.shape[1]))


def _kalman_cell(m, P, zbar, ncount, H, R):
    """Kalman update of one component with the mean of ``ncount`` measurements (noise R / n)."""
    Rn = R / jnp.maximum(ncount, 1.0)
    PHt = _mm(P, H.T)
    Sinv, _ = inv_logdet(symmetrize(_mm(H, PHt) + Rn))
    K = _mm(PHt, Sinv)
    v = zbar - _mm(H, m[:, None])[:, 0]
    I_KH = jnp.eye(P.shape[-1], dtype=P.dtype) - _mm(K, H)
    P_new = symmetrize(_mm(_mm(I_KH, P), I_KH.T) + _mm(_mm(K, Rn), K.T))
    return m + _mm(K, v[:, None])[:, 0], P_new


def compact_rows(
    keep: Bool[Array, "R C"], K: int
) -> tuple[Int[Array, " K"], Int[Array, " K"], Int[Array, ""]]:
    """(row, column) of the first ``K`` True entries of ``keep`` in row-major order, and the count.

    Loop-free and sort-free (top_k or a sort over ~10^4 candidates is slow on the CPU, and so
    are prefix sums over the rows: XLA:CPU makes them a reduce-window or a dozen scan kernels):
    each row is packed into 32-bit words, the row of slot k comes from the running row totals,
    its word from the words' population counts, and its bit by a 5-level binary search on the
    population counts of halves of that word. Slots beyond the count get (0, 0).
    """
    R, C = keep.shape
    nw = -(-C // 32)
    bits = jnp.pad(keep, ((0, 0), (0, nw * 32 - C))).reshape(R, nw, 32).astype(jnp.uint32)
    words = jnp.sum(bits << jnp.arange(32, dtype=jnp.uint32), axis=2, dtype=jnp.uint32)  # (R, nw)
    pc = jax.lax.population_count(words).astype(jnp.int32)
    rcs = jnp.cumsum(jnp.sum(pc, axis=1))  # (R,) entries up to and including each row
    total = rcs[-1]
    slots = jnp.arange(K, dtype=jnp.int32)
    row = jnp.minimum(jnp.sum(rcs[None, :] <= slots[:, None], axis=1), R - 1).astype(jnp.int32)
    q = slots - jnp.where(row > 0, rcs[jnp.maximum(row - 1, 0)], 0)  # rank within its row
    pcr, wr = pc[row], words[row]  # (K, nw)
    # the word holding the q-th entry of its row: running word counts, written out (nw is small)
    col = jnp.zeros((K,), jnp.int32)
    x = wr[:, 0]
    before = jnp.zeros((K,), jnp.int32)
    base = jnp.zeros((K,), jnp.int32)
    for k in range(1, nw):
        before = before + pcr[:, k - 1]
        step = q >= before
        base = jnp.where(step, before, base)
        col = jnp.where(step, 32 * k, col)
        x = jnp.where(step, wr[:, k], x)
    q = q - base
    for half in (16, 8, 4, 2, 1):  # the q-th set bit of x
        low = jax.lax.population_count(x & jnp.uint32((1 << half) - 1)).astype(jnp.int32)
        up = q >= low
        q = jnp.where(up, q - low, q)
        col = jnp.where(up, col + half, col)
        x = jnp.where(up, x >> half, x)
    ok = slots < total
    return jnp.where(ok, row, 0), jnp.where(ok, jnp.minimum(col, C - 1), 0), total


def finalize(
    pred: GaussianMixture,
    w: Float[Array, "C1 J"],
    cell_zbar: Float[Array, "C d"],
    cell_n: Float[Array, " C"],
    params: PHDParams,
    config: PHDConfig,
) -> tuple[GaussianMixture, Int[Array, ""], Int[Array, ""]]:
    """Shared tail of the point and extended updates: prune, compact, Kalman-update, merge, cap.

    Args:
        pred: predicted mixture (J slots).
        w: (1 + C, J) posterior weights; row 0 the missed-detection terms, row c + 1 the terms
            of measurement cell c (a single measurement for the point filter).
        cell_zbar: (C, d) mean measurement of each cell; cell_n: (C,) its number of measurements.

    Returns:
        (posterior mixture, pruned survivors left out of merging, merged components capped).
    """
    row, comp, wsel, total = _prune(w, pred.mask, min(config.merge_capacity, w.size), config)
    return _finalize_selected(pred, row, comp, wsel, total, cell_zbar, cell_n, params, config)


def _prune(w, mask, Kc, config):
    """Pruning: (row, comp, weight) of the first ``Kc`` (1 + C, J) terms above the threshold,
    of components in use (``compact_rows``), and their count (with
    ``config.spread_pruned_weight`` the pruned weight is shared equally by the survivors)."""
    keep = (w > config.prune_threshold) & mask[None, :]
    row, comp, total = compact_rows(keep, Kc)
    wsel = w[row, comp]
    if config.spread_pruned_weight:
        pruned = jnp.sum(jnp.where(mask[None, :] & ~keep, w, 0.0))
        wsel = wsel + pruned / jnp.maximum(total, 1).astype(w.dtype)
    return row, comp, wsel, total


def _finalize_selected(pred, row, comp, wsel, total, cell_zbar, cell_n, params, config):
    """Kalman-update, merge and cap the pruned survivors (row, comp) of ``compact_rows``."""
    Kc = row.shape[0]
    kmask = jnp.arange(Kc, dtype=jnp.int32) < total
    prune_overflow = jnp.maximum(total - Kc, 0)
    m0, P0 = pred.means[comp], pred.covs[comp]
    c = jnp.maximum(row - 1, 0)
    dtype = pred.weights.dtype
    zbar = cell_zbar[c] if cell_zbar.shape[0] > 0 else jnp.zeros((Kc, params.H.shape[0]), dtype)
    nc = cell_n[c] if cell_n.shape[0] > 0 else jnp.ones((Kc,), dtype)
    m1, P1 = jax.vmap(_kalman_cell, in_axes=(0, 0, 0, 0, None, None))(
        m0, P0, zbar, nc, params.H, params.R
    )
    det = (row > 0)[:, None]
    means = jnp.where(det, m1, m0)
    covs = jnp.where(det[:, :, None], P1, P0)
    mix, capped = merge_cap(
        jnp.where(kmask, wsel, 0.0),
        means,
        covs,
        kmask,
        config.merge_threshold,
        config.max_components,
        config.max_merged_weight,
        config.merge_rule,
    )
    return mix, prune_overflow, capped


def log_clutter_intensity(params: PHDParams):
    """log kappa: the clutter intensity (rate over area) of the uniform clutter model."""
    return jnp.log(params.clutter_rate) - jnp.log(params.clutter_area)


def update(
    pred: GaussianMixture,
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    params: PHDParams,
    config: PHDConfig,
    p_detect: Float[Array, " J"] | None = None,
    persist: Bool[Array, " J"] | None = None,
) -> UpdateResult:
    """Point-target PHD update (Vo & Ma Table I, steps 3-4) followed by prune/merge/cap.

    Args:
        pred: predicted mixture. Z: (M, d) measurements (m), Zmask: (M,) which are real.
        p_detect: optional per-component detection probability (J,); defaults to params.p_detect.
        persist: optional (J,) mask of the components that keep a missed-detection term
            (default: all); ``step`` clears it on the birth slots when
            ``config.birth_missed_detection`` is False.

    Returns:
        :class:`UpdateResult` (posterior, loglik, prune_overflow, cap_dropped). ``loglik`` is
        ``-lambda - sum_j pD_j w_j + sum_z log(kappa + sum_j pD_j w_j q_j(z))``.
    """
    dtype = pred.weights.dtype
    J = pred.weights.shape[0]
    pd = jnp.broadcast_to(params.p_detect if p_detect is None else p_detect, (J,)).astype(dtype)
    Kc = min(config.merge_capacity, (Z.shape[0] + 1) * J)

    keep = jnp.ones((J,), bool) if persist is None else persist

    def select(mix, pdj, keepj):
        w, loglik = _point_weights(mix, pdj, Z, Zmask, params, config, keepj)
        return (*_prune(w, mix.mask, Kc, config), loglik)

    Ja = min(_SMALL_MIXTURE, J)
    if Ja < J:
        # the predicted mixture rarely has more than a few dozen components in use out of its
        # J_max (+ births, spawns) slots: then the (M, J) likelihood pass runs on the first Ja
        # slots in use, gathered, instead of all J (lax.cond: one branch runs in a scan; under
        # vmap both do, selected per run). The result is the same either way.
        def small(_):
            _, act, n = compact_rows(pred.mask[None, :], Ja)
            sub = GaussianMixture(
                pred.weights[act], pred.means[act], pred.covs[act], jnp.arange(Ja) < n
            )
            row, col, wsel, total, loglik = select(sub, pd[act], keep[act])
            return row, act[col], wsel, total, loglik

        sel = jax.lax.cond(jnp.sum(pred.mask) <= Ja, small, lambda _: select(pred, pd, keep), None)
    else:
        sel = select(pred, pd, keep)
    row, comp, wsel, total, loglik = sel
    ones = jnp.ones(Z.shape[0], dtype)
    mix, po, cd = _finalize_selected(pred, row, comp, wsel, total, Z, ones, params, config)
    return UpdateResult(mix, loglik, po, cd)


_SMALL_MIXTURE = 32  # slots of the small-mixture path of the point update (see update)


def _point_weights(pred, pd, Z, Zmask, params, config, keep):
    """(1 + M, J) posterior weights (row 0 missed detections, 0 where ``keep`` is False; row
    m + 1 measurement m) and the scan's log-likelihood."""
    dtype = pred.weights.dtype
    d = params.H.shape[0]
    H, R = params.H, params.R
    eta = pred.means @ H.T
    S = symmetrize(H @ pred.covs @ H.T + R)
    Sinv, logdet = inv_logdet(S)
    wj = jnp.where(pred.mask, pred.weights, 0.0)
    # linear domain: c_j = pD_j w_j / sqrt|2 pi S_j| and g(z, j) = exp(-q/2) (0 beyond the gate),
    # so the denominators kappa + sum_j c_j g(z, j) are one matrix-vector product (the (M, J)
    # log-sum-exp was a third of a scan's time); a pair's weight underflows to 0 only where it
    # is far below any pruning threshold
    c = pd * wj * jnp.exp(-0.5 * (logdet + d * jnp.log(2.0 * jnp.pi).astype(dtype)))
    if d == 2:  # per-component coefficients as (J,) rows and measurement columns: the (M, J)
        # pass then reads contiguous rows (2x faster on the CPU than slicing (J, 2, 2) arrays)
        quad = _quad2(Z[:, 0:1] - eta[None, :, 0], Z[:, 1:2] - eta[None, :, 1], Sinv)
    else:
        quad = _quad(Z[:, None, :] - eta[None], Sinv[None])  # (M, J)
    g = jnp.exp(-0.5 * quad)
    if config.gate != float("inf"):
        g = jnp.where(quad <= config.gate**2, g, 0.0)
    g = jnp.where(Zmask[:, None], g, 0.0)
    kappa = params.clutter_rate / params.clutter_area
    den = kappa + g @ c  # (M,)
    w_det = g * c[None, :] / den[:, None]
    w = jnp.concatenate([jnp.where(keep, wj * (1.0 - pd), 0.0)[None, :], w_det], axis=0)
    loglik = -params.clutter_rate - jnp.sum(pd * wj) + jnp.sum(jnp.where(Zmask, jnp.log(den), 0.0))
    return w, loglik


def phd_info(up, config) -> PHDInfo:
    """The step's :class:`PHDInfo` from an update's result: :class:`UpdateResult` or the
    ET-GM-PHD's ``ETUpdateResult`` (whose ``partitions`` fill the partition counts)."""
    mix = up.posterior
    est = extract_states(mix, config.max_estimates, config.extract_threshold)
    zero = jnp.asarray(0, jnp.int32)
    parts = getattr(up, "partitions", None)
    return PHDInfo(
        estimates=est.states,
        estimate_mask=est.mask,
        n_estimates=est.count,
        cardinality=jnp.sum(jnp.where(mix.mask, mix.weights, 0.0)),
        loglik=up.loglik,
        n_components=jnp.sum(mix.mask).astype(jnp.int32),
        prune_overflow=up.prune_overflow.astype(jnp.int32),
        cap_dropped=up.cap_dropped.astype(jnp.int32),
        estimate_overflow=est.overflow,
        partition_overflow=zero if parts is None else parts.overflow.astype(jnp.int32),
        split_overflow=zero if parts is None else parts.split_overflow.astype(jnp.int32),
        n_partitions=zero if parts is None else jnp.sum(parts.part_mask).astype(jnp.int32),
    )


def step(
    state: GaussianMixture,
    Z: Float[Array, "M d"],
    Zmask: Bool[Array, " M"],
    params: PHDParams,
    config: PHDConfig,
) -> tuple[GaussianMixture, PHDInfo]:
    """One scan: predict, update with (Z, Zmask), prune, merge, cap, extract."""
    pred = predict(state, params, config.use_spawn)
    persist = None
    if not config.birth_missed_detection:  # predict's layout: survivors, births, spawns
        J, B = state.weights.shape[0], params.birth_weights.shape[0]
        slot = jnp.arange(pred.weights.shape[0])
        persist = (slot < J) | (slot >= J + B)
    up = update(pred, Z, Zmask, params, config, persist=persist)
    return up.posterior, phd_info(up, config)


@partial(jax.jit, static_argnames=("config",))
def run(
    params: PHDParams,
    Z: Float[Array, "T M d"],
    Zmask: Bool[Array, "T M"],
    config: PHDConfig = PHDConfig(),
) -> tuple[GaussianMixture, PHDInfo]:
    """Filter a whole sequence (``lax.scan`` over scans) from an empty prior.

    Returns:
        (final posterior, PHDInfo stacked over the T scans).
    """
    return scan_filter(step, params, Z, Zmask, config)


def scan_filter(step_fn, params: PHDParams, Z, Zmask, config):
    """``lax.scan`` of ``step_fn(state, Z_k, Zmask_k, params, config)`` over the scans, from an
    empty prior (shared by the point and extended filters' ``run``)."""

    def body(s, zs):
        return step_fn(s, zs[0], zs[1], params, config)

    return jax.lax.scan(body, init(params, config), (Z, Zmask))
