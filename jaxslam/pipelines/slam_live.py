"""Online 2D laser SLAM on RPLIDAR revolutions as the driver delivers them (laser only).

The log pipeline's loop body (:class:`jaxslam.pipelines.slam.IncrementalSlam`) fed one scan at a
time: a reader thread drains the driver's revolutions into a queue stamped with their arrival time,
the main thread bins each revolution to a fixed beam count (one compiled front-end shape for the
whole run), matches it, adds keyframes and, every ``optimize_every`` keyframes and at the end,
searches loops and solves the pose graph; the map is built at the end. The lag of a scan is the
time from its arrival (the driver handing the completed revolution over) to the end of its match.

One scan per compiled call: on this CPU a front-end step costs the same per scan in chunks of 1,
4 or 8 (~23 ms at 360 beams), so batching while behind would only add lag.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import replace

import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError, DataFileNotFoundError, DataFormatError, RPLidarError
from jaxslam.pipelines import _slam_frontend as frontend
from jaxslam.pipelines.slam import (
    IncrementalSlam,
    SlamConfig,
    SlamResult,
    frontend_config,
)
from jaxslam.pipelines.slam_metrics import ate_se2, between_poses
from jaxslam.registration.correlative import CorrelativeParams

__all__ = ["live_config", "bin_scan", "bin_bearings", "LiveSlam", "read_truth", "truth_metrics"]


def live_config(**overrides) -> SlamConfig:
    """The SLAM configuration of the live path: no wheel odometry, the A1's 0.15-12 m, keyframes
    every 0.5 m or 0.35 rad.

    The sparser keyframes (log path: 0.2 m / 0.15 rad) are measured: on the emulator's generated
    world (seed 3, 60 scans, 3.5 m driven) the front end drifts per keyframe hop, ATE 0.038 m with
    0.2 m keyframes, 0.009 m with 0.5 m, 0.006 m with 0.8 m (noise-free casts give the same), and a
    360-degree 12 m scan still overlaps its local map well at 0.5 m.
    """
    base = SlamConfig(odometry="none", min_range=0.15, max_range=12.0, map_range=12.0)
    base = replace(base, frontend=replace(base.frontend, key_distance=0.5, key_angle=0.35))
    return replace(base, **overrides)


def bin_bearings(beams: int) -> np.ndarray:
    """Bearing (counter-clockwise rad) of the centre of each of ``beams`` bins, bin 0 straight ahead."""
    return np.arange(beams) * (2.0 * np.pi / beams)


def bin_scan(angle_rad, range_m, beams: int, min_range: float = 0.15, max_range: float = 12.0):
    """One revolution (driver angles: clockwise rad; ranges m, 0 = no return) on ``beams`` bins.

    Each bin keeps the valid sample nearest its centre (``min_range <= r <= max_range``). The
    points keep that sample's exact bearing (front end, loop search); the range is the one the map
    casts along the bin's centre bearing (an angle error of at most half a bin).

    Returns:
        ``points`` (beams, 2) in the sensor frame (x forward, y left), ``mask`` (beams,),
        ``ranges`` (beams,) with 0 where the bin has no valid sample.
    """
    a = np.mod(-np.asarray(angle_rad, np.float64), 2.0 * np.pi)
    r = np.asarray(range_m, np.float64)
    w = 2.0 * np.pi / beams
    b = np.rint(a / w).astype(np.int64) % beams
    off = np.abs(np.angle(np.exp(1j * (a - b * w))))
    ok = (r >= min_range) & (r <= max_range)
    order = np.lexsort((off, ~ok, b))  # per bin: valid samples first, nearest the centre first
    head = order[np.r_[True, b[order][1:] != b[order][:-1]]] if len(order) else order
    sel = head[ok[head]]
    points, mask, ranges = np.zeros((beams, 2)), np.zeros(beams, bool), np.zeros(beams)
    points[b[sel]] = np.stack([r[sel] * np.cos(a[sel]), r[sel] * np.sin(a[sel])], -1)
    mask[b[sel]] = True
    ranges[b[sel]] = r[sel]
    return points, mask, ranges


_END = object()


class LiveSlam:
    """``LiveSlam(scans, config).run()`` -> :class:`~jaxslam.pipelines.slam.SlamResult`.

    Args:
        scans: an iterable of revolutions with ``angle_rad``/``range_m`` (e.g.
            :meth:`jaxslam.io.rplidar.RPLidar.iter_scans`); it is iterated on a reader thread and
            closed there when the run stops. An :class:`~jaxslam.errors.RPLidarError` it raises
            (timeout, disconnect) ends the stream: the run finishes with what it has.
        config: :class:`SlamConfig` (default :func:`live_config`); ``odometry`` must be ``"none"``.
        beams: fixed bin count of every scan.
        initial_pose: ``(x, y, theta)`` of the first scan in the output frame (default: origin).
        max_scans: stop after this many received revolutions.
        min_points: revolutions with fewer valid bins are skipped (counted).
        should_stop: asked between scans; True ends the run (``interrupted``).
        progress: called with 1 after every processed scan.
        driver_stats: ``() -> dict`` of the driver's counters, read at the end (summary).
    """

    def __init__(
        self,
        scans: Iterable,
        config: SlamConfig | None = None,
        *,
        beams: int = 360,
        initial_pose=None,
        max_scans: int | None = None,
        min_points: int = 20,
        should_stop: Callable[[], bool] | None = None,
        progress: Callable[[int], None] | None = None,
        driver_stats: Callable[[], dict] | None = None,
    ):
        config = live_config() if config is None else config
        if config.odometry != "none":
            raise ConfigError("the live path has no wheel odometry: config.odometry must be 'none'")
        if beams < 8 or min_points < 3:
            raise ConfigError(f"need beams >= 8 and min_points >= 3, got {beams}, {min_points}")
        if max_scans is not None and max_scans < 2:
            raise ConfigError(f"max_scans must be >= 2, got {max_scans}")
        if initial_pose is not None:
            initial_pose = np.asarray(initial_pose, np.float64).reshape(-1)
            if initial_pose.shape != (3,) or not np.isfinite(initial_pose).all():
                raise ConfigError(f"initial_pose must be 3 finite numbers, got {initial_pose}")
        self.scans, self.config, self.beams = scans, config, int(beams)
        self.initial_pose, self.max_scans, self.min_points = (
            initial_pose,
            max_scans,
            int(min_points),
        )
        self.should_stop, self.progress, self.driver_stats = should_stop, progress, driver_stats
        self.params = CorrelativeParams.default(jnp.float64)
        self.fcfg = frontend_config(config, self.beams)

    def warm_up(self) -> float:
        """Compile the front-end step (one scan) before the scans flow; returns the seconds."""
        t = time.perf_counter()
        a = bin_bearings(self.beams)
        pts = np.stack([3.0 * np.cos(a), 2.0 * np.sin(a)], -1)
        one = frontend.FrontEndInputs(jnp.asarray(pts), jnp.ones(self.beams, bool), jnp.zeros(3))
        state = frontend.init_jit(self.fcfg, self.params, one)
        x = frontend.FrontEndInputs(*(v[None] for v in one))
        np.asarray(frontend.run_chunk(state, x, self.params, self.fcfg)[1].pose)
        return time.perf_counter() - t

    def _read(self, q: queue.Queue, halt: threading.Event) -> None:
        it = iter(self.scans)
        n = 0
        try:
            for scan in it:
                q.put((scan, time.time(), time.perf_counter()))
                n += 1
                if halt.is_set() or (self.max_scans is not None and n >= self.max_scans):
                    break
            q.put(_END)
        except BaseException as e:  # noqa: BLE001 - handed to the main thread (RPLidarError: end of stream)
            q.put(e)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    def run(self) -> SlamResult:
        t0 = time.perf_counter()
        cfg = self.config
        q: queue.Queue = queue.Queue()
        halt = threading.Event()
        reader = threading.Thread(
            target=self._read, args=(q, halt), name="slam-live-reader", daemon=True
        )
        reader.start()
        core = None
        received = skipped = 0
        lags, stamps, index = [], [], []
        reason, stream_error, interrupted = "scans", None, False
        try:
            while True:
                if self.should_stop is not None and self.should_stop():
                    reason, interrupted = "interrupted", True
                    break
                try:
                    item = q.get(timeout=0.05)
                except queue.Empty:
                    continue
                if item is _END:
                    reason = (
                        "scans"
                        if self.max_scans is not None and received >= self.max_scans
                        else "end_of_stream"
                    )
                    break
                if isinstance(item, RPLidarError):
                    reason, stream_error = "end_of_stream", f"{type(item).__name__}: {item}"
                    break
                if isinstance(item, BaseException):
                    raise item
                scan, wall, arrived = item
                k = received
                received += 1
                pts, mask, ranges = bin_scan(
                    scan.angle_rad, scan.range_m, self.beams, cfg.min_range, cfg.max_range
                )
                if mask.sum() < self.min_points:
                    skipped += 1
                    continue
                if core is None:
                    core = IncrementalSlam(
                        cfg, self.fcfg, self.params, (pts, mask, ranges, np.zeros(3))
                    )
                else:
                    x = frontend.FrontEndInputs(
                        jnp.asarray(pts[None]), jnp.asarray(mask[None]), jnp.zeros((1, 3))
                    )
                    core.add(x, 1, (pts[None], mask[None], ranges[None]))
                lags.append(time.perf_counter() - arrived)
                stamps.append(wall)
                index.append(k)
                if self.progress is not None:
                    self.progress(1)
        finally:
            halt.set()
        pending = 0
        reader.join(timeout=5.0)
        while True:  # revolutions received but not processed (the run stopped first)
            try:
                item = q.get_nowait()
            except queue.Empty:
                break
            if isinstance(item, tuple):
                pending += 1
        received += pending
        if core is None or core.scans < 2:
            raise ConfigError(
                f"a SLAM run needs at least 2 scans with >= {self.min_points} valid returns, got "
                f"{0 if core is None else core.scans} of {received} received"
                + (f" ({stream_error})" if stream_error else "")
            )
        if cfg.loops != "none" and core.pending_keyframes > 0:
            core.search()
        res = core.finish(
            np.asarray(stamps),
            bin_bearings(self.beams),
            origin=self.initial_pose,
            interrupted=interrupted,
            t0=t0,
        )
        res.scan_index = np.asarray(index, np.int64)
        lag = np.asarray(lags)
        res.metrics = {
            "source": "live",
            "stop_reason": reason,
            "stream_error": stream_error,
            "scans_received": received,
            "scans_processed": core.scans,
            "scans_skipped_empty": skipped,
            "scans_dropped_unprocessed": pending,
            "beams": self.beams,
            "keyframe_scans": res.scan_index[res.keyframes].tolist(),
            "lag_mean_s": float(lag.mean()),
            "lag_median_s": float(np.median(lag)),
            "lag_p95_s": float(np.percentile(lag, 95)),
            "lag_max_s": float(lag.max()),
            "arrival_rate_hz": (len(stamps) - 1) / (stamps[-1] - stamps[0])
            if stamps[-1] > stamps[0]
            else None,
            "initial_pose": None if self.initial_pose is None else self.initial_pose.tolist(),
        }
        if self.driver_stats is not None:
            st = self.driver_stats()
            res.metrics["driver"] = st
            res.metrics["driver_nodes_lost"] = int(st.get("overflow_nodes", 0)) + int(
                st.get("lost_unreported", 0)
            )
            res.metrics["driver_dropped_packets"] = int(st.get("dropped_packets", 0))
        return res


def read_truth(path) -> np.ndarray:
    """The emulator's truth CSV (columns ``scan,t,x,y,theta``) as an (R, 5) array.

    Raises:
        DataFormatError: missing file, wrong header or a bad row.
    """
    from pathlib import Path

    path = Path(path)
    if not path.is_file():
        raise DataFileNotFoundError(path)
    lines = path.read_text().splitlines()
    if not lines or [h.strip() for h in lines[0].split(",")] != ["scan", "t", "x", "y", "theta"]:
        raise DataFormatError(path, 1, "header must be scan,t,x,y,theta")
    rows = []
    for i, line in enumerate(lines[1:], start=2):
        try:
            v = [float(c) for c in line.split(",")]
        except ValueError:
            raise DataFormatError(path, i, f"not numbers: {line!r}") from None
        if len(v) != 5:
            raise DataFormatError(path, i, f"need 5 columns, got {len(v)}")
        rows.append(v)
    return np.asarray(rows, np.float64).reshape(-1, 5)


def truth_metrics(res: SlamResult, truth: np.ndarray) -> dict:
    """ATE of a live run against the emulator's truth rows (scan ``k`` of the driver = truth row
    ``k`` in one clean scan session): ``ate_m`` after the best SE(2) alignment (as the log path),
    ``ate_world_m`` without any alignment (the output frame is the world's when the run had the
    true ``initial_pose``), ``ate_frontend_m`` of the front-end poses, and the final heading error."""
    idx = res.scan_index if res.scan_index is not None else np.arange(len(res.poses))
    byscan = {int(r[0]): r[2:5] for r in truth}
    keep = np.array([int(k) in byscan for k in idx])
    if not keep.any():
        return {"truth_rows": int(len(truth)), "truth_matched": 0}
    ref = np.stack([byscan[int(k)] for k in idx[keep]])
    est, fe = res.poses[keep], res.frontend_poses[keep]
    d = between_poses(ref, est)
    return {
        "truth_rows": int(len(truth)),
        "truth_matched": int(keep.sum()),
        "ate_m": ate_se2(est[:, :2], ref[:, :2]),
        "ate_world_m": float(np.sqrt(np.mean(np.sum((est[:, :2] - ref[:, :2]) ** 2, -1)))),
        "ate_frontend_m": ate_se2(fe[:, :2], ref[:, :2]),
        "heading_rmse_deg": float(np.degrees(np.sqrt(np.mean(d[:, 2] ** 2)))),
        "truth_path_m": float(np.sum(np.hypot(*np.diff(ref[:, :2], axis=0).T))),
    }
