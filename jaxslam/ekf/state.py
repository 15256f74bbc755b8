"""EKF-SLAM configuration (static), parameters (differentiable leaves) and state pytrees."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxslam._types import Array, Bool, Float, Int
from jaxslam.ekf.models import MOTION_MODELS, AckermannGeometry
from jaxslam.errors import ConfigError

__all__ = ["EkfConfig", "EkfParams", "EkfState", "StepInfo", "init_state", "landmark_estimates"]


@dataclass(frozen=True)
class EkfConfig:
    """Structural choices of an EKF-SLAM filter (hashable: pass it as a static argument).

    Attributes:
        capacity: maximum number of landmarks (state size 3 + 2 * capacity).
        motion: "odometry" (u = [dx, dalpha]), "unicycle" (u = [v, omega, dt]) or
            "ackermann" (u = [v_encoder, steering, dt], the Victoria Park car).
        association: "indexed" (row k of a step's measurements is landmark k, slot k: the fast
            layout for known association, batch-friendly since no index depends on data),
            "known" (measurement ids name the landmarks; slots filled in order of first sight) or
            "nn" (unknown association: gated nearest neighbour in Mahalanobis distance).
        gate: individual-compatibility gate on z' Z^-1 z (chi-square, 2 DoF); ``inf`` disables it.
        new_landmark_threshold: ("nn") a measurement whose smallest Mahalanobis distance to the
            map exceeds this starts a new landmark; between ``gate`` and this it is discarded.
        init: "one" (at most one new landmark per step, as the classic course) or "all".
        joseph: Joseph-form covariance update (else the classic ``P - K Z K^T``).
        geometry: car geometry of the "ackermann" model.
        unroll: loop unroll factor of the per-measurement loop (speed knob, no effect on results).
        sparse_steps: skip padded measurement rows and measurement-free steps with ``lax.cond``
            (faster for single runs on real data with few measurements per step; keep False
            under ``vmap``, where ``cond`` becomes ``select`` and costs both branches). No effect
            on results.
        block: measurement updates per pass over P ("indexed" and "known" association): the
            updates stay sequential, but their rank-2 downdates are subtracted from P together
            (speed knob for batched runs, where each pass over the covariances is memory-bound;
            results equal up to rounding).
        linearization: "standard" (every Jacobian at the current estimate) or "fej", the
            first-estimates Jacobian EKF (Huang, Mourikis & Roumeliotis 2008): the motion
            Jacobian's heading column uses the difference of the propagated poses of this step
            and the last (``p_{k+1|k} - p_{k|k-1}``), the measurement Jacobians the robot's
            propagated pose of the step and each landmark's first estimate. The linearised
            system then keeps the three unobservable directions (global position and heading)
            unobservable, which the standard filter does not (it gains spurious information on
            them and becomes over-confident). Innovations, association and initialisation use
            the current estimate in both.
        tentative_steps, min_sightings: landmark management ("known" and "nn" association). A
            new landmark is tentative until ``min_sightings`` sightings (its initialisation and
            accepted updates) confirm it; one still tentative ``tentative_steps`` steps after its
            initialisation is removed and its slot freed for another (spurious detections no longer
            fill the capacity). ``tentative_steps=0`` (default) keeps every landmark. New
            landmarks take the first free slot (with no removal: the slots in order).
    """

    capacity: int = 36
    motion: str = "odometry"
    association: str = "known"
    gate: float = 9.0
    new_landmark_threshold: float = 13.8155  # chi2(2).ppf(0.999)
    init: str = "one"
    joseph: bool = True
    geometry: AckermannGeometry = field(default_factory=AckermannGeometry)
    unroll: int = 1
    sparse_steps: bool = False
    block: int = 1
    linearization: str = "standard"
    tentative_steps: int = 0
    min_sightings: int = 2

    def __post_init__(self):
        if not isinstance(self.capacity, (int, np.integer)) or self.capacity < 1:
            raise ConfigError(
                f"EkfConfig.capacity must be a positive integer, got {self.capacity!r}"
            )
        if self.motion not in MOTION_MODELS:
            raise ConfigError(
                f"EkfConfig.motion must be one of {sorted(MOTION_MODELS)}, got {self.motion!r}"
            )
        if self.association not in ("indexed", "known", "nn"):
            raise ConfigError(
                f"EkfConfig.association must be 'indexed', 'known' or 'nn', got {self.association!r}"
            )
        if not (self.gate > 0) or math.isnan(self.gate):
            raise ConfigError(f"EkfConfig.gate must be positive, got {self.gate!r}")
        if not (self.new_landmark_threshold > 0):
            raise ConfigError(
                f"EkfConfig.new_landmark_threshold must be positive, got {self.new_landmark_threshold!r}"
            )
        if self.init not in ("one", "all"):
            raise ConfigError(f"EkfConfig.init must be 'one' or 'all', got {self.init!r}")
        if self.unroll < 1:
            raise ConfigError(f"EkfConfig.unroll must be >= 1, got {self.unroll!r}")
        if not isinstance(self.block, (int, np.integer)) or self.block < 1:
            raise ConfigError(f"EkfConfig.block must be a positive integer, got {self.block!r}")
        if self.linearization not in ("standard", "fej"):
            raise ConfigError(
                f"EkfConfig.linearization must be 'standard' or 'fej', got {self.linearization!r}"
            )
        if self.tentative_steps < 0 or self.min_sightings < 1:
            raise ConfigError("EkfConfig: tentative_steps must be >= 0 and min_sightings >= 1")
        if self.tentative_steps > 0 and self.association == "indexed":
            raise ConfigError(
                "EkfConfig.tentative_steps needs association 'known' or 'nn' (indexed rows own their slots)"
            )
        if self.block > 1 and self.association == "nn":
            raise ConfigError(
                "EkfConfig.block > 1 needs association 'indexed' or 'known' ('nn' updates one at a time)"
            )

    @property
    def state_dim(self) -> int:
        return 3 + 2 * self.capacity

    @property
    def control_dim(self) -> int:
        return MOTION_MODELS[self.motion][1]

    @property
    def noise_dim(self) -> int:
        return MOTION_MODELS[self.motion][2]


class EkfParams(NamedTuple):
    """Noise parameters (array leaves: differentiable, tunable by gradient).

    Attributes:
        Q: (noise_dim, noise_dim) covariance of the control perturbation.
        S: (2, 2) covariance of a range-bearing measurement (m^2, rad^2).
    """

    Q: Float[Array, "nq nq"]
    S: Float[Array, "2 2"]

    @classmethod
    def from_std(cls, q, s, dtype=None) -> EkfParams:
        """Diagonal covariances from standard deviations; rejects non-positive or non-finite values."""
        q = np.asarray(q, dtype=np.float64)
        s = np.asarray(s, dtype=np.float64)
        for name, v, n in (("q", q, None), ("s", s, 2)):
            if v.ndim != 1 or (n is not None and v.shape[0] != n):
                raise ConfigError(
                    f"EkfParams.from_std: {name} must be a 1-D vector, got shape {v.shape}"
                )
            if not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ConfigError(
                    f"EkfParams.from_std: {name} must be finite and positive, got {v.tolist()}"
                )
        dtype = dtype or jnp.result_type(float)
        return cls(Q=jnp.diag(jnp.asarray(q**2, dtype)), S=jnp.diag(jnp.asarray(s**2, dtype)))

    @classmethod
    def from_log_std(cls, log_q, log_s) -> EkfParams:
        """Differentiable map from log standard deviations (for gradient tuning)."""
        return cls(Q=jnp.diag(jnp.exp(2 * log_q)), S=jnp.diag(jnp.exp(2 * log_s)))


class EkfState(NamedTuple):
    """Carried state of the filter (fixed capacity).

    Attributes:
        x: (3 + 2C,) mean: robot pose then landmark slots.
        P: (3 + 2C, 3 + 2C) covariance; rows/columns of empty slots are zero.
        mask: (C,) which slots hold a landmark.
        ids: (C,) landmark id held by each slot (-1 when empty or unknown association).
        n: () number of landmarks in the map (slots are filled in order).
        first: (C, 2) each landmark's first estimate (at its initialisation), the linearisation
            point of ``linearization="fej"``.
        prior: (3,) the robot pose after the last prediction (before that step's updates).
        seen: (C,) sightings of each landmark (initialisation + accepted updates).
        born: (C,) step at which each landmark was initialised.
        step: () steps run so far.
    """

    x: Float[Array, " n"]
    P: Float[Array, "n n"]
    mask: Bool[Array, " C"]
    ids: Int[Array, " C"]
    n: Int[Array, ""]
    first: Float[Array, "C 2"]
    prior: Float[Array, " 3"]
    seen: Int[Array, " C"]
    born: Int[Array, " C"]
    step: Int[Array, ""]


class UpdateStats(NamedTuple):
    """Sums over one step's updates (:func:`jaxslam.ekf.update`).

    Attributes:
        nis: sum of z' Z^-1 z over the accepted updates.
        nll: negative log-likelihood of the accepted innovations.
        n_associated: measurements used in updates.
        n_rejected: measurements of mapped landmarks rejected by the gate (or ambiguous for "nn").
    """

    nis: Float[Array, ""]
    nll: Float[Array, ""]
    n_associated: Int[Array, ""]
    n_rejected: Int[Array, ""]


class UpdateResult(NamedTuple):
    """:func:`jaxslam.ekf.update`'s result.

    Attributes:
        state: the updated state.
        new: (K,) measurements that should start a new landmark (unmapped id for "known"; for
            "nn", farther than ``new_landmark_threshold`` from every mapped landmark).
        stats: :class:`UpdateStats`.
    """

    state: EkfState
    new: Bool[Array, " K"]
    stats: UpdateStats


class InitResult(NamedTuple):
    """:func:`jaxslam.ekf.initialize`'s result.

    Attributes:
        state: the state with the new landmarks.
        n_added: landmarks added.
        n_overflow: candidates dropped because the map is full.
    """

    state: EkfState
    n_added: Int[Array, ""]
    n_overflow: Int[Array, ""]


class StepInfo(NamedTuple):
    """Per-step diagnostics (not carried).

    Attributes:
        nis: sum of z' Z^-1 z over the accepted updates of the step.
        nll: negative log-likelihood of the accepted innovations.
        n_assoc: number of measurements used in updates.
        n_rejected: measurements of mapped landmarks rejected by the gate (or ambiguous for "nn").
        n_new: landmarks added.
        n_overflow: new landmarks that did not fit in the capacity (never silent).
        nees: robot NEES against ``truth`` when given, else NaN.
        pose: (3,) robot pose estimate after the step.
        pose_cov: (3, 3) its covariance.
        n_removed: tentative landmarks removed at this step (``EkfConfig.tentative_steps``).
    """

    nis: Float[Array, ""]
    nll: Float[Array, ""]
    n_assoc: Int[Array, ""]
    n_rejected: Int[Array, ""]
    n_new: Int[Array, ""]
    n_overflow: Int[Array, ""]
    nees: Float[Array, ""]
    pose: Float[Array, "3"]
    pose_cov: Float[Array, "3 3"]
    n_removed: Int[Array, ""]


def init_state(pose0, capacity: int, pose_cov=None, dtype=None) -> EkfState:
    """Initial state: robot at ``pose0`` with covariance ``pose_cov`` (zeros: known start), empty map.

    The dtype follows ``pose0`` unless ``dtype`` is given.
    """
    pose0 = jnp.asarray(pose0, dtype=dtype)
    if pose0.shape != (3,):
        raise ConfigError(f"init_state: pose0 must have shape (3,), got {pose0.shape}")
    if capacity < 1:
        raise ConfigError(f"init_state: capacity must be >= 1, got {capacity}")
    n = 3 + 2 * capacity
    x = jnp.zeros(n, pose0.dtype).at[:3].set(pose0)
    P = jnp.zeros((n, n), pose0.dtype)
    if pose_cov is not None:
        P = P.at[:3, :3].set(jnp.asarray(pose_cov, pose0.dtype))
    return EkfState(
        x=x,
        P=P,
        mask=jnp.zeros(capacity, bool),
        ids=jnp.full(capacity, -1, jnp.int32),
        n=jnp.zeros((), jnp.int32),
        first=jnp.zeros((capacity, 2), pose0.dtype),
        prior=pose0,
        seen=jnp.zeros(capacity, jnp.int32),
        born=jnp.zeros(capacity, jnp.int32),
        step=jnp.zeros((), jnp.int32),
    )


def landmark_estimates(
    state: EkfState,
) -> tuple[Float[Array, "C 2"], Float[Array, "C 2 2"], Bool[Array, " C"]]:
    """Landmark means (C, 2), their 2x2 marginal covariances and the slot mask."""
    C = state.mask.shape[-1]
    lm = state.x[..., 3:].reshape(state.x.shape[:-1] + (C, 2))
    Pl = state.P[..., 3:, 3:].reshape(state.P.shape[:-2] + (C, 2, C, 2))
    idx = jnp.arange(C)
    covs = Pl[..., idx, :, idx, :]
    if covs.ndim > 3:  # batched: advanced indexing moved the slot axis first
        covs = jnp.moveaxis(covs, 0, -3)
    return lm, covs, state.mask
