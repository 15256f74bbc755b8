"""Path planning: 1,000 start-goal queries on a SLAM-built map of the Intel log, against pyastar2d.

    python benchmarks/planning.py            # 1,000 queries (8 goals x 125 starts), 3 repeats
    python benchmarks/planning.py --quick    # 200 queries (4 goals x 50 starts), 1 repeat

The map: ``jaxslam slam`` on the first ``--scans`` raw Intel scans (radish ``intel.clf.bz2``),
written once to ``--cache`` (its build time is reported apart, from that run's summary), obstacles
inflated by 0.15 m, unknown cells blocked, cropped to the traversable cells' bounding box.
Endpoints are drawn from the largest 8-connected traversable component (every query has a path).

Costs. pyastar2d (C++ A*, used as its README shows: float32 weights, ``np.inf`` on obstacles,
``allow_diagonal=True``) charges the weight of the cell entered for every move, corner moves too:
with unit weights a path costs its number of moves. Our planners take the same cost with
``diagonal=1`` (length = moves x resolution), so both solve the same problem and the lengths must be
equal; that comparison is the headline. Our default Euclidean corner cost (sqrt(2)) is timed too
(same kernel, same work) and pyastar2d's paths measured in that metric are reported beside our
optimal ones (its paths are optimal for its cost, not for Euclidean length).

Grouping. A distance field answers every query that shares its goal: the 1,000 queries are
``--goals`` goals x (1,000 / goals) starts, and the batched planner computes the fields of all
goals in one ``vmap``-ed call (float32), then reads each start's distance. pyastar2d answers each
query on its own. Rows with 4x fewer and 5x more goals (more or fewer queries per field) show how
the ratio moves with sharing; the single-query rows (our host A* and one field per query) are the
latency of one query, where pyastar2d wins.

Statistic: median over ``--repeats`` of the wall time of the whole query set, both sides measured
in this run on the same (shared) machine; pyastar2d is single-threaded; XLA may use every core.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def _build_map(cache: Path, scans: int) -> tuple[Path, dict]:
    """Run ``jaxslam slam`` once on an Intel prefix; reuse the cached map afterwards."""
    from jaxslam.data import data_path

    out = cache / f"intel_{scans}"
    yaml = out / "map.yaml"
    if not yaml.is_file():
        log = data_path("lidar", "radish", "intel.clf.bz2")
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "jaxslam.cli.main",
                "slam",
                str(log),
                "--max-scans",
                str(scans),
                "--out",
                str(out),
            ],
            check=True,
            stdout=subprocess.DEVNULL,
        )
        (out / "build_wall_s.txt").write_text(f"{time.perf_counter() - t0:.3f}\n")
    summary = json.loads((out / "summary.json").read_text())
    wall = out / "build_wall_s.txt"
    info = {
        "slam_time_s": summary.get("time_s"),
        "scans": summary.get("scans"),
        "build_wall_s": float(wall.read_text()) if wall.is_file() else None,
    }
    return yaml, info


def _grid(yaml: Path, radius: float):
    import numpy as np
    from scipy.ndimage import label

    from jaxslam.io.mapserver import read_map
    from jaxslam.mapping import planning_grid

    occ = read_map(yaml)
    full = planning_grid(occ, radius)
    rows, cols = np.nonzero(full.traversable)
    r0, r1, c0, c1 = rows.min() - 1, rows.max() + 2, cols.min() - 1, cols.max() + 2
    r0, c0 = max(r0, 0), max(c0, 0)
    origin = (occ.origin[0] + c0 * occ.resolution, occ.origin[1] + r0 * occ.resolution)
    grid = planning_grid(occ.data[r0:r1, c0:c1], radius, resolution=occ.resolution, origin=origin)
    lab, _ = label(grid.traversable, structure=np.ones((3, 3)))
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return grid, np.argwhere(lab == sizes.argmax())


def _median_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="200 queries, 1 repeat")
    ap.add_argument("--queries", type=int, default=None)
    ap.add_argument("--goals", type=int, default=None, help="distinct goals (queries share them)")
    ap.add_argument("--repeats", type=int, default=None)
    ap.add_argument("--single", type=int, default=None, help="queries timed one by one (our A*)")
    ap.add_argument(
        "--scans", type=int, default=1500, help="Intel scans the SLAM map is built from"
    )
    ap.add_argument("--radius", type=float, default=0.15)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--cache",
        default=os.path.join(os.environ.get("XDG_CACHE_HOME", "/tmp"), "jaxslam_plan_cache"),
    )
    args = ap.parse_args(argv)
    n_q = args.queries or (200 if args.quick else 1000)
    n_goals = args.goals or (4 if args.quick else 8)
    repeats = args.repeats or (1 if args.quick else 3)
    n_single = args.single or (5 if args.quick else 30)
    if n_q % n_goals:
        raise SystemExit("--queries must be a multiple of --goals")

    import jax
    import jax.numpy as jnp
    import numpy as np
    import pyastar2d

    import jaxslam
    from jaxslam.mapping import astar, distance_field, distance_fields

    yaml, build = _build_map(Path(args.cache), args.scans)
    grid, cells = _grid(yaml, args.radius)
    res = grid.resolution
    rng = np.random.default_rng(args.seed)
    per_goal = n_q // n_goals

    def queries(goals_count):
        goals = cells[rng.choice(len(cells), goals_count, replace=False)]
        starts = cells[rng.choice(len(cells), (goals_count, n_q // goals_count))]
        return goals, starts

    goals, starts = queries(n_goals)
    trav = jnp.asarray(grid.traversable)
    res32 = jnp.float32(res)

    def batched(goals, starts, diagonal):
        # unit corners: the field counts moves (resolution 1), exact in float32, then x resolution
        scale = (res32, 1.0) if diagonal != 1.0 else (jnp.float32(1.0), res)
        f = distance_fields(trav, jnp.asarray(goals), scale[0], diagonal)
        d = np.asarray(f.distance)  # (G, H, W) to the host, then one gather
        d = d[np.arange(len(goals))[:, None], starts[..., 0], starts[..., 1]]
        return d.astype(np.float64) * scale[1], f

    t0 = time.perf_counter()
    jax.block_until_ready(batched(goals, starts, 1.0)[1])
    compile_s = time.perf_counter() - t0
    t_ours, (len_ours, field) = _median_time(lambda: batched(goals, starts, 1.0), repeats)
    t_eucl, (len_eucl, _) = _median_time(lambda: batched(goals, starts, math.sqrt(2)), repeats)
    sweeps = np.asarray(field.sweeps)

    weights = np.where(grid.traversable, 1.0, np.inf).astype(np.float32)

    def anchor():
        paths = []
        for g, ss in zip(goals, starts, strict=True):
            for s in ss:
                paths.append(
                    pyastar2d.astar_path(
                        weights, (int(s[0]), int(s[1])), (int(g[0]), int(g[1])), allow_diagonal=True
                    )
                )
        return paths

    t_anchor, paths = _median_time(anchor, repeats)
    len_anchor = np.asarray([(len(p) - 1) * res for p in paths]).reshape(n_goals, per_goal)
    diff = float(np.max(np.abs(len_ours - len_anchor)))
    equal = diff < 1e-9
    eucl_anchor = np.asarray(
        [np.linalg.norm(np.diff(p, axis=0), axis=1).sum() * res for p in paths]
    )
    excess = float(np.mean(eucl_anchor.reshape(n_goals, per_goal) / np.maximum(len_eucl, 1e-9) - 1))

    # other groupings of the same number of queries: more or less sharing per field
    sharing = {}
    for k in (n_goals // 4, n_goals * 5):
        if k < 1 or n_q % k:
            continue
        gk, sk = queries(k)
        jax.block_until_ready(batched(gk, sk, 1.0)[1])
        sharing[k] = _median_time(lambda gk=gk, sk=sk: batched(gk, sk, 1.0), repeats)[0]

    # single queries: our host A* (octile heuristic, unit corners) and one wavefront field per query
    single = [(starts[i % n_goals, i], goals[i % n_goals]) for i in range(n_single)]
    lat_astar, astar_equal = [], True
    for s, g in single:
        t0 = time.perf_counter()
        r = astar(grid, s, g, in_cells=True, diagonal=1.0)
        lat_astar.append(time.perf_counter() - t0)
        p = pyastar2d.astar_path(
            weights, tuple(map(int, s)), tuple(map(int, g)), allow_diagonal=True
        )
        astar_equal &= abs(r.length_m - (len(p) - 1) * res) < 1e-9
    lat_anchor = []
    for s, g in single:
        t0 = time.perf_counter()
        pyastar2d.astar_path(weights, tuple(map(int, s)), tuple(map(int, g)), allow_diagonal=True)
        lat_anchor.append(time.perf_counter() - t0)
    jax.block_until_ready(distance_field(trav, jnp.asarray(goals[0]), res32, 1.0))
    lat_field = []
    for s, g in single[: max(3, n_single // 5)]:
        t0 = time.perf_counter()
        f = distance_field(trav, jnp.asarray(g), res32, 1.0)
        float(f.distance[s[0], s[1]])
        lat_field.append(time.perf_counter() - t0)

    qps_ours, qps_anchor = n_q / t_ours, n_q / t_anchor
    v_anchor = importlib.metadata.version("pyastar2d")
    print(
        f"jaxslam {jaxslam.__version__}, jax {jax.__version__}, pyastar2d {v_anchor}; cores: "
        f"{os.cpu_count()} (machine shared with other jobs); map: Intel first {build['scans']} scans, "
        f"SLAM {build['slam_time_s']:.1f} s (build wall {build['build_wall_s'] or float('nan'):.1f} s, "
        f"cached), {grid.shape[0]}x{grid.shape[1]} cells of {res} m, "
        f"{int(grid.traversable.sum())} traversable (radius {args.radius} m)"
    )
    print(
        f"wavefront: {n_goals} goals x {per_goal} starts, sweeps per field "
        f"{int(sweeps.min())}-{int(sweeps.max())}, compile {compile_s:.1f} s (excluded)"
    )
    hdr = ("planner", "queries", "fields", "median s", "queries/s", "x pyastar2d", "lengths")
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    rows = [
        (
            f"pyastar2d {v_anchor} (C++ A*, looped)",
            n_q,
            "-",
            t_anchor,
            qps_anchor,
            1.0,
            "reference",
        ),
        (
            f"ours, wavefront vmap over {n_goals} goals (unit corners)",
            n_q,
            n_goals,
            t_ours,
            qps_ours,
            qps_ours / qps_anchor,
            f"equal (max diff {diff:.1e} m)" if equal else f"DIFFER {diff:.3g} m",
        ),
        (
            f"ours, wavefront vmap over {n_goals} goals (sqrt2 corners)",
            n_q,
            n_goals,
            t_eucl,
            n_q / t_eucl,
            n_q / t_eucl / qps_anchor,
            f"optimal; pyastar2d paths {100 * excess:.1f}% longer",
        ),
        *[
            (
                f"ours, wavefront vmap over {k} goals (unit corners)",
                n_q,
                k,
                t,
                n_q / t,
                n_q / t / qps_anchor,
                "-",
            )
            for k, t in sorted(sharing.items())
        ],
        (
            "ours, host A* one query at a time",
            n_single,
            "-",
            statistics.median(lat_astar),
            1 / statistics.median(lat_astar),
            1 / statistics.median(lat_astar) / (1 / statistics.median(lat_anchor)),
            "equal" if astar_equal else "DIFFER",
        ),
        (
            "pyastar2d, same single queries",
            n_single,
            "-",
            statistics.median(lat_anchor),
            1 / statistics.median(lat_anchor),
            1.0,
            "-",
        ),
        (
            "ours, one wavefront field per query",
            len(lat_field),
            len(lat_field),
            statistics.median(lat_field),
            1 / statistics.median(lat_field),
            1 / statistics.median(lat_field) / (1 / statistics.median(lat_anchor)),
            "-",
        ),
    ]
    for name, q, f, t, qps, ratio, lengths in rows:
        print(f"| {name} | {q} | {f} | {t:.4f} | {qps:.1f} | {ratio:.2f} | {lengths} |")
    print("(single-query rows: median latency per query in the 'median s' column)")
    print(
        json.dumps(
            {
                "benchmark": "planning",
                "metric": f"queries_per_s_{n_q}_queries_{n_goals}_goals",
                "ours": qps_ours,
                "anchor": qps_anchor,
                "anchor_name": "pyastar2d (C++ A*, looped, allow_diagonal)",
                "ratio": qps_ours / qps_anchor,
                "higher_is_better": True,
                "anchor_version": v_anchor,
                "cores_ours": os.cpu_count(),
                "cores_anchor": 1,
                "lengths_equal": bool(equal and astar_equal),
                "max_length_diff_m": diff,
                "queries_per_field": per_goal,
                "ratio_by_goals": {
                    str(k): n_q / t / qps_anchor for k, t in sorted(sharing.items())
                },
                "single_query_astar_ms": 1e3 * statistics.median(lat_astar),
                "single_query_pyastar2d_ms": 1e3 * statistics.median(lat_anchor),
                "single_query_wavefront_ms": 1e3 * statistics.median(lat_field),
                "pyastar2d_euclidean_excess": excess,
                "map_cells": list(grid.shape),
                "map_slam_s": build["slam_time_s"],
                "compile_s": compile_s,
                "quick": bool(args.quick),
            }
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
