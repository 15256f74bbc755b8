"""Loop verification: registration against the reference poses, a wrong candidate rejected, the
pairwise consistency, the graph check on a constructed case (planted false loops rejected, true
ones kept), the accepted-set metrics by hand, and precision of accepted loops on two shared logs."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from sklearn.metrics import precision_score, recall_score

from jaxslam.errors import ConfigError
from jaxslam.io.carmen import read_carmen, scans_to_points
from jaxslam.place import evaluate as E
from jaxslam.place import loop_graph as LG
from jaxslam.place import verify as V


def test_compose_between_inverse():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(20, 3))
    b = rng.normal(size=(20, 3))
    np.testing.assert_allclose(V.compose(a, V.between(a, b))[:, :2], b[:, :2], atol=1e-12)
    d = V.compose(a, V.between(a, b))[:, 2] - b[:, 2]
    np.testing.assert_allclose(np.sin(d), 0, atol=1e-12)


def test_consistency_by_hand():
    """Loops of nearby queries that agree through the odometry chains support each other; a
    loop whose pose is off by 1 m, or that has no neighbour, is rejected."""
    rng = np.random.default_rng(1)
    odo = np.cumsum(np.c_[np.full(60, 0.5), rng.normal(0, 0.05, (60, 2))], 0)
    world = V.compose(odo, np.zeros(3))  # the true poses: here the odometry itself
    q = np.array([50, 52, 54, 40])
    m = np.array([5, 6, 8, 30])
    rel = V.between(world[m], world[q])
    rel[2] = V.compose(rel[2], [1.0, 0.0, 0.0])  # the third loop is wrong by 1 m
    ok = np.ones(4, bool)
    cfg = V.VerifyConfig(consistency_window=4)
    got = V.consistent_loops(q, m, rel, ok, odo, cfg)
    # 50 and 52 agree; 54 is wrong; 40 has no query within 4 scans
    np.testing.assert_array_equal(got, [True, True, False, False])
    assert not V.consistent_loops(q, m, rel, np.array([1, 0, 1, 1], bool), odo, cfg).any()
    # the third as a corridor edge along its query's x axis: the 1 m along x is not compared
    # (50 and 52 still support it), 1 m across would be
    axis = np.array([np.nan, np.nan, 0.0, np.nan])
    got = V.consistent_loops(q, m, rel, ok, odo, cfg, axis=axis)
    np.testing.assert_array_equal(got, [True, True, True, False])
    rel[2] = V.compose(V.between(world[m[2:3]], world[q[2:3]]), [[0.0, 1.0, 0.0]])[0]
    got = V.consistent_loops(q, m, rel, ok, odo, cfg, axis=axis)
    np.testing.assert_array_equal(got, [True, True, False, False])


def _square_run(seed=0):
    """Three laps of a 10 m square (the reference), laser-odometry-like noise on each step."""
    rng = np.random.default_rng(seed)
    side, step = 10.0, 0.5
    n = int(4 * side / step)
    gt = []
    x, y, th = 0.0, 0.0, 0.0
    for _lap in range(3):
        for k in range(n):
            gt.append((x, y, th))
            x, y = x + step * np.cos(th), y + step * np.sin(th)
            if (k + 1) % int(side / step) == 0:
                th += np.pi / 2
    gt = np.array(gt)
    steps = V.between(gt[:-1], gt[1:])
    noisy = steps + np.c_[rng.normal(0, 0.05, (len(steps), 2)), rng.normal(0, 0.01, len(steps))]
    odo = np.zeros_like(gt)
    for t in range(len(steps)):
        odo[t + 1] = V.compose(odo[t], noisy[t])
    return gt, odo, n


def test_graph_check_rejects_planted_false_run():
    """True loops (later laps against the first) are kept; a run of planted false loops that
    agree with each other (a look-alike: the same 5 m offset for all) passes the pairwise test
    but not the graph check; a single false loop is rejected too."""
    gt, odo, n = _square_run()
    q_true = np.arange(n + 5, 3 * n, 4)
    m_true = q_true % n
    q_false = np.arange(n + 21, n + 30, 2)
    m_false = (q_false + 10) % n  # 5 m further along the first lap
    q = np.r_[q_true, q_false, [2 * n + 50]]
    m = np.r_[m_true, m_false, [30]]
    rel = V.between(gt[m], gt[q])
    # the false loops claim the query is where the true one is (rel of the true place)
    rel[len(q_true) : len(q_true) + len(q_false)] = V.between(gt[q_false % n], gt[q_false])
    rel[-1] = V.compose(V.between(gt[[30]], gt[[2 * n + 50]]), [[4.0, 0.0, 1.5]])[0]
    ok = np.ones(len(q), bool)
    truth = np.r_[np.ones(len(q_true), bool), np.zeros(len(q_false) + 1, bool)]
    pair = V.consistent_loops(q, m, rel, ok, odo, V.VerifyConfig(consistency_window=4))
    assert pair[len(q_true) : len(q_true) + len(q_false)].all()  # the run fools the pairwise test
    # the graph's odometry sigmas are those of the planted noise
    cfg = LG.GraphCheckConfig(odometry_sigma=(0.05, 0.05, 0.01))
    chk = LG.graph_check(q, m, rel, ok, odo, cfg)
    np.testing.assert_array_equal(chk.kept, truth)
    # the false loops are left far from the solution; the true ones close to it
    assert (chk.translation[~truth] > 2.0).all() and (chk.translation[truth] < 0.3).all()
    # the same loops without the graph check's rejection (a plain solve) keep every false one
    plain = LG.graph_check(q, m, rel, ok, odo, replace(cfg, max_translation=1e3, max_rotation=10.0))
    assert plain.kept.all()


def test_merge_rows_of_a_later_pass_by_hand():
    """A later pass's rows: a kept loop stays, a registered row replaces an unkept one, any row
    replaces an unregistered one, an unregistered row never replaces a registered one, a new
    query joins in query order; ``kept`` follows its rows (new rows are not kept). A kept
    corridor edge (finite axis) gives way to a registered loop only, an unkept one to a
    corridor edge too."""
    from jaxslam.place.loop_graph import IncrementalConfig, _merge_rows

    def rows(q, m, reg, axis=None):
        n = len(q)
        rel = np.c_[np.asarray(m, float), np.zeros(n), np.zeros(n)]  # dx = match: traceable
        axis = np.full(n, np.nan) if axis is None else np.asarray(axis, float)
        return (np.asarray(q), np.asarray(m), rel, np.asarray(m) / 10.0, np.full(n, 0.5),
                np.full(n, 0.05), axis, np.asarray(reg, bool))  # fmt: skip

    # queries 60 (kept), 61 (registered, not kept), 62 (unregistered), 63 (registered)
    old = rows([60, 61, 62, 63], [1, 2, 3, 4], [True, True, False, True])
    kept = np.array([True, False, False, False])
    # new rows: 60 registered, 61 registered, 62 unregistered, 63 unregistered, 55 new
    new = rows([55, 60, 61, 62, 63], [9, 10, 11, 12, 13], [False, True, True, False, False])
    (q, m, rel, score, fit, rmse, axis, reg), k = _merge_rows(old, kept, new)
    assert q.tolist() == [55, 60, 61, 62, 63]
    assert m.tolist() == [9, 1, 11, 12, 4]
    assert reg.tolist() == [False, True, True, False, True]
    assert k.tolist() == [False, True, False, False, False]
    np.testing.assert_array_equal(rel[:, 0], m)  # every column moved with its row
    np.testing.assert_array_equal(score, m / 10.0)
    assert rel.shape == (5, 3) and q.dtype.kind == "i" and reg.dtype == bool
    assert np.isnan(axis).all()
    # corridor edges: 70 kept, 71 kept, 72 not kept, 73 a kept loop
    nan = np.nan
    old = rows([70, 71, 72, 73], [1, 2, 3, 4], [True] * 4, [0.5, 0.5, 0.5, nan])
    kept = np.array([True, True, False, True])
    # new: 70 a loop, 71 a corridor edge, 72 a corridor edge, 73 a corridor edge
    new = rows([70, 71, 72, 73], [10, 11, 12, 13], [True] * 4, [nan, 1.0, 1.0, 1.0])
    (q, m, rel, score, fit, rmse, axis, reg), k = _merge_rows(old, kept, new)
    assert m.tolist() == [10, 2, 12, 4]
    np.testing.assert_array_equal(axis, [nan, 0.5, 1.0, nan])
    assert k.tolist() == [False, True, False, True]
    with pytest.raises(ConfigError, match="repasses"):
        IncrementalConfig(repasses=-1)
    with pytest.raises(ConfigError, match="rematch"):
        IncrementalConfig(rematch_translation=0.0)


def test_corridor_edge_pulls_across_its_axis_and_heading_only():
    """A straight chain along x (laser frame = world frame), closed by one edge 60 -> 0 whose
    measurement is the chain's with an offset in the query's frame. As a full loop edge the
    solution satisfies it. As a corridor edge along x (10 m sigma along) it satisfies the
    heading and the offset across x, and leaves the 3 m along x unpulled; with the axis along
    y, x is pulled and y is not. Residuals by hand: the across component only."""
    T = 61
    odo = np.c_[np.arange(T) * 0.5, np.zeros(T), np.zeros(T)]
    true = V.between(odo[[0]], odo[[T - 1]])[0]
    cfg = LG.GraphCheckConfig()
    i, j = np.array([0]), np.array([T - 1])

    def solve_and_split(offset, axis):
        meas = V.compose(true, offset)[None]
        sol = LG.solve_loop_graph(odo, odo, i, j, meas, cfg, axis=axis)
        # the edge's error in the measurement's frame, and its turn
        err = V.between(meas, V.between(sol[i], sol[j]))[0]
        return err, LG.loop_residuals(sol, i, j, meas, axis)

    turned = [3.0, 0.4, np.radians(2.0)]
    err, (t, r) = solve_and_split(turned, None)
    assert np.hypot(err[0], err[1]) < 0.05 and r[0] < np.radians(0.1)
    err, (t, r) = solve_and_split(turned, np.array([0.0]))
    assert abs(err[1]) < 0.01 and r[0] < np.radians(0.1)  # across and heading: held
    assert abs(err[0]) > 2.9  # along: free
    assert t[0] == pytest.approx(abs(err[1]), abs=1e-12)
    err, (t, r) = solve_and_split([3.0, 0.4, 0.0], np.array([np.pi / 2]))
    assert abs(err[0]) < 0.05 and abs(err[1]) > 0.35  # x is across now, y along
    assert t[0] == pytest.approx(abs(err[0]), abs=1e-12)
    # residuals of the edge in the chain itself (no solve)
    meas = V.compose(true, turned)[None]
    t_full, r = LG.loop_residuals(odo, i, j, meas)
    t_ax, _ = LG.loop_residuals(odo, i, j, meas, np.array([0.0]))
    e = V.between(meas, V.between(odo[i], odo[j]))[0]
    assert t_full[0] == pytest.approx(np.hypot(3.0, 0.4), abs=1e-9)
    assert t_ax[0] == pytest.approx(abs(e[1]), abs=1e-12) and t_ax[0] < t_full[0] / 5
    assert r[0] == pytest.approx(np.radians(2.0))


def test_settled_pairs_by_hand():
    """A matched pair is settled while the estimate's relative pose of its two scans stays
    within the rematch bounds of the one it was matched from."""
    from jaxslam.place.loop_graph import _settled

    est = np.zeros((10, 3))
    est[:, 0] = np.arange(10.0)
    done = {(9, 0): V.between(est[[0]], est[[9]])[0], (8, 1): V.between(est[[1]], est[[8]])[0],
            (7, 2): V.between(est[[2]], est[[7]])[0]}  # fmt: skip
    moved = est.copy()
    moved[8] += [0.6, 0.0, 0.0]  # (8, 1) moved 0.6 m
    moved[7] += [0.0, 0.0, np.radians(6.0)]  # (7, 2) turned 6 degrees
    assert _settled(done, est, 0.5, np.radians(5.0)) == set(done)
    assert _settled(done, moved, 0.5, np.radians(5.0)) == {(9, 0)}
    assert _settled(done, moved, 1.0, np.radians(10.0)) == set(done)
    assert _settled({}, est, 0.5, 0.1) == set()


def test_accepted_metrics_by_hand():
    poses = np.zeros((10, 3))
    poses[:, 0] = [0, 1, 2, 3, 4, 5, 0.5, 1.5, 9, 2.2]
    q = np.array([6, 7, 8, 9])
    m = np.array([0, 4, 3, 2])
    acc = np.array([True, True, False, True])
    r = E.accepted_loop_metrics(q, m, acc, poses, 1.0, 2)
    right = np.abs(poses[q, 0] - poses[m, 0]) < 1.0  # [T, F, F, T]
    assert r.precision == pytest.approx(precision_score(right, acc))
    # recall over queries with a revisit: 6 (0, 1), 7 (1, 2), 9 (2, 3...; j < 7), 8: none
    assert r.queries_with_revisit == 3
    assert r.recall == pytest.approx(2 / 3)
    # over the rows, sklearn's recall would count query 8's (absent) revisit as none as well
    assert recall_score(right, acc) == pytest.approx(1.0)
    assert r.f1 == pytest.approx(2 * r.precision * r.recall / (r.precision + r.recall))
    assert (r.accepted, r.correct) == (3, 2)


@pytest.fixture(scope="module")
def aces(data_file):
    log = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=120)
    pts, mask = scans_to_points(log, max_range=20.0)
    return log, pts, mask


def test_registration_against_reference_and_wrong_candidate(aces):
    """A true candidate registers to the reference relative pose (cm); a candidate 15 m away by
    the reference poses fails the fitness test."""
    log, pts, mask = aces
    g = log.poses
    d = np.linalg.norm(g[:, None, :2] - g[None, :, :2], axis=-1)
    # the prefix has no revisit: consecutive scans (1 m apart, off a corridor: along one the
    # translation is not observable) are the true pairs, the reference heading of the query
    # relative to the match, off by a few degrees, the prior (as Scan Context gives one)
    q = np.array([71, 91, 100, 100])
    m = np.array([70, 90, 99, 10])
    assert (V.scan_constraint(pts[q[:3]], mask[q[:3]]) > 0.4).all()
    assert d[100, 10] > 15.0
    gt = V.between(g[m], g[q])
    priors = np.c_[np.zeros((4, 2)), gt[:, 2] + np.radians([4.0, -4.0, 3.0, 0.0])]
    # the fitness over what each side could see (the search's registration): a scan 1 m
    # ahead does not see the part of the place behind it that the other saw
    base = V.VerifyConfig()
    cfg = replace(base, loop=replace(base.loop, visible_fitness=True))
    ver = V.verify_loops(q, m, priors, pts, mask, g, cfg)  # odometry = reference: test 3 off below
    # within 10 cm and 1 degree of the reference (itself a SLAM solution, good to a few cm)
    np.testing.assert_allclose(ver.relative[:3, :2], gt[:3, :2], atol=0.1)
    np.testing.assert_allclose(ver.relative[:3, 2], gt[:3, 2], atol=np.radians(1.0))
    assert ver.registered[:3].all() and (ver.fitness[:3] > ver.fitness[3] + 0.5).all()
    assert not ver.registered[3] and ver.fitness[3] < 0.35
    # over all points the same registration (the default for one-scan candidates) counts
    # the scans' unshared halves against them: 71 -> 70 falls below min_fitness (measured
    # 0.48 against 0.82)
    plain = V.verify_loops(q, m, priors, pts, mask, g)
    np.testing.assert_allclose(plain.relative, ver.relative)
    assert plain.fitness[0] < base.min_fitness <= ver.fitness[0] and not plain.registered[0]


def test_laser_odometry_finds_a_turn_past_its_window(data_file):
    """A step that turns by 78 degrees, past the matcher's +-50-degree window (the corrected
    logs turn by up to 80 degrees between scans), is found by the retry windows: the scan is a
    real ACES scan seen again from a pose turned by 78 degrees and shifted by (0.3, -0.2) m."""
    log = read_carmen(data_file("lidar", "carmen2d", "aces-corrected.log.gz"), max_scans=4)
    pts, mask = scans_to_points(log, max_range=80.0)
    cfg = V.OdometryConfig()
    turn = np.radians(78.0)
    assert cfg.matcher.angular_window < turn - np.radians(20.0)
    step = np.array([0.3, -0.2, turn])
    c, s = np.cos(turn), np.sin(turn)
    # points of scan 3 in a frame at ``step`` (in scan 3's frame): R^T (p - t)
    seen = (pts[3] - step[:2]) @ np.array([[c, -s], [s, c]])
    poses, score = V.laser_odometry(np.stack([pts[3], seen]), np.stack([mask[3], mask[3]]), cfg)
    # the weak motion prior pulls the translation toward the previous step's (zero): measured
    # (0.235, -0.165)
    np.testing.assert_allclose(poses[1, :2], step[:2], atol=0.1)
    assert abs(poses[1, 2] - turn) < np.radians(1.0) and score[0] > cfg.retry_score
    with pytest.raises(ConfigError, match="retry_turn"):
        V.OdometryConfig(retry_turn=0.0)


def _read(out):
    import csv
    import json

    with open(out / "loops.csv") as fh:
        rows = list(csv.DictReader(fh))
    return rows, json.loads((out / "summary.json").read_text())


def _check_rows(rows, summ, poses, gt_dist):
    """Columns, dx/dy/dtheta only on accepted rows, and the summary's figures by hand."""
    assert list(rows[0]) == ["query", "match", "score", "yaw_rad", "accepted", "dx", "dy", "dtheta"]
    acc = np.array([r["accepted"] == "1" for r in rows])
    assert all((r["dx"] != "") == a for r, a in zip(rows, acc, strict=True))
    q = np.array([int(r["query"]) for r in rows])
    m = np.array([int(r["match"]) for r in rows])
    d = np.linalg.norm(poses[q, :2] - poses[m, :2], axis=1)
    right = acc & (d < gt_dist)
    assert summ["accepted"] == acc.sum() and summ["accepted_correct"] == right.sum()
    if acc.any():
        assert summ["precision"] == pytest.approx(right.sum() / acc.sum())
        # the verified pose of every accepted row is in the csv (a row "right" by the 3 m rule
        # may still carry a wrong pose: measured, corridor loops 2.4 m off along the corridor on
        # Intel, and turned by 180 degrees on FR079)
        rel = np.array([[float(r[k] or "nan") for k in ("dx", "dy", "dtheta")] for r in rows])
        assert np.isfinite(rel[acc]).all() and np.isnan(rel[~acc]).all()
    return acc, right


@pytest.mark.slow
def test_loops_search_cli(tmp_path, data_file):
    """``--method search`` (verification on by default) on an Intel prefix with revisits."""
    from jaxslam.cli.main import main

    path = data_file("lidar", "carmen2d", "intel-corrected.log.gz")
    out = tmp_path / "search"
    args = ["loops", "intel", "--method", "search", "--out", str(out), "--max-scans", "150"]
    assert main(args) == 0
    rows, summ = _read(out)
    poses = read_carmen(path, max_scans=150).poses
    assert summ["verified"] is True and summ["method"] == "search"
    # candidates of any heading, each against a 5-scan submap, fitness over what each side saw
    assert summ["search_max_turn_deg"] == pytest.approx(180.0)
    assert summ["search_submap_scans"] == 5 and summ["search_visible_fitness"] is True
    assert summ["queries_with_revisit"] == E.revisit_mask(poses, 3.0, 50).sum()
    acc, right = _check_rows(rows, summ, poses, 3.0)
    assert np.all(
        np.array([int(r["match"]) for r in rows]) < np.array([int(r["query"]) for r in rows]) - 50
    )
    # measured: 46 accepted, all right (56 queries have a revisit: recall 0.82, F1 0.90;
    # without the repasses' rematching 33, F1 0.74; with one-scan submaps, the plain fitness
    # and candidates facing within 120 degrees, 43, F1 0.87, where the whole log gives
    # 251 / 253 against 329 / 329; before the graph-corrected estimate and the Scan Context
    # seeds, 2)
    assert summ["precision"] == 1.0 and right.sum() >= 20


@pytest.fixture(scope="module")
def prefix_log(data_file):
    """``(log, laser odometry)`` of a shared log's prefix, the odometry computed once per log."""
    cache = {}

    def get(name, scans):
        if (name, scans) not in cache:
            path = data_file("lidar", "carmen2d", f"{name}-corrected.log.gz")
            log = read_carmen(path, max_scans=scans)
            pts, mask = scans_to_points(log, max_range=80.0)
            cache[name, scans] = (log, V.laser_odometry(pts, mask)[0])
        return cache[name, scans]

    return get


@pytest.mark.slow
@pytest.mark.parametrize(
    "name,scans,method,min_right", [("intel", 200, "search", 20), ("aces", 440, "scancontext", 5)]
)
def test_accepted_loop_precision(prefix_log, name, scans, method, min_right):
    """Precision of the accepted (registered, pairwise-consistent, graph-checked) loops on an
    Intel prefix (the search) and the whole ACES log (Scan Context, verified), with a floor on
    the right ones (accepting nothing fails). Measured here: Intel 200 scans 89 of 89 right
    (87 / 87 without the repasses' rematching), ACES 13 of 13; whole logs (README, float64, 3
    repasses): search 329 of 329 right on Intel, 55 of 55 on ACES, 22 of 22 on CSAIL;
    verified Scan Context 45 / 13 / 8, all right. The registered candidates alone:
    0.33-0.74.
    ACES and CSAIL have their revisits after scan 300, so no shorter prefix tests them."""
    from jaxslam.place import loops as LP

    log, odo = prefix_log(name, scans)
    res = LP.detect_loops(log, LP.LoopOptions(method=method, verify=True), odometry=odo)
    r = res.metrics
    right = np.linalg.norm(log.poses[res.query, :2] - log.poses[res.match, :2], axis=1) < 3.0
    assert r.precision == pytest.approx(right[res.accepted].mean())
    assert r.precision >= 0.99 and r.correct >= min_right
    # every accepted row carries its verified pose, within the 3 m of a loop
    assert np.isfinite(res.relative[res.accepted]).all()
    assert (np.hypot(*res.relative[res.accepted, :2].T) <= 2.5).all()
