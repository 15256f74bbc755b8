"""Monte Carlo consistency, sharding over devices, and gradients of the EKF-SLAM likelihood."""

from __future__ import annotations

import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxslam.ekf import EkfParams
from jaxslam.pipelines.ekf_slam import (
    default_config,
    innovation_nll,
    monte_carlo,
    nees_band,
    nees_in_band_fraction,
    tune_noise,
)
from jaxslam.sim.worlds import CloisterScenario, simulate

SC = CloisterScenario()
RUNS = 50


@pytest.fixture(scope="module")
def mc_true():
    return monte_carlo(jax.random.PRNGKey(2024), RUNS, EkfParams.from_std(SC.q, SC.s), SC)


def test_nees_band_is_the_chi2_quantiles():
    lo, hi = nees_band(50, 3)
    # 95 % two-sided quantiles of chi2(150) / 50, by the Wilson-Hilferty approximation
    k, z = 150, 1.959964
    wh = [k * (1 - 2 / (9 * k) + sgn * z * np.sqrt(2 / (9 * k))) ** 3 / 50 for sgn in (-1, 1)]
    assert lo == pytest.approx(wh[0], abs=0.01) and hi == pytest.approx(wh[1], abs=0.01)


def test_nees_consistency_true_vs_overconfident(mc_true):
    """With the true noise most steps are inside the band; with S halved almost none are.

    EKF-SLAM is known to grow overconfident over long runs (Bailey et al. 2006, Huang et al.
    2008): the average NEES drifts above 3 late in the run, so the fraction is below 95 %; the
    filter with S halved is far outside the band (measured with this seed: 0.62 vs 0.08 of the
    steps inside, mean NEES 3.3 vs 6.9).
    """
    frac, avg, _ = nees_in_band_fraction(np.asarray(mc_true.nees))
    bad = monte_carlo(
        jax.random.PRNGKey(2024), RUNS, EkfParams.from_std(SC.q, np.asarray(SC.s) / np.sqrt(2)), SC
    )
    frac_bad, avg_bad, _ = nees_in_band_fraction(np.asarray(bad.nees))
    assert frac >= 0.45, frac
    assert frac_bad <= 0.2, frac_bad
    assert np.nanmean(avg_bad) > np.nanmean(avg) + 2
    # the map itself is good in both cases
    assert float(np.mean(mc_true.landmark_rmse)) < 0.2
    assert mc_true.nees.shape == (RUNS, SC.steps)


def test_monte_carlo_equals_single_runs(mc_true):
    from jaxslam.pipelines.ekf_slam import run_simulated

    keys = jax.random.split(jax.random.PRNGKey(2024), RUNS)
    st, info, _ = run_simulated(keys[7], EkfParams.from_std(SC.q, SC.s), SC)
    np.testing.assert_allclose(
        np.asarray(mc_true.nis[7]), np.asarray(info.nis), rtol=1e-9, atol=1e-9
    )


def test_sharded_monte_carlo_matches_unsharded(on_forced_devices):
    code = textwrap.dedent(
        """
        import json, jax, numpy as np
        jax.config.update("jax_enable_x64", True)
        from jax.sharding import Mesh
        from jaxslam.ekf import EkfParams
        from jaxslam.pipelines.ekf_slam import monte_carlo
        from jaxslam.sim.worlds import CloisterScenario
        sc = CloisterScenario(steps=25)
        p = EkfParams.from_std(sc.q, sc.s)
        assert len(jax.devices()) == 4
        mesh = Mesh(np.array(jax.devices()), ("runs",))
        a = monte_carlo(jax.random.PRNGKey(0), 8, p, sc, batch_size=2, mesh=mesh)
        b = monte_carlo(jax.random.PRNGKey(0), 8, p, sc, batch_size=2)
        from jaxslam.diagnostics import CompileCounter
        with CompileCounter() as c:  # a second call: no new compilation
            monte_carlo(jax.random.PRNGKey(1), 8, p, sc, batch_size=2, mesh=mesh)
        compiled = c.count
        shards = len(a.nees.sharding.device_set)
        print(json.dumps({"shards": shards, "compiled": compiled,
                          "nees": float(np.nanmax(np.abs(np.asarray(a.nees) - np.asarray(b.nees)))),
                          "rmse": float(np.max(np.abs(np.asarray(a.landmark_rmse) - np.asarray(b.landmark_rmse))))}))
        """
    )
    res = on_forced_devices(code)
    assert res["shards"] == 4
    assert res["compiled"] == 0, "every call with the same mesh must reuse one compilation"
    assert res["nees"] < 1e-9 and res["rmse"] < 1e-12


def test_streams_give_the_same_runs():
    """Two concurrent streams (unequal parts: 3 runs, one padded) and a traced call (one stream)
    give the numbers of a single stream, run for run.

    3 runs in chunks of 2: the two streams and the two callback groups are both parts of 2 keys
    (the last padded), so they run one program (the second is a persistent-cache hit)."""
    sc = CloisterScenario(steps=25)
    p = EkfParams.from_std(sc.q, sc.s)
    key = jax.random.PRNGKey(3)
    one = monte_carlo(key, 3, p, sc, batch_size=2, streams=1)
    two = monte_carlo(key, 3, p, sc, batch_size=2, streams=2)
    traced = jax.jit(lambda k: monte_carlo(k, 3, p, sc, batch_size=2, streams=2).nis)(key)
    reports = []
    grouped = monte_carlo(
        key, 3, p, sc, batch_size=2, streams=2, callback=lambda d, n: reports.append((d, n))
    )
    assert two.nees.shape == (3, 25)
    for a, b, c in zip(
        jax.tree.leaves(one), jax.tree.leaves(two), jax.tree.leaves(grouped), strict=True
    ):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(np.asarray(c), np.asarray(a), rtol=1e-12, atol=1e-12)
    # compiled first, then two groups of 2 (the last padded): every run counted once, in order
    assert reports[0] == (0, 3) and [d for d, _ in reports[1:]] == sorted(d for d, _ in reports[1:])
    assert len(reports) == 3 and reports[-1] == (3, 3)
    np.testing.assert_allclose(np.asarray(traced), np.asarray(one.nis), rtol=1e-12, atol=1e-12)
    # the runs differ from one another (a part returned twice would not)
    assert len({float(v) for v in np.asarray(two.landmark_rmse)}) == 3


def test_mesh_validation():
    from jax.sharding import Mesh

    from jaxslam.errors import ConfigError

    mesh = Mesh(np.array(jax.devices()[:1]), ("runs",))
    with pytest.raises(ConfigError, match="axis"):
        monte_carlo(
            jax.random.PRNGKey(0), 2, EkfParams.from_std(SC.q, SC.s), SC, mesh=mesh, axis="x"
        )
    with pytest.raises(ConfigError, match="n_runs"):
        monte_carlo(jax.random.PRNGKey(0), 0, EkfParams.from_std(SC.q, SC.s), SC)
    with pytest.raises(ConfigError, match="streams"):
        monte_carlo(jax.random.PRNGKey(0), 2, EkfParams.from_std(SC.q, SC.s), SC, streams=0)
    with pytest.raises(ConfigError, match="streams"):
        monte_carlo(
            jax.random.PRNGKey(0), 2, EkfParams.from_std(SC.q, SC.s), SC, mesh=mesh, streams=2
        )


TUNE_SC = CloisterScenario(steps=100)


@pytest.fixture(scope="module")
def tune_sims():
    return jax.vmap(lambda k: simulate(k, TUNE_SC))(jax.random.split(jax.random.PRNGKey(7), 4))


def test_nll_gradient_matches_finite_differences(tune_sims):
    cfg = default_config(TUNE_SC, gate=1e6)
    sims = jax.tree.map(lambda a: a[:1, :30], tune_sims)
    sc30 = CloisterScenario(steps=30)
    th = jnp.log(jnp.asarray([*SC.q, *SC.s])) + jnp.array([0.3, -0.2, 0.1, 0.4])

    # jitted: eager, the likelihood and its gradient compile a few dozen small programs each
    f = jax.jit(lambda t: innovation_nll(t[:2], t[2:], sims, sc30, cfg))
    g = np.asarray(jax.jit(jax.jacfwd(f))(th))  # forward mode (4 tangents) compiles faster
    eps = 1e-5
    fd = np.array(
        [(float(f(th.at[i].add(eps))) - float(f(th.at[i].add(-eps)))) / (2 * eps) for i in range(4)]
    )
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6)
    assert np.all(np.abs(g) > 1e-3)


def test_tuning_recovers_true_noise(tune_sims):
    """Start with q and s wrong by a factor of 3; L-BFGS on the innovation NLL recovers them
    (measured: the loss settles by step 19; q / truth 1.07 and 0.97 after 20 steps as after 25)."""
    res = tune_noise(tune_sims, np.asarray(SC.q) * 3, np.asarray(SC.s) * 3, TUNE_SC, steps=20)
    np.testing.assert_allclose(res.q, SC.q, rtol=0.1)
    np.testing.assert_allclose(res.s, SC.s, rtol=0.1)
    assert res.loss[-1] < res.loss[0]
