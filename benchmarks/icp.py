"""Benchmark: jaxslam ICP vs small_gicp (float64, CPU), small_gicp called as its API recommends for
repeated registration: ``small_gicp.PointCloud`` for both clouds, a ``KdTree`` of the target built
once per pair, only the preprocessing the method needs (normals for PLANE_ICP, covariances of both
clouds for GICP, by its own ``estimate_normals`` / ``estimate_covariances``, 10 neighbours), then
``align(target, source, target_tree, ...)`` with its default stopping rule (20 iterations, 1e-3 m,
0.1 deg). Everything from the point arrays on is timed, on both sides; the version is read from
the installed package.

(a) 3D: KITTI 00 frames 95 -> 94, both downsampled with 0.25 m voxels (our JAX voxel grid, not
    timed on either side: the same points go to small_gicp), 1 m maximum correspondence distance
    for everyone, small_gicp's stopping rule for both. Like for like, each with time (median of repeats; compilation excluded, shown
    apart) and error against the KITTI ground truth: our point-to-point vs its ICP, our
    point-to-plane vs its PLANE_ICP, our GICP vs its GICP (1 and 2 threads; each side at its
    best). Ours: ``prepare_target`` (index + normals / covariances) + ``icp`` (for GICP also the
    source covariances).
(b) 2D batch: 1024 consecutive Intel scan pairs (the log has 909; pairs 0..114 are used twice),
    identity initial guess, 1 m correspondence distance, small_gicp's stopping rule for both.
    Ours: one vmapped call (or two half-batches dispatched from two threads); small_gicp ICP
    looped over the same pairs (points with z = 0), 1 and 2 threads. Pairs per second and median
    error against the corrected relative poses. small_gicp's PLANE_ICP is run for its accuracy
    only: its PCA normals of z = 0 points are ill-defined and it fails there.

Usage: ``python benchmarks/icp.py [--quick]``. The last line is one JSON object reporting (b),
with (a) in extra keys.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import statistics
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from jaxslam.data import data_path  # noqa: E402
from jaxslam.geometry import between_xytheta  # noqa: E402
from jaxslam.io.carmen import read_carmen, scans_to_points  # noqa: E402
from jaxslam.io.pointcloud import read_kitti_bin  # noqa: E402
from jaxslam.io.trajectory import read_kitti  # noqa: E402
from jaxslam.registration import (  # noqa: E402
    Cloud,
    icp,
    icp_batch,
    lidar_config,
    prepare_target,
    scan_config,
    voxel_downsample,
)

TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0, 0, 0, 1],
    ]
)
MAX_CORR = 1.0
# small_gicp's own stopping rule (its align() defaults), used by both sides
SMALL_GICP_STOP = {
    "max_iterations": 20,
    "translation_eps": 1e-3,
    "rotation_eps": float(np.radians(0.1)),
}
CORES = len(os.sched_getaffinity(0))


def _small_gicp_version() -> str:
    import small_gicp

    v = getattr(small_gicp, "__version__", None)  # 1.0.1 has none: the installed distribution's
    return v or importlib.metadata.version("small_gicp")


def _median_time(fn, reps):
    t0 = time.perf_counter()
    out = fn()  # warm-up / compile
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out, first


def _err3(T, gt):
    E = np.linalg.inv(gt) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(ang)


def _small_gicp_3d(tp, sp, kind, threads):
    """One registration as small_gicp's API does it for a new pair (everything timed)."""
    import small_gicp

    T = small_gicp.PointCloud(tp)
    S = small_gicp.PointCloud(sp)
    tree = small_gicp.KdTree(T, num_threads=threads)
    if kind == "PLANE_ICP":
        small_gicp.estimate_normals(T, tree, num_neighbors=10, num_threads=threads)
    elif kind == "GICP":
        small_gicp.estimate_covariances(T, tree, num_neighbors=10, num_threads=threads)
        small_gicp.estimate_covariances(S, num_neighbors=10, num_threads=threads)
    return small_gicp.align(
        T,
        S,
        tree,
        registration_type=kind,
        max_correspondence_distance=MAX_CORR,
        num_threads=threads,
    )


def bench_3d(reps):
    reps = max(reps, 7)  # medians of at least 7 even in --quick
    a = read_kitti_bin(data_path("lidar", "kitti00", "000094.bin")).points
    b = read_kitti_bin(data_path("lidar", "kitti00", "000095.bin")).points
    P = read_kitti(data_path("lidar", "kitti00", "poses_00_cam0.csv"))
    gt = np.linalg.inv(TR) @ np.linalg.inv(P[94]) @ P[95] @ TR
    ds = jax.jit(lambda p: voxel_downsample(p, None, 0.25, 24576))
    A, B = jax.block_until_ready((ds(a), ds(b)))
    tp = np.asarray(A.points)[np.asarray(A.mask)]
    sp = np.asarray(B.points)[np.asarray(B.mask)]
    pairs = (("p2p", "ICP"), ("p2plane", "PLANE_ICP"), ("gicp", "GICP"))
    rows, out, Ts = [], {}, {}
    for ours_m, kind in pairs:
        cfg = lidar_config(0.25, ours_m, MAX_CORR, **SMALL_GICP_STOP)
        prep = jax.jit(lambda t, m, cfg=cfg: prepare_target(Cloud(t, m), cfg))
        align = jax.jit(lambda s, m, tg, cfg=cfg: icp(Cloud(s, m), tg, None, cfg))

        def ours(prep=prep, align=align):
            tg = prep(A.points, A.mask)
            return jax.block_until_ready(align(B.points, B.mask, tg))

        t_ours, r, first = _median_time(ours, reps)
        tg = jax.block_until_ready(prep(A.points, A.mask))
        t_al, _, _ = _median_time(
            lambda align=align, tg=tg: jax.block_until_ready(align(B.points, B.mask, tg)), reps
        )
        T_ours = np.asarray(r.transform.as_matrix())
        e = _err3(T_ours, gt)
        rows.append((f"jaxslam {ours_m}", t_ours, t_al, first, e, int(r.iterations)))
        sg = {}
        for th in (1, 2):
            t_sg, res, _ = _median_time(
                lambda kind=kind, th=th: _small_gicp_3d(tp, sp, kind, th), reps
            )
            T_sg = np.asarray(res.T_target_source)
            sg[th] = (t_sg, _err3(T_sg, gt), T_sg)
            rows.append(
                (
                    f"small_gicp {kind}, {th} thread(s)",
                    t_sg,
                    float("nan"),
                    float("nan"),
                    sg[th][1],
                    int(res.iterations),
                )
            )
        best = min(sg, key=lambda k: sg[k][0])
        d = _err3(T_ours, sg[best][2])
        out[ours_m] = {
            "ours_ms": t_ours * 1e3,
            "ours_align_ms": t_al * 1e3,
            "ours_first_call_s": first,
            "ours_err_cm": e[0] * 100,
            "ours_err_deg": e[1],
            "anchor": f"small_gicp {kind}",
            "anchor_ms": sg[best][0] * 1e3,
            "anchor_threads": best,
            "anchor_err_cm": sg[best][1][0] * 100,
            "anchor_err_deg": sg[best][1][1],
            "ratio": sg[best][0] / t_ours,
            "ours_vs_anchor_cm": d[0] * 100,
            "ours_vs_anchor_deg": d[1],
        }
        Ts[ours_m] = T_ours
    print(f"\n(a) 3D KITTI 95->94, 0.25 m voxels ({len(sp)} / {len(tp)} points), max corr. {MAX_CORR} m; "
          f"small_gicp {_small_gicp_version()} called with PointCloud + KdTree(target) + its own "
          f"normals/covariances (10 neighbours), default stop; all of it timed")  # fmt: skip
    print(
        f"{'method':36s} {'total ms':>9s} {'align ms':>9s} {'1st call s':>10s} {'err cm':>7s} {'err deg':>8s} {'iters':>5s}"
    )
    for name, t, ta, f1, (et, er), it in rows:
        print(
            f"{name:36s} {t * 1e3:9.1f} {ta * 1e3:9.1f} {f1:10.2f} {et * 100:7.2f} {er:8.4f} {it:5d}"
        )
    print("like for like (total time, each side's best: small_gicp at its faster thread count):")
    for m, o in out.items():
        print(
            f"  ours {m:8s} {o['ours_ms']:8.1f} ms {o['ours_err_cm']:5.2f} cm | {o['anchor']:20s} "
            f"({o['anchor_threads']} thr) {o['anchor_ms']:8.1f} ms {o['anchor_err_cm']:5.2f} cm | "
            f"ratio {o['ratio']:.2f} (> 1: we are faster); results {o['ours_vs_anchor_cm']:.4f} cm / "
            f"{o['ours_vs_anchor_deg']:.4f} deg apart"
        )
    flat = {}
    for m, o in out.items():
        for k, v in o.items():
            flat[f"kitti_{m}_{k}"] = v
    return flat


def _err2(est, gt):
    et = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
    er = np.degrees(np.abs((est[:, 2] - gt[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return float(np.median(et)), float(np.median(er))


def _xytheta(T):
    return np.concatenate(
        [np.asarray(T.translation()), np.asarray(T.rotation().as_radians())[:, None]], 1
    )


def _small_gicp_2d_loop(clouds, kind, threads):
    import small_gicp

    res, its = [], []
    for tp_, sp_ in clouds:
        T = small_gicp.PointCloud(tp_)
        S = small_gicp.PointCloud(sp_)
        tree = small_gicp.KdTree(T, num_threads=threads)
        if kind == "PLANE_ICP":
            small_gicp.estimate_normals(T, tree, num_neighbors=10, num_threads=threads)
        r = small_gicp.align(
            T,
            S,
            tree,
            registration_type=kind,
            max_correspondence_distance=MAX_CORR,
            num_threads=threads,
        )
        M = r.T_target_source
        res.append([M[0, 3], M[1, 3], np.arctan2(M[1, 0], M[0, 0])])
        its.append(r.iterations)
    return np.asarray(res), np.asarray(its)


def bench_2d(reps, n_pairs=1024, quick=False):
    log = read_carmen(data_path("lidar", "carmen2d", "intel-corrected.log.gz"))
    pts, mask = scans_to_points(log)
    k = np.arange(n_pairs) % (len(log) - 1)
    src, sm, tgt, tm = pts[k + 1], mask[k + 1], pts[k], mask[k]
    # ours gets its inputs already in device memory, as small_gicp gets its point arrays
    src_d, sm_d, tgt_d, tm_d = (jax.device_put(a) for a in (src, sm, tgt, tm))
    gt = np.asarray(between_xytheta(jnp.asarray(log.poses[k]), jnp.asarray(log.poses[k + 1])))
    a0, inc = float(log.angles[0]), float(log.angles[1] - log.angles[0])
    rows, out = [], {}
    # small_gicp's own stopping rule (its align() defaults: 20 iterations, 1e-3 m, 0.1 deg) for
    # both; the library default (30 iterations, 1e-4) is the "strict" row
    stop = SMALL_GICP_STOP
    variants = (  # (name, key, scan_config options, streams)
        ("jaxslam p2plane batch, 1 stream", "default1", stop, 1),
        ("jaxslam p2plane batch, 2 streams", "default2", stop, 2),
        ("  same, library default stop (30 it., 1e-4)", "strict", {}, 2),
        ("jaxslam p2plane, per-point projected window", "window", {"band": False, **stop}, 2),
    )
    pool = ThreadPoolExecutor(2)
    for name, key, opts, streams in variants:
        cfg = scan_config(a0, inc, max_correspondence_distance=MAX_CORR, **opts)
        f = jax.jit(lambda s, a, t, b, cfg=cfg: icp_batch(Cloud(s, a), Cloud(t, b), None, cfg))
        h = n_pairs // streams
        parts = [
            tuple(x[i * h : (i + 1) * h] for x in (src_d, sm_d, tgt_d, tm_d))
            for i in range(streams)
        ]

        def call(f=f, parts=parts):
            # JAX releases the GIL while a computation runs: the halves run side by side
            rs = list(pool.map(lambda p: jax.block_until_ready(f(*p)), parts))
            return jax.tree_util.tree_map(lambda *leaves: jnp.concatenate(leaves), *rs)

        t, r, _ = _median_time(call, max(reps, 7))  # one call is ~0.1 s
        e = _err2(_xytheta(r.transform), gt)
        rows.append((name, n_pairs / t, e, float(np.mean(np.asarray(r.iterations)))))
        out[key] = (n_pairs / t, e)
    pool.shutdown()
    n_sg = 256 if quick else n_pairs
    clouds = [
        (np.c_[tgt[i][tm[i]], np.zeros(tm[i].sum())], np.c_[src[i][sm[i]], np.zeros(sm[i].sum())])
        for i in range(n_sg)
    ]
    sg = {}
    for th in (1, 2):
        t, (est, its), _ = _median_time(
            lambda th=th: _small_gicp_2d_loop(clouds, "ICP", th), 1 if quick else 3
        )
        sg[th] = (n_sg / t, _err2(est, gt[:n_sg]))
        rows.append(
            (
                f"small_gicp ICP looped, {th} thread(s) [{n_sg} pairs]",
                n_sg / t,
                sg[th][1],
                float(np.mean(its)),
            )
        )
    est, its = _small_gicp_2d_loop(clouds, "PLANE_ICP", 1)
    plane_err = _err2(est, gt[:n_sg])
    rows.append(
        (
            f"small_gicp PLANE_ICP (fails on z=0) [{n_sg}]",
            float("nan"),
            plane_err,
            float(np.mean(its)),
        )
    )
    print(
        f"\n(b) 2D batch: {n_pairs} consecutive Intel pairs (180 beams), identity initial guess, "
        f"max corr. {MAX_CORR} m; small_gicp PointCloud + KdTree(target) per pair, timed"
    )
    print(
        f"{'method':48s} {'pairs/s':>10s} {'median err m':>13s} {'median err deg':>15s} {'mean iters':>11s}"
    )
    for name, rate, (et, er), its in rows:
        rs = "-" if np.isnan(rate) else f"{rate:.1f}"
        print(f"{name:48s} {rs:>10s} {et:13.4f} {er:15.3f} {its:11.2f}")
    best_th = max(sg, key=lambda t: sg[t][0])
    best_ours = max(("default1", "default2"), key=lambda kk: out[kk][0])
    ours, anchor = out[best_ours][0], sg[best_th][0]
    streams = 1 if best_ours == "default1" else 2
    print(
        f"headline: ours ({streams} stream(s), {CORES} cores) {ours:.0f} pairs/s, "
        f"{out[best_ours][1][0]:.3f} m / {out[best_ours][1][1]:.2f} deg vs small_gicp ICP "
        f"({best_th} thread(s)) {anchor:.0f} pairs/s, {sg[best_th][1][0]:.3f} m / {sg[best_th][1][1]:.2f} deg: "
        f"ratio {ours / anchor:.2f}; library default stop {out['strict'][0] / anchor:.2f}; "
        f"small_gicp PLANE_ICP is no anchor here ({plane_err[0]:.2f} m / {plane_err[1]:.1f} deg median error)"
    )
    return (
        ours,
        anchor,
        best_th,
        streams,
        {
            "ours_err_m": out[best_ours][1][0],
            "ours_err_deg": out[best_ours][1][1],
            "ours_1stream_pairs_per_s": out["default1"][0],
            "ours_2streams_pairs_per_s": out["default2"][0],
            "ours_strict_stop_pairs_per_s": out["strict"][0],
            "ours_strict_stop_err_m": out["strict"][1][0],
            "ours_window_pairs_per_s": out["window"][0],
            "ours_window_err_m": out["window"][1][0],
            "small_gicp_err_m": sg[best_th][1][0],
            "small_gicp_err_deg": sg[best_th][1][1],
            "small_gicp_1thread_pairs_per_s": sg[1][0],
            "small_gicp_2threads_pairs_per_s": sg[2][0],
            "small_gicp_plane_icp_err_m": plane_err[0],
            "small_gicp_plane_icp_err_deg": plane_err[1],
            "small_gicp_pairs_timed": n_sg,
            "pairs": n_pairs,
        },
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    reps = 2 if args.quick else 5
    version = _small_gicp_version()
    print(
        f"jax {jax.__version__}, devices {jax.devices()}, float64, {CORES} cores; small_gicp {version}"
    )
    extra3 = bench_3d(reps)
    ours, anchor, th, streams, extra2 = bench_2d(reps, quick=args.quick)
    print(
        json.dumps(
            {
                "benchmark": "icp",
                "metric": "2D batch registration throughput [pairs/s]",
                "ours": ours,
                "anchor": anchor,
                "anchor_name": f"small_gicp {version} ICP, PointCloud + KdTree(target) per pair, looped ({th} thread(s))",
                "ratio": ours / anchor,
                "higher_is_better": True,
                "anchor_version": version,
                "cores_ours": CORES,
                "cores_anchor": th,
                "ours_streams": streams,
                **extra2,
                **extra3,
            }
        )
    )


if __name__ == "__main__":
    main()
