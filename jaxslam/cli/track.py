"""``jaxslam track``: multi-target tracking scenarios (GM-PHD, extended-target GM-PHD), Monte Carlo
in one ``vmap``; writes tracks/OSPA/cardinality PNGs and summary.json."""

from __future__ import annotations

SCENARIOS = ("vo-ma", "extended", "laser")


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
    p.add_argument("--runs", type=int, default=10, help="Monte Carlo runs (one vmap)")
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


def _mc(simulate, filt, truth, alive, keys, c):
    import jax

    from jaxslam.tracking import evaluate_run

    def one(key):
        sc = simulate(key)
        _, info = filt(sc.Z, sc.Zmask)
        return evaluate_run(info, truth, alive, 1.0, c), info, (sc.Z, sc.Zmask)

    return jax.jit(jax.vmap(one))(keys)


def run(args) -> int:
    from jaxslam.errors import ConfigError

    if args.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {args.runs}")
    import time

    import jax
    import jax.numpy as jnp
    import numpy as np

    from jaxslam.cli._common import prepare_out, write_summary
    from jaxslam.plot.tracking import plot_metrics, plot_tracks
    from jaxslam.sim import tracking as simt
    from jaxslam.tracking import ETPHDConfig, PHDConfig, etphd, gmphd

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.runs)
    dtype = jnp.float32
    results = {}
    tic = time.perf_counter()
    if args.scenario in ("vo-ma", "extended"):
        ext = args.scenario == "extended"
        params = gmphd.vo_ma_params(clutter_rate=10.0 if ext else 50.0, meas_rate=10.0, dtype=dtype)
        truth, alive = simt.vo_ma_truth(100, dtype)
        mcfg = simt.MeasurementConfig(max_measurements=64 if ext else 80, extended=ext)
        region = simt.VO_MA_REGION
        c = 100.0

        def simulate(k):
            return simt.simulate_measurements(k, truth, alive, params, mcfg)

        filters = {"GM-PHD": lambda Z, m: gmphd.run(params, Z, m, PHDConfig())}
        if ext:
            filters = {
                "ET-GM-PHD": lambda Z, m: etphd.run(params, Z, m, ETPHDConfig()),
                **filters,
            }
    else:
        lc = simt.LaserConfig()
        params = simt.laser_params(lc, dtype)
        truth, alive = simt.laser_truth(lc, dtype)
        region = lc.region
        c = 1.0
        cfg = ETPHDConfig(
            variable_pd=True, occluder_radius=0.35, max_merged_weight=1.0, max_components=50
        )

        def simulate(k):
            return simt.simulate_laser(k, lc, dtype)

        p0 = params._replace(occlusion=jnp.asarray(0.0, dtype))
        filters = {
            "ET-GM-PHD, variable pD": lambda Z, m: etphd.run(params, Z, m, cfg),
            "ET-GM-PHD, constant pD": lambda Z, m: etphd.run(p0, Z, m, cfg),
        }
    for name, f in filters.items():
        t0 = time.perf_counter()
        score, info, meas = _mc(simulate, f, truth, alive, keys, c)
        jax.block_until_ready(score)
        o, ce = np.asarray(score.ospa), np.abs(np.asarray(score.n_est - score.n_true))
        results[name] = dict(
            mean_ospa=float(o.mean()),
            mean_cardinality_error=float(ce.mean()),
            mean_gospa=float(np.asarray(score.gospa).mean()),
            seconds=time.perf_counter() - t0,
            curves=(o.mean(0), np.asarray(score.n_est).mean(0)),
            info0=jax.tree.map(lambda a: a[0], info),
            meas0=jax.tree.map(lambda a: a[0], meas),
            ospa_per_run=o.mean(1),
            overflow=int(
                np.asarray(info.prune_overflow).max() + np.asarray(info.partition_overflow).max()
            ),
        )
    first = next(iter(results))
    out = prepare_out(args.out, args)
    i0 = results[first]["info0"]
    Z0, Zmask0 = results[first]["meas0"]  # run 0's measurements, from the Monte Carlo itself
    _write_estimates(out / "estimates_run0.csv", i0.estimates, i0.estimate_mask)
    plot_tracks(
        out / "tracks.png",
        Z0,
        Zmask0,
        truth,
        alive,
        i0.estimates,
        i0.estimate_mask,
        title=f"{args.scenario}: {first}, run 0",
        region=region,
    )
    plot_metrics(
        out / "ospa_cardinality.png",
        {k: v["curves"] for k, v in results.items()},
        n_true=np.asarray(alive).sum(1),
        title=f"{args.scenario}: mean over {args.runs} runs",
        ospa_label=f"OSPA (m, p=1, c={c:g})",
    )
    summary = dict(
        scenario=args.scenario,
        runs=args.runs,
        filter=first,
        mean_ospa=results[first]["mean_ospa"],
        mean_cardinality_error=results[first]["mean_cardinality_error"],
        ospa_cutoff_m=c,
        seconds=time.perf_counter() - tic,
        filters={
            k: {kk: vv for kk, vv in v.items() if kk not in ("curves", "info0", "meas0")}
            for k, v in results.items()
        },
        pngs=["tracks.png", "ospa_cardinality.png"],
        estimates=f"estimates_run0.csv (run 0 of {first}: step, then the state)",
    )
    overflow = sum(v["overflow"] for v in results.values())
    note = f"{first}: mean OSPA {summary['mean_ospa']:.3f} (c={c:g}) over {args.runs} runs"
    note += f", CAPACITY HIT: {overflow} components/partitions dropped" if overflow else ""
    write_summary(
        out,
        summary,
        args,
        note=note,
        outputs=["estimates_run0.csv", "tracks.png", "ospa_cardinality.png"],
    )
    return 0
