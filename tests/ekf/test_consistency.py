"""The first-estimates Jacobian EKF (``EkfConfig(linearization="fej")``): equal to the standard
filter wherever their linearisation points coincide, different where they do not, consistent
(NEES in the chi-square band) where the standard filter is over-confident, and it composes with
``vmap`` and ``grad``."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
from jaxslam.errors import ConfigError
from jaxslam.pipelines.ekf_slam import default_config, monte_carlo, nees_in_band_fraction
from jaxslam.sim.worlds import CloisterScenario, simulate

SC = CloisterScenario()
PARAMS = EkfParams.from_std(SC.q, SC.s)
STD = default_config(SC)
FEJ = dataclasses.replace(STD, linearization="fej")
# the single-run tests add all of a step's new landmarks at once (two compiled programs in all)
STD_ALL, FEJ_ALL = (dataclasses.replace(c, init="all") for c in (STD, FEJ))


@pytest.fixture(scope="module")
def sim():
    return jax.tree.map(np.asarray, simulate(jax.random.PRNGKey(3), SC))


def _run(sim, cfg, mask=None, params=PARAMS):
    st0 = init_state(jnp.asarray(SC.start), cfg.capacity)
    m = sim.mask if mask is None else mask
    meas = Measurements(jnp.asarray(sim.z), jnp.asarray(sim.ids), jnp.asarray(m))
    return run(st0, jnp.asarray(sim.controls), meas, params, cfg, jnp.asarray(sim.truth))


def test_equal_where_the_linearisation_points_coincide(sim):
    # only predictions: the last prior is the current estimate
    none = np.zeros_like(sim.mask)
    a, b = _run(sim, STD_ALL, none), _run(sim, FEJ_ALL, none)
    np.testing.assert_allclose(b[0].P, a[0].P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[0].x, a[0].x, rtol=0, atol=1e-12)
    # every landmark seen once, at its initialisation (all of a step's new ones at once): no
    # update, so no Jacobian differs either
    first = sim.mask & (np.cumsum(sim.mask, axis=0) == 1)
    a, b = _run(sim, STD_ALL, first), _run(sim, FEJ_ALL, first)
    assert int(a[0].n) > 20
    np.testing.assert_allclose(b[0].P, a[0].P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b[0].x, a[0].x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        b[0].first, a[0].x[3:].reshape(-1, 2) * a[0].mask[:, None], atol=1e-12
    )
    # with re-observations they differ (the test above is not vacuous)
    a, b = _run(sim, STD_ALL), _run(sim, FEJ_ALL)
    assert np.abs(np.asarray(b[1].pose_cov) - np.asarray(a[1].pose_cov)).max() > 1e-6


def test_fej_is_consistent_where_the_standard_filter_is_not():
    """NEES of the robot pose averaged over 40 runs, inside the 95 % band on most steps (measured
    over 100 runs: FEJ 0.98 of the steps, mean NEES 2.77; standard 0.37, mean NEES 3.93)."""
    key = jax.random.PRNGKey(7)
    f_std = nees_in_band_fraction(monte_carlo(key, 40, PARAMS, SC, STD).nees)
    f_fej = nees_in_band_fraction(monte_carlo(key, 40, PARAMS, SC, FEJ).nees)
    print(f"in band: standard {f_std[0]:.2f}, FEJ {f_fej[0]:.2f}")
    assert f_fej[0] >= 0.8
    assert f_std[0] <= 0.6
    assert np.nanmean(f_fej[1]) < np.nanmean(f_std[1])  # the standard filter is over-confident


def test_fej_composes_with_grad_and_rejects_unknown_names(sim):
    def nll(log_s):
        p = EkfParams(PARAMS.Q, jnp.diag(jnp.exp(2 * log_s)))
        return jnp.sum(_run(sim, FEJ_ALL, params=p)[1].nll)

    log_s = jnp.log(jnp.asarray(SC.s))
    g = jax.jacfwd(nll)(log_s)  # forward mode: compiles faster than reverse through the scan
    # the directional derivative along (1, -2) by central differences (the forward run compiled
    # once above)
    d, eps = jnp.asarray([1.0, -2.0]), 1e-5
    fd = (nll(log_s + eps * d) - nll(log_s - eps * d)) / (2 * eps)
    np.testing.assert_allclose(float(g @ d), float(fd), rtol=1e-4)
    assert np.all(np.abs(np.asarray(g)) > 0)
    with pytest.raises(ConfigError, match="linearization"):
        EkfConfig(linearization="oc")
