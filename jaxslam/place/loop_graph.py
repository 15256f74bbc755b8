"""Global check of registered loops in a pose graph, and the incremental loop search that follows
the corrected estimate (host-side orchestration on top of :mod:`jaxslam.posegraph`).

**Graph check** (:func:`graph_check`): the registered loops become edges of an SE(2) pose graph
beside the laser-odometry chain (one edge per consecutive scan pair), the graph is solved with a
robust kernel on the loop edges (DCS, Agarwal et al. 2013), and a loop is kept when its residual
in the solution is small (``max_translation`` m, ``max_rotation`` rad). The loops kept are solved
again without the rejected ones and the residuals recomputed, ``rounds`` times. A look-alike
place that registers well still has to agree with every other loop through the whole odometry
chain: a false loop pulls the graph against the true loops around it and is left with a large
residual, where a pairwise test along a run of consistent false matches cannot see it.

**Incremental search** (:func:`incremental_search`): queries are taken in time order in blocks of
``block`` scans; each block's queries are matched (:func:`jaxslam.place.windowed.match_pairs`)
against older scans within ``radius`` of the current estimate, the registered loops (fitness,
RMSE, distance of the registered pose: :mod:`jaxslam.place.verify`, test 2) join the graph, the
graph is solved and the estimate (the solution up to the block, the odometry chain after it)
replaces the old one. The search window therefore follows the corrected trajectory instead of the
raw laser odometry, which drifts by metres within a hundred scans on the shared logs. Then, up to
``repasses`` times, every query's candidates around the corrected estimate that were not matched
before are matched, merged into the rows (a kept row stays) and checked with the rest from that
estimate: a revisit whose window missed the drifting estimate of the first pass is found once
later loops have corrected it, and a pair matched before is matched again when the estimate
has moved its window since (``rematch_translation``, ``rematch_rotation``); a loop of these
passes must also agree with the corrected estimate (``repass_innovation``). On request
(``corridor_edges``) a match that fits as well slid along a corridor (test 2's slide bound)
joins the graph as a **corridor edge**: its heading and its offset across the slide's axis,
not along it (:func:`solve_loop_graph`'s ``axis``); it is never an accepted loop. Measured on
the whole corrected logs in float64 with the laser odometry's turn retry
(:class:`jaxslam.place.verify.OdometryConfig`), five-scan submaps and the fitness over what each
side could see (:class:`jaxslam.place.verify.SearchConfig`), right / accepted loops Intel
329 / 329, ACES 55 / 55, CSAIL 22 / 22 (without rematching 322 / 322, 52 / 52, 21 / 21; with
corridor edges CSAIL 33 / 33, figures at :class:`IncrementalConfig`). The accepted loops are those the final :func:`graph_check` keeps. This is
the loop stage of the 2D SLAM pipeline (:mod:`jaxslam.pipelines.slam`) with scans as keyframes
and the laser odometry as the front end.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from jaxslam.errors import ConfigError
from jaxslam.geometry import between_poses, compose_poses
from jaxslam.place import verify as V
from jaxslam.place.windowed import _wrap, loop_candidates, match_pairs

__all__ = [
    "GraphCheckConfig",
    "GraphCheck",
    "solve_loop_graph",
    "loop_residuals",
    "graph_check",
    "IncrementalConfig",
    "incremental_search",
]


@dataclass(frozen=True)
class GraphCheckConfig:
    """Static configuration of the graph check.

    Attributes:
        odometry_sigma: (x, y, theta) sigma of a laser-odometry edge between consecutive scans
            (m, m, rad): measured on the shared logs, the scan-to-scan odometry's step error
            has median 0.15 m and 0.5-1 degree, with a tail to tens of degrees.
        loop_sigma: (x, y, theta) sigma of a loop edge.
        corridor_sigma: (along, across) translation sigma of a corridor edge (m): a match that
            fits as well slid along its ``slide_axis`` (:class:`jaxslam.place.windowed.PairMatches`)
            measures the heading (``loop_sigma``'s) and the offset across the axis only.
        kernel, kernel_k: robust kernel of the loop edges (:mod:`jaxslam.posegraph.robust`).
        max_translation, max_rotation: residual bound of a kept loop in the solution (m, rad).
        rounds: solve / reject rounds.
    """

    odometry_sigma: tuple[float, float, float] = (0.15, 0.15, math.radians(2.0))
    loop_sigma: tuple[float, float, float] = (0.1, 0.1, math.radians(1.0))
    corridor_sigma: tuple[float, float] = (10.0, 0.1)
    kernel: str = "dcs"
    kernel_k: float = 100.0
    max_translation: float = 0.5
    max_rotation: float = math.radians(5.0)
    rounds: int = 3

    def __post_init__(self):
        if (
            min(self.odometry_sigma) <= 0
            or min(self.loop_sigma) <= 0
            or min(self.corridor_sigma) <= 0
        ):
            raise ConfigError("graph sigmas must be > 0")
        if self.max_translation <= 0 or self.max_rotation <= 0 or self.rounds < 1:
            raise ConfigError("need max_translation > 0, max_rotation > 0, rounds >= 1")


def _capacity(T: int, L: int) -> tuple[int, int]:
    from jaxslam.posegraph import bucket

    return bucket(T), bucket(T - 1 + max(L, 1))


def _loop_info(axis, L: int, config: GraphCheckConfig) -> np.ndarray:
    """(L, 3, 3) information of the loop edges: ``loop_sigma``'s, and where ``axis`` (L,) is
    finite (a corridor edge) the translation's along that direction of the query's frame weighs
    ``corridor_sigma[0]``, across it ``corridor_sigma[1]``."""
    info = np.repeat(np.diag(1.0 / np.square(config.loop_sigma))[None], L, 0)
    if axis is None:
        return info
    axis = np.asarray(axis, float).reshape(L)
    k = np.isfinite(axis)
    c, s = np.cos(axis[k]), np.sin(axis[k])
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)  # columns: along, across
    w = 1.0 / np.square(config.corridor_sigma)
    info[k, :2, :2] = np.einsum("kij,j,klj->kil", R, w, R)
    return info


def solve_loop_graph(
    odometry, init, match, query, relative, config: GraphCheckConfig, capacity=None, axis=None
) -> np.ndarray:
    """Solved poses (T, 3) of the graph: odometry chain ``odometry`` (T, 3) and loop edges
    ``match -> query`` measuring ``relative`` (L, 3) (pose of the query in the match's frame),
    from ``init`` (T, 3); ``init`` when there is no loop. ``capacity``: padded (nodes, edges) so
    that graphs of different sizes share one compiled solver. ``axis`` (L,): corridor edges
    where finite (:func:`_loop_info`)."""
    from jaxslam.posegraph import SolverConfig, optimize_chain

    init = np.asarray(init, float)
    T = init.shape[0]
    match, query = np.asarray(match, int).reshape(-1), np.asarray(query, int).reshape(-1)
    L = match.size
    if L == 0 or T < 2:
        return init
    out = optimize_chain(
        init,
        between_poses(odometry[:-1], odometry[1:]),
        match,
        query,
        relative,
        np.diag(1.0 / np.square(config.odometry_sigma)),
        _loop_info(axis, L, config),
        SolverConfig(kernel=config.kernel, kernel_k=config.kernel_k),
        capacity=capacity or _capacity(T, L),
    )
    return np.asarray(out, float) if np.all(np.isfinite(out)) else init


def loop_residuals(poses, match, query, relative, axis=None) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and |rotation| (rad) residuals of loop edges in the solution ``poses``;
    where ``axis`` (L,) is finite (a corridor edge), the translation's across that direction of
    the query's frame only."""
    err = between_poses(np.asarray(relative, float), between_poses(poses[match], poses[query]))
    err = np.asarray(err).reshape(-1, 3)
    t = np.hypot(err[:, 0], err[:, 1])
    if axis is not None:
        axis = np.asarray(axis, float).reshape(-1)
        k = np.isfinite(axis)
        t[k] = V._across(err[k], axis[k])
    return t, np.abs(_wrap(err[:, 2]))


class GraphCheck(NamedTuple):
    """Result of :func:`graph_check`.

    Attributes:
        kept: (P,) loops with ``ok`` whose residual in the final solution is within bounds.
        poses: (T, 3) the final solution (the odometry where no loop was kept).
        translation, rotation: (P,) residuals in that solution (NaN where not ``ok``).
    """

    kept: np.ndarray
    poses: np.ndarray
    translation: np.ndarray
    rotation: np.ndarray


def graph_check(
    query, match, relative, ok, odometry, config: GraphCheckConfig = GraphCheckConfig(),
    init=None, axis=None,
) -> GraphCheck:  # fmt: skip
    """Keep the loops ``ok`` (P,) that agree with each other through the odometry chain.

    Args:
        query, match: (P,) scan indices; relative: (P, 3) pose of the query in the match's frame.
        ok: (P,) the loops to check (registered); the others are never kept.
        odometry: (T, 3) laser-odometry poses (the chain's edges).
        init: (T, 3) first estimate (default: ``odometry``).
        axis: (P,) corridor edges where finite (:func:`solve_loop_graph`, :func:`loop_residuals`).
    """
    query, match = np.asarray(query, int), np.asarray(match, int)
    relative = np.asarray(relative, float).reshape(-1, 3)
    ok = np.asarray(ok, bool)
    odometry = np.asarray(odometry, float)
    init = odometry if init is None else np.asarray(init, float)
    P = len(query)
    axis = np.full(P, np.nan) if axis is None else np.asarray(axis, float).reshape(P)
    nan = np.full(P, np.nan)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return GraphCheck(np.zeros(P, bool), init, nan, nan.copy())
    cap = _capacity(len(odometry), idx.size)
    use = idx
    for _ in range(config.rounds):
        poses = solve_loop_graph(
            odometry, init, match[use], query[use], relative[use], config, cap, axis[use]
        )
        t, r = loop_residuals(poses, match[idx], query[idx], relative[idx], axis[idx])
        good = (t <= config.max_translation) & (r <= config.max_rotation)
        new = idx[good]
        if np.array_equal(new, use):
            break
        use = new
    kept = np.zeros(P, bool)
    kept[use] = True
    # the last solve was with ``use``: residuals against it (a round that changed ``use`` solved
    # again at its top; the final ``use`` equals the previous when the loop broke)
    tr, rr = nan.copy(), nan.copy()
    tr[idx], rr[idx] = t, r
    return GraphCheck(kept & ok, poses, tr, rr)


@dataclass(frozen=True)
class IncrementalConfig:
    """Static configuration of :func:`incremental_search`.

    Attributes:
        search: candidate selection of the windowed search (``loop``: radius, separation,
            candidates per query, matcher window) and the registration thresholds and pairwise
            consistency (``verify``; its ``loop`` registers the descriptor candidates).
        graph: the graph check, solved after every block and at the end.
        block: queries between two solves.
        windowed: search older scans near the current estimate (off: descriptor candidates
            only).
        pairwise: a registered loop joins the graph only with the pairwise support of
            :func:`jaxslam.place.verify.consistent_loops` (test 3 of :mod:`~jaxslam.place.verify`).
        descriptor_min_constraint: a descriptor candidate registers only when both scans pin
            a translation (:func:`jaxslam.place.verify.scan_constraint` at least this): a
            corridor looks the same from both ends, and Scan Context matches it turned by 180
            degrees, with a fit as good as a true loop's and in runs that agree with each other
            (measured on CSAIL: the false loops the graph kept had constraints 0.12-0.25, the
            true ones 0.41-0.82). The windowed candidates need no such test: their matcher
            window is centred on the estimate's heading.
        repasses: after the pass in time order, at most this many passes over every query
            around the corrected estimate (:func:`incremental_search`); 0: none. Measured on
            the whole corrected logs (float64, before the odometry's turn retry), accepted
            right / accepted with 0 and 3: Intel 158 / 159 -> 241 / 242 (F1 0.36 -> 0.50),
            ACES 13 / 13 -> 24 / 24, CSAIL 10 / 10 -> 16 / 16. Without ``repass_innovation``
            the third pass on Intel added matches slid 2-3 m along a corridor (251 / 254).
        repass_innovation: in those passes a registered loop must agree with the corrected
            estimate's relative pose of its two scans within this distance (m): once a pass of
            loops has corrected the estimate, the right matches agree with it to decimetres
            (measured on the Intel prefix of 200 scans: median 0.07 m, p90 0.5 m) and a match
            slid along a corridor does not (2.7 m). With the odometry's turn retry (before
            the search's heading limit), Intel with 1.5 / 1.25 / 1.0 m: 242 / 246, 235 / 236, 233 / 234 right (1.0 m: ACES 42 / 42,
            CSAIL 14 / 14).
        repass_next: in those passes a query whose nearest candidates were all matched
            before takes the next nearest ones (:func:`loop_candidates`' ``exclude``) instead of
            none. Off: measured on the whole corrected Intel log (float64, before the search's
            heading limit), 269 right of 273 accepted (precision 0.985, F1 0.54) against
            233 / 234: more right loops, and three
            wrong ones from a room the estimate had not yet placed.
        corridor_edges: a windowed match that passes test 2 but for its slide bound (it fits
            as well slid along a corridor) joins the graph as a corridor edge: heading and
            offset across the slide's axis (``graph.corridor_sigma``), with the pairwise
            support (``pairwise``) of a loop or another corridor edge across that axis; the
            graph check keeps it on those residuals. It is never an accepted loop (its two
            scans may lie metres apart along the corridor). Off by default: it helps where
            the revisits pass the other way along corridors and the heading drifts (CSAIL)
            but lowers the precision on the held-out MIT infinite corridor log (below).
        rematch_translation, rematch_rotation: in the repasses a pair matched before is matched
            again when the estimate's relative pose of its two scans has since moved by at
            least this much (m, rad): its matcher window is centred elsewhere now (inf: a pair
            is matched once). Measured on the whole corrected logs (float64, the CLI's
            options), right / accepted, rematching only (the default) / with corridor edges
            (with their pairwise test) / neither: CSAIL 22 / 22 (F1 0.42), 33 / 33 (0.56),
            21 / 21; ACES 55 / 55 (0.80), 56 / 56 (0.81), 52 / 52; Intel 329 / 329 (0.63),
            323 / 325 (precision 0.994), 322 / 322; held out (thresholds not chosen on it),
            MIT infinite corridor 336 / 346 (precision 0.971, F1 0.61), 323 / 347 (0.931),
            325 / 335 (0.970). Corridor edges
            without their pairwise test: CSAIL 30 / 30, Intel 349 / 349, ACES 56 / 56, the
            infinite corridor 224 / 243 (0.922).
        accept_distance: an accepted loop's registered pose puts the two scans at most this far
            apart (m). The graph takes every kept loop within the registration's
            ``max_distance``; the accepted set leaves a margin below the 3 m of a revisit for
            a match slid along a corridor (measured on CSAIL: two kept windowed loops between
            scans 3.6 m apart, registered 2.3-2.4 m apart).
    """

    search: V.SearchConfig = field(default_factory=V.SearchConfig)
    graph: GraphCheckConfig = field(default_factory=GraphCheckConfig)
    block: int = 10
    windowed: bool = True
    pairwise: bool = True
    descriptor_min_constraint: float = 0.3
    accept_distance: float = 2.0
    repasses: int = 3
    repass_innovation: float = 1.0
    repass_next: bool = False
    corridor_edges: bool = False
    rematch_translation: float = 0.5
    rematch_rotation: float = math.radians(5.0)

    def __post_init__(self):
        if self.block < 1 or self.accept_distance <= 0:
            raise ConfigError("need block >= 1 and accept_distance > 0")
        if self.repass_innovation <= 0:
            raise ConfigError(f"repass_innovation must be > 0, got {self.repass_innovation}")
        if self.repasses < 0:
            raise ConfigError(f"repasses must be >= 0, got {self.repasses}")
        if self.rematch_translation <= 0 or self.rematch_rotation <= 0:
            raise ConfigError(
                "rematch_translation and rematch_rotation must be > 0, got "
                f"{self.rematch_translation}, {self.rematch_rotation}"
            )


class IncrementalResult(NamedTuple):
    """One row per query that had a candidate (NumPy).

    Attributes:
        query, match: (Q,) indices; verification: :class:`jaxslam.place.verify.Verification`
            of the rows (``consistent``: kept by the graph check, within ``accept_distance``).
        estimate: (T, 3) the final graph solution (corrected laser odometry).
        pairs_evaluated: pairs matched.
        corridor: (Q,) rows that are corridor edges the graph kept (``corridor_edges``): in
            the estimate, not accepted loops.
    """

    query: np.ndarray
    match: np.ndarray
    verification: V.Verification
    estimate: np.ndarray
    pairs_evaluated: int
    corridor: np.ndarray


def _propagate(est, odometry, start):
    """``est[start:]`` follows the odometry chain from ``est[start - 1]``."""
    if 0 < start < len(est):
        rel = between_poses(odometry[start - 1], odometry[start:])
        est[start:] = compose_poses(est[start - 1], rel)
    return est


class _Rows:
    """Growing per-query rows (host side): the best candidate of each query. ``axis`` is the
    slide axis of a corridor edge, NaN for a loop."""

    _cols = ("q", "m", "rel", "score", "fit", "rmse", "axis", "reg")

    def __init__(self):
        for c in self._cols:
            setattr(self, c, [])

    def add(self, *values):
        for c, v in zip(self._cols, values, strict=True):
            getattr(self, c).append(v)

    def arrays(self):
        return (
            np.asarray(self.q, int), np.asarray(self.m, int),
            np.asarray(self.rel, float).reshape(-1, 3), np.asarray(self.score, float),
            np.asarray(self.fit, float), np.asarray(self.rmse, float),
            np.asarray(self.axis, float), np.asarray(self.reg, bool),
        )  # fmt: skip


def _best_rows(pairs, res, reg, rows: _Rows, corridor=None):
    """Append the best candidate of each query of ``pairs``: registered loops first, then
    corridor edges (``corridor`` (P,)), then the rest, each by score."""
    corridor = np.zeros(len(pairs), bool) if corridor is None else corridor & ~reg
    for q in np.unique(pairs[:, 0]):
        k = np.flatnonzero(pairs[:, 0] == q)
        pick = k[reg[k]] if reg[k].any() else k[corridor[k]] if corridor[k].any() else k
        b = pick[np.argmax(res.score[pick])]
        fit = min(res.fitness[b], res.fitness_back[b])
        axis = res.slide_axis[b] if corridor[b] else np.nan
        rows.add(
            q, pairs[b, 1], res.relative[b], res.score[b], fit, res.rmse[b], axis,
            reg[b] or corridor[b],
        )  # fmt: skip


def _level(axis, reg):
    """2: a registered loop, 1: a corridor edge, 0: neither."""
    return np.where(reg, np.where(np.isfinite(axis), 1, 2), 0)


def _merge_rows(old, kept, new):
    """Per-query rows ``(q, m, rel, score, fit, rmse, axis, reg)`` of a later pass merged into
    the earlier ones: a kept loop stays, a kept corridor edge gives way to a new registered
    loop; a row not kept gives way to a new row of its level (loop, corridor edge, neither) or
    above. Returns the rows in query order and their ``kept``."""
    at = {int(v): k for k, v in enumerate(old[0])}
    keep_old = np.ones(len(old[0]), bool)
    take_new = np.zeros(len(new[0]), bool)
    lo, ln = _level(old[-2], old[-1]), _level(new[-2], new[-1])
    for k, v in enumerate(new[0]):
        j = at.get(int(v))
        if j is None or (ln[k] >= lo[j] if not kept[j] else lo[j] == 1 and ln[k] == 2):
            take_new[k] = True
            if j is not None:
                keep_old[j] = False
    cols = [np.concatenate([o[keep_old], n[take_new]]) for o, n in zip(old, new, strict=True)]
    kept = np.concatenate([kept[keep_old], np.zeros(int(take_new.sum()), bool)])
    order = np.argsort(cols[0], kind="stable")
    return tuple(c[order] for c in cols), kept[order]


def _settled(done, est, translation: float, rotation: float) -> set[tuple[int, int]]:
    """The pairs of ``done`` (``(query, match) -> relative pose of the two in the estimate when
    they were matched``) whose relative pose in ``est`` is within ``translation`` (m) and
    ``rotation`` (rad) of that: their matcher window would be the same again."""
    if not done:
        return set()
    keys = list(done)
    k = np.asarray(keys, int)
    d = between_poses(np.stack([done[p] for p in keys]), between_poses(est[k[:, 1]], est[k[:, 0]]))
    same = (np.hypot(d[:, 0], d[:, 1]) < translation) & (np.abs(_wrap(d[:, 2])) < rotation)
    return {p for p, ok in zip(keys, same, strict=True) if ok}


def incremental_search(
    points, mask, odometry, config: IncrementalConfig = IncrementalConfig(), descriptor=None
) -> IncrementalResult:
    """Loop search in time order around the graph-corrected estimate (module doc).

    Args:
        points, mask: (T, N, 2) laser-frame points and (T, N) validity.
        odometry: (T, 3) laser-odometry poses.
        descriptor: optional ``(query (D,), match (D,), yaw (D,))`` place-recognition candidates
            (Scan Context): registered from ``(0, 0, yaw)`` with ``config.search.verify.loop``
            and merged with the windowed candidates of their query.
    """
    odometry = np.asarray(odometry, float)
    points = np.asarray(points)
    mask = np.asarray(mask, bool)
    T = odometry.shape[0]
    loop, vcfg, gcfg = config.search.loop, config.search.verify, config.graph
    dt = np.dtype(jnp.asarray(np.zeros(1, points.dtype)).dtype)
    params = V._params(dt, vcfg)
    tried = 0
    dq = np.zeros(0, int)
    if descriptor is not None:
        dq, dm, yaw = (np.asarray(a).reshape(-1) for a in descriptor)
        dpairs = np.stack([dq.astype(int), dm.astype(int)], -1)
        priors = np.stack([np.zeros(dq.size), np.zeros(dq.size), yaw.astype(float)], -1)
        # one scan, no submap: the registration does not depend on the estimate
        dres = match_pairs(dpairs, odometry, points, mask, params, vcfg.loop, priors=priors)
        c = V.scan_constraint(points, mask)
        pinned = np.minimum(c[dpairs[:, 0]], c[dpairs[:, 1]]) >= config.descriptor_min_constraint
        tried += dq.size

    def supported(q, m, rel, axis, reg):
        """Registered loops and corridor edges with the pairwise support (when asked): a loop
        from another loop, a corridor edge from a loop or another corridor edge, across its
        axis."""
        corr = reg & np.isfinite(axis)
        full = reg & ~corr
        if config.pairwise:
            full = full & V.consistent_loops(q, m, rel, full, est, vcfg)
            if corr.any():
                corr = corr & V.consistent_loops(q, m, rel, reg, est, vcfg, axis=axis)
        return full | corr

    def corridor_rows(res, full, pairs=None):
        """Test 2 passed but for the slide bound; with ``pairs`` (a repass), the offset across
        the slide's axis agreeing with the estimate (``repass_innovation``)."""
        if not config.corridor_edges:
            return np.zeros(len(full), bool)
        ok = V._registered(res, vcfg, slide=False) & ~full
        if pairs is not None:
            across = loop_residuals(est, pairs[:, 1], pairs[:, 0], res.relative, res.slide_axis)
            ok &= across[0] <= config.repass_innovation
        return ok

    est = odometry.copy()
    rows = _Rows()
    kept = seen = np.zeros(0, bool)
    cap = _capacity(T, T)
    # windowed pairs matched, with the estimate's relative pose of the pair at the time
    done: dict[tuple[int, int], np.ndarray] = {}

    def record(pairs):
        for (qq, mm), rp in zip(
            pairs, between_poses(est[pairs[:, 1]], est[pairs[:, 0]]), strict=True
        ):
            done[(int(qq), int(mm))] = rp

    for a in range(loop.min_separation, T, config.block):
        e = min(a + config.block, T)
        qs = np.arange(a, e)
        before = len(rows.q)
        pairs = loop_candidates(est, qs, loop) if config.windowed else []
        pairs = np.asarray(pairs, int).reshape(-1, 2)
        pin = np.ones(len(pairs), bool)
        windowed = np.ones(len(pairs), bool)
        if len(pairs):
            res = match_pairs(pairs, est, points, mask, params, loop)
            tried += len(pairs)
            record(pairs)
        else:
            res = None
        if dq.size:
            sel = np.flatnonzero((dq >= a) & (dq < e))
            if sel.size:
                sub = type(dres)(*(v[sel] for v in dres))
                pin = np.concatenate([np.ones(len(pairs), bool), pinned[sel]])
                windowed = np.concatenate([windowed, np.zeros(sel.size, bool)])
                pairs = np.concatenate([pairs, dpairs[sel]])
                res = (
                    sub
                    if res is None
                    else type(sub)(*(np.concatenate([u, v]) for u, v in zip(res, sub, strict=True)))
                )
        if res is None or not len(pairs):
            continue
        full = V._registered(res, vcfg) & pin
        _best_rows(pairs, res, full, rows, corridor_rows(res, full) & windowed)
        q, m, rel, *_, axis, reg = rows.arrays()
        grow = np.zeros(len(q) - before, bool)
        kept, seen = np.concatenate([kept, grow]), np.concatenate([seen, grow])
        ok = supported(q, m, rel, axis, reg)
        if not (ok & ~seen).any():
            continue
        seen = seen | ok
        use = np.flatnonzero(kept | ok)
        sol = solve_loop_graph(
            odometry[:e], est[:e], m[use], q[use], rel[use], gcfg, cap, axis[use]
        )
        t, r = loop_residuals(sol, m[use], q[use], rel[use], axis[use])
        good = use[(t <= gcfg.max_translation) & (r <= gcfg.max_rotation)]
        kept = np.zeros(len(q), bool)
        kept[good] = True
        if good.size and good.size < use.size:
            sol = solve_loop_graph(
                odometry[:e], est[:e], m[good], q[good], rel[good], gcfg, cap, axis[good]
            )
        if good.size:
            est[:e] = sol
            est = _propagate(est, odometry, e)
    cols = rows.arrays()
    if kept.any():  # the kept loops in the final solution
        chk = graph_check(*cols[:3], kept, odometry, gcfg, init=est, axis=cols[-2])
        kept, est = chk.kept, chk.poses
    for _ in range(config.repasses if config.windowed else 0):
        qs = np.arange(loop.min_separation, T)
        skip = _settled(done, est, config.rematch_translation, config.rematch_rotation)
        if config.repass_next:
            pairs = loop_candidates(est, qs, loop, exclude=skip)
        else:
            pairs = [p for p in loop_candidates(est, qs, loop) if p not in skip]
        if not pairs:
            break
        pairs = np.asarray(pairs, int).reshape(-1, 2)
        record(pairs)
        res = match_pairs(pairs, est, points, mask, params, loop)
        tried += len(pairs)
        # the registered pose against the corrected estimate's, as a loop's residual (a
        # corridor edge's: across its axis, in corridor_rows)
        agree = loop_residuals(est, pairs[:, 1], pairs[:, 0], res.relative)[0] <= (
            config.repass_innovation
        )
        full = V._registered(res, vcfg) & agree
        new = _Rows()
        _best_rows(pairs, res, full, new, corridor_rows(res, full, pairs))
        cols, kept = _merge_rows(cols, kept, new.arrays())
        q, m, rel, *_, axis, reg = cols
        ok = supported(q, m, rel, axis, reg) | kept
        chk = graph_check(q, m, rel, ok, odometry, gcfg, init=est, axis=axis)
        kept, est = chk.kept, chk.poses
    q, m, rel, score, fit, rmse, axis, reg = cols
    corridor = np.isfinite(axis)
    loops = kept & ~corridor & (np.hypot(rel[:, 0], rel[:, 1]) <= config.accept_distance)
    ver = V.Verification(rel, score, fit, rmse, reg & ~corridor, loops)
    return IncrementalResult(q, m, ver, est, tried, kept & corridor)
