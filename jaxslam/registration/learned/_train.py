"""Training PCRNet with optax: Adam, exponentially decayed learning rate, jit + vmap over a batch.

Each step draws a fresh batch of procedural pairs on the host (seeded by the seed, the training
stream and the step number), runs iterative PCRNet for ``train_iterations``
iterations, and minimises the registration loss between the moved source and the template
(Chamfer, or Sinkhorn EMD for small clouds), optionally plus a supervised pose term on the known
transform. Rotation error is tracked on a fixed held-out batch drawn from another key stream.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxslam._types import Array, Float
from jaxslam.errors import ConfigError
from jaxslam.registration.learned._data import PairConfig, RegistrationPair, make_pairs
from jaxslam.registration.learned._losses import chamfer_distance, sinkhorn_emd
from jaxslam.registration.learned._model import PCRNetConfig, PCRNetParams, init_params, iterative

__all__ = [
    "TrainConfig",
    "TrainResult",
    "pair_loss",
    "batch_loss",
    "rotation_error_deg",
    "translation_error",
    "train",
    "TRAIN_STREAM",
    "HELD_OUT_STREAM",
]

# key streams: training batches and held-out pairs never share a key
TRAIN_STREAM = 0
HELD_OUT_STREAM = 1

_LOSSES = ("chamfer", "emd")


@dataclass(frozen=True)
class TrainConfig:
    """Static training settings (reference PCRNet: 1,024 points, batch 32, lr 1e-3, decay 0.7).

    Attributes:
        steps: optimiser steps.
        batch_size: pairs per step.
        learning_rate: initial Adam learning rate.
        decay_rate: the learning rate is multiplied by this every ``decay_steps`` steps.
        decay_steps: steps per decay (staircase).
        train_iterations: PCRNet iterations unrolled in the loss (gradients flow through all).
        loss: ``"chamfer"`` or ``"emd"`` (Sinkhorn, for small clouds).
        emd_epsilon: Sinkhorn regularisation (squared length units) for ``loss="emd"``.
        pose_weight: weight of the supervised pose term
            ``|R - R_gt|_F^2 + translation_weight |t - t_gt|^2`` (0: unsupervised, the loss alone).
        translation_weight: weight of the translation inside the pose term (clouds scaled by
            ``1 / r`` put translations in units of ``r``: ``r^2`` weighs them in metres).
        pairs: how training pairs are made.
        eval_every: steps between held-out rotation-error measurements (0: only at the end).
        eval_pairs: size of the held-out batch.
    """

    steps: int = 2000
    batch_size: int = 32
    learning_rate: float = 1e-3
    decay_rate: float = 0.7
    decay_steps: int = 500
    train_iterations: int = 2
    loss: str = "chamfer"
    emd_epsilon: float = 0.01
    pose_weight: float = 1.0
    translation_weight: float = 1.0
    pairs: PairConfig = field(default_factory=PairConfig)
    eval_every: int = 100
    eval_pairs: int = 64

    def __post_init__(self):
        if self.loss not in _LOSSES:
            raise ConfigError(f"TrainConfig.loss must be one of {_LOSSES}, got {self.loss!r}")
        for name in ("steps", "batch_size", "decay_steps", "train_iterations", "eval_pairs"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not (
            self.learning_rate > 0
            and 0 < self.decay_rate <= 1
            and self.pose_weight >= 0
            and self.translation_weight >= 0
        ):
            raise ConfigError(
                "TrainConfig needs learning_rate > 0, 0 < decay_rate <= 1, pose_weight >= 0 and "
                f"translation_weight >= 0, got {self.learning_rate}, {self.decay_rate}, "
                f"{self.pose_weight}, {self.translation_weight}"
            )
        if self.eval_every < 0 or not self.emd_epsilon > 0:
            raise ConfigError("TrainConfig.eval_every must be >= 0 and emd_epsilon > 0")


class TrainResult(NamedTuple):
    """Output of :func:`train`.

    Attributes:
        params: trained weights.
        losses: (steps,) training loss per step.
        eval_steps: steps at which the held-out rotation error was measured (0 = before training).
        eval_rotation_errors_deg: mean held-out rotation error (iterative PCRNet) at those steps.
        seconds: wall time of the loop (including compilation).
        interrupted: training stopped early on request (``should_stop``); ``losses`` has the
            steps done.
    """

    params: PCRNetParams
    losses: np.ndarray
    eval_steps: np.ndarray
    eval_rotation_errors_deg: np.ndarray
    seconds: float
    interrupted: bool = False

    def summary(self) -> dict:
        """Figures of the run: first/last loss, held-out rotation error before and after."""
        tail = self.losses[-max(1, len(self.losses) // 10) :]
        return {
            "interrupted": bool(self.interrupted),
            "steps": int(len(self.losses)),
            "first_loss": float(self.losses[0]),
            "final_loss_mean_last_10pct": float(np.mean(tail)),
            "held_out_rot_err_deg_initial": float(self.eval_rotation_errors_deg[0]),
            "held_out_rot_err_deg_final": float(self.eval_rotation_errors_deg[-1]),
            "held_out_eval_steps": self.eval_steps.tolist(),
            "held_out_rot_err_deg": self.eval_rotation_errors_deg.tolist(),
            "seconds_including_compile": float(self.seconds),
        }


def rotation_error_deg(
    estimate: Float[Array, "... 4 4"], truth: Float[Array, "... 4 4"]
) -> Float[Array, "..."]:
    """Geodesic angle of ``R_truth^T R_estimate`` in degrees (4x4 matrices, leading axes allowed)."""
    R = jnp.swapaxes(truth[..., :3, :3], -1, -2) @ estimate[..., :3, :3]
    c = jnp.clip((jnp.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    return jnp.rad2deg(jnp.arccos(c))


def translation_error(
    estimate: Float[Array, "... 4 4"], truth: Float[Array, "... 4 4"]
) -> Float[Array, "..."]:
    """Euclidean distance between the translations (4x4 matrices)."""
    return jnp.linalg.norm(estimate[..., :3, 3] - truth[..., :3, 3], axis=-1)


def _move(T, p):
    return p @ T.rotation().as_matrix().T + T.translation()


def pair_loss(
    params: PCRNetParams, pair: RegistrationPair, model: PCRNetConfig, config: TrainConfig
) -> Float[Array, ""]:
    """Loss of one pair after ``config.train_iterations`` iterations of PCRNet."""
    est = iterative(params, pair.source, pair.template, model, iterations=config.train_iterations)
    moved = _move(est.transform, pair.source)
    if config.loss == "chamfer":
        loss = chamfer_distance(moved, pair.template)
    else:
        loss = sinkhorn_emd(moved, pair.template, config.emd_epsilon)
    if config.pose_weight > 0:
        dR = est.transform.rotation().as_matrix() - pair.transform[:3, :3]
        dt = est.transform.translation() - pair.transform[:3, 3]
        loss = loss + config.pose_weight * (
            jnp.sum(dR * dR) + config.translation_weight * jnp.sum(dt * dt)
        )
    return loss


def batch_loss(
    params: PCRNetParams, pairs: RegistrationPair, model: PCRNetConfig, config: TrainConfig
):
    """Mean :func:`pair_loss` over a leading batch axis."""
    return jnp.mean(jax.vmap(lambda p: pair_loss(params, p, model, config))(pairs))


def _optimizer(config: TrainConfig) -> optax.GradientTransformation:
    schedule = optax.exponential_decay(
        config.learning_rate, config.decay_steps, config.decay_rate, staircase=True
    )
    return optax.adam(schedule)


def train(
    seed: int,
    model: PCRNetConfig,
    config: TrainConfig = TrainConfig(),
    params: PCRNetParams | None = None,
    callback: Callable[[int, float], None] | None = None,
    dtype=np.float32,
    should_stop: Callable[[], bool] | None = None,
    sampler: Callable[[int], RegistrationPair] | None = None,
    held_out: RegistrationPair | None = None,
) -> TrainResult:
    """Train PCRNet on procedural pairs; ``callback(step, loss)`` is called after every step.

    Args:
        seed: initial weights, training batches and the held-out batch derive from it (on
            separate streams: no training batch is a held-out pair).
        model: network shape.
        config: training settings.
        params: weights to start from (fresh ones from ``key`` when None).
        callback: progress hook (host side), e.g. a progress bar's update.
        dtype: float dtype of weights and data.
        should_stop: asked after every step; when it returns True training ends there (the
            held-out error is measured on the weights reached) with ``interrupted=True``.
        sampler: ``sampler(step)`` returns the step's batch of ``config.batch_size`` pairs
            (default: procedural shapes, :func:`make_pairs` with ``config.pairs``), e.g. scan
            pairs of a simulated drive (:func:`scan_pair_sampler`).
        held_out: the fixed held-out batch (default: procedural pairs from the held-out stream).
    """
    import time

    if params is None:
        params = init_params(jax.random.PRNGKey(seed), model, dtype)
    opt = _optimizer(config)
    opt_state = opt.init(params)
    if held_out is None:
        held_out = make_pairs((seed, HELD_OUT_STREAM), config.eval_pairs, config.pairs, dtype)
    if sampler is None:

        def sampler(i):
            return make_pairs((seed, TRAIN_STREAM, i), config.batch_size, config.pairs, dtype)

    @jax.jit
    def step(params, opt_state, pairs):
        loss, grads = jax.value_and_grad(batch_loss)(params, pairs, model, config)
        updates, opt_state = opt.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    @jax.jit
    def held_out_error(params):
        est = jax.vmap(lambda s, t: iterative(params, s, t, model).transform.as_matrix())(
            held_out.source, held_out.template
        )
        return jnp.mean(rotation_error_deg(est, held_out.transform))

    t0 = time.perf_counter()
    losses = np.zeros(config.steps)
    eval_steps, eval_errs = [0], [float(held_out_error(params))]
    done = 0
    interrupted = False
    for i in range(config.steps):
        pairs = sampler(i)
        params, opt_state, loss = step(params, opt_state, pairs)
        losses[i] = float(loss)
        if callback is not None:
            callback(i + 1, losses[i])
        done = i + 1
        if (config.eval_every and done % config.eval_every == 0) or done == config.steps:
            if done != eval_steps[-1]:
                eval_steps.append(done)
                eval_errs.append(float(held_out_error(params)))
        if done < config.steps and should_stop is not None and should_stop():
            interrupted = True
            if done != eval_steps[-1]:
                eval_steps.append(done)
                eval_errs.append(float(held_out_error(params)))
            break
    return TrainResult(
        params,
        losses[:done],
        np.asarray(eval_steps),
        np.asarray(eval_errs),
        time.perf_counter() - t0,
        interrupted,
    )
