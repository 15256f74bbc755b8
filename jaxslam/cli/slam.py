"""``jaxslam slam LOG``: 2D laser SLAM over a CARMEN log (raw ``.clf.bz2`` or corrected ``.log.gz``).

Thin: parses arguments, calls :class:`jaxslam.pipelines.slam.SlamPipeline`, writes
``trajectory.tum``, ``trajectory.csv``, ``graph.g2o``, ``map.png``, ``map.pgm`` + ``map.yaml``,
``loops.png`` and ``summary.json``.
"""

from __future__ import annotations

import argparse

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser("slam", help="2D laser SLAM over a CARMEN log")
    p.add_argument("log", help="CARMEN log (.log, .log.gz, .clf, .clf.bz2)")
    p.add_argument("--odometry", choices=("wheel", "none"), default="wheel")
    p.add_argument("--loops", choices=("search", "scancontext", "both", "none"), default="search")
    p.add_argument("--backend", choices=("jax", "gtsam"), default="jax")
    p.add_argument("--relations", default=None, help="Freiburg .relations file of the log")
    p.add_argument("--reference", action="store_true",
                   help="use the log's own FLASER poses as the ATE reference (corrected logs)")
    p.add_argument("--max-scans", type=int, default=None)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _write_outputs(out, res, cfg) -> None:
    import numpy as np

    from jaxslam.io.g2o import G2OData, write_g2o
    from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, write_map
    from jaxslam.io.trajectory import poses_from_xytheta, write_tum

    write_tum(out / "trajectory.tum", res.timestamps, poses_from_xytheta(res.poses))
    rows = np.column_stack([np.arange(len(res.poses)), res.timestamps, res.poses])
    np.savetxt(out / "trajectory.csv", rows, delimiter=",", header="scan_index,timestamp,x,y,theta",
               comments="", fmt=["%d", "%.6f", "%.6f", "%.6f", "%.6f"])
    edges = np.concatenate([res.odometry_edges, res.loop_edges]).reshape(-1, 2)
    meas = np.concatenate([res.odometry_measurements, res.loop_measurements]).reshape(-1, 3)
    info_o = np.diag(1.0 / np.square(cfg.odometry_sigma))
    info_l = np.diag(1.0 / np.square(cfg.loop_sigma))
    info = np.concatenate([np.repeat(info_o[None], len(res.odometry_edges), 0),
                           np.repeat(info_l[None], len(res.loop_edges), 0)])
    write_g2o(out / "graph.g2o", G2OData(
        dim=2, ids=np.arange(len(res.keyframes)), poses=res.keyframe_poses, edge_i=edges[:, 0],
        edge_j=edges[:, 1], edge_meas=meas, edge_info=info,
    ))
    if res.grid is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        lo = np.asarray(res.grid.log_odds)
        seen = np.asarray(res.grid.observed)
        data = np.full(lo.shape, UNKNOWN, np.int8)
        data[seen & (lo < -0.4)] = FREE
        data[seen & (lo > 0.4)] = OCCUPIED
        origin = np.asarray(res.grid.origin)
        write_map(out / "map", data, res.grid.resolution, (origin[0], origin[1], 0.0))
        img = np.where(seen, 1.0 / (1.0 + np.exp(lo)), 0.5)
        plt.imsave(out / "map.png", img[::-1], cmap="gray", vmin=0, vmax=1)
        fig, ax = plt.subplots(figsize=(8, 8))
        ax.plot(res.poses[:, 0], res.poses[:, 1], lw=0.6, label="trajectory")
        kp = res.keyframe_poses
        for i, j in res.loop_edges:
            ax.plot([kp[i, 0], kp[j, 0]], [kp[i, 1], kp[j, 1]], "r-", lw=0.5)
        ax.set_aspect("equal")
        ax.set_title(f"{len(res.loop_edges)} accepted loop edges (red)")
        fig.savefig(out / "loops.png", dpi=120)
        plt.close(fig)


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)

    from jaxslam.cli._common import prepare_out, progress, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.carmen import read_carmen
    from jaxslam.pipelines.slam import SlamConfig, SlamPipeline

    if args.max_scans is not None and args.max_scans < 2:
        raise ConfigError("--max-scans must be >= 2")
    if args.loops in ("scancontext", "both"):
        raise ConfigError("--loops scancontext/both is not implemented yet; use search or none")
    out = prepare_out(args.out)
    log = read_carmen(args.log, max_scans=args.max_scans)
    relations = None
    if args.relations:
        from jaxslam.io.relations import read_relations

        r = read_relations(args.relations)
        relations = (r.t1, r.t2, r.delta)
    cfg = SlamConfig(odometry=args.odometry, loops=args.loops, backend=args.backend)
    bar = progress(total=len(log), desc="slam")
    bar.update(1)
    res = SlamPipeline(log, cfg, relations=relations, reference=log.poses if args.reference else None,
                       progress=bar.update).run()
    bar.close()
    _write_outputs(out, res, cfg)
    write_summary(out, res.summary())
    return 0
