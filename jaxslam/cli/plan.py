"""``jaxslam plan MAP.yaml --start X Y --goal X Y``: shortest collision-free path on a map_server map.

Obstacles are inflated by ``--radius`` (Euclidean distance transform), unknown cells are blocked
unless ``--allow-unknown``; the path is the 8-connected A* (or Dijkstra) shortest path, steps of 1
or sqrt(2) cells. Writes ``path.csv`` (``x,y`` cell centres in metres, map frame, start to goal),
``plan.png`` and ``summary.json`` (``length_m``, ``cells_expanded``, ``time_s``, inputs, outputs).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser("plan", help="plan a path on an occupancy map (A*/Dijkstra)")
    p.add_argument("map", help="map_server YAML (e.g. map.yaml written by `jaxslam slam`)")
    p.add_argument(
        "--start",
        nargs=2,
        type=float,
        required=True,
        metavar=("X", "Y"),
        help="start, metres in the map frame",
    )
    p.add_argument(
        "--goal",
        nargs=2,
        type=float,
        required=True,
        metavar=("X", "Y"),
        help="goal, metres in the map frame",
    )
    p.add_argument("--radius", type=float, default=0.2, help="robot radius for inflation (m)")
    p.add_argument("--allow-unknown", action="store_true", help="let the path cross unknown cells")
    p.add_argument(
        "--method",
        choices=("astar", "dijkstra"),
        default="astar",
        help="astar: A* with the octile heuristic; dijkstra: the same search without it",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _validate(args: argparse.Namespace) -> Path:
    """Checks that need no JAX: the map file, finite coordinates, a non-negative radius."""
    from jaxslam.cli._common import require_file
    from jaxslam.errors import ConfigError

    path = require_file(args.map, "map file")
    if not all(math.isfinite(v) for v in (*args.start, *args.goal)):
        raise ConfigError(
            f"--start and --goal must be finite numbers, got {args.start} {args.goal}"
        )
    if not (math.isfinite(args.radius) and args.radius >= 0):
        raise ConfigError(f"--radius must be >= 0 metres, got {args.radius}")
    return path


def _plot(out: Path, grid, result, start, goal, method: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    h, w = grid.shape
    ox, oy = grid.origin
    extent = (ox, ox + w * grid.resolution, oy, oy + h * grid.resolution)
    # 0 free, 1 unknown, 2 inflation margin, 3 occupied
    layer = np.zeros(grid.shape, np.int8)
    layer[grid.unknown] = 1
    layer[grid.inflated & ~grid.occupied] = 2
    layer[grid.occupied] = 3
    cmap = ListedColormap(["white", "#c8c8c8", "#f4a6a6", "black"])
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.5))
    ax.imshow(
        layer,
        origin="lower",
        extent=extent,
        cmap=cmap,
        vmin=-0.5,
        vmax=3.5,
        interpolation="nearest",
    )
    ax.plot(result.points[:, 0], result.points[:, 1], "b-", lw=1.5, label="path")
    ax.plot(*start, "go", ms=8, label="start")
    ax.plot(*goal, "r*", ms=12, label="goal")
    handles, _ = ax.get_legend_handles_labels()
    handles += [
        Patch(color="black", label="occupied"),
        Patch(color="#f4a6a6", label=f"inflation ({grid.radius:g} m)"),
        Patch(color="#c8c8c8", label="unknown"),
    ]
    ax.legend(handles=handles, loc="best", fontsize=8)
    ax.set_xlabel("x (m, map frame)")
    ax.set_ylabel("y (m, map frame)")
    ax.set_title(f"{method} path: {result.length_m:.2f} m, {result.cells_expanded} cells expanded")
    ax.set_aspect("equal")
    fig.tight_layout()
    path = out / "plan.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    import time

    map_path = _validate(args)

    import numpy as np

    from jaxslam.cli._common import prepare_out, write_summary
    from jaxslam.io.mapserver import read_map
    from jaxslam.mapping.planning import planning_grid, shortest_path

    t0 = time.perf_counter()
    occ = read_map(map_path)
    grid = planning_grid(occ, args.radius, allow_unknown=args.allow_unknown)
    res = shortest_path(grid, args.start, args.goal, method=args.method)
    elapsed = time.perf_counter() - t0
    out = prepare_out(args.out, args)
    csv = out / "path.csv"
    np.savetxt(csv, res.points, delimiter=",", header="x,y", comments="", fmt="%.6f")
    png = _plot(out, grid, res, args.start, args.goal, args.method)
    write_summary(out, {
        "plan_s": elapsed,  # reading the map, inflating it and the search (compilation included)
        "length_m": res.length_m,
        "cells_expanded": res.cells_expanded,
        "path_cells": int(len(res.cells)),
        "map_shape": list(grid.shape),
        "resolution_m": grid.resolution,
    }, args, outputs=[(csv.name, "path"), png.name],
        note=f"{args.method} path {res.length_m:.2f} m, {res.cells_expanded} cells expanded")  # fmt: skip
    return 0
