"""Long runs stay bounded: the covariance of a 100,000-step EKF-SLAM run (float64) is still
symmetric positive semidefinite, to rounding, and the map stays where it was (landmark errors
measured 0.16 m at most after 10,000 steps, 0.30 m after 100,000). The covariance does not stay
consistent: the landmarks' NEES grows with the run (median near 30 after 10,000 steps, ~400 after
100,000), the standard EKF-SLAM's known over-confidence in the unobservable heading."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, landmark_estimates, run
from jaxslam.sim.worlds import CloisterScenario, simulate


def _long_run(steps: int):
    # 20 landmarks, a 2.5 m sensor: about 4 updates per step, landmarks leave and re-enter view
    sc = CloisterScenario(steps=steps, world=(-4.0, 4.0, -4.0, 4.0, 5), max_range=2.5)
    cfg = EkfConfig(capacity=20, association="indexed")
    params = EkfParams.from_std(sc.q, sc.s)
    sim = jax.jit(lambda k: simulate(k, sc, jnp.float64))(
        jax.random.PRNGKey(0)
    )  # x64: tests/conftest.py
    st, info = jax.jit(lambda s, c, m: run(s, c, m, params, cfg))(
        init_state(jnp.asarray(sc.start, jnp.float64), 20),
        sim.controls,
        Measurements(sim.z, sim.ids, sim.mask),
    )
    lm, covs, mask = (np.asarray(a) for a in landmark_estimates(st))
    return (
        np.asarray(st.P),
        np.asarray(info.nll),
        lm,
        covs,
        mask,
        np.asarray(sim.landmarks),
        np.asarray(st.ids),
    )


def _check(steps: int):
    P, nll, lm, covs, mask, true_lm, ids = _long_run(steps)
    assert np.all(np.isfinite(P)) and np.all(np.isfinite(nll))
    assert np.array_equal(P, P.T)  # symmetric by construction (the update is a symmetric downdate)
    eig = np.linalg.eigvalsh(P)
    assert eig.min() >= -1e-12 * eig.max()  # PSD to rounding (unseen slots give exact zeros)
    assert mask.sum() >= 16
    err = np.linalg.norm(lm[mask] - true_lm[ids[mask]], axis=1)
    print(f"{steps} steps: landmark errors max {err.max():.3f} m, median {np.median(err):.3f} m")
    assert err.max() < 0.5


def test_ten_thousand_steps_keep_the_covariance_psd():
    _check(10_000)


@pytest.mark.slow
def test_hundred_thousand_steps_keep_the_covariance_psd():
    """The same check over 100,000 steps (about a minute here; the 10,000-step test covers the
    same behaviour in the default suite). Measured: min eigenvalue -2e-19 against a largest of
    8.9e-3. In float32 the covariance form does not keep it: min eigenvalue -0.02 at the end and
    a non-finite likelihood from step 82,910 (its smallest eigenvalues fall below float32's
    resolution of the largest); long runs need float64."""
    _check(100_000)
