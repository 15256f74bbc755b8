"""The batched NumPy EKF-SLAM anchor equals the per-run NumPy loop and jaxslam on the same draws."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.baselines.ekf_numpy import run_ekf
from benchmarks.baselines.ekf_numpy_batched import run_ekf_batched, run_ekf_batched_chunks
from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
from jaxslam.sim.worlds import CloisterScenario, simulate

SC = CloisterScenario(steps=30)
PARAMS = EkfParams.from_std(SC.q, SC.s)
R = 4


@pytest.fixture(scope="module")
def sims():
    """Four runs; a third of the measurements dropped, differently in every run, so that the
    batch's runs differ in which updates and initialisations they make."""
    s = jax.tree.map(
        np.asarray, jax.vmap(lambda k: simulate(k, SC))(jax.random.split(jax.random.PRNGKey(11), R))
    )
    drop = np.random.default_rng(0).random(s.mask.shape) < 1 / 3
    return s._replace(mask=s.mask & ~drop)


def _ours(sims, cfg):
    st0 = init_state(jnp.asarray(SC.start), cfg.capacity)

    def one(c, z, ids, m, tr):
        return run(st0, c, Measurements(z, ids, m), PARAMS, cfg, tr)

    return jax.vmap(one)(
        *(jnp.asarray(a) for a in (sims.controls, sims.z, sims.ids, sims.mask, sims.truth))
    )


@pytest.mark.parametrize(
    "cfg",
    [
        EkfConfig(capacity=36, association="indexed", init="one", joseph=True, block=2, gate=2.0),
        EkfConfig(capacity=36, association="known", init="all", joseph=False, gate=2.0),
    ],
    ids=["indexed-one-joseph-block2", "known-all-classic"],
)
def test_batched_numpy_equals_loop_and_ours(sims, cfg):
    Q, S = np.asarray(PARAMS.Q), np.asarray(PARAMS.S)
    kw = dict(gate=cfg.gate, init=cfg.init, joseph=cfg.joseph)
    b = run_ekf_batched(
        np.asarray(SC.start), sims.controls, sims.z, sims.mask, Q, S, truth=sims.truth, **kw
    )
    st, info = _ours(sims, cfg)
    # the gate is tight, so the runs reject different updates: the batch's masks matter
    rejected = np.asarray(info.n_rejected).sum(axis=1)
    assert rejected.min() > 10 and len(set(rejected.tolist())) > 1
    for r in range(R):
        loop = run_ekf(
            np.asarray(SC.start),
            sims.controls[r],
            sims.z[r],
            sims.mask[r],
            Q,
            S,
            truth=sims.truth[r],
            **kw,
        )
        for key in ("x", "P", "nis"):
            np.testing.assert_allclose(
                b[key][r], loop[key], rtol=0, atol=1e-9, err_msg=f"run {r} {key}"
            )
        for key in ("n_assoc", "n_new", "mapped"):
            np.testing.assert_array_equal(b[key][r], loop[key], err_msg=f"run {r} {key}")
        np.testing.assert_array_equal(np.isnan(b["nees"][r]), np.isnan(loop["nees"]))
    # ours puts landmarks in slots in order of first sight ("known"; "indexed": slot k is landmark
    # k): compare the state through the slot -> landmark map
    ids = np.asarray(st.ids)
    for r in range(R):
        slots = np.flatnonzero(ids[r] >= 0)
        np.testing.assert_array_equal(np.sort(ids[r][slots]), np.flatnonzero(b["mapped"][r]))
        ours_i = np.concatenate([[0, 1, 2], (3 + 2 * slots[:, None] + np.arange(2)).ravel()])
        ref_i = np.concatenate([[0, 1, 2], (3 + 2 * ids[r][slots][:, None] + np.arange(2)).ravel()])
        np.testing.assert_allclose(np.asarray(st.x[r])[ours_i], b["x"][r][ref_i], rtol=0, atol=1e-9)
        np.testing.assert_allclose(
            np.asarray(st.P[r])[np.ix_(ours_i, ours_i)],
            b["P"][r][np.ix_(ref_i, ref_i)],
            rtol=0,
            atol=1e-9,
        )
    np.testing.assert_array_equal(np.asarray(info.n_assoc), b["n_assoc"])
    np.testing.assert_allclose(np.asarray(info.nis), b["nis"], rtol=1e-9, atol=1e-9)
    nees = np.asarray(info.nees)
    ok = np.isfinite(nees)
    assert ok[:, 5:].all()
    np.testing.assert_allclose(nees[ok], b["nees"][ok], rtol=1e-7)


def test_chunks_equal_one_batch(sims):
    Q, S = np.asarray(PARAMS.Q), np.asarray(PARAMS.S)
    args = (np.asarray(SC.start), sims.controls[:, :8], sims.z[:, :8], sims.mask[:, :8], Q, S)
    whole = run_ekf_batched(*args, truth=sims.truth[:, :8])
    parts = run_ekf_batched_chunks(*args, batch_size=3, truth=sims.truth[:, :8])
    for key in ("x", "P", "nis", "n_assoc", "nees"):
        np.testing.assert_allclose(parts[key], whole[key], rtol=0, atol=1e-12, equal_nan=True)
