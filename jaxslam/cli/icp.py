"""``jaxslam icp SOURCE TARGET``: register two point clouds (KITTI .bin, PLY, PCD).

Writes ``overlay.png`` (top view before/after) and ``summary.json`` with ``transform`` (4x4,
T_target_source: maps source points into the target frame), ``rmse``, ``fitness``, ``converged``.
Defaults (0.25 m voxels, point-to-plane, 1 m correspondence distance) are the accurate choice for
real LiDAR scans.
"""

from __future__ import annotations

import argparse

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser("icp", help="register two point clouds (ICP, 2D/3D)")
    p.add_argument("source", help="source cloud (.bin KITTI, .ply, .pcd)")
    p.add_argument("target", help="target cloud (.bin KITTI, .ply, .pcd)")
    p.add_argument(
        "--method",
        choices=["p2p", "p2plane", "gicp"],
        default="p2plane",
        help="p2plane (default: fast, meets KITTI 2 cm / 0.05 deg at 0.25 m), gicp (small_gicp's GICP: "
        "exact neighbour search, slower), p2p",
    )
    p.add_argument("--voxel", type=float, default=0.25, help="downsampling voxel (m)")
    p.add_argument(
        "--max-distance", type=float, default=1.0, help="max correspondence distance (m)"
    )
    p.add_argument(
        "--max-iterations",
        type=int,
        default=None,
        help="ICP iterations at most (default: the method's preset; 60 for p2p)",
    )
    p.add_argument(
        "--kernel",
        choices=["none", "huber", "cauchy", "geman_mcclure"],
        default="none",
        help="robust kernel on the residuals",
    )
    p.add_argument("--kernel-scale", type=float, default=1.0, help="robust kernel scale (m)")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _prepare(points, voxel: float):
    """Downsample in JAX, compact on the host, pad to a multiple of 4096 (fewer compilations)."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxslam.registration import voxel_downsample

    # one compiled program (eagerly its ops would compile one by one)
    ds = jax.jit(voxel_downsample, static_argnums=3)(jnp.asarray(points), None, voxel, len(points))
    pts = np.asarray(ds.points)[np.asarray(ds.mask)]
    cap = max(4096, -(-len(pts) // 4096) * 4096)
    out = np.zeros((cap, 3))
    out[: len(pts)] = pts
    mask = np.zeros(cap, bool)
    mask[: len(pts)] = True
    return out, mask, len(pts)


def run(args: argparse.Namespace) -> int:
    import time

    from jaxslam.cli._common import require_file

    require_file(args.source, "source cloud")
    require_file(args.target, "target cloud")
    import jax

    jax.config.update("jax_enable_x64", True)  # the CLI is a host program: float64 like small_gicp
    import numpy as np

    from jaxslam.cli._common import StageBar, prepare_out, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.pointcloud import read_point_cloud
    from jaxslam.plot.registration import plot_overlay
    from jaxslam.registration import Cloud, icp, lidar_config

    if not args.voxel > 0 or not args.max_distance > 0:
        raise ConfigError("--voxel and --max-distance must be > 0")
    bar = StageBar("icp", ["read", "voxelise", "compile", "align", "plot"])
    bar("read")
    src = read_point_cloud(args.source)
    tgt = read_point_cloud(args.target)
    if len(src) < 3 or len(tgt) < 3:
        raise ConfigError(
            f"need at least 3 points per cloud (source {len(src)}, target {len(tgt)})"
        )
    over = dict(kernel=args.kernel, kernel_scale=args.kernel_scale)
    if args.max_iterations is not None:
        over["max_iterations"] = args.max_iterations
    elif args.method == "p2p":
        over["max_iterations"] = 60
    cfg = lidar_config(args.voxel, args.method, args.max_distance, **over)
    out = prepare_out(args.out, args)
    t0 = time.perf_counter()
    bar("voxelise")
    sp, sm, ns = _prepare(src.points, args.voxel)
    tp, tm, nt = _prepare(tgt.points, args.voxel)
    bar("compile")
    t1 = time.perf_counter()
    f = jax.jit(lambda a, b, c, d: icp(Cloud(a, b), Cloud(c, d), None, cfg))
    f = f.lower(sp, sm, tp, tm).compile()
    t2 = time.perf_counter()
    bar("align")
    res = jax.block_until_ready(f(sp, sm, tp, tm))
    t3 = time.perf_counter()
    bar("plot")
    T = np.asarray(res.transform.as_matrix())
    after = src.points @ T[:3, :3].T + T[:3, 3]
    plot_overlay(
        tgt.points,
        src.points,
        after,
        out / "overlay.png",
        title=f"ICP {args.method}: source -> target",
    )
    bar.close()
    write_summary(
        out,
        {
            "transform": T.tolist(),
            "rmse": float(res.rmse),
            "fitness": float(res.fitness),
            "converged": bool(res.converged),
            "iterations": int(res.iterations),
            "method": args.method,
            "voxel": args.voxel,
            "max_distance": args.max_distance,
            "kernel": args.kernel,
            "source_points": len(src),
            "target_points": len(tgt),
            "source_voxels": ns,
            "target_voxels": nt,
            "seconds_including_compile": t3 - t0,
            "compile_s": t2 - t1,
            "align_s": t3 - t2,
        },
        args,
        outputs=["overlay.png"],
        note=f"rmse {float(res.rmse):.4f} m, fitness {float(res.fitness):.3f}, "
        f"{'converged' if bool(res.converged) else 'NOT converged'} in {int(res.iterations)} iterations",
    )
    return 0
