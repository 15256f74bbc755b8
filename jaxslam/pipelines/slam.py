"""2D laser SLAM: a CARMEN log in; trajectory, pose graph and occupancy grid out.

Named steps (``SlamPipeline.run``): load -> front end (correlative scan-to-local-map matching,
``lax.scan`` over chunks, wheel odometry as the prior when asked) -> keyframes -> every
``optimize_every`` new keyframes: loop search against older submaps near the current estimate,
verified matches become DCS-robust edges, pose graph solved (``jaxslam.posegraph.optimize``, our
solver or GTSAM) -> final solve -> every scan's pose from its keyframe -> occupancy grid from the
optimised keyframe poses -> metrics (relations error, ATE) where references exist.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.pipelines import _slam_frontend as frontend
from jaxslam.pipelines._slam_graph import solve_keyframe_graph
from jaxslam.pipelines.slam_metrics import (
    ate_se2,
    between_poses,
    compose_poses,
    loop_precision,
    relations_error,
    speed_summary,
)
from jaxslam.place.windowed import (
    DescriptorLoopConfig,
    LoopConfig,
    descriptor_candidates,
    keyframe_descriptors,
    loop_candidates,
    match_candidates,
    match_descriptor_candidates,
)
from jaxslam.registration.correlative import CorrelativeConfig, CorrelativeParams

__all__ = [
    "SlamConfig",
    "SlamResult",
    "SlamPipeline",
    "IncrementalSlam",
    "frontend_config",
    "scan_spacing",
    "run_slam",
    "LOOP_MODES",
]


LOOP_MODES = ("search", "scancontext", "both", "none")


@dataclass(frozen=True)
class SlamConfig:
    """Pipeline configuration.

    Attributes:
        odometry: ``"wheel"`` (the log's odometry as the matching prior) or ``"none"``.
        loops: ``"search"`` (windowed search of older submaps near the estimate), ``"scancontext"``
            (Scan Context candidates over all older keyframes, verified from the descriptor's
            yaw), ``"both"`` or ``"none"``.
        backend: ``"jax"`` or ``"gtsam"``.
        max_range, min_range: beams used by the front end (m).
        chunk: scans per compiled ``lax.scan`` call.
        optimize_every: keyframes between incremental loop searches + solves.
        prior_weights: (translation 1/m, rotation 1/rad) weights of the motion prior in the
            front end's matching (``CorrelativeParams.prior_translation`` / ``prior_rotation``;
            the loop search keeps the matcher's defaults). The default suits the dense raw logs;
            on widely spaced scans (the subsampled corrected logs, ~1 m apart) a corridor's
            along-axis shift costs the score little, and a stronger prior (3, 3) keeps the match
            on a wheel prior (ACES, noisy odometry: ATE 1.74 m -> 0.77 m without loops).
        frontend: the front end (:class:`FrontEndConfig`; its ``beams`` and ``use_odometry`` are
            set per log). Each match is refined 10 steps on the search field (sigma 0.05 m),
            then polished 10 steps on a field 0.4 times as smooth (0.02 m), a polish that moves
            the pose a cell or more dropped: whole raw logs with the loop search, relations
            error Intel 0.0309 -> 0.0210 m, FR079 0.0438 -> 0.0363 m (20 steps on the search
            field alone before); the sharp field alone loses Intel's front end. Each scan is
            also refined from the prior alone, and the search's pose is taken only when its
            score is higher by more than 0.01 (``search_margin``; the search skipped when
            that refinement moved the pose less than 0.02 m and 0.5 degrees): before, a 0.2 %
            change of a prior weight turned Intel's 0.021 m into 0.061 m (a corridor stretch
            slid), now 0.0198-0.0207 m over three such weights (see ``sparse_spacing``).
        odometry_sigma: (x, y, theta) sigma of a front-end edge (m, m, rad).
        loop_sigma: (x, y, theta) sigma of a loop edge.
        loop, descriptor: settings of the windowed search and of the Scan Context candidates.
            The windowed search refuses matches that fit as well slid 0.5-1 m
            (``LoopConfig.max_slide`` 0.9): on the whole raw logs the solved graph left 188
            of Intel's 1,558 accepted loops (DCS at 10) and 94 of FR079's 712 (at 1) more
            than 0.3 m off, and the slide test refuses 152 of those (79) for 153 (8) of the
            rest.
        kernel, kernel_k: robust kernel of loop edges (``jaxslam.posegraph.robust``). DCS at
            3: loops found late, when the estimate has drifted 1-2 m, weigh little at 1 and
            the graph stays in the drifted state (whole raw logs, with the slide test:
            relations error Intel 0.084 / 0.031 / 0.034 m at 1 / 3 / 10, FR079 0.041 /
            0.042 / 0.046 m).
        map_resolution, map_range: occupancy grid cell (m) and beam range used (m).
        sparse_spacing: on a log whose scans lie this far apart or farther (median step of
            its odometry fields, m) the front end takes every search's pose
            (``FrontEndConfig.search_margin`` and ``search_gate`` off): there the prior is
            poor and its basin no guide. The corrected logs, subsampled ~1 m apart, with
            noisy odometry: margin 0.01 / 0.005 / 0.002 gives ACES ATE 0.319 / 0.314 / 0.202 m
            with 2 wrong loops (0.215 m, none wrong, without); the raw logs step ~5 cm.
    """

    odometry: str = "wheel"
    loops: str = "search"
    backend: str = "jax"
    max_range: float = 20.0
    min_range: float = 0.05
    chunk: int = 100
    optimize_every: int = 200
    frontend: frontend.FrontEndConfig = field(
        default_factory=lambda: frontend.FrontEndConfig(
            matcher=CorrelativeConfig(refine_iterations=10),
            polish_scale=0.4,
            polish_iterations=10,
            search_margin=0.01,
            search_gate=(0.02, float(np.radians(0.5))),
        )
    )
    loop: LoopConfig = field(default_factory=lambda: LoopConfig(max_slide=0.9))
    descriptor: DescriptorLoopConfig = field(default_factory=DescriptorLoopConfig)
    prior_weights: tuple[float, float] = (0.5, 0.5)
    odometry_sigma: tuple[float, float, float] = (0.02, 0.02, 0.005)
    loop_sigma: tuple[float, float, float] = (0.05, 0.05, 0.01)
    kernel: str = "dcs"
    kernel_k: float = 3.0
    map_resolution: float = 0.05
    map_range: float = 12.0
    sparse_spacing: float = 0.3

    def __post_init__(self):
        if self.odometry not in ("wheel", "none"):
            raise ConfigError(f"odometry must be 'wheel' or 'none', got {self.odometry!r}")
        if self.loops not in LOOP_MODES:
            raise ConfigError(f"loops must be one of {LOOP_MODES}, got {self.loops!r}")
        if self.backend not in ("jax", "gtsam"):
            raise ConfigError(f"backend must be 'jax' or 'gtsam', got {self.backend!r}")
        if not self.sparse_spacing > 0:
            raise ConfigError(f"sparse_spacing must be > 0 (m), got {self.sparse_spacing}")
        if self.chunk < 1 or self.optimize_every < 1:
            raise ConfigError("chunk and optimize_every must be >= 1")
        if len(self.prior_weights) != 2 or not all(
            np.isfinite(w) and w >= 0 for w in self.prior_weights
        ):
            raise ConfigError(
                f"prior_weights must be two finite weights >= 0, got {self.prior_weights}"
            )


@dataclass
class SlamResult:
    """What a run produced (host NumPy arrays).

    Attributes:
        poses: (S, 3) optimised pose of every scan ``[x, y, theta]``: of the robot frame where
            the log gives the laser's mounting (:func:`jaxslam.io.carmen.laser_mount`; raw
            logs), else of the laser.
        frontend_poses: (S, 3) front-end (odometry-frame) poses.
        timestamps: (S,) the log's stamps.
        keyframes: (K,) scan index of each keyframe.
        keyframe_poses: (K, 3) optimised keyframe poses.
        odometry_edges, loop_edges: (E, 2) keyframe index pairs; loop_measurements (L, 3).
        loop_scores: (L,) match scores of the accepted loops; loops_tried: candidate pairs matched.
        grid: occupancy grid (``jaxslam.mapping.OccupancyGrid``) or None.
        time_s, compile_s: wall time of the whole run and of the first (compiling) chunk's excess.
        log_duration_s: span of the log's stamps.
        metrics: relations error / ATE entries where references were given.
        interrupted: the run stopped early on request (``should_stop``); the results cover the
            scans processed until then.
        scan_index: (S,) source number of each scan (the live path skips empty revolutions);
            None = ``0 .. S-1``.
    """

    poses: np.ndarray
    frontend_poses: np.ndarray
    timestamps: np.ndarray
    keyframes: np.ndarray
    keyframe_poses: np.ndarray
    odometry_edges: np.ndarray
    odometry_measurements: np.ndarray
    loop_edges: np.ndarray
    loop_measurements: np.ndarray
    loop_scores: np.ndarray
    loops_tried: int
    grid: Any
    time_s: float
    compile_s: float
    log_duration_s: float
    metrics: dict = field(default_factory=dict)
    interrupted: bool = False
    scan_index: np.ndarray | None = None

    def occupancy_map(self, threshold: float = 0.4, observed_free: bool = False):
        """The grid as a trinary :class:`~jaxslam.io.mapserver.OccupancyMap` (what ``map.pgm``
        holds): observed cells with log-odds above ``threshold`` occupied, below ``-threshold``
        free, the rest unknown. With ``observed_free`` every observed cell that is not occupied
        is free (a tracker's background: cells whose hits and misses cancel are not walls).
        ``None`` without a grid."""
        if self.grid is None:
            return None
        from jaxslam.io.mapserver import FREE, OCCUPIED, UNKNOWN, OccupancyMap

        lo = np.asarray(self.grid.log_odds)
        seen = np.asarray(self.grid.observed)
        data = np.full(lo.shape, UNKNOWN, np.int8)
        data[seen & ((lo < -threshold) | observed_free)] = FREE
        data[seen & (lo > threshold)] = OCCUPIED
        o = np.asarray(self.grid.origin, np.float64)
        return OccupancyMap(data, float(self.grid.resolution), (float(o[0]), float(o[1]), 0.0))

    def summary(self) -> dict:
        out = {
            "interrupted": self.interrupted,
            "scans": int(self.poses.shape[0]),
            "keyframes": int(self.keyframes.shape[0]),
            "loops_tried": int(self.loops_tried),
            "loops_accepted": int(self.loop_edges.shape[0]),
            "time_s": self.time_s,
            "compile_s": self.compile_s,
            "log_duration_s": self.log_duration_s,
            **speed_summary(self.poses.shape[0], self.time_s, self.compile_s, self.log_duration_s),
        }
        out.update(self.metrics)
        return out


class IncrementalSlam:
    """The pipeline's loop body, fed scan chunks as they come (the log path and the live path).

    ``IncrementalSlam(config, fcfg, params, first)`` starts with the first scan as keyframe 0 at
    the origin; :meth:`add` runs one compiled front-end chunk, appends keyframes and, every
    ``config.optimize_every`` keyframes (or when ``last``), searches loops and solves the graph;
    :meth:`finish` solves once more, gives every scan its pose from its keyframe and builds the map.

    Args:
        config: :class:`SlamConfig`.
        fcfg: the front end's static configuration (beam count, odometry prior).
        params: matcher parameters.
        first: ``(points (N, 2), mask (N,), ranges (N,), odometry (3,))`` of the first scan, host
            arrays; ``ranges`` (0 or below ``min_range`` = no return) are what the map integrates.
        mount: the laser's pose in the frame of the poses estimated (the points' frame; default:
            the same frame): the map casts the ranges from the keyframe poses composed with it.
    """

    def __init__(
        self, config: SlamConfig, fcfg: frontend.FrontEndConfig, params, first, mount=None
    ):
        self.config, self.fcfg, self.params = config, fcfg, params
        self.mount = None if mount is None else np.asarray(mount, np.float64).reshape(3)
        wt, wr = (jnp.asarray(w, params.prior_translation.dtype) for w in config.prior_weights)
        self.fe_params = params._replace(prior_translation=wt, prior_rotation=wr)
        pts, mask, ranges, odo = (np.asarray(v) for v in first)
        x0 = frontend.FrontEndInputs(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(odo))
        self.state = frontend.init_jit(fcfg, self.fe_params, x0)
        self.fe_poses, self.is_key = [np.zeros((1, 3))], [np.ones(1, bool)]
        self.key_points, self.key_mask, self.key_ranges = [pts[None]], [mask[None]], [ranges[None]]
        self.key_desc = np.zeros((0, 0, 0))  # Scan Context of the keyframes searched so far
        self.estimates = np.zeros((1, 3))  # optimised keyframe poses so far
        self.loops: list = []
        self.tried = 0
        self.last_opt = 0
        self.scans = 1

    def add(self, x: frontend.FrontEndInputs, k: int, rows, last: bool = False) -> np.ndarray:
        """Run the front end on chunk ``x`` (device arrays, padded) of which the first ``k`` scans
        are real; ``rows`` = host ``(points, mask, ranges)`` of those ``k`` scans. Returns their
        front-end poses (k, 3)."""
        cfg = self.config
        self.state, info = frontend.run_chunk(self.state, x, self.fe_params, self.fcfg)
        p, kf = np.asarray(info.pose)[:k], np.asarray(info.keyframe)[:k]
        self.fe_poses.append(p)
        self.is_key.append(kf)
        for store, v in zip((self.key_points, self.key_mask, self.key_ranges), rows, strict=True):
            store.append(np.asarray(v)[:k][kf])
        self.scans += k
        kf_fe = self.keyframe_frontend_poses()
        # keyframes added since the last solve follow the front end from the last estimate
        est = self.estimates
        new = compose_poses(est[-1], between_poses(kf_fe[len(est) - 1], kf_fe[len(est) :]))
        self.estimates = np.concatenate([est, new.reshape(-1, 3)])
        if cfg.loops != "none" and (
            len(self.estimates) - self.last_opt >= cfg.optimize_every or last
        ):
            self.search()
        return p

    def keyframe_index(self) -> np.ndarray:
        return np.flatnonzero(np.concatenate(self.is_key))

    def keyframe_frontend_poses(self) -> np.ndarray:
        return np.concatenate(self.fe_poses)[self.keyframe_index()]

    @property
    def pending_keyframes(self) -> int:
        """Keyframes added since the last loop search."""
        return len(self.estimates) - self.last_opt

    def search(self) -> None:
        """Loop search for the keyframes since the last search; solve when one is found.

        Windowed search (``loops`` "search" / "both"): older keyframes near each query's current
        estimate. Scan Context ("scancontext" / "both"): the best descriptor match among all
        older keyframes, wherever the estimate puts it; a pair the windowed search already
        tries (its candidate within ``submap_half`` of one of the query's) is not tried twice.
        """
        mode = self.config.loops
        kf_fe = self.keyframe_frontend_poses()
        queries = np.arange(self.last_opt, len(self.estimates))
        pairs = []
        if mode in ("search", "both"):
            pairs = loop_candidates(self.estimates, queries, self.config.loop)
        kp = km = None
        if pairs or mode != "search":  # matching or descriptors need the keyframes' scans
            kp, km = np.concatenate(self.key_points), np.concatenate(self.key_mask)
        d_pairs, d_priors = [], np.zeros((0, 3))
        if mode in ("scancontext", "both"):
            self.key_desc = keyframe_descriptors(self.key_desc, kp, km, self.config.descriptor)
            d_pairs, d_priors = descriptor_candidates(
                self.key_desc, queries, self.config.descriptor, tried=pairs,
                submap_half=self.config.loop.submap_half,
            )  # fmt: skip
        found, n = [], 0
        if pairs or d_pairs:
            found, n = match_candidates(
                pairs, self.estimates, kp, km, self.params, self.config.loop
            )
            d_found, d_n = match_descriptor_candidates(
                d_pairs, d_priors, self.estimates, kp, km, self.params, self.config.loop,
                self.config.descriptor,
            )  # fmt: skip
            found, n = found + d_found, n + d_n
        self.loops += found
        self.tried += n
        if found:
            self.estimates = solve_keyframe_graph(self.estimates, kf_fe, self.loops, self.config)
        self.last_opt = len(self.estimates)

    def finish(
        self,
        timestamps,
        angles,
        *,
        build_map: bool = True,
        origin=None,
        interrupted=False,
        t0: float | None = None,
        compile_s: float = 0.0,
    ) -> SlamResult:
        """Final solve, every scan's pose from its keyframe, the map; ``origin`` (x, y, theta) is
        where the first scan sits (default: the origin), ``angles`` (N,) the beams' bearings."""
        fe = np.concatenate(self.fe_poses)
        key = self.keyframe_index()
        kf_fe = fe[key]
        estimates = solve_keyframe_graph(self.estimates, kf_fe, self.loops, self.config)
        S = fe.shape[0]
        owner = np.searchsorted(key, np.arange(S), side="right") - 1
        poses = compose_poses(estimates[owner], between_poses(kf_fe[owner], fe))
        if origin is not None:
            o = np.asarray(origin, np.float64).reshape(3)
            poses, fe, estimates = (compose_poses(o, v) for v in (poses, fe, estimates))
        grid = self._map(estimates, np.concatenate(self.key_ranges), angles) if build_map else None
        stamps = np.asarray(timestamps)[:S]
        loops = self.loops
        return SlamResult(
            poses=poses,
            frontend_poses=fe,
            timestamps=stamps,
            keyframes=key,
            keyframe_poses=estimates,
            odometry_edges=np.stack([np.arange(len(key) - 1), np.arange(1, len(key))], -1),
            odometry_measurements=between_poses(kf_fe[:-1], kf_fe[1:]),
            loop_edges=np.array([(c, q) for q, c, _, _ in loops], int).reshape(-1, 2),
            loop_measurements=np.array([m for _, _, m, _ in loops]).reshape(-1, 3),
            loop_scores=np.array([s for *_, s in loops]),
            loops_tried=self.tried,
            grid=grid,
            time_s=time.perf_counter() - t0 if t0 is not None else 0.0,
            compile_s=compile_s,
            log_duration_s=float(np.max(stamps) - np.min(stamps)),
            interrupted=interrupted,
        )

    def _map(self, estimates, ranges, angles):
        from jaxslam.mapping.occupancy import OccupancyConfig, grid_bounds, occupancy_grid

        res, rng = self.config.map_resolution, self.config.map_range
        if self.mount is not None:  # the rays start at the laser
            estimates = compose_poses(estimates, self.mount)
        origin, w, h = grid_bounds(estimates, None, res, margin=rng)
        cfg = OccupancyConfig(resolution=res, width=w, height=h, max_range=rng)
        valid = ranges > self.config.min_range
        f = jax.jit(occupancy_grid, static_argnames="config")
        return f(
            jnp.asarray(estimates),
            jnp.asarray(np.minimum(ranges, 1e3)),
            jnp.asarray(angles),
            jnp.asarray(valid),
            jnp.asarray(origin),
            cfg,
        )


def frontend_config(
    config: SlamConfig, beams: int, spacing: float = 0.0
) -> frontend.FrontEndConfig:
    """The front end's static configuration for scans of ``beams`` beams lying ``spacing``
    metres apart (median; at ``config.sparse_spacing`` or more every search's pose is taken)."""
    out = dataclasses.replace(config.frontend, beams=beams, use_odometry=config.odometry == "wheel")
    if spacing >= config.sparse_spacing:
        out = dataclasses.replace(out, search_margin=None, search_gate=None)
    return out


def scan_spacing(odometry: np.ndarray) -> float:
    """Median distance (m) between consecutive poses of ``odometry`` (S, 3); 0 for fewer
    than two."""
    o = np.asarray(odometry, np.float64)
    if o.shape[0] < 2:
        return 0.0
    return float(np.median(np.hypot(*np.diff(o[:, :2], axis=0).T)))


class SlamPipeline:
    """``SlamPipeline(log, config).run()`` -> :class:`SlamResult`.

    Args:
        log: a :class:`jaxslam.io.carmen.CarmenLog` (raw or corrected).
        config: :class:`SlamConfig`.
        relations: optional ``(t1, t2, delta)`` of the Freiburg benchmark for the log.
        reference: optional (S, 3) reference poses (corrected logs) for the ATE.
        progress: optional callable ``progress(n_scans_done)``.
        should_stop: optional callable asked after every chunk; when it returns True the run
            ends there (loops found so far are solved, the map is built from the keyframes so far)
            and the result has ``interrupted=True``.
    """

    def __init__(
        self,
        log,
        config: SlamConfig = SlamConfig(),
        *,
        relations=None,
        reference=None,
        progress: Callable[[int], None] | None = None,
        build_map: bool = True,
        should_stop: Callable[[], bool] | None = None,
    ):
        if len(log) < 2:
            raise ConfigError("a SLAM run needs at least 2 scans")
        self.log, self.config = log, config
        self.relations, self.reference, self.progress = relations, reference, progress
        self.build_map = build_map
        self.should_stop = should_stop
        self.params = CorrelativeParams.default(jnp.float64)
        from jaxslam.io.carmen import laser_mount

        # the robot frame is estimated where the log gives the laser's mounting (raw logs): the
        # wheel odometry and the benchmark relations are motions of that frame
        m = laser_mount(log)
        self.mount = None if m is None or not np.any(m) else m

    # -- named steps -------------------------------------------------------------------------
    def _inputs(self):
        from jaxslam.io.carmen import scans_to_points

        cfg = self.config
        pts, mask = scans_to_points(
            self.log, max_range=cfg.max_range, min_range=cfg.min_range, mount=self.mount
        )
        odo = self.log.odom if cfg.odometry == "wheel" else np.zeros_like(self.log.odom)
        return pts, mask, odo

    def run(self) -> SlamResult:
        t0 = time.perf_counter()
        cfg = self.config
        # the log's own odometry fields give the scans' spacing in either mode
        fcfg = frontend_config(cfg, self.log.ranges.shape[1], scan_spacing(self.log.odom))
        pts, mask, odo = self._inputs()
        ranges = self.log.ranges
        S = mask.shape[0]
        X = frontend.FrontEndInputs(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(odo))
        first = (pts[0], mask[0], ranges[0], odo[0])
        core = IncrementalSlam(cfg, fcfg, self.params, first, mount=self.mount)
        C = cfg.chunk
        compile_s = 0.0
        interrupted = False
        for a in range(1, S, C):
            k = min(C, S - a)
            tc = time.perf_counter()
            last = a + k >= S
            core.add(
                frontend.pad_chunk(X, a, C),
                k,
                (pts[a : a + k], mask[a : a + k], ranges[a : a + k]),
                last=last,
            )
            if a == 1:
                compile_s = max(time.perf_counter() - tc, 0.0)
            if self.progress is not None:
                self.progress(k)
            if not last and self.should_stop is not None and self.should_stop():
                interrupted = True
                break
        result = core.finish(
            self.log.timestamps,
            self.log.angles,
            build_map=self.build_map,
            interrupted=interrupted,
            t0=t0,
            compile_s=compile_s,
        )
        result.metrics = self._metrics(result)
        return result

    def _metrics(self, r: SlamResult) -> dict:
        m = {}
        if self.relations is not None:
            t1, t2, delta = self.relations
            span = (t1 >= r.timestamps.min()) & (t2 <= r.timestamps.max())
            if span.any():
                m.update(
                    relations_error(
                        r.timestamps, r.poses, t1[span], t2[span], delta[span]
                    ).summary()
                )
                w = relations_error(
                    r.timestamps, self.log.odom[: len(r.poses)], t1[span], t2[span], delta[span]
                )
                m["wheel_relations_trans_m"] = w.translation_mean
                m["wheel_relations_rot_deg"] = w.rotation_mean
        if self.reference is not None:
            m.update(loop_precision(r.keyframes, r.loop_edges, r.loop_measurements, self.reference))
            m["ate_m"] = ate_se2(r.poses[:, :2], np.asarray(self.reference)[: len(r.poses), :2])
            m["ate_frontend_m"] = ate_se2(
                r.frontend_poses[:, :2], np.asarray(self.reference)[: len(r.poses), :2]
            )
        return m


def run_slam(log, config: SlamConfig = SlamConfig(), **kw) -> SlamResult:
    """``SlamPipeline(log, config, **kw).run()``."""
    return SlamPipeline(log, config, **kw).run()
