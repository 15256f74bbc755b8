"""EKF-SLAM kernels against the independent NumPy implementation of the course algorithm."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.baselines.ekf_numpy import run_ekf
from jaxslam.diagnostics import CompileCounter
from jaxslam.ekf import EkfConfig, EkfParams, Measurements, init_state, run
from jaxslam.errors import ConfigError
from jaxslam.sim.worlds import CloisterScenario, simulate

SC = CloisterScenario()
PARAMS = EkfParams.from_std(SC.q, SC.s)


@pytest.fixture(scope="module")
def sim():
    return jax.tree.map(np.asarray, simulate(jax.random.PRNGKey(3), SC))


def _run(sim, cfg, params=PARAMS, dtype=jnp.float64):
    st0 = init_state(jnp.asarray(SC.start, dtype), cfg.capacity)
    meas = Measurements(jnp.asarray(sim.z, dtype), jnp.asarray(sim.ids), jnp.asarray(sim.mask))
    return run(
        st0, jnp.asarray(sim.controls, dtype), meas, params, cfg, jnp.asarray(sim.truth, dtype)
    )


@pytest.mark.parametrize(
    "cfg",
    [
        EkfConfig(capacity=36, association="indexed", init="one", joseph=True),
        EkfConfig(capacity=36, association="known", init="all", joseph=False),
        EkfConfig(capacity=36, association="indexed", init="one", joseph=True, block=2),
        EkfConfig(capacity=36, association="known", init="all", joseph=False, block=5),
    ],
    ids=[
        "indexed-one-joseph",
        "known-all-classic",
        "indexed-one-joseph-block2",
        "known-all-classic-block5",
    ],
)
def test_equals_numpy_course_filter(sim, cfg):
    st, info = _run(sim, cfg)
    ref = run_ekf(
        np.asarray(SC.start),
        sim.controls,
        sim.z,
        sim.mask,
        np.asarray(PARAMS.Q),
        np.asarray(PARAMS.S),
        gate=cfg.gate,
        init=cfg.init,
        joseph=cfg.joseph,
        truth=sim.truth,
    )
    # same slot layout: with every landmark visible from the start, landmark k is added at step k
    # ("one") or all at step 0 in id order ("all"), so slot k holds landmark k in both
    np.testing.assert_array_equal(np.asarray(st.ids), np.arange(36))
    np.testing.assert_allclose(np.asarray(st.x), ref["x"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(st.P), ref["P"], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(info.n_assoc), ref["n_assoc"])
    np.testing.assert_array_equal(np.asarray(info.n_new), ref["n_new"])
    np.testing.assert_allclose(np.asarray(info.nis), ref["nis"], rtol=1e-7, atol=1e-9)
    nees = np.asarray(info.nees)
    np.testing.assert_array_equal(np.isnan(nees), np.isnan(ref["nees"]))
    ok = ~np.isnan(nees)
    np.testing.assert_allclose(nees[ok], ref["nees"][ok], rtol=1e-6)
    # and the filter works: the map is close to the truth
    lm = np.asarray(st.x[3:]).reshape(36, 2)
    assert np.sqrt(np.mean(np.sum((lm - sim.landmarks) ** 2, -1))) < 0.3


def test_float32_follows_input(sim):
    cfg = EkfConfig(capacity=36, association="indexed")
    p32 = EkfParams(PARAMS.Q.astype(jnp.float32), PARAMS.S.astype(jnp.float32))
    st32, info32 = _run(sim, cfg, p32, jnp.float32)
    st64, _ = _run(sim, cfg)
    assert (
        st32.x.dtype == jnp.float32
        and st32.P.dtype == jnp.float32
        and info32.nis.dtype == jnp.float32
    )
    assert np.isfinite(np.asarray(st32.P)).all()
    np.testing.assert_allclose(np.asarray(st32.x), np.asarray(st64.x), atol=5e-3)


def test_no_recompile_for_new_values(sim):
    cfg = EkfConfig(capacity=36, association="indexed")
    _run(sim, cfg)
    sim2 = jax.tree.map(np.asarray, simulate(jax.random.PRNGKey(11), SC))
    p2 = EkfParams.from_std(np.array(SC.q) * 2, SC.s)
    with CompileCounter() as c:
        _run(sim2, cfg, p2)
    assert c.count == 0
    with CompileCounter() as c:  # the counter can fail: a new static config compiles again
        _run(sim2, EkfConfig(capacity=36, association="indexed", gate=12.0), p2)
    assert c.count >= 1


def test_vmap_equals_loop(sim):
    cfg = EkfConfig(capacity=36, association="indexed")
    sims = jax.vmap(lambda k: simulate(k, SC))(jax.random.split(jax.random.PRNGKey(5), 2))
    st0 = init_state(jnp.asarray(SC.start), 36)

    def one(s):
        st, info = run(st0, s.controls, Measurements(s.z, s.ids, s.mask), PARAMS, cfg, s.truth)
        return st.x, info.nis

    xb, nisb = jax.jit(jax.vmap(one))(sims)
    for i in range(2):
        x, nis = one(jax.tree.map(lambda a, i=i: a[i], sims))
        np.testing.assert_allclose(xb[i], x, atol=1e-10)
        np.testing.assert_allclose(nisb[i], nis, atol=1e-8)


def test_capacity_overflow_is_counted(sim):
    cfg = EkfConfig(capacity=10, association="known", init="all")
    st0 = init_state(jnp.asarray(SC.start), 10)
    meas = Measurements(jnp.asarray(sim.z[:5]), jnp.asarray(sim.ids[:5]), jnp.asarray(sim.mask[:5]))
    st, info = run(st0, jnp.asarray(sim.controls[:5]), meas, PARAMS, cfg)
    assert int(st.n) == 10
    np.testing.assert_array_equal(np.asarray(st.ids), np.arange(10))
    # step 0: 10 added, 26 refused; later steps: the 26 unmapped landmarks are refused again
    np.testing.assert_array_equal(np.asarray(info.n_new), [10, 0, 0, 0, 0])
    np.testing.assert_array_equal(np.asarray(info.n_overflow), [26, 26, 26, 26, 26])


def test_outlier_is_gated_out(sim):
    cfg = EkfConfig(capacity=36, association="indexed", init="all")
    st0 = init_state(jnp.asarray(SC.start), 36)
    z = np.array(sim.z[:3])
    z[2, 7] = [z[2, 7, 0] + 3.0, z[2, 7, 1]]  # 3 m range error = 30 sigma
    meas = Measurements(jnp.asarray(z), jnp.asarray(sim.ids[:3]), jnp.asarray(sim.mask[:3]))
    _, info = run(st0, jnp.asarray(sim.controls[:3]), meas, PARAMS, cfg)
    assert int(info.n_rejected[2]) >= 1
    assert int(info.n_assoc[2]) + int(info.n_rejected[2]) == 36


def test_unknown_association_nearest_neighbour(sim):
    """Gated nearest neighbour recovers the true association on the cloister (ids unused)."""
    cfg = EkfConfig(
        capacity=48, association="nn", init="all", new_landmark_threshold=30.0, sparse_steps=True
    )
    st0 = init_state(jnp.asarray(SC.start), 48)
    T = 120
    meas = Measurements(
        jnp.asarray(sim.z[:T]), jnp.full((T, 36), -1, jnp.int32), jnp.asarray(sim.mask[:T])
    )
    st, info = run(
        st0, jnp.asarray(sim.controls[:T]), meas, PARAMS, cfg, jnp.asarray(sim.truth[:T])
    )
    assert int(st.n) == 36, "one map landmark per true landmark"
    lm = np.asarray(st.x[3:]).reshape(48, 2)[:36]
    d = np.linalg.norm(lm[:, None] - sim.landmarks[None], axis=-1)
    nearest = d.argmin(1)
    assert len(set(nearest.tolist())) == 36 and d.min(1).max() < 0.5
    assert int(np.sum(info.n_assoc)) > 0.97 * 36 * (T - 1)


def test_blocked_update_with_gating_and_gaps_equals_unblocked(sim):
    """Deferred downdates give the one-at-a-time update with rejections, missing rows and padding.

    A tight gate rejects a share of the updates, a third of the measurements are missing (and
    rows 10-19 of steps 5-14, two whole blocks), and block 5 does not divide K = 36 without four
    padding rows; ``sparse_steps`` skips the blocks with no measurement. Everything the filter
    reports must agree with block 1.
    """
    T = 40
    rng = np.random.default_rng(0)
    mask = np.asarray(sim.mask[:T]) & (rng.random((T, 36)) > 0.33)
    mask[5:15, 10:20] = False
    meas = Measurements(jnp.asarray(sim.z[:T]), jnp.asarray(sim.ids[:T]), jnp.asarray(mask))
    st0 = init_state(jnp.asarray(SC.start), 36)
    out = {}
    for block in (1, 5):
        cfg = EkfConfig(
            capacity=36, association="known", init="all", gate=2.0, block=block, sparse_steps=True
        )
        out[block] = run(
            st0, jnp.asarray(sim.controls[:T]), meas, PARAMS, cfg, jnp.asarray(sim.truth[:T])
        )
    (st1, info1), (st4, info4) = out[1], out[5]
    assert int(np.sum(info1.n_rejected)) > 100, "the gate must reject a share of the updates"
    np.testing.assert_array_equal(np.asarray(info4.n_assoc), np.asarray(info1.n_assoc))
    np.testing.assert_array_equal(np.asarray(info4.n_rejected), np.asarray(info1.n_rejected))
    np.testing.assert_array_equal(np.asarray(st4.ids), np.asarray(st1.ids))
    np.testing.assert_allclose(np.asarray(st4.x), np.asarray(st1.x), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(st4.P), np.asarray(st1.P), rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(info4.nll), np.asarray(info1.nll), rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize(
    "kw, msg",
    [
        ({"capacity": 0}, "capacity"),
        ({"block": 0}, "block"),
        ({"block": 2.5}, "block"),
        ({"block": 2, "association": "nn"}, "block"),
        ({"gate": -1.0}, "gate"),
        ({"motion": "bicycle"}, "motion"),
        ({"association": "jcbb"}, "association"),
        ({"init": "some"}, "init"),
        ({"new_landmark_threshold": 0.0}, "new_landmark_threshold"),
    ],
)
def test_config_validation(kw, msg):
    with pytest.raises(ConfigError, match=msg):
        EkfConfig(**kw)


@pytest.mark.parametrize(
    "q, s", [((0.0, 0.1), (0.1, 0.1)), ((0.1, 0.1), (-1.0, 0.1)), ((np.nan, 0.1), (0.1, 0.1))]
)
def test_noise_validation(q, s):
    with pytest.raises(ConfigError, match="positive"):
        EkfParams.from_std(q, s)


def test_indexed_needs_one_row_per_slot(sim):
    cfg = EkfConfig(capacity=20, association="indexed")
    st0 = init_state(jnp.asarray(SC.start), 20)
    meas = Measurements(jnp.asarray(sim.z[:2]), jnp.asarray(sim.ids[:2]), jnp.asarray(sim.mask[:2]))
    with pytest.raises(ConfigError, match="indexed"):
        run(st0, jnp.asarray(sim.controls[:2]), meas, PARAMS, cfg)
