"""``jaxslam loops LOG``: loop-closure detection on a CARMEN laser log (Scan Context or AdaBoost).

Writes ``loops.csv`` (query, match, score, yaw_rad, accepted: one row per query scan that had a
candidate, its best match whether accepted or not), ``pr.png`` (and ``roc.png`` for adaboost),
``loops.png`` and ``summary.json``. Ground truth comes from the log's corrected poses.
"""

from __future__ import annotations

from pathlib import Path

_DEFAULT_TRAIN = ("intel", "aces", "csail")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "loops",
        help="loop-closure detection on a CARMEN log (Scan Context or AdaBoost)",
        description=__doc__,
    )
    p.add_argument("log", help="CARMEN log file, or a name of the shared logs (e.g. intel, aces)")
    p.add_argument(
        "--method",
        choices=("scancontext", "adaboost"),
        default="scancontext",
        help="Scan Context descriptors, or AdaBoost on scan-pair features (trained on --train)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--gt-dist", type=float, default=2.0, help="ground-truth loop radius, m")
    p.add_argument("--exclude-recent", type=int, default=50, help="frames a query may not match")
    p.add_argument(
        "--threshold",
        type=float,
        default=None,
        help="accept threshold (scancontext: distance below, default 0.3; adaboost: probability "
        "at or above, default 0.5)",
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
    import numpy as np

    from jaxslam.cli._common import prepare_out, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.carmen import read_carmen, scans_to_points
    from jaxslam.place import evaluate as E
    from jaxslam.place import features as F
    from jaxslam.place import loops as LP
    from jaxslam.place import scancontext as sc
    from jaxslam.plot import place as P

    if args.gt_dist <= 0 or args.exclude_recent < 0 or args.stride < 1 or args.max_range <= 0:
        raise ConfigError(
            "need --gt-dist > 0, --exclude-recent >= 0, --stride >= 1, --max-range > 0"
        )
    names = None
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
    poses = log.poses
    summary = {
        "log": str(path),
        "method": args.method,
        "scans": len(log),
        "gt_dist_m": args.gt_dist,
        "exclude_recent": args.exclude_recent,
    }
    if args.method == "scancontext":
        thr = 0.3 if args.threshold is None else args.threshold
        cfg = sc.ScanContextConfig.for_2d(
            args.max_range,
            exclude_recent=args.exclude_recent,
            num_candidates=args.num_candidates,
            fast=args.fast,
        )
        pts, mask = scans_to_points(log, max_range=max(args.max_range, 40.0))
        res = LP.scancontext_loops(pts, mask, cfg, thr)
        full_match = np.full(len(log), -1)
        full_score = np.ones(len(log))
        full_match[res.query] = res.match
        full_score[res.query] = res.score
        pr = E.loop_pr_curve(full_match, full_score, poses, args.gt_dist, args.exclude_recent)
        summary.update(
            threshold=thr,
            f1_max=pr.f1_max,
            threshold_at_f1_max=pr.threshold_at_f1_max,
            detection_at_zero_fa=pr.recall_at_precision_1,
            detection_at_zero_fa_protocol="recall at 100 % precision of per-query best matches",
            queries_with_revisit=pr.num_positive,
        )
        P.save(
            P.plot_pr(
                {"Scan Context": pr}, title=f"{Path(path).name}, loops within {args.gt_dist:g} m"
            ),
            out / "pr.png",
        )
    else:
        thr = 0.5 if args.threshold is None else args.threshold
        fcfg = F.FeatureConfig(
            max_range=max(args.max_range, 30.0), hist_max=max(args.max_range, 30.0)
        )
        train = []
        for n in train_paths:
            tl = read_carmen(n)  # any beam count: features are per-scan statistics
            train.append((tl.ranges, tl.angles, tl.poses))
        clf = LP.train_adaboost(
            train,
            fcfg,
            gt_dist=args.gt_dist,
            exclude_recent=args.exclude_recent,
            n_estimators=args.n_estimators,
        )
        res, pairs, prob = LP.adaboost_loops(
            clf,
            log.ranges,
            log.angles,
            fcfg,
            exclude_recent=args.exclude_recent,
            threshold=thr,
            stride=args.stride,
        )
        labels = E.pair_labels(poses, pairs, args.gt_dist)
        fpr, tpr, _ = E.roc_curve(prob, labels)
        d0 = E.detection_at_zero_fa(prob, labels)
        full_match = np.full(len(log), -1)
        full_score = np.zeros(len(log))
        full_match[res.query] = res.match
        full_score[res.query] = res.score
        valid = np.zeros(len(log), bool)
        valid[np.arange(0, len(log), args.stride)] = True
        pr = E.loop_pr_curve(
            full_match,
            full_score,
            poses,
            args.gt_dist,
            args.exclude_recent,
            lower_is_better=False,
            valid=valid,
        )
        f1_pairs, ap = E.precision_recall_pairs(prob, labels)
        summary.update(
            threshold=thr,
            train_logs=names,
            f1_max=pr.f1_max,
            detection_at_zero_fa=d0,
            detection_at_zero_fa_protocol="pair ROC: positives scoring above every negative pair",
            roc_auc=float(np.trapezoid(tpr, fpr)),
            pair_f1_max=f1_pairs,
            pair_average_precision=ap,
            positive_pairs=int(labels.sum()),
            weak_classifiers=clf.num_weak,
            top_features=clf.top_features(5),
        )
        P.save(
            P.plot_roc(
                {"AdaBoost": (fpr, tpr, d0)}, title=f"{Path(path).name}, {args.gt_dist:g} m"
            ),
            out / "roc.png",
        )
        P.save(P.plot_pr({"AdaBoost (per query)": pr}), out / "pr.png")
    err = np.linalg.norm(poses[res.query, :2] - poses[res.match, :2], axis=1)
    correct = err < args.gt_dist
    P.save(P.plot_loops(poses, res.query, res.match, res.accepted, correct), out / "loops.png")
    from jaxslam.io.atomic import atomic_path

    with atomic_path(out / "loops.csv") as tmp, open(tmp, "w") as fh:
        fh.write("query,match,score,yaw_rad,accepted\n")
        for q, m, s, y, a in zip(
            res.query, res.match, res.score, res.yaw, res.accepted, strict=True
        ):
            fh.write(f"{int(q)},{int(m)},{float(s):.6f},{float(y):.6f},{int(bool(a))}\n")
    summary.update(
        pairs_evaluated=res.pairs_evaluated,
        queries=len(res.query),
        accepted=int(np.sum(res.accepted)),
        accepted_correct=int(np.sum(res.accepted & correct)),
    )
    written = ["pr.png", "loops.png", "loops.csv"] + (
        ["roc.png"] if args.method == "adaboost" else []
    )
    note = f"{summary['accepted']} loops accepted ({summary['accepted_correct']} correct), F1 max {summary['f1_max']:.3f}"
    write_summary(out, summary, args, outputs=written, note=note)
    return 0
