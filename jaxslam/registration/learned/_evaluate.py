"""Evaluation of PCRNet against ICP: the table of the PCRNet paper and its reference repository.

For each pair: identity (the initial misalignment), ICP from the identity, single-pass PCRNet,
iterative PCRNet, and iterative PCRNet followed by ICP. Rotation error is the geodesic angle in
degrees, translation error the Euclidean distance (unit-sphere clouds), and a registration
succeeds at (a deg, b) when both errors are below the thresholds.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import jaxlie
import numpy as np

from jaxslam.registration import BruteForce, Cloud, ICPConfig, icp_batch
from jaxslam.registration.learned._data import PairConfig, RegistrationPair, cloud_pairs, make_pairs
from jaxslam.registration.learned._model import PCRNetConfig, PCRNetParams, iterative
from jaxslam.registration.learned._train import (
    HELD_OUT_STREAM,
    rotation_error_deg,
    translation_error,
)

__all__ = [
    "METHODS",
    "THRESHOLDS",
    "EVAL_STREAM",
    "icp_baseline_config",
    "MethodErrors",
    "RegistrationTable",
    "PCRNetEvaluation",
    "register_pairs",
    "evaluate_pairs",
    "evaluate_pcrnet",
]

METHODS = ("identity", "icp", "pcrnet_single", "pcrnet", "pcrnet_icp")
THRESHOLDS = ((5.0, 0.05), (10.0, 0.1), (20.0, 0.2))
# evaluation pairs come from their own stream: never a training batch nor the training monitor
EVAL_STREAM = HELD_OUT_STREAM + 1


def icp_baseline_config(max_iterations: int = 50) -> ICPConfig:
    """Point-to-point ICP with exact neighbours and no distance rejection on unit-sphere clouds
    (the classic ICP of the PCRNet comparison)."""
    return ICPConfig(
        method="p2p",
        search=BruteForce(),
        normal_search=None,
        max_correspondence_distance=4.0,
        max_iterations=max_iterations,
    )


@dataclass(frozen=True)
class MethodErrors:
    """Per-pair errors of one method: rotation (degrees) and translation (cloud units)."""

    rotation_deg: np.ndarray
    translation: np.ndarray

    def success_rate(self, max_rotation_deg: float, max_translation: float) -> float:
        ok = (self.rotation_deg < max_rotation_deg) & (self.translation < max_translation)
        return float(np.mean(ok))


def _key(deg: float, t: float) -> str:
    return f"{deg:g}deg_{t:g}"


@dataclass(frozen=True)
class RegistrationTable:
    """Errors of every method on one set of pairs."""

    dataset: str
    errors: dict[str, MethodErrors]

    @property
    def count(self) -> int:
        return len(next(iter(self.errors.values())).rotation_deg)

    def summary(self) -> dict[str, Any]:
        """Flat dict: ``{method}_rot_err_deg``, ``{method}_trans_err`` (means),
        ``{method}_success_{deg}deg_{t}`` for every threshold, and ``pairs``."""
        out: dict[str, Any] = {"pairs": self.count}
        for m, e in self.errors.items():
            out[f"{m}_rot_err_deg"] = float(np.mean(e.rotation_deg))
            out[f"{m}_rot_err_median_deg"] = float(np.median(e.rotation_deg))
            out[f"{m}_trans_err"] = float(np.mean(e.translation))
            for deg, t in THRESHOLDS:
                out[f"{m}_success_{_key(deg, t)}"] = e.success_rate(deg, t)
        return out

    def rows(self) -> list[str]:
        """The table as text lines (a header and one line per method)."""
        head = f"{'method':<14} {'rot err deg':>11} {'trans err':>9} " + " ".join(
            f"{'ok ' + _key(d, t):>14}" for d, t in THRESHOLDS
        )
        lines = [f"{self.dataset} ({self.count} pairs)", head]
        for m, e in self.errors.items():
            rates = " ".join(f"{100 * e.success_rate(d, t):13.1f}%" for d, t in THRESHOLDS)
            lines.append(
                f"{m:<14} {np.mean(e.rotation_deg):11.2f} {np.mean(e.translation):9.4f} {rates}"
            )
        return lines


@dataclass(frozen=True)
class PCRNetEvaluation:
    """Tables of every dataset (the first is the held-out synthetic set)."""

    tables: tuple[RegistrationTable, ...]
    settings: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The first table's keys at top level (``pcrnet_rot_err_deg``, ``icp_rot_err_deg``,
        ``pcrnet_icp_rot_err_deg``, ``identity_rot_err_deg``, ...), every table under
        ``datasets``, and the goal check (PCRNet + ICP >= 95 % at 5 deg where ICP <= 70 %)."""
        first = self.tables[0].summary()
        ok = "success_5deg_0.05"
        out = dict(first)
        out["datasets"] = {t.dataset: t.summary() for t in self.tables}
        out["goal_icp_success_5deg"] = first[f"icp_{ok}"]
        out["goal_pcrnet_icp_success_5deg"] = first[f"pcrnet_icp_{ok}"]
        out["goal_met"] = bool(first[f"pcrnet_icp_{ok}"] >= 0.95 and first[f"icp_{ok}"] <= 0.70)
        out["settings"] = dict(self.settings)
        return out

    def rows(self) -> list[str]:
        return [line for t in self.tables for line in t.rows() + [""]]


def _se3_batch(T: np.ndarray) -> jaxlie.SE3:
    return jax.vmap(jaxlie.SE3.from_matrix)(jnp.asarray(T))


def register_pairs(
    params: PCRNetParams,
    model: PCRNetConfig,
    pairs: RegistrationPair,
    icp_config: ICPConfig | None = None,
) -> dict[str, np.ndarray]:
    """Estimated ``T_template_source`` (B, 4, 4) of every method in :data:`METHODS`."""
    icp_config = icp_baseline_config() if icp_config is None else icp_config
    src = jnp.asarray(pairs.source)
    tpl = jnp.asarray(pairs.template)
    B, N, _ = src.shape
    mask = jnp.ones((B, N), bool)
    mask_t = jnp.ones(tpl.shape[:2], bool)
    single, full = _networks(params, model, src, tpl)
    icp_fn = _icp_fn(icp_config)
    ident = np.tile(np.eye(4, dtype=src.dtype), (B, 1, 1))
    icp0 = icp_fn(src, mask, tpl, mask_t, _se3_batch(ident).parameters())
    icp1 = icp_fn(src, mask, tpl, mask_t, _se3_batch(full).parameters())
    return {
        "identity": ident,
        "icp": np.asarray(icp0),
        "pcrnet_single": np.asarray(single),
        "pcrnet": np.asarray(full),
        "pcrnet_icp": np.asarray(icp1),
    }


@functools.partial(jax.jit, static_argnames="model")
def _networks(params, model, src, tpl):
    def one(s, t):
        single = iterative(params, s, t, model, iterations=1).transform.as_matrix()
        return single, iterative(params, s, t, model).transform.as_matrix()

    return jax.vmap(one)(src, tpl)


@functools.lru_cache(maxsize=8)
def _icp_fn(config: ICPConfig):
    # one compiled function per config (and shape), reused across datasets and calls
    @jax.jit
    def run(src, mask, tpl, mask_t, inits):
        res = icp_batch(
            Cloud(src, mask), Cloud(tpl, mask_t), jaxlie.SE3(inits), config, stages=None
        )
        return res.transform.as_matrix()

    return run


def evaluate_pairs(
    params: PCRNetParams,
    model: PCRNetConfig,
    pairs: RegistrationPair,
    dataset: str = "synthetic",
    icp_config: ICPConfig | None = None,
) -> RegistrationTable:
    """Errors of every method on ``pairs`` (ground truth ``pairs.transform``)."""
    est = register_pairs(params, model, pairs, icp_config)
    truth = np.asarray(pairs.transform, np.float64)
    errors = {
        m: MethodErrors(
            np.asarray(rotation_error_deg(np.asarray(T, np.float64), truth)),
            np.asarray(translation_error(np.asarray(T, np.float64), truth)),
        )
        for m, T in est.items()
    }
    return RegistrationTable(dataset, errors)


def evaluate_pcrnet(
    params: PCRNetParams,
    model: PCRNetConfig,
    *,
    seed: int = 0,
    synthetic_pairs: int = 256,
    pair_config: PairConfig = PairConfig(),
    clouds: dict[str, np.ndarray] | None = None,
    cloud_pairs_count: int = 64,
    icp_config: ICPConfig | None = None,
    dtype=np.float32,
) -> PCRNetEvaluation:
    """The comparison on held-out synthetic pairs and on given real clouds.

    Args:
        params, model: the network.
        seed: seed of the evaluation pairs (on :data:`EVAL_STREAM`, apart from training).
        synthetic_pairs: number of procedural pairs.
        pair_config: how pairs are made (the same ranges as training by default).
        clouds: name -> (M, 3) real cloud, each normalised into the unit sphere here; each gives
            ``cloud_pairs_count`` pairs with random known transforms.
        icp_config: ICP for the baseline and the refinement (:func:`icp_baseline_config`).
    """
    from jaxslam.registration.learned._data import normalise_cloud

    tables = [
        evaluate_pairs(
            params,
            model,
            make_pairs((seed, EVAL_STREAM), synthetic_pairs, pair_config, dtype),
            "synthetic",
            icp_config,
        )
    ]
    for j, (name, cloud) in enumerate((clouds or {}).items()):
        pairs = cloud_pairs(
            (seed, EVAL_STREAM, j + 1),
            normalise_cloud(cloud),
            cloud_pairs_count,
            pair_config,
            dtype,
        )
        tables.append(evaluate_pairs(params, model, pairs, name, icp_config))
    settings = {
        "seed": seed,
        "num_points": pair_config.num_points,
        "max_angle_deg": pair_config.max_angle_deg,
        "max_translation": pair_config.max_translation,
        "noise": pair_config.noise,
        "iterations": model.iterations,
        "point_widths": list(model.point_widths),
        "head_widths": list(model.head_widths),
    }
    return PCRNetEvaluation(tuple(tables), settings)
