"""``jaxslam sim world``: generate a rooms-and-corridors occupancy world (map_server PGM + YAML);
``jaxslam sim street``: a simulated 3D LiDAR drive through a street grid, written as KITTI scans.

Arguments are checked before anything heavy is imported; the generator needs no JAX.
"""

from __future__ import annotations

import argparse

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser("sim", help="simulated worlds for the 2D LiDAR simulator")
    sub = p.add_subparsers(dest="sim_command", metavar="ACTION")
    w = sub.add_parser("world", help="generate a rooms-and-corridors world (PGM + YAML)")
    w.add_argument("--seed", type=int, required=True, help="seed of the layout (and of the people)")
    w.add_argument("--out", required=True, help="folder: world.pgm, world.yaml, world.png, ...")
    w.add_argument("--width", type=float, default=16.0, help="metres")
    w.add_argument("--height", type=float, default=12.0, help="metres")
    w.add_argument("--resolution", type=float, default=0.05, help="metres per cell")
    w.add_argument("--people", type=int, default=0, help="walkers written to people.json")
    w.add_argument("--pillars", type=int, default=4, help="round pillars placed in the rooms")
    w.set_defaults(func=run_world)
    st = sub.add_parser(
        "street",
        help="a 3D LiDAR drive with loops through a street grid of boxes (KITTI .bin scans, "
        "poses.txt, times.txt): the input of `jaxslam slam FOLDER`",
    )
    st.add_argument("--seed", type=int, default=0, help="seed of the world and the range noise")
    st.add_argument("--out", required=True, help="folder: 000000.bin ..., poses.txt, times.txt")
    st.add_argument(
        "--scans", type=int, default=None, help="first N scans of the route (default all)"
    )
    st.add_argument("--rate", type=float, default=10.0, help="scans per second (10 m/s drive)")
    st.add_argument("--rings", type=int, default=32, help="laser rings (-25 to +15 degrees)")
    st.add_argument("--azimuths", type=int, default=1024, help="samples per revolution")
    st.set_defaults(func=run_street)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def run_world(args: argparse.Namespace) -> int:
    from jaxslam.errors import ConfigError

    if not (args.resolution > 0 and args.width > 0 and args.height > 0):
        raise ConfigError("--width, --height and --resolution must be > 0")
    if args.people < 0 or args.pillars < 0:
        raise ConfigError("--people and --pillars must be >= 0")
    if args.width / args.resolution * args.height / args.resolution > 4e7:
        raise ConfigError("world larger than 40 million cells: raise --resolution")

    from jaxslam.cli._common import prepare_out, write_summary
    from jaxslam.io.mapserver import FREE, OCCUPIED, write_map
    from jaxslam.plot.sim import plot_grid_world
    from jaxslam.sim.gridworld import free_components, generate_people, generate_world, write_people

    m = generate_world(
        args.seed,
        width=args.width,
        height=args.height,
        resolution=args.resolution,
        pillars=args.pillars,
    )
    out = prepare_out(args.out, args)
    pgm, yml = write_map(out / "world", m.data, m.resolution, m.origin)
    outputs = [(pgm.name, "map"), (yml.name, "map")]
    people = None
    if args.people:
        people = generate_people(m, args.people, args.seed)
        outputs.append((write_people(out / "people.json", people).name, "people"))
    png = plot_grid_world(m, out / "world.png", people=people, title=f"world seed {args.seed}")
    outputs.append((png.name, "picture"))
    _, n = free_components(m)
    h, w = m.data.shape
    write_summary(
        out,
        {
            "cells": [h, w],
            "free_fraction": float((m.data == FREE).mean()),
            "occupied_fraction": float((m.data == OCCUPIED).mean()),
            "free_components": int(n),
        },
        args,
        outputs=outputs,
        note=f"{w} x {h} cells, {float((m.data == FREE).mean()):.2f} free",
    )
    return 0


def run_street(args: argparse.Namespace) -> int:
    from jaxslam.errors import ConfigError

    if args.scans is not None and args.scans < 2:
        raise ConfigError(f"--scans must be >= 2, got {args.scans}")
    if not (args.rate > 0 and args.rings >= 1 and args.azimuths >= 3):
        raise ConfigError("--rate must be > 0, --rings >= 1, --azimuths >= 3")

    import numpy as np

    from jaxslam.cli._common import prepare_out, progress, write_summary
    from jaxslam.io.pointcloud import write_kitti_bin
    from jaxslam.io.trajectory import write_kitti
    from jaxslam.plot.sim import plot_street_world
    from jaxslam.sim.lidar3d import Lidar3DConfig, street_sequence

    lidar = Lidar3DConfig(rings=args.rings, azimuths=args.azimuths)
    seq = street_sequence(args.seed, lidar=lidar, rate=args.rate, max_scans=args.scans)
    out = prepare_out(args.out, args)
    bar = progress(total=len(seq.poses), desc="writing scans")
    for k in range(len(seq.poses)):
        write_kitti_bin(out / f"{k:06d}.bin", seq.points[k][seq.mask[k]])
        bar.update(1)
    bar.close()
    rel = np.linalg.inv(seq.poses[0]) @ seq.poses  # KITTI convention: the first pose is identity
    write_kitti(out / "poses.txt", rel)
    np.savetxt(out / "times.txt", seq.timestamps, fmt="%.6f")
    png = plot_street_world(
        seq.world, seq.poses, out / "world.png", title=f"street seed {args.seed}"
    )
    path = float(np.sum(np.linalg.norm(np.diff(seq.poses[:, :3, 3], axis=0), axis=1)))
    write_summary(
        out,
        {
            "scans": int(len(seq.poses)),
            "boxes": int(len(seq.world.lower)),
            "path_m": path,
            "duration_s": float(seq.timestamps[-1]),
            "rings": args.rings,
            "azimuths": args.azimuths,
            "valid_fraction": float(seq.mask.mean()),
        },
        args,
        outputs=[(f"{k:06d}.bin", "scan") for k in range(len(seq.poses))]
        + [("poses.txt", "trajectory"), ("times.txt", "times"), (png.name, "picture")],
        note=f"{len(seq.poses)} scans over {path:.0f} m",
    )
    return 0
