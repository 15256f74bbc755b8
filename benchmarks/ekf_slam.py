"""EKF-SLAM Monte Carlo throughput: jaxslam vs NumPy, on equal cores.

Usage: ``python benchmarks/ekf_slam.py [--quick] [--runs N] [--batch-size B] [--np-batches 8,16,...]
[--np-repeats K] [--loop-runs K] [--setting one|all|both]``

Scenario: the course's cloister world (36 landmarks, state 75), 200 steps, every landmark seen every
step (7,200 landmark updates per run), float64.

- Ours: ``jaxslam.pipelines.ekf_slam.monte_carlo`` (simulation + filter of every run, chunks of
  ``batch_size`` runs vmapped under ``lax.map``, one stream of the compiled program per core it may
  use); compile time apart.
- Anchor 1, the NumPy course loop (``benchmarks/baselines/ekf_numpy.run_ekf``): one Python loop per
  run, timed on a sample of runs (its cost per run does not depend on the run) and scaled.
- Anchor 2, batched NumPy (``benchmarks/baselines/ekf_numpy_batched``): the runs along a leading
  axis, the same sequential gated updates and rank-2 covariance update vectorised over runs; timed
  at several batch sizes, quoted at its best.

Two settings, each measured in its own child process: **one core** (the child pinned to one core
by ``os.sched_setaffinity`` before JAX or NumPy start: ours one stream, NumPy in that process) and
**all cores** (ours one stream per core; NumPy split over one process per core, each with one BLAS
thread, started together). Statistic: median of repeats on both sides. The headline is ours vs
batched NumPy, both on all cores. The last line is the JSON summary.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


# ----------------------------------------------------------------------------------- NumPy workers
def _np_worker(kind, data, batch, repeats, barrier, queue):
    """One anchor process: warm up, start with the others, time ``repeats`` units of work.

    A unit is one run of the loop (``kind="loop"``, run j of ``data``) or one batch of ``batch``
    runs (``kind="batched"``). Puts the list of seconds per unit on ``queue``.
    """

    from benchmarks.baselines.ekf_numpy import run_ekf
    from benchmarks.baselines.ekf_numpy_batched import run_ekf_batched

    pose0, controls, z, mask, truth, Q, S, joseph, init = data
    kw = dict(joseph=joseph, init=init)
    run_ekf_batched(
        pose0, controls[:2, :3], z[:2, :3], mask[:2, :3], Q, S, truth=truth[:2, :3], **kw
    )
    if barrier is not None:
        barrier.wait()
    times, cpu = [], []
    for j in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        if kind == "loop":
            r = j % controls.shape[0]
            run_ekf(pose0, controls[r], z[r], mask[r], Q, S, truth=truth[r], **kw)
        else:
            sl = slice(0, batch)
            run_ekf_batched(pose0, controls[sl], z[sl], mask[sl], Q, S, truth=truth[sl], **kw)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    queue.put((times, cpu))
    return times, cpu


def _np_throughput(kind, data, batch, repeats, procs):
    """Runs/s of an anchor on ``procs`` processes (1: in this process): ``procs`` x runs per unit
    over the median unit time (all processes' units pooled); then the median seconds per unit and
    the runs per CPU-second (runs per unit over its median CPU time)."""
    import multiprocessing as mp

    import numpy as np

    per_unit = 1 if kind == "loop" else batch
    if procs == 1:
        times, cpu = _np_worker(kind, data, batch, repeats, None, _ListQueue())
    else:
        ctx = mp.get_context("spawn")
        q, bar = ctx.Queue(), ctx.Barrier(procs)
        ps = [
            ctx.Process(target=_np_worker, args=(kind, data, batch, repeats, bar, q))
            for _ in range(procs)
        ]
        for p in ps:
            p.start()
        got = [q.get() for _ in ps]
        times, cpu = [t for g in got for t in g[0]], [t for g in got for t in g[1]]
        for p in ps:
            p.join()
    med = float(np.median(times))
    return procs * per_unit / med, med, per_unit / float(np.median(cpu))


class _ListQueue(list):
    def put(self, x):
        self.append(x)


# ----------------------------------------------------------------------------------- one setting
def measure(args) -> dict:
    """Everything of one setting, on the cores this process may use."""
    cores = len(os.sched_getaffinity(0))
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    from jaxslam.ekf import EkfParams
    from jaxslam.pipelines.ekf_slam import (
        default_config,
        default_streams,
        monte_carlo,
        run_simulated,
    )
    from jaxslam.sim.worlds import CloisterScenario, simulate

    runs, repeats = args.runs, args.repeats
    sc = CloisterScenario()
    params = EkfParams.from_std(sc.q, sc.s)
    over = {k: v for k, v in (("unroll", args.unroll), ("block", args.block)) if v is not None}
    over["linearization"] = args.linearization
    cfg = default_config(sc, **over)
    key = jax.random.PRNGKey(0)
    streams = default_streams(runs, args.batch_size)

    def call(k):
        return monte_carlo(k, runs, params, sc, cfg, batch_size=args.batch_size, streams=streams)

    t0 = time.perf_counter()
    jax.block_until_ready(call(key))
    first = time.perf_counter() - t0
    t_ours, c_ours = [], []
    for r in range(repeats):
        c0 = time.process_time()
        t0 = time.perf_counter()
        jax.block_until_ready(call(jax.random.fold_in(key, r + 1)))
        t_ours.append(time.perf_counter() - t0)
        c_ours.append(time.process_time() - c0)
    t_ours, c_ours = float(np.median(t_ours)), float(np.median(c_ours))

    # single-run latency per step (one jitted run of 200 steps, simulation included)
    one = jax.jit(lambda k: run_simulated(k, params, sc, cfg)[1].nis)
    jax.block_until_ready(one(key))
    lat = []
    for r in range(max(repeats, 3)):
        t0 = time.perf_counter()
        jax.block_until_ready(one(jax.random.fold_in(key, 100 + r)))
        lat.append(time.perf_counter() - t0)

    # the anchors' runs: simulated like ours, as NumPy arrays
    nb = max(args.np_batches)
    sims = jax.tree.map(np.asarray, jax.vmap(lambda k: simulate(k, sc))(jax.random.split(key, nb)))
    data = (
        np.asarray(sc.start),
        sims.controls,
        sims.z,
        sims.mask,
        sims.truth,
        np.asarray(params.Q),
        np.asarray(params.S),
        cfg.joseph,
        cfg.init,
    )
    loop_rps, loop_s, loop_cpu = _np_throughput("loop", data, 1, args.loop_runs, cores)
    batched, batched_cpu = {}, {}
    for b in args.np_batches:
        batched[b], _, batched_cpu[b] = _np_throughput("batched", data, b, args.np_repeats, cores)
    best_b = max(batched, key=batched.get)
    return {
        "cores": cores,
        "streams": streams,
        "ours_rps": runs / t_ours,
        "ours_s": t_ours,
        "ours_rpcpu": runs / c_ours,
        "loop_rpcpu": loop_cpu,
        "batched_rpcpu": {str(k): v for k, v in batched_cpu.items()},
        "compile_s": max(first - t_ours, 0.0),
        "ours_step_us": float(np.median(lat)) / sc.steps * 1e6,
        "loop_rps": loop_rps,
        "loop_step_us": loop_s / sc.steps * 1e6,
        "batched_rps": {str(k): v for k, v in batched.items()},
        "batched_best": best_b,
        "block": cfg.block,
        "unroll": cfg.unroll,
        "joseph": cfg.joseph,
        "backend": jax.default_backend(),
    }


def _child(args, setting: str) -> dict:
    """Run :func:`measure` in a child process, pinned to one core for ``setting="one"``."""
    cmd = [sys.executable, os.path.abspath(__file__), "--_worker", *sys.argv[1:]]
    cpu0 = min(os.sched_getaffinity(0))
    pre = (lambda: os.sched_setaffinity(0, {cpu0})) if setting == "one" else None
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    out = subprocess.run(cmd, env=env, preexec_fn=pre, capture_output=True, text=True, check=False)
    if out.returncode:
        sys.stderr.write(out.stderr)
        raise SystemExit(f"benchmark child ({setting} core) failed")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer runs and repeats (a few minutes)")
    ap.add_argument("--runs", type=int, default=None)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument(
        "--unroll",
        type=int,
        default=None,
        help="measurement-loop unroll (default: default_config's)",
    )
    ap.add_argument(
        "--block",
        type=int,
        default=None,
        help="updates per covariance pass (default: default_config's)",
    )
    ap.add_argument(
        "--np-batches", default=None, help="batch sizes tried for batched NumPy, comma-separated"
    )
    ap.add_argument(
        "--np-repeats", type=int, default=None, help="timed batches per process, batched NumPy"
    )
    ap.add_argument(
        "--loop-runs", type=int, default=None, help="timed runs per process, NumPy loop"
    )
    ap.add_argument("--setting", choices=("one", "all", "both"), default="both")
    ap.add_argument(
        "--linearization", choices=("standard", "fej"), default="standard",
        help="our filter's Jacobians (the NumPy anchors run the standard filter)",
    )  # fmt: skip
    ap.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    args.runs = args.runs or (200 if args.quick else 1000)
    args.repeats = args.repeats or (2 if args.quick else 3)
    args.np_batches = [
        int(b)
        for b in (args.np_batches or ("16,64" if args.quick else "8,16,32,64,128")).split(",")
    ]
    args.np_repeats = args.np_repeats or (2 if args.quick else 3)
    args.loop_runs = args.loop_runs or (2 if args.quick else 4)
    if args._worker:
        print(json.dumps(measure(args)))
        return

    import numpy as np

    cores_all = len(os.sched_getaffinity(0))
    res = {}
    for setting in ("one", "all") if args.setting == "both" else (args.setting,):
        if setting == "all" and cores_all == 1 and "one" in res:
            res["all"] = res["one"]
            continue
        res[setting] = _child(args, setting)

    r0 = next(iter(res.values()))
    print(
        f"EKF-SLAM Monte Carlo, cloister world (36 landmarks, 200 steps, float64), backend {r0['backend']}, "
        f"NumPy {np.__version__}"
    )
    print(
        f"{'runs/s':44s}{'jaxslam':>10s}{'NumPy loop':>12s}{'ratio':>8s}{'NumPy batched':>15s}{'ratio':>8s}"
    )
    for r in res.values():
        b = r["batched_best"]
        lab = f"{r['cores']} core(s): ours {r['streams']} stream(s), NumPy {r['cores']} proc."
        print(
            f"{lab:44s}{r['ours_rps']:10.1f}{r['loop_rps']:12.2f}{r['ours_rps'] / r['loop_rps']:8.1f}"
            f"{r['batched_rps'][str(b)]:15.1f}{r['ours_rps'] / r['batched_rps'][str(b)]:8.1f}"
        )
    for r in res.values():
        b = r["batched_best"]
        print(
            f"  {r['cores']} core(s), runs per CPU-second: ours {r['ours_rpcpu']:.2f}, loop {r['loop_rpcpu']:.3f} "
            f"({r['ours_rpcpu'] / r['loop_rpcpu']:.1f}x), batched (batch {b}) {r['batched_rpcpu'][str(b)]:.2f} "
            f"({r['ours_rpcpu'] / r['batched_rpcpu'][str(b)]:.1f}x)"
        )
    for r in res.values():
        tried = ", ".join(f"{k}: {v:.1f}" for k, v in r["batched_rps"].items())
        print(
            f"  batched NumPy runs/s by batch size, {r['cores']} core(s): {tried} (best {r['batched_best']})"
        )
    for r in res.values():
        per_core = r["ours_rps"] / r["cores"]
        print(
            f"  {r['cores']} core(s): ours per core {per_core:.1f} runs/s = {per_core / (r['loop_rps'] / r['cores']):.1f}x "
            f"the loop per core; time for {args.runs} runs {r['ours_s']:.2f} s; compile {r['compile_s']:.1f} s"
        )
    r1 = res.get("one", r0)
    print(
        f"  single run, per step [us] (1 core): ours {r1['ours_step_us']:.1f}, NumPy loop {r1['loop_step_us']:.1f}, "
        f"{r1['loop_step_us'] / r1['ours_step_us']:.1f}x"
    )
    print(
        f"(ours: median of {args.repeats} calls of {args.runs} runs, batch_size {args.batch_size}, block {r0['block']}, "
        f"unroll {r0['unroll']}; NumPy loop: median of {args.loop_runs} runs per process, scaled; batched NumPy: "
        f"median of {args.np_repeats} batches per process; one-core setting pinned by sched_setaffinity; "
        "headline: all cores, ours vs batched NumPy at its best batch)"
    )
    head = res.get("all", r0)
    hb = head["batched_best"]
    anchor = head["batched_rps"][str(hb)]
    out = {
        "benchmark": "ekf_slam_monte_carlo",
        "metric": "runs_per_s",
        "ours": round(head["ours_rps"], 3),
        "anchor": round(anchor, 3),
        "anchor_name": f"batched NumPy EKF-SLAM (benchmarks/baselines/ekf_numpy_batched.py, batch {hb}, "
        f"{head['cores']} processes)",
        "ratio": round(head["ours_rps"] / anchor, 3),
        "higher_is_better": True,
        "anchor_version": np.__version__,
        "cores_ours": head["cores"],
        "cores_anchor": head["cores"],
        "runs": args.runs,
        "batch_size": args.batch_size,
        "block": head["block"],
        "unroll": head["unroll"],
        "streams": head["streams"],
        "anchor_batch": hb,
        "loop_anchor": round(head["loop_rps"], 3),
        "ratio_loop": round(head["ours_rps"] / head["loop_rps"], 3),
        "compile_s": round(head["compile_s"], 2),
        "backend": head["backend"],
    }
    if "one" in res:
        o = res["one"]
        out.update(
            ours_one_core=round(o["ours_rps"], 3),
            loop_one_core=round(o["loop_rps"], 3),
            batched_one_core=round(o["batched_rps"][str(o["batched_best"])], 3),
            ratio_loop_one_core=round(o["ours_rps"] / o["loop_rps"], 3),
            ratio_batched_one_core=round(
                o["ours_rps"] / o["batched_rps"][str(o["batched_best"])], 3
            ),
            anchor_batch_one_core=o["batched_best"],
            single_run_step_us_ours=round(o["ours_step_us"], 2),
            single_run_step_us_anchor=round(o["loop_step_us"], 2),
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
