"""Pose-graph optimisation: our JAX LM (sparse direct solve) against GTSAM LM, per shared file.

For each file of ``../shared/data/posegraph`` that GTSAM solves: nodes, edges, GTSAM LM error and
time (``LevenbergMarquardtOptimizer(graph, initial, LevenbergMarquardtParams()).optimize()``, its
documented use: default parameters, maxIterations 100, prior sigma 1e-4 on the first pose, as in
GTSAM_REFERENCE.md; time = optimiser construction + optimize(), so GTSAM orders and analyses the
system on every call), our error and times and our compile time in its own column, the relative
error difference (ours - GTSAM) / GTSAM (<= 0: ours is equal or lower). float64 throughout.

Two times of ours, both compiled (compilation reported apart, one warm-up call untimed):
- cold: the sparsity-pattern and symbolic-factorisation cache is cleared before every timed call,
  so each call orders and analyses the system as GTSAM does: what a user solving a graph once
  pays. The headline ratio is GTSAM time / our cold time (> 1: we are faster).
- warm: the cache kept (incremental use: the same graph structure solved again), shown as context.
Statistic: median of --runs calls on both sides (21 for files GTSAM solves in under 50 ms, one
for files where one GTSAM call takes over 5 s).
Cores: both sides run in this process with every core it may use (GTSAM's TBB, CHOLMOD's BLAS).

Ours runs with GTSAM's stopping tolerances (rel 1e-5, abs 1e-5; then both take the same
iterations); ``--ours-default-tol`` times the library default (rel 1e-10) instead.

Usage: ``python benchmarks/pose_graph.py [--quick] [--runs 3] [--files a.g2o b.g2o]
[--ours-default-tol]``.
The last line is one JSON object (geometric mean of the time ratios; worst error difference).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxslam.data import data_available, data_path  # noqa: E402
from jaxslam.io.g2o import load_posegraph  # noqa: E402
from jaxslam.posegraph import SolverConfig, solve_jit  # noqa: E402
from jaxslam.posegraph.gtsam_backend import optimize_gtsam  # noqa: E402
from jaxslam.posegraph.linsolve import available_backends, clear_cache  # noqa: E402

QUICK = [
    "gtsam/noisyToyGraph.txt",
    "gtsam/pose2example.txt",
    "gtsam/w100.graph",
    "se-sync/MIT.g2o",
    "se-sync/CSAIL.g2o",
    "se-sync/intel.g2o",
    "dpgo/input_M3500_g2o.g2o",
    "gtsam/toyExample.g2o",
    "se-sync/smallGrid3D.g2o",
]
FULL = [
    "gtsam/noisyToyGraph.txt",
    "gtsam/pose2example.txt",
    "gtsam/w100.graph",
    "se-sync/MIT.g2o",
    "se-sync/CSAIL.g2o",
    "se-sync/intel.g2o",
    "se-sync/manhattan.g2o",
    "se-sync/kitti_05.g2o",
    "se-sync/kitti_00.g2o",
    "se-sync/kitti_02.g2o",
    "se-sync/city10000.g2o",
    "se-sync/ais2klinik.g2o",
    "gtsam/w20000.txt",
    "dpgo/input_M3500_g2o.g2o",
    "dpgo/kitti_06.g2o",
    "dpgo/input_INTEL_g2o.g2o",
    "gtsam/Klaus3.g2o",
    "gtsam/pose3example.txt",
    "gtsam/toyExample.g2o",
    "gtsam/pose3example-grid.txt",
    "se-sync/tinyGrid3D.g2o",
    "se-sync/smallGrid3D.g2o",
    "se-sync/parking-garage.g2o",
    "se-sync/sphere2500.g2o",
    "se-sync/sphere_bignoise_vertex3.g2o",
    "se-sync/torus3D.g2o",
    "se-sync/cubicle.g2o",
]

GTSAM_CFG = SolverConfig(rel_tol=1e-5, abs_tol=1e-5)  # GTSAM's defaults
# ours with GTSAM's stopping tolerances: the same LM (lambda schedule, damping, gain-ratio rule)
# then takes exactly GTSAM's iterations, so the times compare like with like. The library
# default (SolverConfig(): rel 1e-10, abs 1e-12, a step or two more, error at or below GTSAM's
# by construction) is timed with --ours-default-tol.
OURS_CFG = SolverConfig(rel_tol=1e-5, abs_tol=1e-5)


def _shape_key(graph):
    return tuple((a.shape, str(a.dtype)) for a in jax.tree_util.tree_leaves(graph))


def run(files, runs, ours_cfg=OURS_CFG):
    compiled: dict = {}
    rows = []
    for rel in files:
        parts = ("posegraph", *rel.split("/"))
        if not data_available(*parts):
            print(f"# skip {rel}: not in the data folder", file=sys.stderr)
            continue
        graph, data = load_posegraph(data_path(*parts))
        g_times, g_res = [], None
        g_res, dt = optimize_gtsam(graph, GTSAM_CFG)
        # sub-50-ms solves move by 2-3x between single calls here: median of 21 calls for them
        reps = runs if dt > 0.05 else max(runs, 21)
        if dt > 5.0:  # GTSAM needs 10-50 s (up to 100 iterations): one call per side
            reps = 1
        g_times.append(dt)
        for _ in range(reps - 1):
            g_res, dt = optimize_gtsam(graph, GTSAM_CFG)
            g_times.append(dt)
        key = _shape_key(graph)
        if key in compiled:
            fn, c_s, shared = compiled[key], 0.0, True
        else:
            t0 = time.perf_counter()
            fn = solve_jit.lower(graph, config=ours_cfg).compile()
            c_s, shared = time.perf_counter() - t0, False
            compiled[key] = fn
        o_times, w_times, o_res = [], [], None
        jax.block_until_ready(fn(graph).final_error)  # warm-up (first-call allocations), untimed
        for _ in range(reps):
            clear_cache()  # cold: pattern, ordering and symbolic analysis redone in the call
            t0 = time.perf_counter()
            o_res = fn(graph)
            jax.block_until_ready(o_res.final_error)
            o_times.append(time.perf_counter() - t0)
        for _ in range(reps):
            t0 = time.perf_counter()
            w_res = fn(graph)
            jax.block_until_ready(w_res.final_error)
            w_times.append(time.perf_counter() - t0)
        gt_fail = int(g_res.iterations) == 0 and float(g_res.final_error) >= float(
            g_res.initial_error
        )
        e_g, e_o = float(g_res.final_error), float(o_res.final_error)
        rows.append(
            dict(
                file=rel,
                dim=data.dim,
                nodes=data.num_poses,
                edges=data.num_edges,
                err_init=float(o_res.initial_error),
                gtsam_err=e_g,
                gtsam_iters=int(g_res.iterations),
                gtsam_s=statistics.median(g_times),
                ours_err=e_o,
                ours_iters=int(o_res.iterations),
                ours_code=int(o_res.code),
                ours_s=statistics.median(o_times),
                ours_warm_s=statistics.median(w_times),
                compile_s=c_s,
                compile_shared=shared,
                gtsam_failed=gt_fail,
                rel_err_diff=(e_o - e_g) / max(abs(e_g), 1e-300),
            )
        )
        r = rows[-1]
        r["ratio"] = r["gtsam_s"] / r["ours_s"]
        r["ratio_warm"] = r["gtsam_s"] / r["ours_warm_s"]
        print(
            f"{rel:38s} {r['dim']}D {r['nodes']:6d} {r['edges']:6d} | GTSAM {e_g:12.6g} {r['gtsam_iters']:3d} it"
            f" {r['gtsam_s']:8.3f} s | ours {e_o:12.6g} {r['ours_iters']:3d} it cold {r['ours_s']:8.3f} s"
            f" warm {r['ours_warm_s']:8.3f} s compile {c_s:6.1f} s{'*' if shared else ' '}"
            f" | cold ratio {r['ratio']:6.2f} warm {r['ratio_warm']:6.2f}"
            f" | rel err diff {r['rel_err_diff']:+.2e}{'  (GTSAM fails)' if gt_fail else ''}",
            flush=True,
        )
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small and medium files only (< 2 min)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--files", nargs="*", default=None)
    ap.add_argument(
        "--ours-default-tol",
        action="store_true",
        help="time ours with the library's default (tighter) tolerances instead of GTSAM's",
    )
    a = ap.parse_args(argv)
    ours_cfg = SolverConfig() if a.ours_default_tol else OURS_CFG
    files = a.files or (QUICK if a.quick else FULL)
    from importlib.metadata import version

    # the gtsam wheel has no __version__ attribute: its installed distribution's version
    gtsam_version = version("gtsam")
    cores = len(os.sched_getaffinity(0))
    print(
        f"# GTSAM {gtsam_version} LevenbergMarquardtOptimizer, default params; ours: jaxslam LM,"
        f" linear solver auto (CHOLMOD via cvxopt for SE(3) blocks, else QDLDL); {cores} cores for both; jax"
        f" {jax.__version__}, float64. cold = symbolic cache cleared before every timed call"
        " (headline), warm = cache kept (incremental use); medians of repeats on both sides"
    )
    print(
        f"{'file':38s} dim  nodes  edges | GTSAM LM err, iters, time | ours LM err, iters, cold time,"
        " warm time, compile (* = shape compiled for an earlier file) | GTSAM time / ours (cold,"
        " warm) | (ours-GTSAM)/GTSAM"
    )
    print(
        f"# ours: rel_tol {ours_cfg.rel_tol:g}, abs_tol {ours_cfg.abs_tol:g}; GTSAM: rel_tol"
        f" {GTSAM_CFG.rel_tol:g}, abs_tol {GTSAM_CFG.abs_tol:g}"
    )
    rows = run(files, a.runs, ours_cfg)
    ok = [r for r in rows if not r["gtsam_failed"]]
    gm = math.exp(sum(math.log(r["ratio"]) for r in ok) / len(ok))
    worst = max(ok, key=lambda r: r["rel_err_diff"])
    gm2 = [r for r in ok if r["dim"] == 2]
    gm3 = [r for r in ok if r["dim"] == 3]

    def geo(rs, key="ratio"):
        return math.exp(sum(math.log(r[key]) for r in rs) / max(len(rs), 1))

    slower = [r["file"] for r in ok if r["ratio"] < 1]
    print(
        f"geometric mean GTSAM time / ours, cold (headline): {gm:.3f} over {len(ok)} files"
        f" (2D {geo(gm2):.3f}, 3D {geo(gm3):.3f}; min {min(r['ratio'] for r in ok):.2f});"
        f" warm: {geo(ok, 'ratio_warm'):.3f} (2D {geo(gm2, 'ratio_warm'):.3f},"
        f" 3D {geo(gm3, 'ratio_warm'):.3f}); worst relative error difference"
        f" {worst['rel_err_diff']:+.2e} ({worst['file']}); cold slower than GTSAM on:"
        f" {', '.join(slower) if slower else 'none'}"
    )
    print(
        json.dumps(
            {
                "benchmark": "pose_graph",
                "metric": "geometric mean over files of GTSAM LM time / our LM cold time"
                " (compiled; symbolic cache cleared before each call)",
                "ours": float(statistics.median([r["ours_s"] for r in ok])),
                "anchor": float(statistics.median([r["gtsam_s"] for r in ok])),
                "anchor_name": "GTSAM LevenbergMarquardtOptimizer, default params"
                " (median time over files, s)",
                "ratio": gm,
                "higher_is_better": True,
                "anchor_version": gtsam_version,
                "cores_ours": cores,
                "cores_anchor": cores,
                "ratio_2d": geo(gm2),
                "ratio_3d": geo(gm3),
                "ratio_min": min(r["ratio"] for r in ok),
                "ratio_warm": geo(ok, "ratio_warm"),
                "slower_files": slower,
                "linear_solver": "auto: " + ", ".join(available_backends()),
                "worst_rel_error_diff": worst["rel_err_diff"],
                "worst_rel_error_file": worst["file"],
                "files": len(ok),
                "quick": a.quick,
                "ours_rel_tol": ours_cfg.rel_tol,
                "ours_abs_tol": ours_cfg.abs_tol,
                "median_compile_s": float(
                    statistics.median([r["compile_s"] for r in rows if not r["compile_shared"]])
                ),
            }
        )
    )


if __name__ == "__main__":
    main()
