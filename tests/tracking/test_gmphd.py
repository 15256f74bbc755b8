"""Point-target GM-PHD: equals a plain NumPy implementation step by step; beats/matches Stone Soup."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.baselines.gmphd_numpy import NumpyGMPHD
from jaxslam.diagnostics import CompileCounter
from jaxslam.errors import ConfigError
from jaxslam.tracking import GaussianMixture, PHDConfig, evaluate_run, extract_states
from jaxslam.tracking.mixture import merge_cap

from ._helpers import np_sets, run_steps


def _reference(p, use_spawn):
    f = lambda a: np.asarray(a, float)  # noqa: E731
    births = list(zip(f(p.birth_weights), f(p.birth_means), f(p.birth_covs), strict=True))
    spawns = (
        list(zip(f(p.spawn_weights), f(p.spawn_F), f(p.spawn_offsets), f(p.spawn_Q), strict=True))
        if use_spawn
        else []
    )
    kappa = float(p.clutter_rate / p.clutter_area)
    return NumpyGMPHD(p.F, p.Q, p.H, p.R, p.p_survival, p.p_detect, kappa, births, spawns)


@pytest.mark.parametrize("use_spawn", [True, False])
def test_equals_numpy_reference_step_by_step(vo_ma, use_spawn):
    """Both prediction paths against the NumPy reference (with and without its spawn terms).

    The no-spawn config clips merged weights at 1 (the reference does not); on these 30 scans no
    merged weight reaches 1, so the comparison at rtol 1e-9 also shows the clip does not bind. The
    compilation of the no-spawn step is shared with ``test_jax_ospa_equals_scipy_on_run``.
    """
    p, sc, step = vo_ma["params"], vo_ma["sc"], vo_ma["step"]
    cfg = vo_ma["config_spawn"] if use_spawn else vo_ma["config"]
    ref = _reference(p, use_spawn)
    Zs = np_sets(sc.Z, sc.Zmask)
    mixes, infos = run_steps(step, p, cfg, sc.Z, sc.Zmask, n=30)
    for k, mix in enumerate(mixes):
        comps = ref.step(Zs[k])
        m = np.asarray(mix.mask)
        assert m.sum() == len(comps), f"scan {k}: {m.sum()} vs {len(comps)} components"
        w = np.asarray(mix.weights)[m]
        order = np.argsort(-w, kind="stable")
        np.testing.assert_allclose(w[order], [c[0] for c in comps], rtol=1e-9, atol=1e-300)
        np.testing.assert_allclose(
            np.asarray(mix.means)[m][order], [c[1] for c in comps], rtol=1e-9, atol=1e-8
        )
        np.testing.assert_allclose(
            np.asarray(mix.covs)[m][order], [c[2] for c in comps], rtol=1e-9, atol=1e-8
        )
        est = ref.estimates()
        assert int(infos[k].n_estimates) == len(est)
        np.testing.assert_allclose(
            np.asarray(infos[k].estimates)[np.asarray(infos[k].estimate_mask)], est, rtol=1e-9
        )
    # no recompilation for new values of the same shapes
    z_new = sc.Z[40] + 1.0  # new values (an eager add compiles a program of its own: not counted)
    with CompileCounter() as c:
        step(mixes[-1], z_new, sc.Zmask[40], p, config=cfg)
    assert c.count == 0


def _same_estimates(E, F, tol=1e-6):
    """Per scan, the same multiset of estimated states (up to order)."""
    for k, (a, b) in enumerate(zip(E, F, strict=True)):
        assert a.shape == b.shape, f"scan {k}: {len(a)} vs {len(b)} estimates"
        if len(a):
            ka, kb = np.lexsort(a.T[::-1]), np.lexsort(b.T[::-1])
            np.testing.assert_allclose(a[ka], b[kb], atol=tol, err_msg=f"scan {k}")


@pytest.mark.parametrize("rules", ["stonesoup", "paper"])
def test_equals_stonesoup(vo_ma, rules):
    """Same 60 measurement sets, same model and reduction settings as Stone Soup's GM-PHD
    (T = 1e-5, U = 4, Jmax = 100, no spawn, Mahalanobis gate 5, merged weights clipped at 1).

    ``stonesoup``: ours under ``gmphd.stonesoup_settings`` (Stone Soup's birth terms, pruned-
    weight spread and running-mean merge) against Stone Soup as shipped. ``paper``: ours with
    the paper's birth terms, pruning and Table II merge against Stone Soup with those changes
    (births of weight w / pS without its "birth" tag, no spread, its merge method replaced).
    Either way the two give the same estimates on every scan, hence the same OSPA. (The two
    rule sets do differ: on 5 of 20 other seeds the paper's rules give a 0.14-0.31 m higher
    mean OSPA, which is why the comparison in benchmarks/phd.py uses Stone Soup's.)"""
    from benchmarks.phd import ospa_np, stonesoup_gmphd
    from jaxslam.tracking import gmphd

    p, sc, step, truth, alive = (vo_ma[k] for k in ("params", "sc", "step", "truth", "alive"))
    n = 60
    if rules == "stonesoup":
        p_ours, cfg = gmphd.stonesoup_settings(p, gate=5.0)
    else:
        p_ours, cfg = p, dataclasses.replace(vo_ma["config"], gate=5.0)
    _, infos = run_steps(step, p_ours, cfg, sc.Z, sc.Zmask, n=n)
    paper = rules == "paper"
    est_ss, _ = stonesoup_gmphd(
        np_sets(sc.Z[:n], sc.Zmask[:n]), p, table2_merge=paper, vo_ma_births=paper
    )
    E = [np.asarray(i.estimates)[np.asarray(i.estimate_mask)] for i in infos]
    _same_estimates(E, est_ss)
    T = np_sets(truth[:n], alive[:n])
    ospa_ours = np.mean([ospa_np(T[k], E[k]) for k in range(n)])
    ospa_ss = np.mean([ospa_np(T[k], est_ss[k]) for k in range(n)])
    np.testing.assert_allclose(ospa_ours, ospa_ss, rtol=1e-9)
    assert ospa_ours < 30.0  # and both track: far below the cut-off


def test_birth_missed_detection_and_pruned_weight_spread(vo_ma):
    """``birth_missed_detection=False``: with no measurement, a scan leaves no birth component
    (the paper keeps each with weight (1 - pD) w_b). ``spread_pruned_weight``: pruning keeps
    the total weight (the cardinality equals that without pruning); without it, it drops."""
    from jaxslam.tracking import gmphd

    p, sc, step = vo_ma["params"], vo_ma["sc"], vo_ma["step"]
    base = PHDConfig(use_spawn=False, merge_threshold=0.0)
    s0 = gmphd.init(p, base)
    noZ = jnp.zeros_like(sc.Zmask[0])
    mix, _ = step(s0, sc.Z[0], noZ, p, config=base)
    wb = np.sort(np.asarray(p.birth_weights) * (1 - float(p.p_detect)))
    np.testing.assert_allclose(np.sort(np.asarray(mix.weights)[np.asarray(mix.mask)]), wb)
    mix, _ = step(
        s0, sc.Z[0], noZ, p, config=dataclasses.replace(base, birth_missed_detection=False)
    )
    assert int(mix.mask.sum()) == 0
    # one scan with measurements from a populated prior: cardinality with T = 1e-3
    s1, _ = step(s0, sc.Z[0], sc.Zmask[0], p, config=base)
    cards = {}
    for name, T, spread in (("all", 0.0, False), ("spread", 1e-3, True), ("drop", 1e-3, False)):
        c = dataclasses.replace(base, prune_threshold=T, spread_pruned_weight=spread)
        _, info = step(s1, sc.Z[1], sc.Zmask[1], p, config=c)
        assert int(info.prune_overflow) == 0
        cards[name] = float(info.cardinality)
    np.testing.assert_allclose(cards["spread"], cards["all"], rtol=1e-12)
    assert cards["drop"] < cards["all"] - 1e-4, cards


def test_jax_ospa_equals_scipy_on_run(vo_ma):
    p, sc, step, truth, alive = (vo_ma[k] for k in ("params", "sc", "step", "truth", "alive"))
    _, infos = run_steps(step, p, vo_ma["config"], sc.Z, sc.Zmask, n=20)
    info = jax.tree.map(lambda *x: jnp.stack(x), *infos)
    score = jax.jit(evaluate_run)(info, truth[:20], alive[:20])
    from benchmarks.phd import ospa_np

    ref = [
        ospa_np(
            np.asarray(truth[k])[np.asarray(alive[k])],
            np.asarray(info.estimates[k])[np.asarray(info.estimate_mask[k])],
        )
        for k in range(20)
    ]
    np.testing.assert_allclose(np.asarray(score.ospa), ref, rtol=1e-6, atol=1e-6)


def test_extract_states_multiplicity():
    w = jnp.asarray([1.6, 0.7, 0.4, 2.4, 0.0], jnp.float32)
    m = jnp.arange(10.0, dtype=jnp.float32).reshape(5, 2)
    mix = GaussianMixture(w, m, jnp.broadcast_to(jnp.eye(2, dtype=jnp.float32), (5, 2, 2)), w > 0)
    est = extract_states(mix, max_estimates=4)
    # heaviest first: 2.4 -> 2 copies, 1.6 -> 2 copies, 0.7 -> 1 copy (does not fit: overflow 1)
    assert int(est.count) == 5 and int(est.overflow) == 1
    np.testing.assert_array_equal(np.asarray(est.states), np.asarray(m)[[3, 3, 0, 0]])
    assert est.states.dtype == jnp.float32


def test_merge_cap_counts_what_the_cap_drops():
    K = 6
    w = jnp.linspace(1.0, 0.5, K)
    means = jnp.stack([jnp.arange(K) * 100.0, jnp.zeros(K)], 1)  # far apart: nothing merges
    covs = jnp.broadcast_to(jnp.eye(2), (K, 2, 2))
    mix, dropped = merge_cap(w, means, covs, jnp.ones(K, bool), 4.0, 4)
    assert int(dropped) == 2 and int(mix.mask.sum()) == 4
    np.testing.assert_allclose(np.asarray(mix.weights), np.asarray(w[:4]), rtol=1e-6)
    # two close ones merge into their moment match
    means2 = means.at[1].set(jnp.asarray([0.5, 0.0]))
    mix2, _ = merge_cap(w, means2, covs, jnp.ones(K, bool), 4.0, 6)
    wm = float(w[0] + w[1])
    np.testing.assert_allclose(float(mix2.weights[0]), wm, rtol=1e-6)
    mbar = (w[0] * means2[0] + w[1] * means2[1]) / wm
    np.testing.assert_allclose(np.asarray(mix2.means[0]), np.asarray(mbar), rtol=1e-6)


def _random_candidates(seed, K=16, n=4, n_masked=3):
    """Clustered candidates (so that groups form, some of total weight above 1), the last
    ``n_masked`` slots unused."""
    rng = np.random.default_rng(seed)
    centers = rng.normal(0.0, 6.0, (4, n))
    means = centers[rng.integers(0, 4, K)] + rng.normal(0.0, 1.0, (K, n))
    A = rng.normal(0.0, 0.5, (K, n, n))
    covs = A @ A.transpose(0, 2, 1) + np.eye(n) * rng.uniform(0.5, 2.0, (K, 1, 1))
    w = rng.uniform(0.05, 0.9, K)
    mask = np.arange(K) < K - n_masked
    return w, means, covs, mask


@pytest.mark.parametrize("seed", range(6))
def test_running_merge_equals_stonesoup_reducer(seed):
    """``merge_rule="running"`` against Stone Soup's own ``GaussianMixtureReducer.merge`` on the
    same candidates (its clipping at 1 included), and different from Table II on some."""
    from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer
    from stonesoup.types.state import WeightedGaussianState

    w, means, covs, mask = _random_candidates(seed)
    K, n = means.shape
    comps = [
        WeightedGaussianState(means[i].reshape(n, 1), covs[i], weight=w[i])
        for i in range(K)
        if mask[i]
    ]
    out = GaussianMixtureReducer(merge_threshold=4.0).merge(comps)
    ref = sorted(
        (
            (float(c.weight), np.asarray(c.state_vector, float).ravel(), np.asarray(c.covar))
            for c in out
        ),
        key=lambda t: -t[0],
    )
    args = (jnp.asarray(w), jnp.asarray(means), jnp.asarray(covs), jnp.asarray(mask), 4.0, K, 1.0)
    mix, dropped = _merge_running(*args)
    m = np.asarray(mix.mask)
    assert int(dropped) == 0 and m.sum() == len(ref)
    order = np.argsort(-np.asarray(mix.weights)[m], kind="stable")
    np.testing.assert_allclose(np.asarray(mix.weights)[m][order], [r[0] for r in ref], rtol=1e-12)
    np.testing.assert_allclose(np.asarray(mix.means)[m][order], [r[1] for r in ref], atol=1e-12)
    np.testing.assert_allclose(np.asarray(mix.covs)[m][order], [r[2] for r in ref], atol=1e-12)


_merge_running = jax.jit(lambda *a: merge_cap(*a, "running"), static_argnums=(4, 5, 6))
_merge_table2 = jax.jit(lambda *a: merge_cap(*a, "table2"), static_argnums=(4, 5, 6))


def test_running_merge_differs_from_table2_on_some_candidates():
    """The two rules are not the same function: on some candidate sets they merge differently
    (the mean of a group moves away from its head's), on others alike."""
    differ = []
    for seed in range(6):
        w, means, covs, mask = _random_candidates(seed)
        args = (jnp.asarray(w), jnp.asarray(means), jnp.asarray(covs), jnp.asarray(mask), 4.0)
        a, _ = _merge_running(*args, w.shape[0], 1.0)
        b, _ = _merge_table2(*args, w.shape[0], 1.0)
        wa = np.sort(np.asarray(a.weights)[np.asarray(a.mask)])
        wb = np.sort(np.asarray(b.weights)[np.asarray(b.mask)])
        differ.append(wa.shape != wb.shape or not np.allclose(wa, wb, rtol=1e-9))
    assert any(differ) and not all(differ), differ


def test_running_merge_gradient_matches_finite_differences():
    """Merged moments of the running rule are differentiable in the candidates' weights, means
    and covariances: reverse mode against central differences (the merge decisions do not
    change for these steps), on candidates where the clipping at 1 acts, three-member groups
    form and a head alone weighs more than 1."""
    w, means, covs, mask = _random_candidates(4)
    w = w * 1.5
    K = w.shape[0]
    rng = np.random.default_rng(0)
    cw = jnp.asarray(rng.normal(size=K))
    cm = jnp.asarray(rng.normal(size=means.shape))
    cP = jnp.asarray(rng.normal(size=covs.shape))

    @jax.jit
    def f(w, means, covs):
        mix, _ = merge_cap(w, means, covs, jnp.asarray(mask), 4.0, K, 1.0, "running")
        ok = mix.mask
        return (
            jnp.sum(jnp.where(ok, mix.weights, 0.0) * cw)
            + jnp.sum(jnp.where(ok[:, None], mix.means, 0.0) * cm)
            + jnp.sum(jnp.where(ok[:, None, None], mix.covs, 0.0) * cP)
        )

    x = (jnp.asarray(w), jnp.asarray(means), jnp.asarray(covs))
    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(*x)
    h = 1e-6
    cases = [(0, (i,)) for i in range(K)] + [(1, (1, 0)), (1, (7, 2)), (2, (4, 1, 1))]
    for a, idx in cases:
        e = np.zeros(x[a].shape)
        e[idx] = h
        xp, xm = list(x), list(x)
        xp[a], xm[a] = x[a] + e, x[a] - e
        fd = (f(*xp) - f(*xm)) / (2 * h)
        np.testing.assert_allclose(float(grads[a][idx]), float(fd), rtol=1e-5, atol=1e-7)
    mix, _ = merge_cap(*x, jnp.asarray(mask), 4.0, K, 1.0, "running")
    assert np.any(np.asarray(mix.weights)[np.asarray(mix.mask)] == 1.0)  # clipped
    assert np.any(w[mask] > 1.0)


def test_running_shares_equal_a_replay_of_stonesoups_pairwise_updates():
    """Each member's share of its merged moments, from the merging loop and from the closed form
    used for the derivative, against a NumPy replay of the pairwise updates (clipping at 1)."""
    from jaxslam.tracking._merging import running_groups, running_shares_closed
    from jaxslam.tracking.mixture import spd_inverse

    w, means, covs, mask = _random_candidates(4)
    w = jnp.asarray(w) * 1.5  # more clipping at the cap
    label, ref, coef, count = running_groups(
        w, jnp.asarray(means), spd_inverse(jnp.asarray(covs)), jnp.asarray(mask), 4.0, 1.0, w
    )
    assert bool(jnp.all((label >= 0) == jnp.asarray(mask)))
    W = np.asarray(w)
    K = W.shape[0]
    shares, plain, seq, t = np.zeros(K), np.zeros(K), np.full(K, -1.0), 0
    for g in range(int(count)):
        members = [i for i in range(K) if int(label[i]) == g]
        head = int(ref[members[0]])
        # a group's members join lightest first
        order = [head] + sorted((i for i in members if i != head), key=lambda i: W[i])
        Wr, mean_w = W[head], {head: 1.0}
        for i in order[1:]:
            r = Wr / (Wr + W[i])
            for k in mean_w:
                mean_w[k] *= r
            mean_w[i] = 1.0 - r
            Wr = min(Wr + W[i], 1.0)
        for i in order:
            shares[i], seq[i], t = mean_w[i], t, t + 1
            plain[i] = W[i] / W[order].sum()
    assert np.abs(shares - plain).max() > 1e-3  # the clipping changes the shares here
    np.testing.assert_allclose(np.asarray(coef), shares, rtol=1e-12, atol=1e-15)
    closed = running_shares_closed(w, jnp.asarray(seq), ref, label >= 0, jnp.asarray(1.0, w.dtype))
    np.testing.assert_allclose(np.asarray(closed), shares, rtol=1e-12, atol=1e-15)


def test_config_validation():
    with pytest.raises(ConfigError, match="merge_rule"):
        PHDConfig(merge_rule="stonesoup")
    with pytest.raises(ConfigError):
        PHDConfig(max_components=0)
    with pytest.raises(ConfigError):
        PHDConfig(prune_threshold=2.0)
    from jaxslam.tracking import ETPHDConfig

    with pytest.raises(ConfigError, match="gate"):
        ETPHDConfig(gate=5.0)  # the extended filter has no measurement gate
    with pytest.raises(ConfigError, match="birth_missed_detection"):
        ETPHDConfig(birth_missed_detection=False)


def test_compact_rows_equals_numpy_nonzero():
    from jaxslam.tracking.gmphd import compact_rows

    f = jax.jit(compact_rows, static_argnums=1)
    rng = np.random.default_rng(3)
    for R, C, p, K in [
        (81, 102, 0.02, 128),
        (5, 33, 0.5, 40),
        (3, 32, 0.9, 7),
        (1, 1, 1.0, 4),
        (7, 200, 0.3, 500),
        (2, 64, 0.0, 8),
    ]:
        keep = rng.uniform(size=(R, C)) < p
        row, col, total = f(jnp.asarray(keep), K)
        rr, cc = np.nonzero(keep)
        n = min(K, rr.size)
        assert int(total) == rr.size
        np.testing.assert_array_equal(np.asarray(row)[:n], rr[:n])
        np.testing.assert_array_equal(np.asarray(col)[:n], cc[:n])
        assert not np.asarray(row)[n:].any() and not np.asarray(col)[n:].any()


def test_small_mixture_path_equals_full_path(vo_ma, monkeypatch):
    """The update's small-mixture branch (at most 32 slots in use) gives the full pass's result."""
    from jaxslam.tracking import gmphd

    p, sc = vo_ma["params"], vo_ma["sc"]
    cfg = vo_ma["config_spawn"]
    mixes, _ = run_steps(vo_ma["step"], p, cfg, sc.Z, sc.Zmask, n=12)
    pred = gmphd.predict(mixes[-1], p, True)
    n_act = int(pred.mask.sum())
    assert 2 < n_act <= gmphd._SMALL_MIXTURE  # the small branch is the one taken below
    small = jax.jit(lambda m: gmphd.update(m, sc.Z[12], sc.Zmask[12], p, cfg))(pred)
    monkeypatch.setattr(gmphd, "_SMALL_MIXTURE", pred.weights.shape[0])  # no small branch
    full = jax.jit(lambda m: gmphd.update(m, sc.Z[12], sc.Zmask[12], p, cfg))(pred)
    assert isinstance(small, gmphd.UpdateResult) and small._fields[:2] == ("posterior", "loglik")
    for a, b in zip(jax.tree_util.tree_leaves(small), jax.tree_util.tree_leaves(full), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


def test_gate_drops_detection_terms_beyond_it(vo_ma):
    """One component, one measurement inside the gate and one outside (analytic weights)."""
    from jaxslam.tracking import gmphd

    p = vo_ma["params"]
    m = jnp.asarray([0.0, 0.0, 0.0, 0.0])
    P = jnp.diag(jnp.asarray([100.0, 100.0, 25.0, 25.0]))
    mix = GaussianMixture(jnp.asarray([0.8]), m[None], P[None], jnp.asarray([True]))
    S = np.asarray(p.H @ P @ p.H.T + p.R)  # 200 m^2 per axis
    Z = jnp.asarray([[10.0, -5.0], [60.0, 40.0]])  # Mahalanobis 0.79 and 5.10
    cfg = PHDConfig(gate=5.0, prune_threshold=0.0, merge_threshold=0.0, max_merged_weight=1.0)
    update = jax.jit(
        gmphd.update, static_argnums=4
    )  # compiled: eager dispatch of its loops is slow
    res = update(mix, Z, jnp.asarray([True, True]), p, cfg)
    post, loglik = res.posterior, res.loglik
    kappa = float(p.clutter_rate / p.clutter_area)
    pd = float(p.p_detect)

    def q(z):
        return np.exp(-0.5 * z @ np.linalg.solve(S, z)) / (2 * np.pi * np.sqrt(np.linalg.det(S)))

    w_in = pd * 0.8 * q(np.asarray(Z[0])) / (kappa + pd * 0.8 * q(np.asarray(Z[0])))
    w = np.sort(np.asarray(post.weights)[np.asarray(post.mask)])[::-1]
    np.testing.assert_allclose(w, [w_in, 0.8 * (1 - pd)], rtol=1e-12)  # no term for Z[1]
    ll = -float(p.clutter_rate) - pd * 0.8 + np.log(kappa + pd * 0.8 * q(np.asarray(Z[0])))
    np.testing.assert_allclose(float(loglik), ll + np.log(kappa), rtol=1e-12)
    ungated = update(
        mix,
        Z,
        jnp.asarray([True, True]),
        p,
        PHDConfig(prune_threshold=0.0, merge_threshold=0.0, max_merged_weight=1.0),
    ).posterior
    assert int(ungated.mask.sum()) == 3
    with pytest.raises(ConfigError):
        PHDConfig(gate=0.0)
