"""Shared, module-compiled fixtures for the tracking tests (compile once, reuse)."""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import pytest

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


@pytest.fixture(scope="session")
def vo_ma():
    """Vo & Ma model (float64), truth, one simulated run, and the jitted point step."""
    from jaxslam.sim.tracking import MeasurementConfig, vo_ma_truth
    from jaxslam.tracking import PHDConfig, gmphd

    from ._helpers import simulate

    params = gmphd.vo_ma_params(dtype=jnp.float64)
    truth, alive = vo_ma_truth(100, jnp.float64)
    mcfg = MeasurementConfig(max_measurements=80)
    sc = simulate(jax.random.PRNGKey(1), truth, alive, params, config=mcfg)
    step = jax.jit(gmphd.step, static_argnames="config")
    return dict(
        params=params,
        truth=truth,
        alive=alive,
        sc=sc,
        step=step,
        mcfg=mcfg,
        config=PHDConfig(use_spawn=False, max_merged_weight=1.0),
        config_spawn=PHDConfig(),
    )
