"""``jaxslam loops LOG``: loop-closure detection on a CARMEN laser log (Scan Context, AdaBoost or
the correlative search), verified by registration on request (on by default for the search).

Writes ``loops.csv`` (query, match, score, yaw_rad, accepted, dx, dy, dtheta: one row per query
scan that had a candidate, its best match whether accepted or not; the verified relative pose of
the query in the match's frame for accepted verified rows), ``pr.png`` (scancontext, adaboost),
``roc.png`` (adaboost), ``loops.png`` and ``summary.json`` (precision, recall and F1 of the
accepted loops; recall over the queries that have a true revisit). Ground truth comes from the
log's corrected poses, used for nothing else: the search and the verification run on our own
scan-to-scan laser odometry, corrected by the accepted loops as the queries come
(:mod:`jaxslam.place.loop_graph`); the search also registers each query's Scan Context candidate,
so that it finds the old path again after the odometry has drifted past its window.
"""

from __future__ import annotations

import argparse
from pathlib import Path

_DEFAULT_TRAIN = ("intel", "aces", "csail")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "loops",
        help="loop-closure detection on a CARMEN log (Scan Context, AdaBoost, search; verified)",
        description=__doc__,
    )
    p.add_argument("log", help="CARMEN log file, or a name of the shared logs (e.g. intel, aces)")
    p.add_argument(
        "--method",
        choices=("scancontext", "adaboost", "search"),
        default="scancontext",
        help="Scan Context descriptors, AdaBoost on scan-pair features (trained on --train), or "
        "the correlative search of older scans near the laser-odometry estimate",
    )
    p.add_argument(
        "--verify",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="register every candidate and accept on fitness, RMSE, pairwise consistency and "
        "the residual in a pose graph with the laser odometry, solved as the queries come "
        "(default: on for --method search, off otherwise)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument(
        "--gt-dist", type=float, default=3.0, help="a loop is right within this radius, m"
    )
    p.add_argument("--exclude-recent", type=int, default=50, help="frames a query may not match")
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="accept threshold (scancontext: distance below, default 0.3; adaboost: probability "
        "at or above, default 0.5); with --verify a pre-filter, off unless given",
    )
    p.add_argument("--max-range", type=float, default=20.0, help="descriptor / feature radius, m")
    p.add_argument(
        "--num-candidates",
        type=int,
        default=10,
        help="scancontext: ring-key nearest neighbours checked per query",
    )
    p.add_argument("--fast", action="store_true", help="sector-key pre-alignment search")
    p.add_argument(
        "--max-scans", type=int, default=None, help="read only the first N scans (default: all)"
    )
    p.add_argument("--stride", type=int, default=1, help="adaboost: use every k-th scan")
    p.add_argument(
        "--train",
        nargs="+",
        default=None,
        help=f"adaboost training logs (default: {', '.join(_DEFAULT_TRAIN)}, minus LOG)",
    )
    p.add_argument("--n-estimators", type=int, default=100, help="adaboost weak classifiers")
    p.add_argument(
        "--repasses",
        type=int,
        default=3,
        help="search: passes over every query around the corrected estimate after the pass in "
        "time order (more loops; 0: none)",
    )
    p.set_defaults(func=run)


def _resolve_log(name: str) -> Path:
    from jaxslam.data import data_path
    from jaxslam.errors import DataFileNotFoundError, DataNotFoundError

    p = Path(name)
    if p.exists():
        return p
    for cand in (name, f"{name}-corrected.log.gz"):
        try:
            return data_path("lidar", "carmen2d", cand)
        except DataNotFoundError:
            continue
    raise DataFileNotFoundError(
        name, "log does not exist (neither a file nor a shared CARMEN log name)"
    )


def run(args) -> int:
    path = _resolve_log(args.log)  # a missing log answers before the heavy imports
    import jax
    import numpy as np

    # an application, as the other commands: float64 (the verified search's graph and
    # registrations; in float32 the incremental search ends elsewhere: CSAIL 3 loops, not 10)
    jax.config.update("jax_enable_x64", True)

    from jaxslam.cli._common import StageBar, prepare_out, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.atomic import atomic_path
    from jaxslam.io.carmen import read_carmen
    from jaxslam.place import loops as LP
    from jaxslam.plot import place as P

    if (
        args.gt_dist <= 0
        or args.exclude_recent < 0
        or args.stride < 1
        or args.max_range <= 0
        or args.repasses < 0
    ):
        raise ConfigError(
            "need --gt-dist > 0, --exclude-recent >= 0, --stride >= 1, --max-range > 0, "
            "--repasses >= 0"
        )
    names, train = None, ()
    if args.method == "adaboost":
        names = (
            args.train
            if args.train is not None
            else [n for n in _DEFAULT_TRAIN if n not in Path(path).name]
        )
        if not names:
            raise ConfigError("no training logs left for adaboost (pass --train LOG ...)")
        train_paths = [_resolve_log(n) for n in names]
    log = read_carmen(path, max_scans=args.max_scans)
    out = prepare_out(args.out, args)
    if args.method == "adaboost":
        # any beam count: features are per-scan statistics
        train = tuple((t.ranges, t.angles, t.poses) for t in map(read_carmen, train_paths))
    options = LP.LoopOptions(
        method=args.method,
        verify=args.verify,
        gt_dist=args.gt_dist,
        exclude_recent=args.exclude_recent,
        threshold=args.threshold,
        max_range=args.max_range,
        num_candidates=args.num_candidates,
        fast=args.fast,
        stride=args.stride,
        n_estimators=args.n_estimators,
        train=train,
        graph=LP.LG.IncrementalConfig(repasses=args.repasses),
    )
    bar = StageBar("jaxslam loops", LP.loop_stages(options))
    try:
        res = LP.detect_loops(log, options, stage=bar)
    finally:
        bar.close()
    summary = {"log": str(path), **res.summary()}
    if names is not None:
        summary["train_logs"] = names
    poses = log.poses
    name = Path(path).name
    written = ["loops.png", "loops.csv"]
    if res.roc is not None:
        P.save(
            P.plot_roc({"AdaBoost": res.roc}, title=f"{name}, {args.gt_dist:g} m"), out / "roc.png"
        )
        written.append("roc.png")
    if res.pr is not None:
        label = "Scan Context" if args.method == "scancontext" else "AdaBoost (per query)"
        title = f"{name}, loops within {args.gt_dist:g} m"
        P.save(P.plot_pr({label: res.pr}, title=title), out / "pr.png")
        written.append("pr.png")
    err = np.linalg.norm(poses[res.query, :2] - poses[res.match, :2], axis=1)
    correct = err < args.gt_dist
    P.save(P.plot_loops(poses, res.query, res.match, res.accepted, correct), out / "loops.png")
    with atomic_path(out / "loops.csv") as tmp, open(tmp, "w") as fh:
        fh.write("query,match,score,yaw_rad,accepted,dx,dy,dtheta\n")
        for row in res.csv_rows():
            fh.write(",".join(row) + "\n")
    note = (
        f"{summary['accepted']} loops accepted ({summary['accepted_correct']} correct): "
        f"precision {summary['precision']:.3f}, recall {summary['recall']:.3f}, "
        f"F1 {summary['f1']:.3f}"
    )
    write_summary(out, summary, args, outputs=written, note=note)
    return 0
