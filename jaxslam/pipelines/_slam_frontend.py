"""Front end of the 2D laser SLAM pipeline: correlative scan-to-local-map matching under lax.scan.

The local map is the scans of the last ``keyframes`` keyframes (world frame, a ring buffer of
points); its likelihood grid is rebuilt only when a keyframe is added (``lax.cond``), centred on it.
The prior of each match is the wheel-odometry increment when the log has it, else the last motion
(constant velocity). With ``polish_scale`` > 0 the matched pose is refined again on a second field
of the same map smoothed ``polish_scale`` times as much (a sharper one): the wide field's basin
finds the match, the sharp one places it (raw Intel / FR079, whole logs with loops: relations error
0.0309 -> 0.0210 m and 0.0438 -> 0.0363 m at 0.4; the sharp field alone loses Intel's front end).
With ``search_margin`` each scan is also refined from the prior alone, and the search's pose is
taken only when it scores clearly better (``search_gate``: the search skipped when that
refinement stayed near the prior): a corridor's along-axis slide for a hair's better score is
not taken, and does not enter the local map.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxslam.errors import ConfigError
from jaxslam.registration.correlative import (
    CorrelativeConfig,
    CorrelativeParams,
    LikelihoodGrid,
    correlative_search,
    likelihood_grid,
    match_score,
    refine_pose,
)

__all__ = [
    "FrontEndConfig", "FrontEndState", "FrontEndInputs", "FrontEndInfo", "init", "step", "run", "run_chunk",
    "init_jit", "run_sequence",
]  # fmt: skip


@dataclass(frozen=True)
class FrontEndConfig:
    """Static front-end configuration.

    Attributes:
        matcher: correlative matcher (window, grid, refinement).
        beams: beams per scan (static shape of the ring buffer).
        keyframes: keyframes kept in the local map.
        key_distance, key_angle: motion since the last keyframe that makes a new one (m, rad).
        use_odometry: wheel odometry as the prior (else constant velocity).
        polish_scale: the polishing field's smoothing as a fraction of ``params.sigma`` (0 = no
            polish; gradients reach ``sigma`` through both fields).
        polish_iterations: Levenberg-Marquardt steps on the polishing field.
        polish_max_shift: a polished pose this far (m) or farther from the match is dropped
            (the match kept). Corrected CSAIL with noisy odometry: without the test a few
            polishes jump, front-end ATE 0.77 m and 2 of 18 loops wrong; with it (one cell,
            0.05 m) 0.38 m and 35 of 35 right.
        search_margin: when set, each scan is also refined from the prior alone, and the
            search's pose replaces that one only when its match score is higher by more than
            this. A search that slides a scan a few centimetres along a corridor for a
            hair's better score is not taken, and a local map built from such slides fails
            (whole raw Intel at prior weights 0.499 / 0.5 / 0.501: 0.0235 / 0.0210 /
            0.0607 m without it, 0.0206 / 0.0201 / 0.0196 m at 0.01, 0.0198 / 0.0207 /
            0.0199 m with the gate as well).
        search_gate: ``(metres, radians)``: with ``search_margin``, the search is skipped
            when the refinement from the prior moved the pose less than both (the prior's
            basin holds; Intel's first 1,000 scans: front end 2.3 -> 2.0 ms a scan).
    """

    matcher: CorrelativeConfig = field(default_factory=CorrelativeConfig)
    beams: int = 180
    keyframes: int = 16
    key_distance: float = 0.2
    key_angle: float = 0.15
    use_odometry: bool = True
    polish_scale: float = 0.0
    polish_iterations: int = 10
    polish_max_shift: float = 0.05
    search_gate: tuple[float, float] | None = None
    search_margin: float | None = None

    def __post_init__(self):
        if not 0.0 <= self.polish_scale <= 1.0 or self.polish_iterations < 0:
            raise ConfigError(
                f"polish_scale must be in [0, 1] and polish_iterations >= 0, got "
                f"{self.polish_scale}, {self.polish_iterations}"
            )
        if self.search_margin is not None and not self.search_margin >= 0:
            raise ConfigError(f"search_margin must be None or >= 0, got {self.search_margin}")
        if self.search_gate is not None and (
            self.search_margin is None
            or len(self.search_gate) != 2
            or not all(g >= 0 for g in self.search_gate)
        ):
            raise ConfigError(
                "search_gate must be None or (metres, radians) >= 0, and needs search_margin;"
                f" got {self.search_gate} with search_margin {self.search_margin}"
            )
        if not self.polish_max_shift > 0:
            raise ConfigError(f"polish_max_shift must be > 0, got {self.polish_max_shift}")


def _polish_params(params: CorrelativeParams, config: FrontEndConfig) -> CorrelativeParams:
    return params._replace(sigma=params.sigma * config.polish_scale)


def _grids(pts, msk, center, params, config: FrontEndConfig):
    """The search field and, when polishing, the sharp field's values (same centre, so the
    same origin; its coarse level is never built)."""
    grid = likelihood_grid(pts, msk, center, params, config.matcher)
    if config.polish_scale <= 0:
        return grid, None
    return grid, likelihood_grid(
        pts, msk, center, _polish_params(params, config), config.matcher
    ).values


def _compose(a, b):
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    return jnp.stack([a[0] + c * b[0] - s * b[1], a[1] + s * b[0] + c * b[1], _wrap(a[2] + b[2])])


def _between(a, b):
    c, s = jnp.cos(a[2]), jnp.sin(a[2])
    dx, dy = b[0] - a[0], b[1] - a[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, _wrap(b[2] - a[2])])


def _wrap(t):
    return jnp.arctan2(jnp.sin(t), jnp.cos(t))


def _place(pose, pts):
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack(
        [c * pts[:, 0] - s * pts[:, 1] + pose[0], s * pts[:, 0] + c * pts[:, 1] + pose[1]], -1
    )


class FrontEndState(NamedTuple):
    """Carried state: laser pose (odometry frame), last motion and odometry, local map, its grid
    (and the sharp field's values when the config polishes, else ``None``)."""

    pose: jax.Array
    velocity: jax.Array
    last_odometry: jax.Array
    key_pose: jax.Array
    map_points: jax.Array
    map_mask: jax.Array
    slot: jax.Array
    grid: LikelihoodGrid
    polish: jax.Array | None = None


class FrontEndInputs(NamedTuple):
    """One scan: points (N, 2) in the laser frame, mask (N,), wheel odometry pose (3,)."""

    points: jax.Array
    mask: jax.Array
    odometry: jax.Array


class FrontEndInfo(NamedTuple):
    """Per-scan diagnostics: pose, match score, whether the scan became a keyframe."""

    pose: jax.Array
    score: jax.Array
    keyframe: jax.Array


def init(config: FrontEndConfig, params: CorrelativeParams, first: FrontEndInputs) -> FrontEndState:
    """State after the first scan, which is the first keyframe at the origin."""
    dtype = first.points.dtype
    K, N = config.keyframes, config.beams
    zero = jnp.zeros(3, dtype)
    pts = jnp.zeros((K * N, 2), dtype).at[:N].set(first.points)
    msk = jnp.zeros((K * N,), bool).at[:N].set(first.mask)
    grid, polish = _grids(pts, msk, zero[:2], params, config)
    return FrontEndState(
        zero, zero, first.odometry, zero, pts, msk, jnp.asarray(1, jnp.int32), grid, polish
    )


def step(
    state: FrontEndState, inputs: FrontEndInputs, params: CorrelativeParams, config: FrontEndConfig
):
    """Match one scan against the local map; add it as a keyframe when it moved enough."""
    N = config.beams
    motion = (
        _between(state.last_odometry, inputs.odometry) if config.use_odometry else state.velocity
    )
    prior = _compose(state.pose, motion)
    # correlative_match's steps, with the polish before the score
    g, pts, msk, mc = state.grid, inputs.points, inputs.mask, config.matcher

    def searched():
        search_pose, _ = correlative_search(g, pts, msk, prior, mc, params)
        return refine_pose(g, pts, msk, search_pose, params, mc, prior)

    if config.search_margin is None:
        pose = searched()
    else:  # the prior's basin unless the search is clearly better
        local = refine_pose(g, pts, msk, prior, params, mc, prior)

        def chosen(_):
            p = searched()
            gain = match_score(g, pts, msk, p, mc) - match_score(g, pts, msk, local, mc)
            return jnp.where(gain > config.search_margin, p, local)

        if config.search_gate is None:
            pose = chosen(None)
        else:
            d = local - prior
            near = (jnp.hypot(d[0], d[1]) < config.search_gate[0]) & (
                jnp.abs(_wrap(d[2])) < config.search_gate[1]
            )
            pose = jax.lax.cond(near, lambda _: local, chosen, None)
    if config.polish_scale > 0:
        sharp = LikelihoodGrid(state.polish, state.polish, g.origin)  # no coarse level needed
        pc = dataclasses.replace(mc, refine_iterations=config.polish_iterations)
        pol = refine_pose(sharp, pts, msk, pose, _polish_params(params, config), pc, prior)
        # a polish that travels a cell or more has left the match's basin: keep the match
        ok = jnp.hypot(pol[0] - pose[0], pol[1] - pose[1]) < config.polish_max_shift
        pose = jnp.where(ok, pol, pose)
    score = match_score(g, pts, msk, pose, mc)
    since = _between(state.key_pose, pose)
    key = (jnp.hypot(since[0], since[1]) > config.key_distance) | (
        jnp.abs(since[2]) > config.key_angle
    )

    def add(s):
        start = s.slot * N
        zero = jnp.zeros((), s.slot.dtype)
        pts = jax.lax.dynamic_update_slice(s.map_points, _place(pose, inputs.points), (start, zero))
        msk = jax.lax.dynamic_update_slice(s.map_mask, inputs.mask, (start,))
        grid, polish = _grids(pts, msk, pose[:2], params, config)
        return pts, msk, (s.slot + 1) % config.keyframes, grid, polish, pose

    def keep(s):
        return s.map_points, s.map_mask, s.slot, s.grid, s.polish, s.key_pose

    pts, msk, slot, grid, polish, key_pose = jax.lax.cond(key, add, keep, state)
    new = FrontEndState(
        pose, _between(state.pose, pose), inputs.odometry, key_pose, pts, msk, slot, grid, polish
    )
    return new, FrontEndInfo(pose, score, key)


def run(
    state: FrontEndState, inputs: FrontEndInputs, params: CorrelativeParams, config: FrontEndConfig
):
    """``lax.scan`` of :func:`step` over stacked inputs (a chunk of scans)."""
    return jax.lax.scan(lambda s, x: step(s, x, params, config), state, inputs)


def run_sequence(
    inputs: FrontEndInputs, params: CorrelativeParams, config: FrontEndConfig
) -> FrontEndInfo:
    """A whole sequence in one call: :func:`init` on the first scan, :func:`run` on the rest.
    The info covers every scan, the first included (pose at the origin, score 0, a keyframe)."""
    first = jax.tree.map(lambda v: v[0], inputs)
    state = init(config, params, first)
    _, info = run(state, jax.tree.map(lambda v: v[1:], inputs), params, config)
    return FrontEndInfo(
        jnp.concatenate([jnp.zeros((1, 3), info.pose.dtype), info.pose]),
        jnp.concatenate([jnp.zeros((1,), info.score.dtype), info.score]),
        jnp.concatenate([jnp.ones((1,), bool), info.keyframe]),
    )


# one compilation per front-end configuration and chunk shape, shared by every run in the process
run_chunk = jax.jit(run, static_argnames="config")
init_jit = jax.jit(init, static_argnames="config")


def pad_chunk(X, a: int, C: int):
    """Scans ``a .. a+C`` padded with copies of the last scan (their outputs are dropped)."""
    x = jax.tree.map(lambda v: v[a : a + C], X)
    k = x.points.shape[0]
    if k < C:
        x = jax.tree.map(lambda v: jnp.concatenate([v, jnp.repeat(v[-1:], C - k, 0)]), x)
    return x
