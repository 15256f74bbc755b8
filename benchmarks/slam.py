"""2D laser SLAM on the Freiburg benchmark: relations error and real-time factor, next to
Cartographer's published figures (Hess et al., ICRA 2016, Tables II and V; other hardware: a Xeon
E5-1650 at 3.2 GHz).

    python benchmarks/slam.py            # Intel and FR079, whole logs, jax and gtsam back ends,
                                         # then the six corrected logs (ATE with and without loops)
    python benchmarks/slam.py --quick    # first 2,000 raw Intel scans (jax back end)
    python benchmarks/slam.py --corrected-only   # the corrected-log table alone
    python benchmarks/slam.py --backends jax --no-corrected   # Intel and FR079, our back end

The corrected logs' odometry fields are their reference poses, so they are run with the protocol
of ``jaxslam.sim.odometry``: the reference's increments plus random-walk noise
(``OdometryNoise(0.05, 0.05, 0.02)``, seed 0), the matcher's motion prior at ``prior_weights=(3, 3)``
(scans ~1 m apart), ATE after an SE(2) alignment; the noisy odometry's own ATE is the baseline.

The last line is one JSON record: ``ratio`` = our Intel real-time factor / 15 (Cartographer's), with
the Intel relations error in extra keys. Cartographer's figures are published ones, not measured in
this run (it is not installed here).
"""

from __future__ import annotations

import argparse
import json
import os
import time

PUBLISHED = {  # Hess et al. 2016: mean relations error and real-time factor
    "intel": {
        "trans_m": 0.0229,
        "rot_deg": 0.453,
        "realtime": 2691 / 179,
        "kummerle_trans_m": 0.031,
    },
    "fr079": {
        "trans_m": 0.0452,
        "rot_deg": 0.538,
        "realtime": 1061 / 62,
        "kummerle_trans_m": 0.056,
    },
}


def _run(name, max_scans, backend, odometry):
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxslam.data import data_path
    from jaxslam.io.carmen import read_carmen
    from jaxslam.io.relations import read_relations
    from jaxslam.pipelines.slam import SlamConfig, run_slam

    log = read_carmen(data_path("lidar", "radish", f"{name}.clf.bz2"), max_scans=max_scans)
    rel = read_relations(data_path("lidar", "relations", f"{name}.relations"))
    t0 = time.perf_counter()
    res = run_slam(
        log,
        SlamConfig(backend=backend, odometry=odometry),
        relations=(rel.t1, rel.t2, rel.delta),
        build_map=True,
    )
    s = res.summary()
    s["wall_s"] = time.perf_counter() - t0
    s.update(log=name, backend=backend, odometry=odometry)
    return s


CORRECTED = ("aces", "intel", "csail", "infinite-corridor", "freiburg-campus", "freiburg-079")


def _run_corrected(name, loops, backend="jax"):
    import dataclasses

    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxslam.data import data_path
    from jaxslam.io.carmen import read_carmen
    from jaxslam.pipelines.slam import SlamConfig, run_slam
    from jaxslam.pipelines.slam_metrics import ate_se2
    from jaxslam.sim.odometry import OdometryNoise, noisy_odometry

    log = read_carmen(data_path("lidar", "carmen2d", f"{name}-corrected.log.gz"))
    odo = noisy_odometry(log.poses, OdometryNoise(0.05, 0.05, 0.02), seed=0)
    cfg = SlamConfig(loops=loops, backend=backend, prior_weights=(3.0, 3.0))
    t0 = time.perf_counter()
    res = run_slam(dataclasses.replace(log, odom=odo), cfg, reference=log.poses, build_map=False)
    s = res.summary()
    s["wall_s"] = time.perf_counter() - t0
    s.update(log=name, loops=loops, backend=backend)
    s["odometry_ate_m"] = ate_se2(odo[:, :2], log.poses[:, :2])
    return s


def _corrected_table(backends=("jax",), logs=CORRECTED, modes=("none", "search", "both")) -> list:
    rows = []
    for name in logs:
        for backend in backends:
            for loops in modes:
                rows.append(_run_corrected(name, loops, backend))
                r = rows[-1]
                print(
                    f"  {name} {backend} loops={loops}: ATE {r['ate_m']:.3f} m "
                    f"({r['loops_accepted']} loops)",
                    flush=True,
                )
    hdr = ("log", "backend", "scans", "odometry ATE m", "loops", "ATE m", "loops accepted",
           "loop precision", "wall s", "scans/s")  # fmt: skip
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in rows:
        prec = r.get("loops_precision")
        print(
            f"| {r['log']} | {r['backend']} | {r['scans']} | {r['odometry_ate_m']:.3f} "
            f"| {r['loops']} | {r['ate_m']:.3f} | {r['loops_accepted']} "
            f"| {'-' if prec is None else f'{prec:.2f}'} | {r['wall_s']:.1f} "
            f"| {r['scans_per_s']:.1f} |"
        )
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2,000-scan Intel prefix only")
    ap.add_argument("--max-scans", type=int, default=None)
    ap.add_argument(
        "--corrected-only", action="store_true", help="only the corrected-log ATE table"
    )
    ap.add_argument("--logs", default=",".join(CORRECTED), help="corrected logs (comma list)")
    ap.add_argument("--modes", default="none,search,both", help="--loops modes (comma list)")
    ap.add_argument(
        "--backends", default="jax,gtsam", help="back ends of the raw logs (comma list)"
    )
    ap.add_argument(
        "--no-corrected", action="store_true", help="the raw-log table only (no corrected logs)"
    )
    args = ap.parse_args(argv)
    import jaxslam

    if args.corrected_only:
        _corrected_table(logs=args.logs.split(","), modes=args.modes.split(","))
        return 0

    runs = []
    if args.quick:
        runs.append(_run("intel", args.max_scans or 2000, "jax", "wheel"))
    else:
        for name in ("intel", "fr079"):
            for backend in args.backends.split(","):
                runs.append(_run(name, args.max_scans, backend, "wheel"))
    print(
        f"jaxslam {getattr(jaxslam, '__version__', '?')}; cores: {os.cpu_count()} (machine shared)"
    )
    hdr = (
        "log",
        "backend",
        "scans",
        "trans m",
        "rot deg",
        "wheel m",
        "RTF",
        "RTF excl. compile",
        "compile s",
        "scans/s",
        "Carto m",
        "Carto deg",
        "Carto RTF (published)",
    )
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    for r in runs:
        p = PUBLISHED[r["log"]]
        print(
            f"| {r['log']} | {r['backend']} | {r['scans']} | {r.get('relations_trans_m', float('nan')):.4f} "
            f"+- {r.get('relations_trans_std_m', float('nan')):.4f} | {r.get('relations_rot_deg', float('nan')):.3f} "
            f"| {r.get('wheel_relations_trans_m', float('nan')):.3f} | {r['realtime_factor']:.2f} "
            f"| {r['realtime_factor_excluding_compile'] or float('nan'):.2f} | {r['compile_s']:.1f} "
            f"| {r['scans_per_s']:.1f} | {p['trans_m']} | {p['rot_deg']} | {p['realtime']:.1f} |"
        )
    if not args.quick and not args.no_corrected:
        _corrected_table(
            tuple(args.backends.split(",")), args.logs.split(","), args.modes.split(",")
        )
    intel = next(r for r in runs if r["log"] == "intel")
    print(
        json.dumps(
            {
                "benchmark": "slam",
                "metric": "realtime_factor_intel" + ("_prefix" if args.quick else ""),
                "ours": intel["realtime_factor"],
                "anchor": PUBLISHED["intel"]["realtime"],
                "anchor_name": "Cartographer (published, Hess et al. 2016, Xeon E5-1650)",
                "ratio": intel["realtime_factor"] / 15.0,
                "higher_is_better": True,
                "anchor_version": "published 2016",
                "cores_ours": os.cpu_count(),
                "cores_anchor": "6 (published)",
                "relations_trans_m": intel.get("relations_trans_m"),
                "relations_rot_deg": intel.get("relations_rot_deg"),
                "relations_used": intel.get("relations_used"),
                "scans": intel["scans"],
                "compile_s": intel["compile_s"],
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
