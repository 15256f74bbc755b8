"""``jaxslam demo``: the robot loop on a generated world (map, trajectory, planned path, people).

The EKF-SLAM demo of earlier versions is ``jaxslam ekf --dataset sim``.
"""

from __future__ import annotations

from jaxslam.cli._common import prepare_out, progress, write_summary


def register(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="robot loop on a generated world: SLAM map, trajectory vs truth, planned path, "
        "tracked people (demo.png + summary.json)",
    )
    p.add_argument("--seed", type=int, default=0, help="world, people, tour and noise seed")
    p.add_argument("--people", type=int, default=3, help="walking people (0-8)")
    p.add_argument("--scans", type=int, default=300, help="LiDAR revolutions (5.5 per second)")
    p.add_argument(
        "--goal", type=float, nargs=2, metavar=("X", "Y"), default=None,
        help="goal of the final plan (m, world frame); default: back to the start",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)  # an application: the SLAM front end in float64
    from jaxslam.pipelines.robot import RobotDemoConfig, run_robot_demo
    from jaxslam.plot.robot import plot_robot_demo

    cfg = RobotDemoConfig(
        seed=args.seed, people=args.people, scans=args.scans,
        goal=None if args.goal is None else tuple(args.goal),
    )  # fmt: skip
    out = prepare_out(args.out, args)
    bar = progress(total=cfg.scans, desc="demo: world")  # the count: scans through the SLAM

    def stage(name):
        bar.set_description(
            f"demo: {name}" + (" (compiling, then scans)" if name == "slam" else "")
        )
        bar.refresh()

    try:
        res = run_robot_demo(cfg, progress=stage, scan_progress=bar.update)
    finally:
        bar.close()
    written = _write_files(out, res)
    png = plot_robot_demo(res, out / "demo.png")
    summary = res.summary()
    note = (
        f"map IoU {summary['map_iou']:.3f}, ATE {summary['ate_m']:.3f} m, planned path "
        f"{summary['path_length_m']:.2f} m, people OSPA {summary['ospa_m']:.3f} m"
    )
    write_summary(out, summary, args, outputs=[png.name, *written], note=note)
    return 0


def _write_files(out, res) -> list:
    """The SLAM outputs as ``jaxslam slam`` writes them, plus the world, the truth, the path;
    returns their names (and kinds) for summary.json."""
    import numpy as np

    from jaxslam.cli.slam import write_slam_outputs
    from jaxslam.io.atomic import atomic_path
    from jaxslam.io.mapserver import write_map
    from jaxslam.pipelines.slam_live import live_config

    written = write_slam_outputs(out, res.slam, live_config())
    w = res.world
    write_map(out / "world", w.data, w.resolution, w.origin)
    written += [("world.pgm", "map"), ("world.yaml", "map")]
    period = res.metrics["scan_period_s"]
    k = np.arange(res.true_poses.shape[0])
    tables = {
        "truth.csv": ("scan,t,x,y,theta", np.column_stack([k, k * period, res.true_poses]),
                      ["%d", "%.6f", "%.6f", "%.6f", "%.6f"]),
        "path.csv": ("x,y", res.path.points, ["%.6f", "%.6f"]),
    }  # fmt: skip
    for name, (header, rows, fmt) in tables.items():
        with atomic_path(out / name) as tmp:
            np.savetxt(tmp, rows, delimiter=",", header=header, comments="", fmt=fmt)
    written += [("truth.csv", "trajectory"), ("path.csv", "path")]
    return written
