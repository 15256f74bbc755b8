"""``jaxslam pcrnet train|eval``: learned registration (PCRNet) against ICP.

``train`` writes ``checkpoint.npz``, ``loss_curve.png`` and ``summary.json`` (training figures);
``eval`` writes ``summary.json`` (the table: ``identity_rot_err_deg``, ``icp_rot_err_deg``,
``pcrnet_rot_err_deg`` (iterative), ``pcrnet_single_rot_err_deg``, ``pcrnet_icp_rot_err_deg``,
the ``*_trans_err`` and ``*_success_{deg}deg_{t}`` rates; every dataset under ``datasets``) and
``errors.png`` (error distributions). ``eval --quick`` trains a tiny model for a bounded number of
steps when no checkpoint is given and uses fewer pairs.
"""

from __future__ import annotations

import argparse

__all__ = ["register", "run_train", "run_eval"]

_REAL_CLOUDS = {
    "bunny": ("lidar", "bunny", "bun0.pcd"),
    "small_gicp": ("lidar", "small_gicp", "target.ply"),
}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "pcrnet", help="learned registration (PCRNet): train, evaluate against ICP"
    )
    sub = p.add_subparsers(dest="pcrnet_command", metavar="ACTION", required=True)
    t = sub.add_parser("train", help="train PCRNet on procedural shapes")
    t.add_argument(
        "--steps", type=int, default=None, help="optimiser steps (default: the width's preset)"
    )
    t.add_argument(
        "--width",
        choices=["tiny", "small", "full"],
        default="small",
        help="network size preset (tiny: seconds on a CPU; full: the paper's widths)",
    )
    t.add_argument("--seed", type=int, default=0, help="seed of the weights and training pairs")
    t.add_argument(
        "--points", type=int, default=None, help="points per cloud (default: the preset's)"
    )
    t.add_argument("--out", required=True, help="output folder")
    t.set_defaults(func=run_train)
    e = sub.add_parser("eval", help="evaluate PCRNet, ICP and PCRNet + ICP")
    e.add_argument("--checkpoint", default=None, help="checkpoint.npz from `pcrnet train`")
    e.add_argument(
        "--quick", action="store_true", help="few pairs; train a tiny model if no checkpoint"
    )
    e.add_argument(
        "--pairs", type=int, default=None, help="synthetic pairs (default 256, quick 48)"
    )
    e.add_argument(
        "--points", type=int, default=None, help="points per cloud (default: checkpoint's)"
    )
    e.add_argument("--seed", type=int, default=0, help="seed of the evaluation pairs")
    e.add_argument("--out", required=True, help="output folder")
    e.set_defaults(func=run_eval)


def _check_positive(**values) -> None:
    from jaxslam.errors import ConfigError

    for name, v in values.items():
        if v is not None and v < 1:
            raise ConfigError(f"--{name} must be >= 1, got {v}")


def run_train(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from jaxslam.cli._common import StopOnInterrupt, prepare_out, progress, write_summary
    from jaxslam.registration.learned import pcrnet_config, save_checkpoint, train, train_config

    _check_positive(steps=args.steps, points=args.points)
    model = pcrnet_config(args.width)
    cfg = train_config(args.width, args.steps)
    if args.points is not None:
        cfg = replace(cfg, pairs=replace(cfg.pairs, num_points=args.points))
    bar = progress(total=cfg.steps, desc=f"pcrnet train ({args.width})")

    def tick(step, loss):
        bar.update(1)
        bar.set_postfix(loss=f"{loss:.4f}", refresh=False)

    with StopOnInterrupt() as stop:
        result = train(args.seed, model, cfg, callback=tick, should_stop=stop)
    bar.close()
    summary = result.summary() | {
        "width": args.width,
        "seed": args.seed,
        "num_points": cfg.pairs.num_points,
    }
    out = prepare_out(args.out, args)
    save_checkpoint(out / "checkpoint.npz", result.params, model, summary)
    _plot_losses(result, out / "loss_curve.png")
    write_summary(
        out,
        summary,
        args,
        outputs=[("checkpoint.npz", "checkpoint"), "loss_curve.png"],
        note=f"{summary.get('steps')} steps"
        + (", interrupted" if summary.get("interrupted") else ""),
    )
    return 0


def _real_clouds() -> dict:
    from jaxslam.data import data_available, data_path
    from jaxslam.io.pointcloud import read_point_cloud

    clouds = {}
    for name, parts in _REAL_CLOUDS.items():
        if data_available(*parts):
            clouds[name] = read_point_cloud(data_path(*parts)).points
    return clouds


def run_eval(args: argparse.Namespace) -> int:
    import sys
    from dataclasses import replace

    from jaxslam.cli._common import StageBar, prepare_out, require_file, write_summary

    require_file(args.checkpoint, "checkpoint")
    from jaxslam.registration.learned import (
        PairConfig,
        evaluate_pcrnet,
        load_checkpoint,
        pcrnet_config,
        train,
        train_config,
    )

    _check_positive(pairs=args.pairs, points=args.points)
    trained_here = None
    bar = StageBar("pcrnet eval", ["load" if args.checkpoint else "train", "evaluate", "plot"])
    if args.checkpoint is not None:
        bar("load")
        ck = load_checkpoint(args.checkpoint)
        params, model = ck.params, ck.config
        points = int(ck.metadata.get("num_points", 128))
    else:
        bar("train")
        width = "tiny" if args.quick else "small"
        model = pcrnet_config(width)
        cfg = train_config(width, 100 if args.quick else None)
        result = train(args.seed, model, cfg)
        params, points = result.params, cfg.pairs.num_points
        trained_here = result.summary() | {"width": width}
    points = args.points or points
    count = args.pairs or (32 if args.quick else 256)
    bar("evaluate")
    evaluation = evaluate_pcrnet(
        params,
        model,
        seed=args.seed,
        synthetic_pairs=count,
        pair_config=replace(PairConfig(), num_points=points),
        clouds=_real_clouds(),
        cloud_pairs_count=max(8, count // 4),
    )
    summary = evaluation.summary()
    summary["checkpoint"] = args.checkpoint
    summary["trained_here"] = trained_here
    out = prepare_out(args.out, args)
    bar("plot")
    _plot_errors(evaluation, out / "errors.png")
    bar.close()
    if sys.stdout.isatty():  # the table is in summary.json too; off a terminal only the last line
        print("\n".join(evaluation.rows()))
    write_summary(
        out,
        summary,
        args,
        outputs=["errors.png"],
        note=f"{len(evaluation.tables)} datasets"
        + (", table above" if sys.stdout.isatty() else ", tables in summary.json"),
    )
    return 0


def _plot_losses(result, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    a.plot(range(1, len(result.losses) + 1), result.losses, lw=0.8)
    a.set_yscale("log")
    a.set_xlabel("step")
    a.set_ylabel("training loss")
    b.plot(result.eval_steps, result.eval_rotation_errors_deg, "o-")
    b.set_xlabel("step")
    b.set_ylabel("held-out mean rotation error (deg)")
    fig.tight_layout()
    from jaxslam.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)


def _plot_errors(evaluation, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    tables = evaluation.tables
    fig, axes = plt.subplots(2, len(tables), figsize=(5 * len(tables), 7), squeeze=False)
    for j, table in enumerate(tables):
        for m, e in table.errors.items():
            for i, (vals, label) in enumerate(
                ((e.rotation_deg, "rotation error (deg)"), (e.translation, "translation error"))
            ):
                x = np.sort(vals)
                axes[i, j].plot(x, np.arange(1, len(x) + 1) / len(x), label=m)
                axes[i, j].set_xscale("log")
                axes[i, j].set_xlabel(label)
                axes[i, j].set_ylabel("fraction of pairs")
        axes[0, j].set_title(f"{table.dataset} ({table.count} pairs)")
        axes[0, j].legend(fontsize=8)
    fig.tight_layout()
    from jaxslam.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=100)
    plt.close(fig)
