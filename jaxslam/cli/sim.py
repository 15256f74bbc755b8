"""``jaxslam sim world``: generate a rooms-and-corridors occupancy world (map_server PGM + YAML).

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
