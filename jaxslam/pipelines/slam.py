"""2D laser SLAM: a CARMEN log in; trajectory, pose graph and occupancy grid out.

Named steps (``SlamPipeline.run``): load -> front end (correlative scan-to-local-map matching,
``lax.scan`` over chunks, wheel odometry as the prior when asked) -> keyframes -> every
``optimize_every`` new keyframes: loop search against older submaps near the current estimate,
verified matches become DCS-robust edges, pose graph solved (``jaxslam.posegraph.optimize``, our
solver or GTSAM) -> final solve -> every scan's pose from its keyframe -> occupancy grid from the
optimised keyframe poses -> metrics (relations error, ATE) where references exist.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.pipelines import _slam_frontend as frontend
from jaxslam.pipelines._slam_loops import LoopConfig, loop_candidates, match_candidates
from jaxslam.pipelines.slam_metrics import ate_se2, relations_error
from jaxslam.registration.correlative import CorrelativeConfig, CorrelativeParams

__all__ = ["SlamConfig", "SlamResult", "SlamPipeline", "run_slam"]


@dataclass(frozen=True)
class SlamConfig:
    """Pipeline configuration.

    Attributes:
        odometry: ``"wheel"`` (the log's odometry as the matching prior) or ``"none"``.
        loops: ``"search"`` or ``"none"``.
        backend: ``"jax"`` or ``"gtsam"``.
        max_range, min_range: beams used by the front end (m).
        chunk: scans per compiled ``lax.scan`` call.
        optimize_every: keyframes between incremental loop searches + solves.
        odometry_sigma: (x, y, theta) sigma of a front-end edge (m, m, rad).
        loop_sigma: (x, y, theta) sigma of a loop edge.
        kernel, kernel_k: robust kernel of loop edges (``jaxslam.posegraph.robust``).
        map_resolution, map_range: occupancy grid cell (m) and beam range used (m).
    """

    odometry: str = "wheel"
    loops: str = "search"
    backend: str = "jax"
    max_range: float = 20.0
    min_range: float = 0.05
    chunk: int = 100
    optimize_every: int = 200
    frontend: frontend.FrontEndConfig = field(
        default_factory=lambda: frontend.FrontEndConfig(matcher=CorrelativeConfig(refine_iterations=20))
    )
    loop: LoopConfig = field(default_factory=LoopConfig)
    odometry_sigma: tuple[float, float, float] = (0.02, 0.02, 0.005)
    loop_sigma: tuple[float, float, float] = (0.05, 0.05, 0.01)
    kernel: str = "dcs"
    kernel_k: float = 1.0
    map_resolution: float = 0.05
    map_range: float = 12.0

    def __post_init__(self):
        if self.odometry not in ("wheel", "none"):
            raise ConfigError(f"odometry must be 'wheel' or 'none', got {self.odometry!r}")
        if self.loops not in ("search", "none"):
            raise ConfigError(f"loops must be 'search' or 'none' (scancontext: not yet), got {self.loops!r}")
        if self.backend not in ("jax", "gtsam"):
            raise ConfigError(f"backend must be 'jax' or 'gtsam', got {self.backend!r}")
        if self.chunk < 1 or self.optimize_every < 1:
            raise ConfigError("chunk and optimize_every must be >= 1")


@dataclass
class SlamResult:
    """What a run produced (host NumPy arrays).

    Attributes:
        poses: (S, 3) optimised laser pose of every scan ``[x, y, theta]``.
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

    def summary(self) -> dict:
        out = {
            "scans": int(self.poses.shape[0]),
            "keyframes": int(self.keyframes.shape[0]),
            "loops_tried": int(self.loops_tried),
            "loops_accepted": int(self.loop_edges.shape[0]),
            "time_s": self.time_s,
            "compile_s": self.compile_s,
            "log_duration_s": self.log_duration_s,
            "realtime_factor": self.log_duration_s / self.time_s if self.time_s > 0 else None,
            "realtime_factor_excluding_compile": (
                self.log_duration_s / (self.time_s - self.compile_s) if self.time_s > self.compile_s else None
            ),
            "scans_per_s": self.poses.shape[0] / self.time_s if self.time_s > 0 else None,
        }
        out.update(self.metrics)
        return out


def _compose(a, b):
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    return np.stack(
        [a[..., 0] + c * b[..., 0] - s * b[..., 1], a[..., 1] + s * b[..., 0] + c * b[..., 1],
         np.arctan2(np.sin(a[..., 2] + b[..., 2]), np.cos(a[..., 2] + b[..., 2]))], -1,
    )


def _between(a, b):
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    dx, dy = b[..., 0] - a[..., 0], b[..., 1] - a[..., 1]
    dt = b[..., 2] - a[..., 2]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, np.arctan2(np.sin(dt), np.cos(dt))], -1)


# one compile per front-end configuration and chunk shape, shared by every run in the process
_run_chunk = jax.jit(frontend.run, static_argnames="config")


def _chunk(X, a: int, C: int):
    """Scans ``a .. a+C`` padded with copies of the last scan (their outputs are dropped)."""
    x = jax.tree.map(lambda v: v[a : a + C], X)
    k = x.points.shape[0]
    if k < C:
        x = jax.tree.map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], C - k, 0)]), x)
    return x


class SlamPipeline:
    """``SlamPipeline(log, config).run()`` -> :class:`SlamResult`.

    Args:
        log: a :class:`jaxslam.io.carmen.CarmenLog` (raw or corrected).
        config: :class:`SlamConfig`.
        relations: optional ``(t1, t2, delta)`` of the Freiburg benchmark for the log.
        reference: optional (S, 3) reference poses (corrected logs) for the ATE.
        progress: optional callable ``progress(n_scans_done)``.
    """

    def __init__(self, log, config: SlamConfig = SlamConfig(), *, relations=None, reference=None,
                 progress: Callable[[int], None] | None = None, build_map: bool = True):
        if len(log) < 2:
            raise ConfigError("a SLAM run needs at least 2 scans")
        self.log, self.config = log, config
        self.relations, self.reference, self.progress = relations, reference, progress
        self.build_map = build_map
        self.params = CorrelativeParams.default(jnp.float64)

    # -- named steps -------------------------------------------------------------------------
    def _inputs(self):
        r = self.log.ranges
        mask = (r > self.config.min_range) & (r < self.config.max_range)
        pts = np.stack([r * np.cos(self.log.angles), r * np.sin(self.log.angles)], -1)
        pts = np.where(mask[..., None], pts, 0.0)
        odo = self.log.odom if self.config.odometry == "wheel" else np.zeros_like(self.log.odom)
        return pts, mask, odo

    def _frontend_config(self):
        fc = self.config.frontend
        return frontend.FrontEndConfig(
            matcher=fc.matcher, beams=self.log.ranges.shape[1], keyframes=fc.keyframes,
            key_distance=fc.key_distance, key_angle=fc.key_angle,
            use_odometry=self.config.odometry == "wheel",
        )

    def _graph(self, kf_fe, loops):
        from jaxslam.posegraph import SolverConfig, from_arrays, optimize, poses_to_array

        K = kf_fe.shape[0]
        oi, oj = np.arange(K - 1), np.arange(1, K)
        om = _between(kf_fe[:-1], kf_fe[1:])
        info_o = np.diag(1.0 / np.square(self.config.odometry_sigma))
        info_l = np.diag(1.0 / np.square(self.config.loop_sigma))
        li = np.array([c for _, c, _, _ in loops], int).reshape(-1)
        lj = np.array([q for q, _, _, _ in loops], int).reshape(-1)
        lm = np.array([m for _, _, m, _ in loops]).reshape(-1, 3)
        ei, ej = np.concatenate([oi, li]), np.concatenate([oj, lj])
        meas = np.concatenate([om, lm])
        info = np.concatenate([np.repeat(info_o[None], len(oi), 0), np.repeat(info_l[None], len(li), 0)])
        robust = np.concatenate([np.zeros(len(oi), bool), np.ones(len(li), bool)])
        return (ei, ej, meas, info, robust), (from_arrays, optimize, SolverConfig, poses_to_array)

    def _solve(self, init, kf_fe, loops):
        (ei, ej, meas, info, robust), (from_arrays, optimize, SolverConfig, poses_to_array) = self._graph(kf_fe, loops)
        if len(loops) == 0:
            return init
        g = from_arrays(poses=init, edge_i=ei, edge_j=ej, edge_meas=meas, edge_info=info, robust_mask=robust)
        res = optimize(g, SolverConfig(kernel=self.config.kernel, kernel_k=self.config.kernel_k),
                       backend=self.config.backend)
        return poses_to_array(res.values.poses)[: init.shape[0]]

    def run(self) -> SlamResult:
        t0 = time.perf_counter()
        cfg = self.config
        fcfg = self._frontend_config()
        pts, mask, odo = self._inputs()
        S, N = mask.shape
        X = frontend.FrontEndInputs(jnp.asarray(pts), jnp.asarray(mask), jnp.asarray(odo))
        state = frontend.init(fcfg, self.params, jax.tree.map(lambda a: a[0], X))
        params = self.params
        C = cfg.chunk
        fe_poses, is_key = [np.zeros((1, 3))], [np.ones(1, bool)]
        estimates = np.zeros((1, 3))  # optimised keyframe poses so far
        loops: list = []
        tried = 0
        last_opt = 0
        compile_s = 0.0
        for a in range(1, S, C):
            x = _chunk(X, a, C)
            k = min(C, S - a)
            tc = time.perf_counter()
            state, info = _run_chunk(state, x, params, fcfg)
            p, kf = np.asarray(info.pose)[:k], np.asarray(info.keyframe)[:k]
            if a == 1:
                compile_s = max(time.perf_counter() - tc, 0.0)
            fe_poses.append(p)
            is_key.append(kf)
            self._key_scan_index = np.flatnonzero(np.concatenate(is_key))
            kf_fe = np.concatenate(fe_poses)[self._key_scan_index]
            # keyframes added since the last solve follow the front end from the last estimate
            new = _compose(estimates[-1], _between(kf_fe[len(estimates) - 1], kf_fe[len(estimates):]))
            estimates = np.concatenate([estimates, new.reshape(-1, 3)])
            last = a + k >= S
            if cfg.loops == "search" and (len(estimates) - last_opt >= cfg.optimize_every or last):
                found, n = self._loops(estimates, kf_fe, np.arange(last_opt, len(estimates)), pts, mask)
                loops += found
                tried += n
                if found:
                    estimates = self._solve(estimates, kf_fe, loops)
                last_opt = len(estimates)
            if self.progress is not None:
                self.progress(k)
        fe = np.concatenate(fe_poses)
        key = np.flatnonzero(np.concatenate(is_key))
        kf_fe = fe[key]
        if loops:
            estimates = self._solve(estimates, kf_fe, loops)
        owner = np.searchsorted(key, np.arange(S), side="right") - 1
        poses = _compose(estimates[owner], _between(kf_fe[owner], fe))
        grid = self._map(estimates, key) if self.build_map else None
        elapsed = time.perf_counter() - t0
        stamps = self.log.timestamps
        loop_edges = np.array([(c, q) for q, c, _, _ in loops], int).reshape(-1, 2)
        result = SlamResult(
            poses=poses, frontend_poses=fe, timestamps=stamps, keyframes=key, keyframe_poses=estimates,
            odometry_edges=np.stack([np.arange(len(key) - 1), np.arange(1, len(key))], -1),
            odometry_measurements=_between(kf_fe[:-1], kf_fe[1:]),
            loop_edges=loop_edges, loop_measurements=np.array([m for _, _, m, _ in loops]).reshape(-1, 3),
            loop_scores=np.array([s for *_, s in loops]), loops_tried=tried, grid=grid,
            time_s=elapsed, compile_s=compile_s,
            log_duration_s=float(np.max(stamps) - np.min(stamps)),
        )
        result.metrics = self._metrics(result)
        return result

    def _loops(self, estimates, kf_fe, queries, pts, mask):
        key_idx = self._key_scan_index
        pairs = loop_candidates(estimates, queries, self.config.loop)
        if not pairs:
            return [], 0
        kp, km = pts[key_idx[: len(estimates)]], mask[key_idx[: len(estimates)]]
        return match_candidates(pairs, estimates, kp, km, self.params, self.config.loop)

    def _map(self, estimates, key):
        from jaxslam.mapping.occupancy import OccupancyConfig, grid_bounds, occupancy_grid

        res, rng = self.config.map_resolution, self.config.map_range
        origin, w, h = grid_bounds(estimates, None, res, margin=rng)
        cfg = OccupancyConfig(resolution=res, width=w, height=h, max_range=rng)
        r = self.log.ranges[key]
        valid = r > self.config.min_range
        f = jax.jit(occupancy_grid, static_argnames="config")
        return f(jnp.asarray(estimates), jnp.asarray(np.minimum(r, 1e3)), jnp.asarray(self.log.angles),
                 jnp.asarray(valid), jnp.asarray(origin), cfg)

    def _metrics(self, r: SlamResult) -> dict:
        m = {}
        if self.relations is not None:
            t1, t2, delta = self.relations
            span = (t1 >= r.timestamps.min()) & (t2 <= r.timestamps.max())
            if span.any():
                m.update(relations_error(r.timestamps, r.poses, t1[span], t2[span], delta[span]).summary())
                w = relations_error(r.timestamps, self.log.odom, t1[span], t2[span], delta[span])
                m["wheel_relations_trans_m"] = w.translation_mean
                m["wheel_relations_rot_deg"] = w.rotation_mean
        if self.reference is not None:
            m["ate_m"] = ate_se2(r.poses[:, :2], np.asarray(self.reference)[: len(r.poses), :2])
            m["ate_frontend_m"] = ate_se2(r.frontend_poses[:, :2], np.asarray(self.reference)[: len(r.poses), :2])
        return m


def run_slam(log, config: SlamConfig = SlamConfig(), **kw) -> SlamResult:
    """``SlamPipeline(log, config, **kw).run()``."""
    return SlamPipeline(log, config, **kw).run()
