"""``jaxslam lidar ...``: emulate an RPLIDAR A1, record and replay scans, calibration report.

Heavy imports happen inside the handlers so that ``jaxslam --help`` stays fast.
"""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser("lidar", help="RPLIDAR A1: emulate, record, replay, calibrate")
    sub = p.add_subparsers(dest="lidar_command", metavar="ACTION")

    e = sub.add_parser("emulate", help="serve a fake RPLIDAR A1 on a pty; prints the port first")
    e.add_argument(
        "--faults",
        type=float,
        default=0.0,
        help="byte corruption rate (drops rate/10, stalls, stale bytes)",
    )
    e.add_argument("--seed", type=int, default=0, help="seed of the scene and of the faults")
    e.add_argument("--no-delay", action="store_true", help="send as fast as the client reads")
    e.add_argument(
        "--max-packets",
        type=int,
        default=None,
        help="stop streaming after N measurement packets (default: no limit)",
    )
    e.add_argument(
        "--out", default=None,
        help="folder for summary.json and world.png, written on exit (default: nothing is written)",
    )  # fmt: skip
    e.add_argument(
        "--world", default=None, help="map_server WORLD.yaml: serve a moving robot's scans in it"
    )
    e.add_argument(
        "--start",
        type=float,
        nargs=3,
        metavar=("X", "Y", "THETA"),
        default=None,
        help="robot start pose (m, m, rad); default a free cell chosen from --seed",
    )
    e.add_argument(
        "--route",
        default=None,
        help="FILE.csv with columns x,y: waypoints driven in order, each leg planned (straight "
        "where it keeps 0.2 m from the walls, else around them by A*)",
    )
    e.add_argument(
        "--explore", action="store_true",
        help="no route: the robot drives to the nearest frontier of what it has seen until none is left",
    )  # fmt: skip
    e.add_argument("--people", type=int, default=0, help="walking people in the world")
    e.add_argument(
        "--speed", type=float, default=1.0, help="k: serve k times faster than the device rate"
    )
    e.add_argument(
        "--truth", default=None, help="FILE.csv: scan,t,x,y,theta of every served revolution"
    )
    e.set_defaults(func=run_emulate)

    r = sub.add_parser("record", help="record scans from a device into DIR/scans.npz")
    r.add_argument(
        "--port", required=True, help="serial port of the device (or the emulator's pty)"
    )
    r.add_argument("--baudrate", type=int, default=115200, help="serial speed (A1: 115200)")
    r.add_argument("--scans", type=int, default=10, help="revolutions to record")
    r.add_argument("--express", action="store_true", help="express scans (~720 samples per turn)")
    r.add_argument(
        "--extrapolate",
        action="store_true",
        help="express: decode a capsule whose successor was lost with the last angle step",
    )
    r.add_argument(
        "--motor",
        choices=["dtr", "pwm", "both", "none"],
        default="dtr",
        help="how the motor is spun: DTR line (A1 adapter), PWM command, both, or not",
    )
    r.add_argument(
        "--timeout", type=float, default=2.0, help="seconds without data that end a read"
    )
    r.add_argument(
        "--reconnect",
        type=int,
        default=0,
        metavar="N",
        help="after a disconnect or timeout, reopen the port up to N times (back-off 0.5 s, "
        "doubling to 8 s); what was recorded is kept either way",
    )
    r.add_argument(
        "--out",
        required=True,
        help="output folder: scans.npz (the recording), scans.png, summary.json",
    )
    r.set_defaults(func=run_record)

    y = sub.add_parser("replay", help="plot a recording")
    y.add_argument("file", help="a recording: the scans.npz of `lidar record`, or its folder")
    y.add_argument("--out", required=True, help="output folder: scans.png, summary.json")
    y.set_defaults(func=run_replay)

    c = sub.add_parser(
        "calibrate", help="compare sensor readings with reference measurements",
        description="REFERENCE is a comma-separated table with a header line, in one of two "
        "layouts:\n  points: sensor_angle_deg,sensor_distance_mm,reference_angle_deg,"
        "reference_distance_mm[,...]\n  sets:   sensor_angle_deg,distance_set1_mm,distance_set2_mm,"
        "... (one object read at distances --step apart)",
    )  # fmt: skip
    c.add_argument("reference", help="calibration table (CSV; layouts above)")
    c.add_argument("--tol-angle", type=float, default=0.5, help="angle tolerance, degrees")
    c.add_argument(
        "--tol-distance", type=float, default=5.0, help="distance tolerance, millimetres"
    )
    c.add_argument(
        "--step", type=float, default=100.0, help="nominal step between distance sets (mm)"
    )
    c.add_argument("--out", required=True, help="output folder: the calibration plot, summary.json")
    c.set_defaults(func=run_calibrate)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_emulate(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading
    from pathlib import Path

    from jaxslam.errors import ConfigError
    from jaxslam.io.rplidar_emulator import Faults, RPLidarEmulator

    if not 0.0 <= args.faults <= 1.0:
        raise ConfigError(f"--faults must be in [0, 1], got {args.faults}")
    if not args.speed > 0:
        raise ConfigError(f"--speed must be > 0, got {args.speed}")
    if args.people < 0:
        raise ConfigError(f"--people must be >= 0, got {args.people}")
    needs_world = (
        [f"--{k}" for k in ("start", "route", "truth") if getattr(args, k) is not None]
        + (["--people"] if args.people else [])
        + (["--explore"] if args.explore else [])
    )
    if args.world is None and needs_world:
        raise ConfigError(f"{', '.join(needs_world)} need --world (a map_server YAML)")
    if args.explore and args.route is not None:
        raise ConfigError("--route and --explore exclude each other")
    from jaxslam.cli._common import require_file

    require_file(args.world, "world map")
    require_file(args.route, "route file")
    if args.truth is not None and not Path(args.truth).resolve().parent.is_dir():
        raise ConfigError(f"--truth {args.truth}: its folder does not exist")
    scene = None
    if args.world is not None:
        scene = _emulator_scene(args)
    emu = RPLidarEmulator(
        seed=args.seed,
        faults=Faults.from_rate(args.faults),
        realtime=not args.no_delay,
        max_packets=args.max_packets,
        scene=scene,
        speed=args.speed,
        truth_path=args.truth,
    )
    done = threading.Event()

    def _stop(*_):
        done.set()

    signal.signal(signal.SIGTERM, _stop)
    signal.signal(signal.SIGINT, _stop)
    port = emu.start()
    print(port, flush=True)
    try:
        while not done.wait(0.2):
            if emu.error is not None:
                break
    finally:
        emu.stop()
    if args.out:
        from jaxslam.cli._common import prepare_out, write_summary
        from jaxslam.plot.lidar import plot_world

        out = prepare_out(args.out, args)
        log = emu.log
        extra = {}
        if scene is None:
            png = plot_world(emu.world.segments, emu.world.pose, None, out / "world.png")
        else:
            import numpy as np

            from jaxslam.plot.sim import plot_grid_world

            traj = np.array([r[2:4] for r in log.truth]) if log.truth else None
            tracks = np.stack(log.truth_people) if log.truth_people else None
            ppl = scene.people_np
            if tracks is not None:
                ppl = ppl._replace(position=tracks[-1])  # where they are at the last scan
            png = plot_grid_world(
                scene.map, out / "world.png", people=ppl, tracks=tracks,
                route=scene.path, trajectory=traj, start=scene.start,
                title=f"emulated world {args.world}",
            )  # fmt: skip
            extra = {
                "world": args.world,
                "route": args.route,
                "truth": args.truth,
                "speed": args.speed,
                "scans_served": len(log.truth),
                "route_done": scene.route_done,
                **scene.summary(),
            }
        write_summary(
            out,
            {
                **extra,
                "port": port,
                "seed": args.seed,
                "faults": args.faults,
                "packets": log.packets,
                "bytes_written": log.bytes_written,
                "bytes_corrupted": log.bytes_corrupted,
                "bytes_dropped": log.bytes_dropped,
                "stalls": log.stalls,
                "sessions": log.mode,
                "error": repr(emu.error) if emu.error else None,
            },
            args,
            outputs=[png.name]
            + ([(_outside(out, args.truth), "trajectory")] if args.truth else []),
            note=f"served {log.packets} packets",
        )
    else:
        print(f"jaxslam lidar emulate: served {emu.log.packets} packets; wrote nothing (no --out)"
              + (f" but the truth file {args.truth}" if args.truth else ""), flush=True)  # fmt: skip
    print("emulator stopped", file=sys.stderr)
    return 0 if emu.error is None else 1


def _outside(out, path) -> str:
    """``path`` relative to ``out`` when inside it, else absolute (a file named by an option)."""
    from pathlib import Path

    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path(out).resolve()))
    except ValueError:
        return str(p)


def _emulator_scene(args: argparse.Namespace):
    """The moving robot of ``lidar emulate --world``: files are read and the route checked
    before JAX is imported (the scene compiles its kernels before the port is printed)."""
    from jaxslam.errors import ConfigError
    from jaxslam.io.mapserver import read_map
    from jaxslam.sim.gridworld import read_route, segment_is_free

    if args.explore and args.route is not None:
        raise ConfigError("--route and --explore exclude each other")
    world = read_map(args.world)
    route = read_route(args.route) if args.route is not None else None
    if args.start is not None:
        ok, _ = segment_is_free(world, args.start[:2], args.start[:2])
        if not ok:
            raise ConfigError(f"--start {args.start[0]} {args.start[1]} is not on a free cell")
    from jaxslam.sim.laser import LiveWorld

    return LiveWorld(world, start=args.start, route=route, people=args.people, seed=args.seed,
                     explore=args.explore)  # fmt: skip


_RECORD_STATS = (
    "bytes_in",
    "dropped_bytes",
    "dropped_packets",
    "overflow_nodes",
    "stale_bytes",
    "rejected",
    "rejected_angle_range",
    "rejected_quality_distance",
    "rejected_angle_sequence",
    "start_flags_cleared",
    "start_flags_added",
    "start_flags_missing",
    "orphan_capsules",
    "extrapolated_capsules",
)


def run_record(args: argparse.Namespace) -> int:
    """Record; on a disconnect (after ``--reconnect`` attempts) write what was completed, then
    raise the driver's error (exit status 2)."""
    from pathlib import Path

    from jaxslam.cli._common import StopOnInterrupt, prepare_out, progress, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.rplidar import RPLidar, record_scans, scans_to_arrays
    from jaxslam.plot.lidar import plot_scans

    if args.scans < 1:
        raise ConfigError(f"--scans must be >= 1, got {args.scans}")
    if args.reconnect < 0:
        raise ConfigError(f"--reconnect must be >= 0, got {args.reconnect}")
    if Path(args.out).suffix == ".npz":
        raise ConfigError(
            f"--out {args.out}: --out takes a folder (the recording is written as DIR/scans.npz, "
            f"beside scans.png and summary.json); e.g. --out {Path(args.out).with_suffix('')}"
        )
    bar = progress(total=args.scans, desc="revolutions")

    def make_driver():
        return RPLidar(
            args.port,
            args.baudrate,
            args.timeout,
            motor=None if args.motor == "none" else args.motor,
            express_extrapolate=args.extrapolate,
        )

    with StopOnInterrupt() as stop:
        rec = record_scans(
            make_driver,
            args.scans,
            express=args.express,
            timeout=args.timeout,
            reconnect=args.reconnect,
            on_scan=lambda _: bar.update(1),
            should_stop=stop,
        )
    bar.close()
    if rec.error is not None and not rec.scans:
        raise rec.error  # nothing recorded: the error alone (e.g. the port cannot be opened)
    scans, st = rec.scans, rec.stats
    arr = scans_to_arrays(scans)
    from jaxslam.io.recording import write_recording

    out = prepare_out(args.out, args)
    path = write_recording(
        out / "scans.npz", arr, st, [s.lost for s in scans], express=args.express
    )
    png = plot_scans(arr, out / "scans.png", title=f"{path.name}: {len(scans)} revolutions")
    info, health = rec.info, rec.health
    write_summary(
        out,
        {
            "scans": len(scans),
            "scans_requested": args.scans,
            "complete": rec.error is None and not rec.interrupted,
            "interrupted": rec.interrupted,
            "error": None if rec.error is None else f"{type(rec.error).__name__}: {rec.error}",
            "reconnects": rec.reconnects,
            "points": int(arr["count"].sum()),
            "model": None if info is None else info.model,
            "firmware": None if info is None else info.firmware_str,
            "hardware": None if info is None else info.hardware,
            "serial_number": None if info is None else info.serial_number,
            "health": None if health is None else health.status_str,
            "express": args.express,
            **{k: st.get(k, 0) for k in _RECORD_STATS},
        },
        args,
        outputs=[(path.name, "recording"), png.name],
        note=f"{len(scans)} of {args.scans} revolutions"
        + ("" if rec.error is None else f", stopped by {type(rec.error).__name__}")
        + (", interrupted" if rec.interrupted else ""),
    )
    if rec.error is not None:
        raise rec.error
    return 0


def run_replay(args: argparse.Namespace) -> int:
    from jaxslam.cli._common import prepare_out, require_file, write_summary

    require_file(args.file, "recording")  # before the heavy imports
    from jaxslam.io.recording import read_recording
    from jaxslam.io.rplidar import scans_to_padded
    from jaxslam.plot.lidar import plot_scans

    arr = read_recording(args.file)
    out = prepare_out(args.out, args)
    png = plot_scans(arr, out / "scans.png", title=args.file)
    _, mask = scans_to_padded(arr)
    write_summary(
        out,
        {
            "scans": int(arr["count"].shape[0]),
            "points": int(arr["count"].sum()),
            "valid_points": int(mask.sum()),
            "dropped_packets": int(arr["dropped_packets"]),
            "dropped_bytes": int(arr["dropped_bytes"]),
        },
        args,
        outputs=[png.name],
        note=f"{int(arr['count'].shape[0])} revolutions, {int(mask.sum())} valid points",
    )
    return 0


def run_calibrate(args: argparse.Namespace) -> int:
    from jaxslam.cli._common import prepare_out, require_file, write_summary

    require_file(args.reference, "calibration table")
    from jaxslam.io.rplidar import calibration_report, read_calibration_csv
    from jaxslam.plot.lidar import plot_calibration, plot_sets

    cols = read_calibration_csv(args.reference)
    rep = calibration_report(cols, args.tol_angle, args.tol_distance, args.step)
    out = prepare_out(args.out, args)
    if rep.layout == "points":
        png = plot_calibration(rep, out / "calibration.png")
    else:
        png = plot_sets(rep, out / "calibration_sets.png")
    write_summary(out, rep.to_dict(), args, outputs=[png.name], note=f"{rep.layout} layout")
    return 0
