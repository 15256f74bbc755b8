"""``jaxslam demo``: the main job on a built-in simulated world (EKF-SLAM on the cloister)."""

from __future__ import annotations

from jaxslam.cli._common import prepare_out, write_summary


def register(sub) -> None:
    p = sub.add_parser("demo", help="EKF-SLAM demo on the simulated cloister world (writes PNGs + summary.json)")
    p.add_argument("--runs", type=int, default=50, help="Monte Carlo runs for the NEES figure")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def run(args) -> int:
    from jaxslam.cli.ekf import run_sim

    out = prepare_out(args.out)
    summary = run_sim(out, runs=max(1, args.runs), steps=200, seed=args.seed)
    summary["pictures"] = ["ekf_map.png", "nees.png"]
    write_summary(out, summary)
    print(f"wrote {out / 'ekf_map.png'} and {out / 'nees.png'}")
    return 0
