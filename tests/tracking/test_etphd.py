"""Extended-target GM-PHD: the update equals a stacked-likelihood NumPy evaluation; it counts
extended targets where the point GM-PHD over-counts (Monte Carlo in one vmap); variable pD keeps an
occluded track in the laser scenario; gradients of the run log-likelihood tune gamma by optax."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy.stats import multivariate_normal

from jaxslam.sim.tracking import (
    LaserConfig,
    MeasurementConfig,
    laser_params,
    simulate_laser,
    vo_ma_truth,
)
from jaxslam.tracking import ETPHDConfig, GaussianMixture, PartitionConfig, etphd, gmphd
from jaxslam.tracking.etphd import occlusion_pd, update_terms
from jaxslam.tracking.evaluate import evaluate_run

from ._helpers import run_steps, simulate

SMALL = ETPHDConfig(
    max_components=30,
    merge_capacity=96,
    max_estimates=8,
    partition=PartitionConfig(max_partitions=8, max_split_cells=3),
)


def test_update_terms_equal_stacked_numpy():
    """Weights and log-likelihood of the ET update vs direct stacked Gaussians (float64)."""
    p = gmphd.vo_ma_params(clutter_rate=3.0, meas_rate=4.0, dtype=jnp.float64)
    p = p._replace(R=jnp.asarray([[60.0, 10.0], [10.0, 90.0]]))
    J, M = 3, 8
    means = jnp.asarray([[0.0, 0, 1, 1], [30.0, 5, 0, 0], [200.0, 200, 0, 0]])
    covs = jnp.stack([jnp.diag(jnp.asarray([50.0, 60, 10, 10]) * (i + 1)) for i in range(J)])
    pred = GaussianMixture(jnp.asarray([0.9, 0.6, 0.3]), means, covs, jnp.ones(J, bool))
    rng = np.random.default_rng(0)
    Z = np.zeros((M, 2))
    Z[:6] = np.concatenate(
        [rng.normal([0, 0], 8, (3, 2)), rng.normal([30, 5], 8, (2, 2)), [[500.0, -300.0]]]
    )
    mask = np.arange(M) < 6
    pd = jnp.asarray([0.9, 0.7, 0.95])
    cfg = ETPHDConfig(partition=PartitionConfig(p_lower=0.05, p_upper=0.95, max_split_cells=2))
    logw, zbar, n, loglik, parts = jax.jit(update_terms, static_argnames="config")(
        pred, jnp.asarray(Z), jnp.asarray(mask), p, config=cfg, p_detect=pd
    )
    # reference, cell by cell, with the stacked |W| * d dimensional Gaussian
    H, R = np.asarray(p.H), np.asarray(p.R)
    gam, lam, kappa = 4.0, 3.0, 3.0 / 4e6
    w, m, P = (np.asarray(a) for a in (pred.weights, pred.means, pred.covs))
    pdn = np.asarray(pd)
    cells = np.asarray(parts.cells)
    used = np.flatnonzero(np.asarray(parts.cell_mask) & (cells.sum(1) > 0))
    num, dW = {}, {}
    for c in used:
        W = Z[cells[c]]
        k = len(W)
        Hs = np.tile(H, (k, 1))
        Rs = np.kron(np.eye(k), R)
        phi = np.array(
            [multivariate_normal.pdf(W.ravel(), Hs @ m[j], Hs @ P[j] @ Hs.T + Rs) for j in range(J)]
        )
        Gam = np.exp(-gam) * gam**k
        num[c] = Gam * pdn * phi / kappa**k * w
        dW[c] = float(k == 1) + num[c].sum()
    pm = np.flatnonzero(np.asarray(parts.part_mask))
    prod = {q: np.prod([dW[c] for c in np.flatnonzero(np.asarray(parts.parts[q]))]) for q in pm}
    tot = sum(prod.values())
    assert len(pm) >= 2
    for c in used:
        rho = sum(prod[q] for q in pm if parts.parts[q, c]) / tot
        np.testing.assert_allclose(
            np.exp(np.asarray(logw[c + 1])), rho * num[c] / dW[c], rtol=1e-8, atol=1e-300
        )
    np.testing.assert_allclose(
        np.exp(np.asarray(logw[0])), w * (1 - (1 - np.exp(-gam)) * pdn), rtol=1e-12
    )
    ref_ll = -lam - np.sum((1 - np.exp(-gam)) * pdn * w) + 6 * np.log(kappa) + np.log(tot)
    np.testing.assert_allclose(float(loglik), ref_ll, rtol=1e-10)


@pytest.fixture(scope="module")
def extended_mc():
    """4 Monte Carlo runs (50 scans, gamma = 10, 10 clutter/scan) of the ET filter in one vmap."""
    p = gmphd.vo_ma_params(clutter_rate=10.0, meas_rate=10.0, dtype=jnp.float64)
    T = 50
    truth, alive = vo_ma_truth(T, jnp.float64)
    mcfg = MeasurementConfig(max_measurements=80, extended=True, max_per_target=20)

    def one(key):
        sc = simulate(key, truth, alive, p, config=mcfg)
        _, info = etphd.run(p, sc.Z, sc.Zmask, SMALL)
        s = evaluate_run(info, truth, alive, 1.0, 100.0)
        return s, info.partition_overflow, info.loglik, sc

    keys = jax.random.split(jax.random.PRNGKey(11), 4)
    score, over, ll, scs = jax.jit(jax.vmap(one))(keys)
    sc0 = jax.tree.map(lambda a: a[0], scs)  # the measurements run 0 filtered
    return dict(p=p, truth=truth, alive=alive, score=score, over=over, sc0=sc0, ll=ll)


def test_extended_counts_where_point_phd_overcounts(extended_mc, vo_ma):
    s = extended_mc["score"]
    card_err = np.abs(np.asarray(s.n_est - s.n_true))
    assert card_err.mean() < 0.25, card_err.mean()
    assert np.asarray(s.ospa).mean() < 25.0
    # the point filter (same compiled step as the Vo & Ma tests) on one of those runs over-counts
    sc0 = extended_mc["sc0"]
    p_pt = vo_ma["params"]._replace(clutter_rate=extended_mc["p"].clutter_rate)
    _, infos = run_steps(vo_ma["step"], p_pt, vo_ma["config"], sc0.Z, sc0.Zmask)
    n_pt = np.array([int(i.n_estimates) for i in infos])
    n_true = np.asarray(extended_mc["alive"]).sum(1)
    assert n_pt.mean() > 2.5 * n_true.mean()
    assert np.isfinite(np.asarray(extended_mc["ll"])).all()


LASER_CFG = ETPHDConfig(
    variable_pd=True,
    occluder_radius=0.35,
    max_merged_weight=1.0,
    max_components=30,
    merge_capacity=96,
    max_estimates=8,
    partition=PartitionConfig(max_partitions=8, max_split_cells=3),
)


@pytest.fixture(scope="module")
def laser():
    """The laser scenario in float32, filtered with occlusion weight 0 (constant pD) and 1
    (variable pD) in one vmap over the two parameter sets."""
    lc = LaserConfig()
    p = laser_params(lc, jnp.float32)
    sc = simulate_laser(jax.random.PRNGKey(0), lc, jnp.float32)
    ps = jax.tree.map(lambda a: jnp.stack([a, a]), p)._replace(
        occlusion=jnp.asarray([0.0, 1.0], jnp.float32)
    )
    f = jax.jit(jax.vmap(lambda q: etphd.run(q, sc.Z, sc.Zmask, LASER_CFG)[1]))
    info = f(ps)
    return sc, {False: jax.tree.map(lambda a: a[0], info), True: jax.tree.map(lambda a: a[1], info)}


def test_variable_pd_keeps_occluded_track(laser):
    sc, out = laser
    src = np.asarray(sc.source)
    hidden = np.flatnonzero((src == 1).sum(1) == 0)  # scans where person B gives no return
    assert len(hidden) >= 15
    n_var = np.asarray(out[True].n_estimates)[hidden]
    n_const = np.asarray(out[False].n_estimates)[hidden]
    assert n_var.mean() >= 1.6, n_var
    assert n_const.mean() <= 1.1, n_const
    # in the middle of the occlusion the kept track is near person B
    k = hidden[len(hidden) // 2]
    est = np.asarray(out[True].estimates[k])[np.asarray(out[True].estimate_mask[k])]
    d = np.linalg.norm(est[:, :2] - np.asarray(sc.truth[k, 1, :2]), axis=1).min()
    assert d < 0.5
    assert out[True].estimates.dtype == jnp.float32 and out[True].loglik.dtype == jnp.float32


def test_occlusion_pd_geometry():
    means = jnp.asarray([[0.0, 2.0, 0, 0], [0.0, 6.0, 0, 0], [3.0, 6.0, 0, 0], [0.1, 2.0, 0, 0]])
    mix = GaussianMixture(
        jnp.asarray([1.0, 1.0, 1.0, 0.2]),
        means,
        jnp.broadcast_to(jnp.eye(4), (4, 4, 4)),
        jnp.ones(4, bool),
    )
    occ = jax.jit(occlusion_pd, static_argnums=(2,))  # both calls share one compilation
    pd = occ(mix, jnp.asarray(0.9), (0.0, 0.0), 0.25, 0.5, 0.02)
    # 0: nearest, visible; 1: straight behind 0 -> hidden; 2: off to the side -> visible;
    # 3: light (w < 0.5) and at the same range as 0 -> not an occluder, not occluded
    np.testing.assert_allclose(np.asarray(pd), [0.9, 0.02, 0.9, 0.9], rtol=1e-6)
    # half overlap: occluded component's bearing interval half covered
    h0 = np.arctan(0.25 / 2.0)
    h1 = np.arctan(0.25 / 6.0)
    th = h0  # component 1 centred on the edge of occluder 0's interval
    m2 = means.at[1].set(jnp.asarray([6 * np.sin(th), 6 * np.cos(th), 0, 0]))
    pd2 = occ(mix._replace(means=m2), jnp.asarray(0.9), (0.0, 0.0), 0.25, 0.5, 0.02)
    np.testing.assert_allclose(float(pd2[1]), 0.9 * 0.5, rtol=1e-4)
    assert h1 < h0


def test_gradient_finite_differences_and_optax_tunes_gamma():
    """d loglik / d (log gamma, log clutter rate, log R scale) vs central differences; then Adam
    (plain gradient descent through optax) recovers gamma = 10 from gamma = 4 within 10 %."""
    p = gmphd.vo_ma_params(clutter_rate=5.0, meas_rate=10.0, dtype=jnp.float64)
    T = 15
    truth, alive = vo_ma_truth(T, jnp.float64)
    mcfg = MeasurementConfig(max_measurements=48, extended=True, max_per_target=20)
    sc = simulate(jax.random.PRNGKey(4), truth, alive, p, config=mcfg)
    cfg = ETPHDConfig(
        max_components=20,
        merge_capacity=64,
        max_estimates=8,
        partition=PartitionConfig(max_partitions=6, max_split_cells=2),
    )

    def nll(theta):
        q = p._replace(
            meas_rate=jnp.exp(theta[0]), clutter_rate=jnp.exp(theta[1]), R=p.R * jnp.exp(theta[2])
        )
        return -jnp.sum(etphd.run(q, sc.Z, sc.Zmask, cfg)[1].loglik) / T

    # forward mode (3 parameters): one pass with 3 tangents; reverse mode works too
    vg = jax.jit(lambda th: (nll(th), jax.jacfwd(nll)(th)))
    theta0 = jnp.log(jnp.asarray([7.0, 4.0, 1.2]))
    _, g = vg(theta0)
    eps = 1e-5
    for i in range(3):
        e = jnp.zeros(3).at[i].set(eps)
        fd = (vg(theta0 + e)[0] - vg(theta0 - e)[0]) / (2 * eps)
        np.testing.assert_allclose(float(g[i]), float(fd), rtol=2e-3, atol=1e-4)
    # tune gamma only (others at the truth)
    opt = optax.sgd(0.04)  # the curvature in log gamma is about 20 here
    theta = jnp.log(jnp.asarray([4.0, 5.0, 1.0]))
    state = opt.init(theta)
    mask = jnp.asarray([1.0, 0.0, 0.0])
    for _ in range(20):
        _, g = vg(theta)
        upd, state = opt.update(g * mask, state)
        theta = optax.apply_updates(theta, upd)
    gamma = float(jnp.exp(theta[0]))
    assert abs(gamma - 10.0) / 10.0 < 0.10, gamma
