"""g2o / TORO reader and writer: against GTSAM's own readers, round trips, malformed input."""

from __future__ import annotations

import numpy as np
import pytest

from jaxslam.errors import DataFormatError
from jaxslam.io.g2o import load_posegraph, read_g2o, sym_to_upper, upper_to_sym, write_g2o

gtsam = pytest.importorskip("gtsam")


def _gtsam_poses2(values, ids):
    return np.array(
        [
            [values.atPose2(int(k)).x(), values.atPose2(int(k)).y(), values.atPose2(int(k)).theta()]
            for k in ids
        ]
    )


@pytest.mark.parametrize(
    "rel",
    [
        "gtsam/noisyToyGraph.txt",
        "se-sync/MIT.g2o",
        "dpgo/kitti_06.g2o",  # edge-only: chained initial values
        "se-sync/CSAIL.g2o",  # edge-only
        "gtsam/w100.graph",  # TORO EDGE2/VERTEX2 + EQUIV
    ],
)
def test_2d_matches_gtsam_reader(data_file, rel):
    path = data_file("posegraph", *rel.split("/"))
    d = read_g2o(path)
    if rel.endswith(".graph"):
        fg, vals = gtsam.load2D(str(path))
    else:
        fg, vals = gtsam.readG2o(str(path), False)
    assert d.dim == 2 and d.num_edges == fg.size() and d.num_poses == vals.size()
    np.testing.assert_allclose(d.poses[:, :2], _gtsam_poses2(vals, d.ids)[:, :2], atol=1e-9)
    dth = np.angle(np.exp(1j * (d.poses[:, 2] - _gtsam_poses2(vals, d.ids)[:, 2])))
    assert np.max(np.abs(dth)) < 1e-9
    # information of every edge equals GTSAM's noise model (R^T R)
    for e in range(0, d.num_edges, max(1, d.num_edges // 50)):
        f = fg.at(e)
        R = f.noiseModel().R()
        keys = f.keys()
        assert (d.ids[d.edge_i[e]], d.ids[d.edge_j[e]]) == (keys[0], keys[1])
        np.testing.assert_allclose(d.edge_info[e], R.T @ R, rtol=1e-9, atol=1e-9)
    if rel.endswith("w100.graph"):
        assert d.skipped == {"EQUIV": 40}
    assert d.has_vertices == (rel not in ("dpgo/kitti_06.g2o", "se-sync/CSAIL.g2o"))


def test_3d_matches_gtsam_reader_with_reordered_information(data_file):
    path = data_file("posegraph", "se-sync", "smallGrid3D.g2o")
    d = read_g2o(path)
    fg, vals = gtsam.readG2o(str(path), True)
    assert d.dim == 3 and d.num_edges == fg.size() and d.num_poses == vals.size()
    perm = np.array([3, 4, 5, 0, 1, 2])  # gtsam (R, t) -> ours (t, R)
    for e in range(d.num_edges):
        R = fg.at(e).noiseModel().R()
        info_g = (R.T @ R)[np.ix_(perm, perm)]
        np.testing.assert_allclose(d.edge_info[e], info_g, rtol=1e-8, atol=1e-6)
    for k in range(0, d.num_poses, 10):
        p = vals.atPose3(int(d.ids[k]))
        np.testing.assert_allclose(d.poses[k, :3], p.translation(), atol=1e-12)
        np.testing.assert_allclose(
            np.abs(np.dot(d.poses[k, 3:], [*p.rotation().toQuaternion().coeffs()])), 1.0, atol=1e-9
        )


def test_3d_edge_only_chaining_and_toro_euler(data_file):
    """sphere2500.txt (TORO EDGE3, no vertices) chains to sphere2500.g2o's vertices."""
    a = read_g2o(data_file("posegraph", "gtsam", "sphere2500.txt"))
    b = read_g2o(data_file("posegraph", "se-sync", "sphere2500.g2o"))
    assert not a.has_vertices and b.has_vertices
    # Euler (roll, pitch, yaw) -> quaternion as GTSAM's Rot3.Ypr(yaw, pitch, roll)
    fg, _ = gtsam.load3D(str(data_file("posegraph", "gtsam", "sphere2500.txt")))
    for e in range(0, a.num_edges, 97):
        q = fg.at(e).measured().rotation().toQuaternion()
        assert abs(np.dot([q.x(), q.y(), q.z(), q.w()], a.edge_meas[e, 3:])) > 1 - 1e-12
    # the same edges as the g2o file (matched by vertex pair), up to the printed digits
    kb = {(int(i), int(j)): e for e, (i, j) in enumerate(zip(b.edge_i, b.edge_j, strict=True))}
    ea = np.arange(a.num_edges)
    eb = np.array([kb[(int(a.edge_i[e]), int(a.edge_j[e]))] for e in ea])
    dq = 1 - np.abs(np.sum(a.edge_meas[ea, 3:] * b.edge_meas[eb, 3:], 1))
    assert np.max(dq) < 1e-9
    # chaining the first 20 odometry edges gives the first 20 g2o vertices (relative to pose 0)
    np.testing.assert_allclose(a.poses[:20, :3], b.poses[:20, :3] - b.poses[0, :3], atol=2e-5)


def test_missing_information_needs_explicit_default(data_file):
    path = data_file("posegraph", "gtsam", "sphere_smallnoise.graph")
    with pytest.raises(DataFormatError, match="no information"):
        read_g2o(path)
    d = read_g2o(path, default_information=np.eye(6))
    assert d.num_edges == 8647 and d.num_poses == 2200
    np.testing.assert_array_equal(d.edge_info[5], np.eye(6))


def test_round_trip_2d_3d_and_landmarks(tmp_path):
    rng = np.random.default_rng(0)
    text = ["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1.5 0.2 0.3", "VERTEX_SE2 2 3 0.1 -0.2"]
    text += [
        "EDGE_SE2 0 1 1.5 0.2 0.3 10 0.5 0 20 0 30",
        "EDGE_SE2 1 2 1.5 -0.1 -0.5 10 0 0 10 0 10",
    ]
    text += [
        "VERTEX_XY 7 2.0 1.0",
        "EDGE_SE2_XY 0 7 2.0 1.0 4 0.1 5",
        "EDGE_SE2_XY 2 7 -1.0 0.9 4 0 4",
    ]
    p = tmp_path / "a.g2o"
    p.write_text("\n".join(text) + "\n")
    d = read_g2o(p)
    assert d.landmarks.shape == (1, 2) and d.lm_pose.tolist() == [0, 2]
    q = write_g2o(tmp_path / "b.g2o", d)
    d2 = read_g2o(q)
    for f in ("poses", "edge_meas", "edge_info", "landmarks", "lm_meas", "lm_info"):
        np.testing.assert_array_equal(getattr(d, f), getattr(d2, f))
    # 3D with random quaternions and full information
    lines = []
    for k in range(4):
        qv = rng.normal(size=4)
        qv /= np.linalg.norm(qv)
        lines.append(
            f"VERTEX_SE3:QUAT {k} {' '.join(map(str, rng.normal(size=3)))} {' '.join(map(str, qv))}"
        )
    for k in range(3):
        A = rng.normal(size=(6, 6))
        info = A @ A.T + 6 * np.eye(6)
        qv = rng.normal(size=4)
        qv /= np.linalg.norm(qv)
        m = " ".join(repr(float(v)) for v in np.r_[rng.normal(size=3), qv, sym_to_upper(info)])
        lines.append(f"EDGE_SE3:QUAT {k} {k + 1} {m}")
    p3 = tmp_path / "c.g2o"
    p3.write_text("\n".join(lines) + "\n")
    d3 = read_g2o(p3)
    d4 = read_g2o(write_g2o(tmp_path / "d.g2o", d3))
    np.testing.assert_allclose(d3.edge_info, d4.edge_info, rtol=1e-15)
    np.testing.assert_allclose(d3.poses, d4.poses, rtol=1e-15)
    np.testing.assert_allclose(upper_to_sym(sym_to_upper(d3.edge_info[0]), 6), d3.edge_info[0])


def test_toro_noise_modes(tmp_path):
    p = tmp_path / "t.graph"
    p.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 4 0 9 16 0 0\n")
    d = read_g2o(p)  # GTSAM AUTO: pattern a 0 b c 0 0 -> covariance in TORO order
    np.testing.assert_allclose(d.edge_info[0], np.diag([1 / 4, 1 / 9, 1 / 16]))
    d = read_g2o(p, toro_noise="information")
    np.testing.assert_allclose(d.edge_info[0], np.diag([4, 9, 16]))
    p.write_text("VERTEX2 0 0 0 0\nVERTEX2 1 1 0 0\nEDGE2 0 1 1 0 0 4 1 9 16 0 0\n")
    with pytest.raises(DataFormatError, match="not recognised"):
        read_g2o(p)


BAD = [
    ("FOO 1 2 3\n", "unknown record tag"),
    ("VERTEX_SE2 0 0 0\n", "needs 5 tokens"),
    ("VERTEX_SE2 0 0 0 x\n", "not a number"),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n",
        "positive definite",
    ),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 0 0 0\nEDGE_SE2 0 5 1 0 0 1 0 0 1 0 1\n",
        "unknown vertex 5",
    ),
    (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 0 1 0 0\nEDGE_SE2 0 0 1 0 0 1 0 0 1 0 1\n",
        "duplicate vertex",
    ),
    ("VERTEX_SE2 0 0 0 0\n", "no edge records"),
    ("VERTEX_SE2 0 0 0 nan\n", "not finite"),
    ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", "zero norm"),
    ("VERTEX_SE2 0 0 0 0\nVERTEX_SE3:QUAT 1 0 0 0 0 0 0 1\n", "mixes 2D and 3D"),
    ("VERTEX_SE2 1.5 0 0 0\n", "not an integer"),
]


@pytest.mark.parametrize(("text", "msg"), BAD)
def test_malformed_input_names_file_and_line(tmp_path, text, msg):
    p = tmp_path / "bad.g2o"
    p.write_text("# comment\n" + text)
    with pytest.raises(DataFormatError, match=msg) as ei:
        read_g2o(p)
    assert ei.value.path == str(p)
    if msg != "no edge records":
        assert ei.value.line is not None and ei.value.line >= 2


def test_missing_file(tmp_path):
    with pytest.raises(DataFormatError, match="does not exist"):
        read_g2o(tmp_path / "nope.g2o")


# ----------------------------------------------------------------------------- bad information
def _bad_information_file(path, n=8, seed=0):
    """A 3D ring of ``n`` poses (noisy vertices, exact edges, two chords); edge 8 (the closing
    chord 0-4) carries the SE-Sync benchmark's defect: I11 = 1, I12 = 2.5e6 (not PD)."""
    rng = np.random.default_rng(seed)
    truth = [
        gtsam.Pose3(
            gtsam.Rot3.Yaw(2 * np.pi * k / n + np.pi / 2),
            np.array([3 * np.cos(2 * np.pi * k / n), 3 * np.sin(2 * np.pi * k / n), 0.1 * k]),
        )
        for k in range(n)
    ]

    def fmt(v):
        return " ".join(repr(float(x)) for x in v)

    def quat(r):
        q = r.toQuaternion()
        return [q.x(), q.y(), q.z(), q.w()]

    lines = []
    for k, p in enumerate(truth):
        noise = gtsam.Pose3(
            gtsam.Rot3.Rodrigues(*(rng.normal(size=3) * 0.05)), rng.normal(size=3) * 0.2
        )
        q = p.compose(noise)
        lines.append(f"VERTEX_SE3:QUAT {k} {fmt(q.translation())} {fmt(quat(q.rotation()))}")
    good = np.diag([100.0, 100.0, 100.0, 400.0, 400.0, 400.0])
    pairs = [(k, k + 1) for k in range(n - 1)] + [(n - 1, 0), (0, 4), (2, 6)]
    bad = good.copy()
    bad[0, 0] = 1.0
    bad[0, 1] = bad[1, 0] = 2.5e6
    for e, (i, j) in enumerate(pairs):
        m = truth[i].between(truth[j])
        info = bad if e == 8 else good
        lines.append(
            f"EDGE_SE3:QUAT {i} {j} {fmt(m.translation())} {fmt(quat(m.rotation()))} "
            f"{fmt(sym_to_upper(info))}"
        )
    path.write_text("\n".join(lines) + "\n")
    return bad, len(truth) + 9  # the bad matrix and its 1-based line


def _higham_reference(a, floor):
    """Nearest symmetric matrix with eigenvalues >= floor by the polar decomposition (Higham 1988,
    Theorem 2.1, applied to a - floor I): independent of the eigenvalue clipping in the reader."""
    from scipy.linalg import polar

    b = 0.5 * (a + a.T) - floor * np.eye(a.shape[0])
    _, h = polar(b)
    return 0.5 * (b + h) + floor * np.eye(a.shape[0])


def test_bad_information_default_is_a_named_error(tmp_path):
    p = tmp_path / "bad.g2o"
    _, line = _bad_information_file(p)
    with pytest.raises(DataFormatError, match="not positive definite") as ei:
        read_g2o(p)
    assert ei.value.line == line and ei.value.path == str(p)
    with pytest.raises(DataFormatError, match="on_bad_information"):
        read_g2o(p, on_bad_information="ignore")


def test_bad_information_nearest_is_pd_and_nearest(tmp_path):
    from jaxslam.io.g2o import PD_FLOOR_REL

    p = tmp_path / "bad.g2o"
    bad, line = _bad_information_file(p)
    d = read_g2o(p, on_bad_information="nearest")
    assert d.num_edges == 10 and d.repaired_edges == 1 and d.dropped_edges == 0
    (rec,) = d.bad_information
    assert (rec.line, rec.tag, rec.vertex_i, rec.vertex_j, rec.action) == (
        line,
        "EDGE_SE3:QUAT",
        0,
        4,
        "nearest",
    )
    fixed = d.edge_info[8]
    floor = PD_FLOOR_REL * np.max(np.abs(np.linalg.eigvalsh(bad)))
    assert rec.min_eigenvalue == pytest.approx(np.linalg.eigvalsh(bad).min(), rel=1e-9)
    np.testing.assert_allclose(fixed, fixed.T, rtol=0, atol=0)
    np.linalg.cholesky(fixed)  # positive definite
    assert np.linalg.eigvalsh(fixed).min() >= floor * (1 - 1e-6)
    ref = _higham_reference(bad, floor)
    np.testing.assert_allclose(fixed, ref, rtol=1e-9, atol=1e-9 * np.abs(bad).max())
    assert rec.change_frobenius == pytest.approx(np.linalg.norm(ref - bad), rel=1e-9)
    # nothing in the feasible set is closer: random symmetric matrices with eigenvalues >= floor
    rng = np.random.default_rng(1)
    dist = np.linalg.norm(fixed - bad)
    for _ in range(200):
        q, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        w = np.maximum(np.linalg.eigvalsh(bad) + rng.normal(scale=1e5, size=6), floor)
        cand = (q * w) @ q.T if rng.random() < 0.5 else fixed + rng.normal(size=(6, 6)) * 1e3
        cand = 0.5 * (cand + cand.T)
        if np.linalg.eigvalsh(cand).min() >= floor:
            assert np.linalg.norm(cand - bad) >= dist * (1 - 1e-12)
    # the good edges are untouched
    np.testing.assert_array_equal(d.edge_info[0], np.diag([100.0, 100, 100, 400, 400, 400]))


def test_bad_information_drop_names_the_edge(tmp_path):
    p = tmp_path / "bad.g2o"
    _, line = _bad_information_file(p)
    d = read_g2o(p, on_bad_information="drop")
    assert d.num_edges == 9 and d.dropped_edges == 1 and d.repaired_edges == 0
    assert d.bad_information[0].line == line and d.bad_information[0].action == "drop"
    pairs = set(zip(d.ids[d.edge_i].tolist(), d.ids[d.edge_j].tolist(), strict=True))
    assert (0, 4) not in pairs and (2, 6) in pairs


@pytest.mark.parametrize("policy", ["nearest", "drop"])
def test_bad_information_solve_matches_gtsam_loader(tmp_path, policy):
    """Our solve of the loaded graph equals GTSAM's solve of the same graph read by GTSAM's own
    loader (the graph as we loaded it, written back: repaired matrix or edge left out). GTSAM
    also reads the raw file, but factors the non-PD matrix without a check (its noise model's
    R^T R is not the matrix in the file), so that solve is not the same problem."""
    from jaxslam.posegraph import optimize, poses_to_array

    p = tmp_path / "bad.g2o"
    _bad_information_file(p)
    graph, d = load_posegraph(p, on_bad_information=policy, capacity=(128, 384))
    res = optimize(graph)
    ours = poses_to_array(res.values.poses)[: d.num_poses]
    back = write_g2o(tmp_path / "loaded.g2o", d)
    fg, vals = gtsam.readG2o(str(back), True)
    assert fg.size() == d.num_edges
    fg.add(gtsam.PriorFactorPose3(0, vals.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-4)))
    lm = gtsam.LevenbergMarquardtParams()
    lm.setRelativeErrorTol(1e-12)
    lm.setAbsoluteErrorTol(1e-12)
    sol = gtsam.LevenbergMarquardtOptimizer(fg, vals, lm).optimize()
    err_g = fg.error(sol)
    assert float(res.final_error) == pytest.approx(err_g, rel=1e-5, abs=1e-8)
    ref = np.array([sol.atPose3(int(k)).translation() for k in d.ids])
    np.testing.assert_allclose(ours[:, :3], ref, atol=1e-5)
    assert float(res.final_error) < 1e-3 * float(res.initial_error)


def test_pgo_cli_bad_information(tmp_path):
    import json

    from jaxslam.cli.main import main

    p = tmp_path / "bad.g2o"
    p.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1.1 0 0\nVERTEX_SE2 2 2 0.1 0\n"
        "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\nEDGE_SE2 1 2 1 0 0 1 0 0 1 0 1\n"
        "EDGE_SE2 0 2 2 0 0 1 2.5e6 0 1 0 1\n"
    )
    assert main(["pgo", str(p), "--out", str(tmp_path / "e")]) == 2
    assert main(["pgo", str(p), "--bad-information", "drop", "--out", str(tmp_path / "d")]) == 0
    s = json.loads((tmp_path / "d" / "summary.json").read_text())
    assert s["edges"] == 2 and s["bad_information"]["dropped"] == 1
    assert s["bad_information"]["edges"][0]["line"] == 6
    assert s["bad_information"]["edges"][0]["vertex_i"] == 0
