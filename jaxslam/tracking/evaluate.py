"""Scoring a filtered run against the truth: OSPA / GOSPA / cardinality per scan (vmapped)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam._types import Array, Bool, Float
from jaxslam.tracking.gmphd import PHDInfo
from jaxslam.tracking.metrics import gospa, ospa

__all__ = ["RunScore", "ospa_sequence", "evaluate_run"]


class RunScore(NamedTuple):
    """Per-scan scores (T,): OSPA (m), GOSPA (m), estimated and true cardinalities."""

    ospa: Float[Array, " T"]
    gospa: Float[Array, " T"]
    n_est: Float[Array, " T"]
    n_true: Float[Array, " T"]


def ospa_sequence(
    est: Float[Array, "T E n"],
    est_mask: Bool[Array, "T E"],
    truth: Float[Array, "T N n"],
    truth_mask: Bool[Array, "T N"],
    p: float = 1.0,
    c: float = 100.0,
) -> Float[Array, " T"]:
    """OSPA (order p, cut-off c, on positions [px, py]) of each scan."""
    f = lambda x, xm, y, ym: ospa(x[:, :2], xm, y[:, :2], ym, p, c).ospa  # noqa: E731
    return jax.vmap(f)(truth, truth_mask, est, est_mask)


def evaluate_run(
    info: PHDInfo,
    truth: Float[Array, "T N n"],
    truth_mask: Bool[Array, "T N"],
    p: float = 1.0,
    c: float = 100.0,
) -> RunScore:
    """OSPA, GOSPA (alpha = 2) and cardinalities of a run's extracted states per scan."""

    def one(x, xm, y, ym):
        return (
            ospa(x[:, :2], xm, y[:, :2], ym, p, c).ospa,
            gospa(x[:, :2], xm, y[:, :2], ym, p, c).gospa,
        )

    o, g = jax.vmap(one)(truth, truth_mask, info.estimates, info.estimate_mask)
    dtype = o.dtype
    return RunScore(o, g, info.n_estimates.astype(dtype), jnp.sum(truth_mask, axis=1).astype(dtype))
