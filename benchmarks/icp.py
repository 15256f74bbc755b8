"""Benchmark: jaxslam ICP vs small_gicp (float64, CPU).

(a) 3D: KITTI 00 frames 95 -> 94, both downsampled with 0.25 m voxels (our JAX voxel grid; the
    same points go to small_gicp), 1 m maximum correspondence distance for everyone. Our
    point-to-plane ICP (``lidar_config``) vs small_gicp ICP, PLANE_ICP and GICP with 1 and 2
    threads: time (median of several runs, compilation excluded) and error against the KITTI
    ground truth. Our GICP (``lidar_config(0.25, "gicp")``: small_gicp's algorithm with the
    exact neighbour search) is timed too (median of 3), against small_gicp GICP.
(b) 2D batch: 1024 consecutive Intel scan pairs (the log has 909; pairs 0..114 are used twice) in
    one vmapped call, identity initial guess, vs small_gicp ICP looped over the same pairs
    (points with z = 0; the faster of 1 and 2 threads). Pairs per second and error against the
    corrected relative poses.

Usage: ``python benchmarks/icp.py [--quick]``. The last line is one JSON object reporting (b),
with (a) in extra keys.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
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


def _median_time(fn, reps):
    out = fn()  # warm-up / compile
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def _err3(T, gt):
    E = np.linalg.inv(gt) @ T
    ang = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1)))
    return float(np.linalg.norm(E[:3, 3])), float(ang)


def bench_3d(reps):
    reps = max(reps, 7)  # every call here is < 0.2 s: medians of at least 7 even in --quick
    import small_gicp

    a = read_kitti_bin(data_path("lidar", "kitti00", "000094.bin")).points
    b = read_kitti_bin(data_path("lidar", "kitti00", "000095.bin")).points
    P = read_kitti(data_path("lidar", "kitti00", "poses_00_cam0.csv"))
    gt = np.linalg.inv(TR) @ np.linalg.inv(P[94]) @ P[95] @ TR
    cap = 24576
    ds = jax.jit(lambda p: voxel_downsample(p, None, 0.25, cap))
    t_ds, (A, B) = _median_time(lambda: jax.block_until_ready((ds(a), ds(b))), reps)
    cfg = lidar_config(0.25)
    prep = jax.jit(lambda t, m: prepare_target(Cloud(t, m), cfg))
    align = jax.jit(lambda s, m, tg: icp(Cloud(s, m), tg, None, cfg))

    def ours():
        tg = prep(A.points, A.mask)
        return jax.block_until_ready(align(B.points, B.mask, tg))

    t_ours, r = _median_time(ours, reps)
    tg = jax.block_until_ready(prep(A.points, A.mask))
    t_align, _ = _median_time(lambda: jax.block_until_ready(align(B.points, B.mask, tg)), reps)
    e_ours = _err3(np.asarray(r.transform.as_matrix()), gt)
    rows = [
        (
            "jaxslam p2plane (target normals+index + align)",
            t_ours,
            t_align,
            e_ours,
            int(r.iterations),
        )
    ]
    # GICP (small_gicp's algorithm, exact neighbour search): each call takes seconds, so 3 calls
    gcfg = lidar_config(0.25, "gicp")
    gprep = jax.jit(lambda t, m: prepare_target(Cloud(t, m), gcfg))
    galign = jax.jit(lambda s, m, tg: icp(Cloud(s, m), tg, None, gcfg))

    def ours_gicp():
        return jax.block_until_ready(galign(B.points, B.mask, gprep(A.points, A.mask)))

    ours_gicp()
    t_gicp, rg = _median_time(ours_gicp, 3)
    gtg = jax.block_until_ready(gprep(A.points, A.mask))
    t_galign, _ = _median_time(lambda: jax.block_until_ready(galign(B.points, B.mask, gtg)), 3)
    e_gicp = _err3(np.asarray(rg.transform.as_matrix()), gt)
    rows.append(("jaxslam gicp (target covariances+index + align)", t_gicp, t_galign, e_gicp, int(rg.iterations)))
    tp = np.asarray(A.points)[np.asarray(A.mask)]
    sp = np.asarray(B.points)[np.asarray(B.mask)]
    sg, sg_T = {}, {}
    for kind in ("ICP", "PLANE_ICP", "GICP"):
        for th in (1, 2):

            def pre(th=th):  # noqa: B023
                T_, tree = small_gicp.preprocess_points(
                    tp, downsampling_resolution=0.25, num_neighbors=10, num_threads=th
                )
                S_, _ = small_gicp.preprocess_points(
                    sp, downsampling_resolution=0.25, num_neighbors=10, num_threads=th
                )
                return T_, S_, tree

            T_, S_, tree = pre()

            def run(kind=kind, th=th, T_=T_, S_=S_, tree=tree):
                return small_gicp.align(
                    T_,
                    S_,
                    tree,
                    registration_type=kind,
                    max_correspondence_distance=1.0,
                    num_threads=th,
                )

            t_pre, _ = _median_time(pre, reps)
            t_al, res = _median_time(run, reps)
            e = _err3(np.asarray(res.T_target_source), gt)
            # small_gicp's preprocessing of the target only (normals/covariances + KD-tree)
            t_tgt, _ = _median_time(
                lambda th=th: small_gicp.preprocess_points(
                    tp, downsampling_resolution=0.25, num_neighbors=10, num_threads=th
                ),
                reps,
            )
            rows.append(
                (
                    f"small_gicp {kind} {th} thr (target prep + align)",
                    t_tgt + t_al,
                    t_al,
                    e,
                    int(res.iterations),
                )
            )
            sg[(kind, th)] = (t_tgt + t_al, t_al, e)
            sg_T[kind] = np.asarray(res.T_target_source)
    print(f"\n(a) 3D KITTI 95->94, 0.25 m voxels ({len(sp)} / {len(tp)} points), max corr. 1 m; "
          f"our voxel downsampling of both scans {t_ds * 1e3:.1f} ms")  # fmt: skip
    print(
        f"{'method':52s} {'total ms':>9s} {'align ms':>9s} {'err cm':>7s} {'err deg':>8s} {'iters':>5s}"
    )
    for name, t, ta, (et, er), it in rows:
        print(f"{name:52s} {t * 1e3:9.1f} {ta * 1e3:9.1f} {et * 100:7.2f} {er:8.4f} {it:5d}")
    best_icp = min(sg[("ICP", 1)][0], sg[("ICP", 2)][0])
    print(
        f"ratio small_gicp ICP (best threads) / ours, total: {best_icp / t_ours:.2f} (> 1: we are faster)"
    )
    best_gicp = min(sg[("GICP", 1)][0], sg[("GICP", 2)][0])
    print(
        f"ratio small_gicp GICP (best threads) / our gicp, total: {best_gicp / t_gicp:.3f}; "
        f"our gicp vs small_gicp GICP result: {_err3(np.asarray(rg.transform.as_matrix()), sg_T['GICP'])[0] * 100:.4f} cm"
    )
    return {
        "kitti_ours_ms": t_ours * 1e3,
        "kitti_ours_align_ms": t_align * 1e3,
        "kitti_ours_err_cm": e_ours[0] * 100,
        "kitti_ours_err_deg": e_ours[1],
        "kitti_small_gicp_icp_ms": best_icp * 1e3,
        "kitti_small_gicp_icp_err_cm": sg[("ICP", 1)][2][0] * 100,
        "kitti_small_gicp_plane_icp_ms": min(sg[("PLANE_ICP", 1)][0], sg[("PLANE_ICP", 2)][0])
        * 1e3,
        "kitti_small_gicp_gicp_ms": min(sg[("GICP", 1)][0], sg[("GICP", 2)][0]) * 1e3,
        "kitti_ratio_vs_small_gicp_icp": best_icp / t_ours,
        "kitti_ours_gicp_ms": t_gicp * 1e3,
        "kitti_ours_gicp_err_cm": e_gicp[0] * 100,
        "kitti_ours_gicp_err_deg": e_gicp[1],
        "kitti_gicp_ratio_vs_small_gicp_gicp": best_gicp / t_gicp,
    }


def _err2(est, gt):
    et = np.linalg.norm(est[:, :2] - gt[:, :2], axis=1)
    er = np.degrees(np.abs((est[:, 2] - gt[:, 2] + np.pi) % (2 * np.pi) - np.pi))
    return float(np.median(et)), float(np.median(er))


def bench_2d(reps, n_pairs=1024, quick=False):
    import small_gicp

    log = read_carmen(data_path("lidar", "carmen2d", "intel-corrected.log.gz"))
    pts, mask = scans_to_points(log)
    k = np.arange(n_pairs) % (len(log) - 1)
    src, sm, tgt, tm = pts[k + 1], mask[k + 1], pts[k], mask[k]
    # ours gets its inputs already in device memory, as small_gicp gets its clouds already built
    src_d, sm_d, tgt_d, tm_d = (jax.device_put(a) for a in (src, sm, tgt, tm))
    gt = np.asarray(between_xytheta(jnp.asarray(log.poses[k]), jnp.asarray(log.poses[k + 1])))
    a0, inc = float(log.angles[0]), float(log.angles[1] - log.angles[0])
    rows = []
    out = {}
    # small_gicp's own stopping rule (its align() defaults: 20 iterations, 1e-3 m, 0.1 deg), so
    # that both stop alike; the library default (30 iterations, 1e-4) is the "strict" row
    stop = {"max_iterations": 20, "translation_eps": 1e-3, "rotation_eps": np.radians(0.1)}
    variants = (  # (name, key, scan_config options)
        ("jaxslam p2plane, 15-beam band segments", "default", stop),
        ("  same, library default stop (30 it., 1e-4)", "strict", {}),
        ("jaxslam p2plane, per-point projected window", "window", {"band": False, **stop}),
        ("jaxslam p2plane, one band per pair", "band", {"segment_beams": 0, "half_width": 8, **stop}),
    )
    for name, key, opts in variants:
        chunk = None
        cfg = scan_config(pts.shape[1], a0, inc, max_correspondence_distance=1.0, **opts)
        f = jax.jit(
            lambda s, a, t, b, cfg=cfg, chunk=chunk: icp_batch(
                Cloud(s, a), Cloud(t, b), None, cfg, chunk=chunk
            )
        )
        # one call is ~0.1 s: a median of at least 7 even in --quick
        t, r = _median_time(lambda f=f: jax.block_until_ready(f(src_d, sm_d, tgt_d, tm_d)), max(reps, 7))
        est = np.concatenate(
            [
                np.asarray(r.transform.translation()),
                np.asarray(r.transform.rotation().as_radians())[:, None],
            ],
            1,
        )
        rows.append((name, n_pairs / t, _err2(est, gt), float(np.mean(np.asarray(r.iterations)))))
        out[key] = (n_pairs / t, _err2(est, gt))
    sg_rate = {}
    for th in (1, 2):
        # the 2-thread loop is ~100x slower here (thread start-up per call): time a subset of it
        n_sg = n_pairs if (th == 1 and not quick) else (256 if th == 1 else 32)
        clouds = [
            (
                np.c_[tgt[i][tm[i]], np.zeros(tm[i].sum())],
                np.c_[src[i][sm[i]], np.zeros(sm[i].sum())],
            )
            for i in range(n_sg)
        ]

        def loop(th=th, clouds=clouds):
            res, its = [], []
            for tp_, sp_ in clouds:
                r = small_gicp.align(tp_, sp_, registration_type="ICP", downsampling_resolution=1e-3,
                                     max_correspondence_distance=1.0, num_threads=th)  # fmt: skip
                T = r.T_target_source
                res.append([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])
                its.append(r.iterations)
            return np.asarray(res), np.asarray(its)

        t, (est, its) = _median_time(loop, 3 if quick else max(1, reps // 2))
        sg_rate[th] = (n_sg / t, _err2(est, gt[:n_sg]))
        rows.append(
            (
                f"small_gicp ICP looped, {th} thread(s) [{n_sg} pairs]",
                n_sg / t,
                _err2(est, gt[:n_sg]),
                float(np.mean(its)),
            )
        )
    print(
        f"\n(b) 2D batch: {n_pairs} consecutive Intel pairs (180 beams), identity initial guess, max corr. 1 m"
    )
    print(f"{'method':48s} {'pairs/s':>10s} {'median err m':>13s} {'median err deg':>15s} {'mean iters':>11s}")
    for name, rate, (et, er), its in rows:
        print(f"{name:48s} {rate:10.1f} {et:13.4f} {er:15.3f} {its:11.2f}")
    best_th = max(sg_rate, key=lambda t: sg_rate[t][0])
    anchor = sg_rate[best_th][0]
    ours = out["default"][0]
    print(
        f"ratio ours / small_gicp ({best_th} thread), same stopping rule: {ours / anchor:.2f}; "
        f"library default stop {out['strict'][0] / anchor:.2f}; "
        f"projected window {out['window'][0] / anchor:.2f}; one band per pair {out['band'][0] / anchor:.2f}"
    )
    return (
        ours,
        anchor,
        best_th,
        {
            "ours_err_m": out["default"][1][0],
            "ours_err_deg": out["default"][1][1],
            "ours_strict_stop_pairs_per_s": out["strict"][0],
            "ours_strict_stop_err_m": out["strict"][1][0],
            "ours_strict_stop_err_deg": out["strict"][1][1],
            "ours_window_pairs_per_s": out["window"][0],
            "ours_window_err_m": out["window"][1][0],
            "ours_window_err_deg": out["window"][1][1],
            "ours_band_pairs_per_s": out["band"][0],
            "ours_band_err_m": out["band"][1][0],
            "ours_band_err_deg": out["band"][1][1],
            "small_gicp_err_m": sg_rate[best_th][1][0],
            "small_gicp_err_deg": sg_rate[best_th][1][1],
            "pairs": n_pairs,
        },
    )


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    reps = 2 if args.quick else 5
    print(f"jax {jax.__version__}, devices {jax.devices()}, float64")
    extra3 = bench_3d(reps)
    ours, anchor, th, extra2 = bench_2d(reps, quick=args.quick)
    print(
        json.dumps(
            {
                "benchmark": "icp",
                "metric": "2D batch registration throughput [pairs/s]",
                "ours": ours,
                "anchor": anchor,
                "anchor_name": f"small_gicp 1.0.1 ICP looped ({th} thread)",
                "ratio": ours / anchor,
                "higher_is_better": True,
                **extra2,
                **extra3,
            }
        )
    )


if __name__ == "__main__":
    main()
