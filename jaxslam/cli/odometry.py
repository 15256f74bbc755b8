"""``jaxslam odometry LOG``: scan-to-map ICP odometry over a 2D CARMEN log (laser only) or a folder
of 3D KITTI ``.bin`` scans.

Writes ``trajectory.tum`` (TUM format, z = 0 for 2D), ``trajectory.png`` and ``summary.json``. For
CARMEN logs the log's own (corrected) poses are used only to report the error, never as input.

Timestamps: CARMEN scans carry their own. KITTI scans are named by frame number (``000094.bin``);
their times come from the sequence's ``times.txt`` (``--times``, else next to the scans or in the
folder above, as in ``sequences/00/{times.txt,velodyne/}``). Without one, the TUM time column is
the frame number, not seconds, and ``summary.json`` says so (``timestamps``): no times are invented.
"""

from __future__ import annotations

import argparse
import functools

__all__ = ["register", "run"]


def register(subparsers) -> None:
    p = subparsers.add_parser("odometry", help="ICP odometry over a CARMEN log or KITTI scans")
    p.add_argument("log", help="CARMEN log (.log / .log.gz) or a folder of KITTI .bin scans")
    p.add_argument(
        "--max-scans", type=int, default=None, help="use only the first N scans (default: all)"
    )
    p.add_argument("--chunk", type=int, default=100, help="scans per compiled lax.scan call")
    p.add_argument(
        "--times",
        default=None,
        help="KITTI times.txt (default: next to the .bin scans or in the folder above; without "
        "one the trajectory's time column is the frame number, flagged in summary.json)",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.set_defaults(func=run)


FRAME_INDEX = (
    "frame index (no times.txt found: the TUM time column is the frame number, not seconds)"
)


def _kitti_times(folder, files, times_path):
    """-> (timestamps (S,), description): the rows of times.txt for these frames, or frame numbers."""
    from pathlib import Path

    import numpy as np

    from jaxslam.errors import DataFormatError
    from jaxslam.io.trajectory import read_kitti_times

    stems = [f.stem for f in files]
    frames = np.array([int(t) for t in stems]) if all(t.isdigit() for t in stems) else None
    if times_path is None:
        found = [d / "times.txt" for d in (folder, folder.parent) if (d / "times.txt").is_file()]
        times_path = found[0] if found else None
    if times_path is None:
        return (np.arange(len(files)) if frames is None else frames).astype(float), FRAME_INDEX
    times = read_kitti_times(times_path)
    if frames is None:
        raise DataFormatError(
            times_path, None, f"scan names in {folder} are not frame numbers (e.g. {stems[0]!r})"
        )
    if frames.max() >= len(times):
        raise DataFormatError(
            times_path, None, f"{len(times)} times, but the scans reach frame {frames.max()}"
        )
    return times[frames], f"times.txt ({Path(times_path)})"


def _load(path, max_scans, times_path=None):
    """-> (points (S, N, d), mask (S, N), timestamps (S,), reference xy or None, 2D flag,
    where the timestamps come from)."""
    from pathlib import Path

    import numpy as np

    from jaxslam.errors import DataFormatError

    path = Path(path)
    if path.is_dir():
        from jaxslam.io.pointcloud import read_kitti_bin

        files = sorted(path.glob("*.bin"))[:max_scans]
        if not files:
            raise DataFormatError(path, None, "folder holds no .bin scans")
        stamps, source = _kitti_times(path, files, times_path)
        clouds = [read_kitti_bin(f).points for f in files]
        n = max(len(c) for c in clouds)
        pts = np.zeros((len(clouds), n, 3))
        mask = np.zeros((len(clouds), n), bool)
        for k, c in enumerate(clouds):
            pts[k, : len(c)] = c
            mask[k, : len(c)] = True
        return pts, mask, stamps, None, False, source
    from jaxslam.io.carmen import read_carmen, scans_to_points

    if times_path is not None:
        from jaxslam.errors import ConfigError

        raise ConfigError(
            "--times applies to a folder of KITTI scans; CARMEN logs carry their times"
        )
    log = read_carmen(path, max_scans=max_scans)
    pts, mask = scans_to_points(log, max_range=30.0)
    return pts, mask, log.timestamps, log.poses, True, "log"


@functools.lru_cache(maxsize=4)
@functools.lru_cache(maxsize=8)
def _chunk_fn(cfg):
    """One jitted chunk per config, kept across calls (in-process runs reuse the compilation)."""
    import jax

    from jaxslam.registration import Cloud, odometry_step

    return jax.jit(
        lambda state, p, m: jax.lax.scan(
            lambda s, x: odometry_step(s, Cloud(*x), cfg), state, (p, m)
        )
    )


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    from jaxslam.cli._common import require_file

    require_file(args.log, "log or scan folder")
    require_file(args.times, "times file")
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np

    from jaxslam.cli._common import StopOnInterrupt, prepare_out, progress, write_summary
    from jaxslam.errors import ConfigError
    from jaxslam.io.trajectory import poses_from_xytheta, write_tum
    from jaxslam.plot.registration import plot_trajectory
    from jaxslam.registration import (
        carmen_odometry_config,
        lidar_odometry_config,
        odometry_init,
    )

    if args.chunk < 1 or (args.max_scans is not None and args.max_scans < 1):
        raise ConfigError("--chunk and --max-scans must be >= 1")
    pts, mask, stamps, ref, is2d, stamp_source = _load(args.log, args.max_scans, args.times)
    out = prepare_out(args.out, args)
    S = pts.shape[0]
    cfg = carmen_odometry_config() if is2d else lidar_odometry_config()
    dim = pts.shape[-1]
    chunk = _chunk_fn(cfg)

    state = odometry_init(dim, jnp.float64, cfg)
    C = min(args.chunk, S)
    poses, infos = [], []
    t0 = time.perf_counter()
    bar = progress(total=S, desc="odometry")
    done = 0
    with StopOnInterrupt() as stop:
        for a in range(0, S, C):
            p, m = pts[a : a + C], mask[a : a + C]
            k = len(p)
            if k < C:  # pad the last chunk with empty scans; their outputs are dropped
                p = np.concatenate([p, np.zeros((C - k,) + p.shape[1:])])
                m = np.concatenate([m, np.zeros((C - k,) + m.shape[1:], bool)])
            state, info = chunk(state, p, m)
            mats = np.asarray(info.pose.as_matrix())[:k]
            poses.append(mats)
            infos.append(
                {
                    f: np.asarray(getattr(info, f))[:k]
                    for f in ("fitness", "rmse", "converged", "threshold")
                }
            )
            bar.update(k)
            done += k
            if done < S and stop():
                break
    bar.close()
    interrupted, S = done < S, done
    elapsed = time.perf_counter() - t0
    M = np.concatenate(poses)
    if is2d:
        xyt = np.stack([M[:, 0, 2], M[:, 1, 2], np.arctan2(M[:, 1, 0], M[:, 0, 0])], -1)
        T4 = poses_from_xytheta(xyt)
    else:
        T4 = M
    write_tum(out / "trajectory.tum", stamps[:S], T4)
    summary = {
        "interrupted": interrupted,
        "scans": int(S),
        "dimension": int(dim),
        "seconds_including_compile": elapsed,
        "scans_per_second": S / elapsed,
        "converged_fraction": float(np.mean(np.concatenate([i["converged"] for i in infos]))),
        "median_fitness": float(np.median(np.concatenate([i["fitness"] for i in infos]))),
        "final_threshold_m": float(infos[-1]["threshold"][-1]),
        "timestamps": stamp_source,
    }
    ref_xy = None
    if ref is not None:
        from jaxslam.geometry import between_xytheta

        gt = np.asarray(between_xytheta(jnp.asarray(ref[0])[None], jnp.asarray(ref[:S])))
        ref_xy = gt[:, :2]
        re = np.asarray(between_xytheta(jnp.asarray(xyt[:-1]), jnp.asarray(xyt[1:])))
        rg = np.asarray(between_xytheta(jnp.asarray(gt[:-1]), jnp.asarray(gt[1:])))
        if len(re):
            et = np.linalg.norm(re[:, :2] - rg[:, :2], axis=1)
            er = np.degrees(np.abs((re[:, 2] - rg[:, 2] + np.pi) % (2 * np.pi) - np.pi))
            summary.update(
                rpe_translation_median_m=float(np.median(et)),
                rpe_rotation_median_deg=float(np.median(er)),
                rpe_translation_p90_m=float(np.percentile(et, 90)),
                final_position_error_m=float(np.linalg.norm(xyt[-1, :2] - gt[-1, :2])),
                reference="corrected poses of the log (evaluation only)",
            )
    plot_trajectory(T4[:, :2, 3], out / "trajectory.png", ref_xy, title=f"ICP odometry: {S} scans")
    note = f"{S} scans, {S / elapsed:.1f} scans/s"
    if "rpe_translation_median_m" in summary:
        note += f", RPE median {summary['rpe_translation_median_m']:.3f} m"
    write_summary(out, summary, args, outputs=["trajectory.tum", "trajectory.png"], note=note)
    if stamp_source == FRAME_INDEX:
        print(f"jaxslam odometry: note: timestamps are the {FRAME_INDEX}", file=sys.stderr)
    return 0
