"""Benchmark: jitted GM-PHD (jaxslam) vs Stone Soup's GM-PHD on the Vo & Ma scenario.

Same measurement sets, same model (F, Q, H, R, pS, pD, clutter intensity, births), same
reduction settings (prune T = 1e-5, merge U = 4, J_max = 100) and the same state extraction
(Vo & Ma Table III). The timed comparison runs ours under Stone Soup's rules
(``gmphd.stonesoup_settings``: a Mahalanobis gate of 5 as in PERFORMANCE.md, no spawning, its
birth terms, its pruned-weight spread, its running-mean merge and clipping at 1). A second pair
runs both with the paper's birth terms, pruning and Table II merge (ours timed; Stone Soup with
its births given weight w / pS and no "birth" tag, no spread and its merge method replaced,
untimed), and one row runs ours with the paper's model (spawn, no clipping).
Timings: in this process (all its cores) and in a child pinned to one core; each filter is
quoted at its faster setting. One statistic on both sides: the time of a whole 100-scan run
divided by 100 (ms per step), median of repeats (ours 21 calls per run, Stone Soup
``SS_REPEATS`` runs of the same scans), then the median over the simulated runs. Stone Soup's
version is read at run time.
Reports ms per step (ours jitted, compile apart), mean OSPA (p = 1, c = 100 m) for both, the
extended-target comparison, and a 100-run Monte Carlo of our filter in one ``vmap``.

    python benchmarks/phd.py [--quick]

Last line: one JSON object (benchmark, metric, ours, anchor, anchor_name, ratio, higher_is_better,
ospa_ours, ospa_anchor, ...).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

PERM = [0, 2, 1, 3]  # ours [px, py, vx, vy] <-> Stone Soup [px, vx, py, vy]
SS_REPEATS = 3  # timed repeats of each Stone Soup run


def _stonesoup_version() -> str:
    import stonesoup

    return stonesoup.__version__


def _table2_reducer_class():
    """Stone Soup's reducer with Vo & Ma (2006) Table II merging: the heaviest remaining
    component j takes every remaining i with (m_i - m_j)^T P_i^-1 (m_i - m_j) < U, moment-matched
    at once; merged weights clipped at 1 as Stone Soup does."""
    from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer
    from stonesoup.types.state import TaggedWeightedGaussianState

    class Table2Reducer(GaussianMixtureReducer):
        def merge(self, components_list):
            rem = sorted(components_list, key=lambda c: -float(c.weight))
            out = []
            while rem:
                h = rem[0]
                mh = np.asarray(h.state_vector, float)
                group = [h] + [
                    c
                    for c in rem[1:]
                    if (
                        (d := np.asarray(c.state_vector, float) - mh).T
                        @ np.linalg.pinv(np.asarray(c.covar, float))
                        @ d
                    ).item()
                    < self.merge_threshold
                ]
                w = np.array([float(c.weight) for c in group])
                ms = [np.asarray(c.state_vector, float) for c in group]
                m = sum(wi * mi for wi, mi in zip(w, ms, strict=True)) / w.sum()
                P = (
                    sum(
                        wi * (np.asarray(c.covar, float) + (mi - m) @ (mi - m).T)
                        for wi, mi, c in zip(w, ms, group, strict=True)
                    )
                    / w.sum()
                )
                out.append(
                    TaggedWeightedGaussianState(
                        state_vector=m,
                        covar=P,
                        weight=min(float(w.sum()), 1.0),
                        tag=h.tag,
                        timestamp=h.timestamp,
                    )
                )
                taken = set(map(id, group))
                rem = [c for c in rem if id(c) not in taken]
            return out

    return Table2Reducer


def stonesoup_gmphd(
    Z_list,
    params,
    *,
    gate=5.0,
    prune=1e-5,
    merge=4.0,
    jmax=100,
    table2_merge=False,
    vo_ma_births=False,
):
    """Run Stone Soup's GM-PHD on a list of (m_k, 2) measurement arrays.

    Args:
        Z_list: measurements of each scan (m), T = 1 s apart.
        params: a ``jaxslam.tracking.PHDParams`` (its F, Q, H, R, pS, pD, clutter, births).
        table2_merge: replace the reducer's merge (each candidate against the running merged
            mean, pairwise moment updates) by Vo & Ma's Table II, jaxslam's default rule
            (paired with ours under ``merge_rule="table2"``; not timed).
        vo_ma_births: remove Stone Soup's two departures from Vo & Ma that remain once the
            merge rule is the same (a diagnostic, not timed): its updater scales the detection
            terms of birth components by pS (they are re-tagged before its "birth" test) and
            gives them no missed-detection term, and its pruning spreads the pruned weight
            over the survivors. Births then enter with weight w / pS and no "birth" tag (so
            both terms come out as in the paper) and the pruning drops the weight.

    Returns:
        (list of (n_k, 4) estimates in our state order, list of seconds per step).
    """
    from stonesoup.hypothesiser.distance import DistanceHypothesiser
    from stonesoup.hypothesiser.gaussianmixture import GaussianMixtureHypothesiser
    from stonesoup.measures import Mahalanobis
    from stonesoup.mixturereducer.gaussianmixture import GaussianMixtureReducer
    from stonesoup.models.measurement.linear import LinearGaussian
    from stonesoup.models.transition.linear import LinearGaussianTimeInvariantTransitionModel
    from stonesoup.predictor.kalman import KalmanPredictor
    from stonesoup.types.detection import Detection
    from stonesoup.types.state import TaggedWeightedGaussianState
    from stonesoup.updater.kalman import KalmanUpdater
    from stonesoup.updater.pointprocess import PHDUpdater

    _Table2Reducer = _table2_reducer_class()

    class _CV(LinearGaussianTimeInvariantTransitionModel):
        """F, Q per scan; identity / zero for a zero time interval (birth components)."""

        def matrix(self, time_interval=None, **kwargs):
            if time_interval is not None and time_interval.total_seconds() == 0:
                return np.eye(4)
            return self.transition_matrix

        def covar(self, time_interval=None, **kwargs):
            if time_interval is not None and time_interval.total_seconds() == 0:
                return np.zeros((4, 4))
            return self.covariance_matrix

    p = {k: np.asarray(v, dtype=float) for k, v in params._asdict().items()}
    F = p["F"][np.ix_(PERM, PERM)]
    Q = p["Q"][np.ix_(PERM, PERM)]
    tm = _CV(transition_matrix=F, covariance_matrix=Q)
    mm = LinearGaussian(ndim_state=4, mapping=(0, 2), noise_covar=p["R"])
    predictor = KalmanPredictor(tm)
    kupd = KalmanUpdater(mm)
    hyp = GaussianMixtureHypothesiser(
        DistanceHypothesiser(predictor, kupd, Mahalanobis(), missed_distance=gate),
        order_by_detection=True,
    )
    kappa = float(p["clutter_rate"] / p["clutter_area"])
    updater = PHDUpdater(
        kupd,
        clutter_spatial_density=kappa,
        prob_detection=float(p["p_detect"]),
        prob_survival=float(p["p_survival"]),
    )
    base = _Table2Reducer if table2_merge else GaussianMixtureReducer

    class _NoSpread(base):
        def prune(self, components_list):
            return [c for c in components_list if c.weight >= self.prune_threshold]

    reducer = (_NoSpread if vo_ma_births else base)(
        prune_threshold=prune,
        pruning=True,
        merge_threshold=merge,
        merging=True,
        max_number_components=jmax,
    )
    t0 = datetime.datetime(2020, 1, 1)
    wscale = 1.0 / float(p["p_survival"]) if vo_ma_births else 1.0
    btag = None if vo_ma_births else "birth"
    births = [
        (float(w) * wscale, m[PERM], P[np.ix_(PERM, PERM)])
        for w, m, P in zip(p["birth_weights"], p["birth_means"], p["birth_covs"], strict=True)
    ]
    state = set()
    estimates, times = [], []
    for k, Z in enumerate(Z_list):
        ts = t0 + datetime.timedelta(seconds=k)
        tic = time.perf_counter()
        dets = {Detection(z.reshape(2, 1), timestamp=ts, measurement_model=mm) for z in Z}
        current = set(state)
        for w, m, P in births:
            current.add(
                TaggedWeightedGaussianState(
                    state_vector=m.reshape(4, 1), covar=P, weight=w, tag=btag, timestamp=ts
                )
            )
        hyps = hyp.hypothesise(current, dets, timestamp=ts, order_by_detection=True)
        updated = updater.update(hyps)
        state = set(reducer.reduce(updated))
        times.append(time.perf_counter() - tic)
        est = []
        for c in sorted(state, key=lambda c: -float(c.weight)):
            if float(c.weight) > 0.5:
                est += [np.asarray(c.state_vector, float).ravel()[PERM]] * max(
                    int(np.round(float(c.weight))), 1
                )
        estimates.append(np.array(est).reshape(-1, 4))
    return estimates, times


def ospa_np(X, Y, p=1.0, c=100.0):
    """OSPA between two (n, d) arrays via scipy's optimal assignment (host-side reference)."""
    from scipy.optimize import linear_sum_assignment

    m, n = len(X), len(Y)
    if m == 0 and n == 0:
        return 0.0
    if m == 0 or n == 0:
        return float(c)
    if m > n:
        X, Y, m, n = Y, X, n, m
    D = np.minimum(np.linalg.norm(X[:, None, :2] - Y[None, :, :2], axis=-1), c) ** p
    r, col = linear_sum_assignment(D)
    return float(((D[r, col].sum() + c**p * (n - m)) / n) ** (1 / p))


def _configs(params):
    """(params, config) of our three rows."""
    from jaxslam.tracking import PHDConfig, gmphd

    return {
        # Stone Soup's rules (gmphd.stonesoup_settings): gate 5, no spawn, its birth terms, its
        # reducer's pruned-weight spread, running-mean merge and clipping at 1
        "same": gmphd.stonesoup_settings(params, gate=5.0),
        # the paper's birth terms, pruning and Table II merge; Stone Soup's gate, clip, no spawn
        "t2": (params, PHDConfig(use_spawn=False, max_merged_weight=1.0, gate=5.0)),
        "paper": (params, PHDConfig()),  # the paper: spawn, no clipping, Table II
    }


def timing(n_runs: int, headline_only: bool = False, ss_repeats: int = SS_REPEATS) -> dict:
    """Ours (the three configurations) and Stone Soup (its rules and the paper's) on the same
    ``n_runs`` simulated runs (seeds 100, 101, ...): per run (ms/step, mean OSPA, mean |card
    err|), our compile time and the largest merge-capacity overflow. ``headline_only``: only
    the timed pair (ours and Stone Soup under Stone Soup's rules)."""
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jaxslam.sim.tracking import MeasurementConfig, simulate_measurements, vo_ma_truth
    from jaxslam.tracking import evaluate_run, gmphd

    params = gmphd.vo_ma_params(dtype=jnp.float64)
    truth, alive = vo_ma_truth(100, jnp.float64)
    mcfg = MeasurementConfig(max_measurements=80)
    run = jax.jit(gmphd.run, static_argnames="config")

    def time_ours(pc, sc):
        p, c = pc
        tic = time.perf_counter()
        jax.block_until_ready(run(p, sc.Z, sc.Zmask, config=c))
        comp = time.perf_counter() - tic
        ts = []
        for _ in range(21):  # median of 21 calls of the 100-scan run (timings here are noisy)
            tic = time.perf_counter()
            _, info = jax.block_until_ready(run(p, sc.Z, sc.Zmask, config=c))
            ts.append(time.perf_counter() - tic)
        score = evaluate_run(info, truth, alive, 1.0, 100.0)
        return (
            (
                float(np.median(ts) / 100 * 1e3),
                float(jnp.mean(score.ospa)),
                float(jnp.mean(jnp.abs(score.n_est - score.n_true))),
            ),
            comp,
            int(jnp.max(info.prune_overflow)),
        )

    keys = ("same", "ss") if headline_only else ("same", "t2", "paper", "ss", "ss_paper")
    res = {k: [] for k in keys}
    compile_s, overflow = None, 0
    T = [np.asarray(truth[k])[np.asarray(alive[k])] for k in range(100)]
    for r in range(n_runs):
        sc = simulate_measurements(jax.random.PRNGKey(100 + r), truth, alive, params, mcfg)
        for name, pc in _configs(params).items():
            if name not in res:
                continue
            row, comp, over = time_ours(pc, sc)
            overflow = max(overflow, over)
            compile_s = comp if compile_s is None else compile_s
            res[name].append(row)
        Zl = [np.asarray(sc.Z[k])[np.asarray(sc.Zmask[k])] for k in range(100)]
        for name, paper in (("ss", False), ("ss_paper", True)):
            if name not in res:
                continue
            est, tt = stonesoup_gmphd(Zl, params, table2_merge=paper, vo_ma_births=paper)
            if name == "ss":  # as ours: whole-run time / scans, median of repeats
                run_ms = [float(np.sum(tt)) / len(tt) * 1e3]
                for _ in range(ss_repeats - 1):
                    _, tt = stonesoup_gmphd(Zl, params)
                    run_ms.append(float(np.sum(tt)) / len(tt) * 1e3)
            res[name].append(
                (
                    float(np.median(run_ms)) if name == "ss" else float("nan"),  # diagnostics
                    float(np.mean([ospa_np(T[k], est[k]) for k in range(100)])),
                    float(np.mean([abs(len(est[k]) - len(T[k])) for k in range(100)])),
                )
            )
        print(
            f"run {r} ({len(os.sched_getaffinity(0))} core(s)): "
            + ", ".join(f"{k} {v[-1]}" for k, v in res.items()),
            file=sys.stderr,
        )
    return {"res": res, "compile_s": compile_s, "overflow": overflow}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs (< 2 minutes)")
    ap.add_argument(
        "--timing-only", action="store_true", help="only the timed comparison, as one JSON line"
    )
    ap.add_argument(
        "--one-core", action="store_true", help="pin this process to one CPU core first"
    )
    args = ap.parse_args(argv)
    if args.one_core:  # before jax starts: XLA sizes its thread pool from the affinity
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    n_ss_runs = 1 if args.quick else 3
    ss_repeats = SS_REPEATS
    if args.timing_only:  # (--quick: only the headline pair, to stay within 2 minutes)
        print(json.dumps(timing(n_ss_runs, headline_only=args.quick, ss_repeats=ss_repeats)))
        return 0
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    from jaxslam.sim.tracking import MeasurementConfig, simulate_measurements, vo_ma_truth
    from jaxslam.tracking import ETPHDConfig, etphd, evaluate_run, gmphd

    n_mc = 100
    params = gmphd.vo_ma_params(dtype=jnp.float64)
    truth, alive = vo_ma_truth(100, jnp.float64)
    mcfg = MeasurementConfig(max_measurements=80)
    params_same, cfg_same = _configs(params)["same"]

    # the timed comparison in this process (all its cores) and in a child pinned to one core:
    # XLA:CPU's thread hand-offs cost more than these small kernels, and Stone Soup's time moves
    # too; each side is quoted at the faster of the two (as PERFORMANCE.md does for the
    # anchors' thread counts)
    cores = len(os.sched_getaffinity(0))
    t_all = timing(n_ss_runs, ss_repeats=ss_repeats)
    t_one = None
    if cores > 1:
        cmd = [sys.executable, __file__, "--timing-only", "--one-core"]
        out = subprocess.run(
            cmd + (["--quick"] if args.quick else []), capture_output=True, text=True, check=True
        )
        t_one = json.loads(out.stdout.strip().splitlines()[-1])
    res = t_all["res"]
    compile_s, overflow = t_all["compile_s"], t_all["overflow"]
    med = {k: np.median(np.array(v), axis=0) for k, v in res.items()}
    med1 = dict(med)
    if t_one:  # same filters, same numbers: only the times differ
        med1.update({k: np.median(np.array(v), axis=0) for k, v in t_one["res"].items()})
        for k in t_one["res"]:
            np.testing.assert_allclose(
                np.array(t_one["res"][k])[:, 1:], np.array(res[k])[:, 1:], rtol=1e-12
            )
    ours_ms = min(float(med["same"][0]), float(med1["same"][0]))
    ss_ms = min(float(med["ss"][0]), float(med1["ss"][0]))
    cores_ours = cores if float(med["same"][0]) <= float(med1["same"][0]) else 1
    cores_ss = cores if float(med["ss"][0]) <= float(med1["ss"][0]) else 1
    ss_version = _stonesoup_version()
    ospa_ours, card_ours = (float(x) for x in med["same"][1:])
    ospa_ss, card_ss = (float(x) for x in med["ss"][1:])

    # Monte Carlo: 100 runs of simulate + filter + OSPA in one vmap
    def mc_one(key):
        sc = simulate_measurements(key, truth, alive, params, mcfg)
        _, info = gmphd.run(params_same, sc.Z, sc.Zmask, cfg_same)
        s = evaluate_run(info, truth, alive, 1.0, 100.0)
        return s.ospa, jnp.abs(s.n_est - s.n_true)

    mc = jax.jit(jax.vmap(mc_one))
    keys = jax.random.split(jax.random.PRNGKey(7), n_mc)
    tic = time.perf_counter()
    jax.block_until_ready(mc(keys))
    mc_compile = time.perf_counter() - tic
    tic = time.perf_counter()
    o_mc, c_mc = jax.block_until_ready(mc(jax.random.split(jax.random.PRNGKey(8), n_mc)))
    mc_s = time.perf_counter() - tic

    # extended targets: ET-GM-PHD vs point GM-PHD (which over-counts), one vmap each
    n_et = 4 if args.quick else 100
    n_et_scans = 60 if args.quick else 100
    p_ext = gmphd.vo_ma_params(clutter_rate=10.0, meas_rate=10.0, dtype=jnp.float64)
    ecfg = MeasurementConfig(max_measurements=64, extended=True)
    etc = ETPHDConfig()
    p_ext_ss, cfg_ext_ss = gmphd.stonesoup_settings(p_ext)  # the point filter: Stone Soup's rules

    truth_e, alive_e = truth[:n_et_scans], alive[:n_et_scans]

    def et_one(key, extended):
        sc = simulate_measurements(key, truth_e, alive_e, p_ext, ecfg)
        if extended:
            _, info = etphd.run(p_ext, sc.Z, sc.Zmask, etc)
        else:
            _, info = gmphd.run(p_ext_ss, sc.Z, sc.Zmask, cfg_ext_ss)
        s = evaluate_run(info, truth_e, alive_e, 1.0, 100.0)
        return jnp.mean(s.ospa), jnp.mean(jnp.abs(s.n_est - s.n_true))

    ekeys = jax.random.split(jax.random.PRNGKey(9), n_et)
    et_res = {}
    for name, ext in (("ET-GM-PHD", True), ("GM-PHD", False)):
        f = jax.jit(jax.vmap(lambda k, ext=ext: et_one(k, ext)))
        tic = time.perf_counter()
        o, c = jax.block_until_ready(f(ekeys))
        et_res[name] = (float(jnp.mean(o)), float(jnp.mean(c)), time.perf_counter() - tic)

    ours, anchor = ours_ms, ss_ms
    ratio = anchor / ours
    print()
    print(
        f"Vo & Ma scenario (100 scans, 50 clutter/scan), float64, CPU, median of {n_ss_runs} run(s); "
        f"ms/step = whole-run time / 100, median of repeats on both sides (ours 21, Stone Soup {ss_repeats})"
    )
    print(
        f"{'':50s} {f'ms/step, {cores} cores':>16s} {'ms/step, 1 core':>16s} "
        f"{'mean OSPA (m)':>14s} {'mean |card err|':>16s}"
    )
    rows_ = (
        ("jaxslam GM-PHD, Stone Soup's rules (jit)", "same"),
        (f"Stone Soup {ss_version} GM-PHD (gate 5)", "ss"),
        ("jaxslam, paper's births/pruning/merge (jit)", "t2"),
        ("Stone Soup, same changes (untimed)", "ss_paper"),
        ("jaxslam GM-PHD, paper (spawn, no clip)", "paper"),
    )
    for name, k in rows_:
        ms, o, ce = med[k]
        ms1 = med1[k][0] if t_one and k in t_one["res"] else float("nan")
        print(f"{name:50s} {ms:16.3f} {ms1:16.3f} {o:14.3f} {ce:16.3f}")
    print(
        f"ratio Stone Soup / ours (same settings, each at its faster setting): {ratio:.1f} "
        f"({cores} cores: {med['ss'][0] / med['same'][0]:.1f}"
        + (f", 1 core: {med1['ss'][0] / med1['same'][0]:.1f})" if t_one else ")")
    )
    d_same = [a[1] - b[1] for a, b in zip(res["same"], res["ss"], strict=True)]
    d_t2 = [a[1] - b[1] for a, b in zip(res["t2"], res["ss_paper"], strict=True)]
    print(
        "per-run mean OSPA, ours - Stone Soup (m): Stone Soup's rules "
        + ", ".join(f"{d:+.1e}" for d in d_same)
        + "; paper's births/pruning/merge in both "
        + ", ".join(f"{d:+.1e}" for d in d_t2)
    )
    print(
        f"compile (ours, first call of the 100-scan scan): {compile_s:.1f} s; "
        f"max pruned survivors over merge capacity: {overflow}"
    )
    print(
        f"Monte Carlo {n_mc} runs (simulate+filter+OSPA, one vmap): {mc_s:.2f} s "
        f"(compile+first {mc_compile:.1f} s); mean OSPA {float(jnp.mean(o_mc)):.2f} m, "
        f"mean |card err| {float(jnp.mean(c_mc)):.3f}"
    )
    print(
        f"Extended targets (gamma = 10, 10 clutter/scan, {n_et_scans} scans), {n_et} runs, one vmap:"
    )
    for name, (o, c, s) in et_res.items():
        print(
            f"  {name:12s} mean OSPA {o:7.2f} m  mean |card err| {c:6.3f}  "
            f"({s:.1f} s incl. compile)"
        )
    out = {
        "benchmark": "phd",
        "metric": "ms per step, Vo & Ma GM-PHD",
        "ours": round(ours, 4),
        "anchor": round(anchor, 3),
        "anchor_name": f"stonesoup {ss_version} GM-PHD (Mahalanobis gate 5)",
        "ratio": round(ratio, 2),
        "higher_is_better": False,
        "anchor_version": ss_version,
        "cores_ours": cores_ours,
        "cores_anchor": cores_ss,
        "statistic": "whole-run time / 100 scans, median of repeats, median over runs (both sides)",
        "ospa_ours": round(ospa_ours, 3),
        "ospa_anchor": round(ospa_ss, 3),
        "ospa_diff_per_run": [float(f"{d:.3g}") for d in d_same],
        "ospa_diff_per_run_paper_rules": [float(f"{d:.3g}") for d in d_t2],
        "ospa_ours_paper_rules": round(float(med["t2"][1]), 3),
        "ospa_anchor_paper_rules": round(float(med["ss_paper"][1]), 3),
        "ms_ours_paper_rules": round(min(float(med["t2"][0]), float(med1["t2"][0])), 4),
        "ms_ours_all_cores": round(float(med["same"][0]), 4),
        "ms_anchor_all_cores": round(float(med["ss"][0]), 3),
        "ms_ours_one_core": round(float(med1["same"][0]), 4) if t_one else None,
        "ms_anchor_one_core": round(float(med1["ss"][0]), 3) if t_one else None,
        "card_err_ours": round(card_ours, 4),
        "card_err_anchor": round(card_ss, 4),
        "ospa_ours_paper_settings": round(float(med["paper"][1]), 3),
        "ms_ours_paper_settings": round(min(float(med["paper"][0]), float(med1["paper"][0])), 4),
        "compile_s": round(compile_s, 2),
        "mc_runs": n_mc,
        "mc_seconds": round(mc_s, 3),
        "mc_mean_ospa": round(float(jnp.mean(o_mc)), 3),
        "et_mean_ospa": round(et_res["ET-GM-PHD"][0], 3),
        "et_card_err": round(et_res["ET-GM-PHD"][1], 4),
        "point_on_extended_mean_ospa": round(et_res["GM-PHD"][0], 3),
        "point_on_extended_card_err": round(et_res["GM-PHD"][1], 4),
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
