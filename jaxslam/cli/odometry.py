"""``jaxslam odometry LOG``: scan-to-map ICP odometry over a 2D CARMEN log (laser only) or a folder
of 3D KITTI ``.bin`` scans.

Writes ``trajectory.tum`` (TUM format, z = 0 for 2D), ``trajectory.png`` and ``summary.json``. For
CARMEN logs the log's own (corrected) poses are used only to report the error, never as input.

Timestamps: CARMEN scans carry their own. KITTI scans are named by frame number (``000094.bin``);
their times come from the sequence's ``times.txt`` (``--times``, else next to the scans or in the
folder above, as in ``sequences/00/{times.txt,velodyne/}``). Without one, the TUM time column is
the frame number, not seconds, and ``summary.json`` says so (``timestamps``): no times are invented.
"""

from __future__ import annotations

import argparse

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser("odometry", help="ICP odometry over a CARMEN log or KITTI scans")
    p.add_argument("log", help="CARMEN log (.log / .log.gz) or a folder of KITTI .bin scans")
    p.add_argument(
        "--max-scans", type=int, default=None, help="use only the first N scans (default: all)"
    )
    p.add_argument("--chunk", type=int, default=100, help="scans per compiled lax.scan call")
    p.add_argument(
        "--times",
        default=None,
        help="KITTI times.txt (default: next to the .bin scans or in the folder above; without "
        "one the trajectory's time column is the frame number, flagged in summary.json)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys

    from jaxslam.cli._common import require_file

    require_file(args.log, "log or scan folder")
    require_file(args.times, "times file")
    import jax

    jax.config.update("jax_enable_x64", True)

    from jaxslam.cli._common import StopOnInterrupt, prepare_out, progress, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.trajectory import write_tum
    from jaxslam.pipelines.odometry import FRAME_INDEX, load_scans, relative_errors, run_odometry
    from jaxslam.plot.registration import plot_trajectory

    if args.chunk < 1 or (args.max_scans is not None and args.max_scans < 1):
        raise ConfigError("--chunk and --max-scans must be >= 1")
    pts, mask, stamps, ref, is2d, stamp_source = load_scans(args.log, args.max_scans, args.times)
    out = prepare_out(args.out, args)
    bar = progress(total=pts.shape[0], desc="odometry")
    with StopOnInterrupt() as stop:
        res = run_odometry(pts, mask, chunk=args.chunk, callback=bar.update, stop=stop)
    bar.close()
    S = res.scans
    write_tum(out / "trajectory.tum", stamps[:S], res.poses)
    summary = res.summary() | {"timestamps": stamp_source}
    ref_xy = None
    if ref is not None:
        figures, gt = relative_errors(res.xytheta, ref)
        summary.update(figures)
        ref_xy = gt[:, :2]
    plot_trajectory(
        res.poses[:, :2, 3], out / "trajectory.png", ref_xy, title=f"ICP odometry: {S} scans"
    )
    note = f"{S} scans, {S / res.seconds:.1f} scans/s"
    if "rpe_translation_median_m" in summary:
        note += f", RPE median {summary['rpe_translation_median_m']:.3f} m"
    write_summary(out, summary, args, outputs=["trajectory.tum", "trajectory.png"], note=note)
    if stamp_source == FRAME_INDEX:
        print(f"jaxslam odometry: note: timestamps are the {FRAME_INDEX}", file=sys.stderr)
    return 0
