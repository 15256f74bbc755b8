"""``jaxslam track``: multi-target tracking scenarios (GM-PHD, extended-target GM-PHD), Monte Carlo
through :func:`jaxslam.pipelines.track.run_tracking`; writes tracks/OSPA/cardinality PNGs and
summary.json."""

from __future__ import annotations

SCENARIOS = (
    "vo-ma",
    "extended",
    "laser",
)  # jaxslam.pipelines.track.SCENARIOS, without importing JAX


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "track",
        help="multi-target tracking: GM-PHD / extended-target GM-PHD Monte Carlo (PNGs + summary)",
    )
    p.add_argument(
        "--scenario",
        choices=SCENARIOS,
        default="vo-ma",
        help="vo-ma: Vo & Ma's point targets (GM-PHD); extended: the same with extended "
        "targets (ET-GM-PHD vs GM-PHD); laser: people in 2D laser scans (ET-GM-PHD)",
    )
    p.add_argument(
        "--runs", type=int, default=10, help="Monte Carlo runs (vmapped in groups of 25)"
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated measurements")
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


def _write_estimates(path, estimates, mask) -> None:
    """Run 0's extracted states, one row per estimate: ``step, x1..xn``."""
    import numpy as np

    E, m = np.asarray(estimates), np.asarray(mask)
    k, j = np.nonzero(m)
    rows = np.column_stack([k, E[k, j]])
    head = "step," + ",".join(f"x{i + 1}" for i in range(E.shape[-1]))
    from jaxslam.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        np.savetxt(tmp, rows, delimiter=",", header=head, comments="", fmt="%.9g")


def run(args) -> int:
    from jaxslam.errors import ConfigError

    if args.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {args.runs}")
    import numpy as np

    from jaxslam.cli._common import CountBar, prepare_out, write_summary
    from jaxslam.pipelines.track import run_tracking
    from jaxslam.plot.tracking import plot_metrics, plot_tracks

    bar = CountBar("track")
    try:
        res = run_tracking(args.scenario, args.runs, args.seed, callback=bar)
    finally:
        bar.close()
    out = prepare_out(args.out, args)
    sc, first = res.scenario, res.first
    head = res.filters[first]
    i0 = head.info0
    Z0, Zmask0 = head.measurements0  # run 0's measurements, from the Monte Carlo itself
    _write_estimates(out / "estimates_run0.csv", i0.estimates, i0.estimate_mask)
    plot_tracks(
        out / "tracks.png",
        Z0,
        Zmask0,
        sc.truth,
        sc.alive,
        i0.estimates,
        i0.estimate_mask,
        title=f"{args.scenario}: {first}, run 0",
        region=sc.region,
    )
    plot_metrics(
        out / "ospa_cardinality.png",
        {k: (f.ospa_curve, f.n_estimates_curve) for k, f in res.filters.items()},
        n_true=np.asarray(sc.alive).sum(1),
        title=f"{args.scenario}: mean over {args.runs} runs",
        ospa_label=f"OSPA (m, p=1, c={sc.cutoff:g})",
    )
    summary = res.summary()
    summary["pngs"] = ["tracks.png", "ospa_cardinality.png"]
    summary["estimates"] = f"estimates_run0.csv (run 0 of {first}: step, then the state)"
    summary["settings"] = (
        "library defaults (PHDConfig / ETPHDConfig); benchmarks/phd.py runs the GM-PHD under "
        "Stone Soup's rules instead (gmphd.stonesoup_settings)"
    )
    note = f"{first}: mean OSPA {summary['mean_ospa']:.3f} (c={sc.cutoff:g}) over {args.runs} runs"
    if res.overflow:
        note += f", CAPACITY HIT: {res.overflow} components/partitions dropped"
    write_summary(
        out,
        summary,
        args,
        note=note,
        outputs=["estimates_run0.csv", "tracks.png", "ospa_cardinality.png"],
    )
    return 0
