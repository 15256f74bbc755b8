"""``jaxslam ekf``: EKF-SLAM on the simulated cloister (Monte Carlo) or on UTIAS / Victoria Park."""

from __future__ import annotations

import argparse
import time

from jaxslam.cli._common import prepare_out, progress, write_summary
from jaxslam.errors import ConfigError


def register(sub) -> None:
    p = sub.add_parser("ekf", help="EKF-SLAM: simulated Monte Carlo, UTIAS MRCLAM or Victoria Park")
    add_arguments(p)
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset", choices=["sim", "utias", "victoria"], default="sim",
        help="sim: Monte Carlo on the simulated cloister (NEES, RMSE); utias: UTIAS MRCLAM 1 "
        "(Vicon truth); victoria: Victoria Park (GPS); real data from $JAXSLAM_DATA/ekf",
    )  # fmt: skip
    p.add_argument(
        "--robot", type=int, default=1, help="UTIAS robot number (1-5; 1 and 2 are shared)"
    )
    p.add_argument("--runs", type=int, default=100, help="Monte Carlo runs (sim)")
    p.add_argument("--steps", type=int, default=200, help="steps per simulated run")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated runs' noise")
    p.add_argument(
        "--max-range", type=float, default=float("inf"), help="sensor range limit (sim), metres"
    )
    p.add_argument(
        "--t-end",
        type=float,
        default=None,
        help="stop the real-data run at this time (s); default: the whole log",
    )
    p.add_argument(
        "--filter", choices=["fej", "standard"], default=None,
        help="fej: first-estimates Jacobian EKF (consistent); standard: Jacobians at the current "
        "estimate; default: fej for sim, standard for utias and victoria",
    )  # fmt: skip
    p.add_argument("--capacity", type=int, default=400,
                   help="landmark slots (victoria); a run that fills them says so")  # fmt: skip
    p.add_argument(
        "--tentative-steps", type=int, default=200,
        help="victoria: a tree detection not seen again within this many steps (44.5 per second) "
        "is removed and its slot reused; 0 keeps every landmark",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output folder")


def run(args) -> int:
    if args.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {args.runs}")
    if args.steps < 1:
        raise ConfigError(f"--steps must be >= 1, got {args.steps}")
    if args.capacity < 1 or args.tentative_steps < 0:
        raise ConfigError("--capacity must be >= 1 and --tentative-steps >= 0")
    if args.filter is None:
        args.filter = "fej" if args.dataset == "sim" else "standard"
    if args.dataset == "sim":
        summary, written = run_sim(args, runs=args.runs, steps=args.steps, seed=args.seed,
                                   max_range=args.max_range)  # fmt: skip
    elif args.dataset == "utias":
        summary, written = run_utias_cli(args, robot=args.robot, t_end=args.t_end)
    else:
        summary, written = run_victoria_cli(args, t_end=args.t_end)
    out = prepare_out(args.out, args)
    write_summary(out, summary, args, outputs=written, note=_note(summary))
    return 0


def _note(s: dict) -> str:
    if s["dataset"] == "sim":
        return (f"{s['filter']} filter: NEES in band {s['nees_in_band_fraction']:.2f} of steps, landmark RMSE "
                f"{s['mean_landmark_rmse_m']:.3f} m over {s['runs']} runs")  # fmt: skip
    if s["dataset"] == "utias":
        return f"ATE {s['ate_m']:.2f} m (odometry {s['odometry_ate_m']:.2f} m), {s['landmarks']} landmarks"
    over = (
        f", LANDMARK CAPACITY HIT: {s['overflow']} new landmarks refused"
        if s.get("overflow")
        else ""
    )
    return (f"RMSE vs GPS {s['rmse_gps_m']:.2f} m, {s['landmarks']} landmarks, "
            f"{s['removed_tentative']} tentative ones removed{over}")  # fmt: skip


def _data_folder(*parts: str):
    """A shared dataset folder, or DataFileNotFoundError naming where it was looked for."""
    from jaxslam.data import data_path
    from jaxslam.errors import DataFileNotFoundError, DataNotFoundError

    try:
        return data_path(*parts)
    except DataNotFoundError as e:
        raise DataFileNotFoundError("/".join(parts), f"dataset folder does not exist ({e})") from e


def _monte_carlo_with_progress(key, runs: int, params, sc, cfg, batch_size: int = 32):
    """:func:`monte_carlo` with a progress bar: compilation as its own step, then the runs as
    groups finish. Returns (MonteCarloResult, compile seconds, run seconds)."""
    from jaxslam.pipelines.ekf_slam import monte_carlo, monte_carlo_groups

    n_groups, g = monte_carlo_groups(runs, batch_size)
    bar = progress(total=runs, desc=f"Monte Carlo: compiling ({n_groups} groups of {g} runs)")
    clock = {"t0": time.perf_counter(), "done": 0}

    def report(done: int, total: int) -> None:
        if done == 0:
            clock["compile_s"] = time.perf_counter() - clock["t0"]
            clock["t1"] = time.perf_counter()
            bar.set_description(
                f"Monte Carlo ({runs} runs, compiled in {clock['compile_s']:.1f} s)"
            )
            bar.refresh()
            return
        bar.update(done - clock["done"])
        clock["done"] = done

    mc = monte_carlo(key, runs, params, sc, cfg, batch_size=batch_size, callback=report)
    elapsed = time.perf_counter() - clock["t1"]
    bar.close()
    return mc, clock["compile_s"], elapsed


def _step_bar(desc: str):
    """A progress bar for :func:`run_chunked`: a compile step, then the real step count."""
    bar = progress(total=None, desc=f"{desc}: loading and compiling")
    state = {"done": 0, "t0": time.perf_counter()}

    def cb(done: int, total: int) -> None:
        if bar.total != total:
            bar.reset(total=total)
            bar.set_description(
                f"{desc} (loaded and compiled in {time.perf_counter() - state['t0']:.1f} s)"
            )
        bar.update(done - state["done"])
        state["done"] = done

    return bar, cb


def run_sim(
    args, *, runs: int, steps: int, seed: int, max_range: float = float("inf")
) -> tuple[dict, list]:
    import jax
    import numpy as np

    from jaxslam.ekf.state import EkfParams, landmark_estimates
    from jaxslam.pipelines.ekf_slam import (
        default_config,
        nees_in_band_fraction,
        run_simulated,
    )
    from jaxslam.plot.ekf import plot_nees, plot_slam_map
    from jaxslam.sim.worlds import CloisterScenario

    jax.config.update("jax_enable_x64", True)
    try:
        sc = CloisterScenario(steps=steps, max_range=max_range)
    except ConfigError as e:
        raise ConfigError(f"invalid scenario: {e}") from e
    out = prepare_out(args.out, args)
    params = EkfParams.from_std(sc.q, sc.s)
    cfg = default_config(sc, linearization=args.filter)
    key = jax.random.PRNGKey(seed)
    st, info, sim = run_simulated(key, params, sc, cfg)
    lm, covs, mask = (np.asarray(a) for a in landmark_estimates(st))
    plot_slam_map(
        out / "ekf_map.png",
        true_traj=np.asarray(sim.truth),
        est_traj=np.asarray(info.pose),
        true_landmarks=np.asarray(sim.landmarks),
        est_landmarks=lm,
        est_landmark_covs=covs,
        mask=mask,
        est_pose_cov=np.asarray(st.P[:3, :3]),
        title=f"EKF-SLAM, cloister world, {steps} steps",
    )
    mc, compile_s, elapsed = _monte_carlo_with_progress(
        jax.random.fold_in(key, 1), runs, params, sc, cfg
    )
    frac, avg, band = nees_in_band_fraction(np.asarray(mc.nees))
    plot_nees(out / "nees.png", avg, band, runs, frac)
    return {
        "dataset": "sim",
        "filter": args.filter,
        "runs": runs,
        "steps": steps,
        "landmarks": int(st.n),
        "nees_in_band_fraction": frac,
        "nees_band": list(band),
        "mean_nees": float(np.nanmean(avg)),
        "mean_landmark_rmse_m": float(np.mean(mc.landmark_rmse)),
        "mean_final_position_error_m": float(
            np.mean(np.linalg.norm(np.asarray(mc.final_pose_error)[:, :2], axis=1))
        ),
        "monte_carlo_time_s": elapsed,
        "monte_carlo_compile_s": compile_s,
    }, ["ekf_map.png", "nees.png"]


def run_utias_cli(args, *, robot: int, t_end) -> tuple[dict, list]:
    folder = _data_folder("ekf", "utias_mrclam", "MRCLAM_Dataset1")
    import jax

    from jaxslam.pipelines.ekf_datasets import run_utias
    from jaxslam.plot.ekf import plot_trajectories

    jax.config.update("jax_enable_x64", True)
    bar, cb = _step_bar(f"UTIAS robot {robot}")
    r = run_utias(folder, robot, t_end=t_end, callback=cb, chunk=5000, linearization=args.filter)
    bar.close()
    out = prepare_out(args.out, args)
    plot_trajectories(
        out / "utias_trajectories.png",
        {"Vicon": r.truth, "EKF-SLAM": r.estimate, "dead reckoning": r.odometry},
        landmarks={"landmarks (Vicon)": r.landmark_truth, "landmarks (EKF)": r.landmark_estimates},
        title=f"UTIAS MRCLAM 1, robot {robot}: ATE {r.ate_m:.2f} m vs odometry {r.odometry_ate_m:.2f} m",
    )
    return {
        "dataset": "utias",
        "filter": args.filter,
        "robot": robot,
        "steps": r.steps,
        "landmarks": r.landmarks,
        "ate_m": r.ate_m,
        "ate_aligned_m": r.ate_aligned_m,
        "odometry_ate_m": r.odometry_ate_m,
        "landmark_rmse_m": r.landmark_rmse_m,
        "landmark_rmse_assigned_m": r.landmark_rmse_assigned_m,
        "landmark_rmse_aligned_m": r.landmark_rmse_aligned_m,
        "n_assoc": r.n_assoc,
        "n_rejected": r.n_rejected,
        "data": str(folder),
    }, ["utias_trajectories.png"]


def run_victoria_cli(args, *, t_end) -> tuple[dict, list]:
    folder = _data_folder("ekf", "victoria_park")
    import jax

    from jaxslam.pipelines.ekf_datasets import run_victoria
    from jaxslam.plot.ekf import plot_trajectories

    jax.config.update("jax_enable_x64", True)
    bar, cb = _step_bar("Victoria Park")
    r = run_victoria(folder, t_end=t_end, callback=cb, capacity=args.capacity,
                     tentative_steps=args.tentative_steps, linearization=args.filter)  # fmt: skip
    bar.close()
    out = prepare_out(args.out, args)
    plot_trajectories(
        out / "victoria_trajectories.png",
        {
            "EKF-SLAM (aligned to GPS)": r.estimate_aligned,
            "dead reckoning (aligned)": r.odometry_aligned,
        },
        landmarks={"GPS": r.gps[:, 1:3], "trees (EKF)": r.landmarks_aligned},
        title=f"Victoria Park: RMSE vs GPS {r.rmse_gps_m:.2f} m, {r.landmarks} landmarks",
    )
    return {
        "dataset": "victoria",
        "filter": args.filter,
        "steps": r.steps,
        "capacity": args.capacity,
        "tentative_steps": args.tentative_steps,
        "landmarks": r.landmarks,
        "overflow": r.overflow,
        "removed_tentative": r.removed,
        "rmse_gps_m": r.rmse_gps_m,
        "odometry_rmse_gps_m": r.odometry_rmse_gps_m,
        "duration_s": r.duration_s,
        "n_assoc": r.n_assoc,
        "n_rejected": r.n_rejected,
        "data": str(folder),
    }, ["victoria_trajectories.png"]
