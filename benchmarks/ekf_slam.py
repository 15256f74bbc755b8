"""EKF-SLAM Monte Carlo throughput: jaxslam (one jitted, vmapped call) vs the NumPy course loop.

Usage: ``python benchmarks/ekf_slam.py [--quick] [--runs N] [--batch-size B]``

Scenario: the course's cloister world (36 landmarks, state 75), 200 steps, every landmark seen every
step (7,200 landmark updates per run), float64. Ours: ``jaxslam.pipelines.ekf_slam.monte_carlo``
(simulation + filter of every run, chunks of ``batch_size`` runs vmapped under ``lax.map``); compile
time is reported apart. Anchor: ``benchmarks/baselines/ekf_numpy.run_ekf`` on the same simulated
runs, timed on a sample of runs and scaled (its cost per run does not depend on the run). The
last line is the JSON summary (ratio = our runs/s over the anchor's).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from benchmarks.baselines.ekf_numpy import run_ekf  # noqa: E402
from jaxslam.ekf import EkfParams  # noqa: E402
from jaxslam.pipelines.ekf_slam import default_config, monte_carlo, run_simulated  # noqa: E402
from jaxslam.sim.worlds import CloisterScenario, simulate  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and repeats (< 2 minutes)")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--unroll", type=int, default=None, help="measurement-loop unroll (default: default_config's)")
    args = ap.parse_args()
    runs = args.runs or (200 if args.quick else 1000)
    repeats = args.repeats or (2 if args.quick else 3)
    n_np = 2 if args.quick else 5

    sc = CloisterScenario()
    params = EkfParams.from_std(sc.q, sc.s)
    cfg = default_config(sc) if args.unroll is None else default_config(sc, unroll=args.unroll)
    key = jax.random.PRNGKey(0)

    # ours: Monte Carlo in one jitted call
    t0 = time.perf_counter()
    jax.block_until_ready(monte_carlo(key, runs, params, sc, cfg, batch_size=args.batch_size))
    first = time.perf_counter() - t0
    times = []
    for r in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(monte_carlo(jax.random.fold_in(key, r + 1), runs, params, sc, cfg, batch_size=args.batch_size))
        times.append(time.perf_counter() - t0)
    t_ours = float(np.median(times))
    compile_s = max(first - t_ours, 0.0)
    ours_rps = runs / t_ours

    # anchor: the NumPy loop on the same kind of runs
    keys = jax.random.split(key, n_np)
    sims = [jax.tree.map(np.asarray, simulate(k, sc)) for k in keys]
    Q, S = np.asarray(params.Q), np.asarray(params.S)
    t_np = []
    for s in sims:
        t0 = time.perf_counter()
        run_ekf(np.asarray(sc.start), s.controls, s.z, s.mask, Q, S, joseph=cfg.joseph, init=cfg.init, truth=s.truth)
        t_np.append(time.perf_counter() - t0)
    np_per_run = float(np.median(t_np))
    np_rps = 1.0 / np_per_run

    # single-run latency per step (ours: one jitted run of 200 steps; includes the simulation)
    one = jax.jit(lambda k: run_simulated(k, params, sc, cfg)[1].nis)
    jax.block_until_ready(one(key))
    lat = []
    for r in range(max(repeats, 3)):
        t0 = time.perf_counter()
        jax.block_until_ready(one(jax.random.fold_in(key, 100 + r)))
        lat.append(time.perf_counter() - t0)
    ours_step_us = float(np.median(lat)) / sc.steps * 1e6
    np_step_us = np_per_run / sc.steps * 1e6

    ratio = ours_rps / np_rps
    print(f"EKF-SLAM Monte Carlo, cloister world (36 landmarks, 200 steps, float64), backend {jax.default_backend()}")
    print(f"{'':34s}{'jaxslam':>14s}{'NumPy loop':>14s}{'ratio':>10s}")
    print(f"{'Monte Carlo runs/s':34s}{ours_rps:14.1f}{np_rps:14.2f}{ratio:10.1f}")
    print(f"{'time for ' + str(runs) + ' runs [s]':34s}{t_ours:14.2f}{runs * np_per_run:14.1f}{'':>10s}")
    print(f"{'single run, per step [us]':34s}{ours_step_us:14.1f}{np_step_us:14.1f}{np_step_us / ours_step_us:10.1f}")
    print(f"{'compile time [s]':34s}{compile_s:14.1f}{'-':>14s}")
    print(f"(ours: median of {repeats} calls, batch_size {args.batch_size}, unroll {cfg.unroll}; NumPy: median of {n_np} runs, scaled)")
    print(json.dumps({
        "benchmark": "ekf_slam_monte_carlo",
        "metric": "runs_per_s",
        "ours": round(ours_rps, 3),
        "anchor": round(np_rps, 3),
        "anchor_name": "NumPy course EKF-SLAM loop (benchmarks/baselines/ekf_numpy.py)",
        "ratio": round(ratio, 3),
        "higher_is_better": True,
        "runs": runs,
        "batch_size": args.batch_size,
        "unroll": cfg.unroll,
        "compile_s": round(compile_s, 2),
        "single_run_step_us_ours": round(ours_step_us, 2),
        "single_run_step_us_anchor": round(np_step_us, 2),
        "backend": jax.default_backend(),
    }))


if __name__ == "__main__":
    main()
